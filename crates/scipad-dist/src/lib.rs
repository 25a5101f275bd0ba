//! Data-parallel training over gRPC.
//!
//! - [`coordinator`]: `scipad-coord`'s service: rendezvous, leases, commits, heartbeats.
//! - [`worker`]: a worker's loop under the coordinator.
//! - [`ring`]: the bandwidth-optimal ring all-reduce between workers over gRPC streams.
//! - [`flat`]: the model's gradients and BatchNorm buffers as one flat buffer, and back.
//! - [`env`]: the launchers' environment contracts (torchrun, Kubeflow, Slurm, Indexed Jobs).

pub mod coordinator;
pub mod env;
pub mod error;
pub mod flat;
pub mod ring;
pub mod worker;

use scipad_train::config::TrainConfig;
use sha2::{Digest, Sha256};

/// The build every process of a run must share.
pub const CODE_VERSION: &str = env!("CARGO_PKG_VERSION");

/// The coordinator's default port.
pub const DEFAULT_PORT: u16 = 29400;

/// SHA-256 (hex) of the run-wide configuration: the TOML with the worker-local keys
/// (`data.path`, `run.backend`, `run.store`, `data.loader_threads`) blanked, since each
/// worker may mount the data, pick its backend and size its loader differently.
pub fn config_digest(config: &TrainConfig) -> String {
    let mut c = config.clone();
    c.data.path.clear();
    c.run.store.clear();
    c.data.loader_threads = 0;
    c.run.backend = scipad_train::config::BackendKind::Flex;
    Sha256::digest(c.to_toml().as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}
