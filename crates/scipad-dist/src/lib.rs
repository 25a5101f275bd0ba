//! Data-parallel training over gRPC.
//!
//! - [`coordinator`]: `scipad-coord`'s service: rendezvous, leases, commits, heartbeats.
//! - [`worker`]: a worker's loop under the coordinator.
//! - [`ledger`]: which snippets each committed step used, kept in the store across restarts.
//! - [`ring`]: the bandwidth-optimal ring all-reduce between workers over gRPC streams.
//! - [`status`]: the coordinator's status page, `/metrics` and report files over HTTP.
//! - [`flat`]: the model's gradients and BatchNorm buffers as one flat buffer, and back.
//! - [`security`]: the shared secret on every RPC, mutual TLS, and the loopback-only plaintext.
//! - [`env`]: the launchers' environment contracts (torchrun, Kubeflow, Slurm, Indexed Jobs).

pub mod coordinator;
pub mod env;
pub mod error;
pub mod flat;
pub mod ledger;
/// Fault injection for the reliability tests (`SCIPAD_FAULT_KILL`, `SCIPAD_FAULT_STOP`).
pub use scipad_store::fault;
pub mod ring;
pub mod security;
pub mod status;
pub mod worker;

/// The build every process of a run must share.
pub const CODE_VERSION: &str = env!("CARGO_PKG_VERSION");

/// The coordinator's default port.
pub const DEFAULT_PORT: u16 = 29400;

/// SHA-256 (hex) of the run-wide configuration, worker-local keys blanked (see
/// [`scipad_train::checkpoint::config_digest`], which every checkpoint manifest records).
pub use scipad_train::checkpoint::config_digest;
