//! Decode workers (issue 7): snippets are read, decoded, resized and augmented in separate
//! `scipad-decode` processes and handed to the trainer through iceoryx2 shared memory.
//!
//! ```text
//! trainer process                                 scipad-decode processes (K)
//! DecodePool ──Task{seq,index,epoch}──> P/tasks/<slot> ──> SnippetLoader::load(index)
//!     ^                                                        │ planes written into a
//!     └──SharedSample (zero copy) <── P/samples <──────────────┘ loaned shm chunk
//! ```
//! - [`DecodePool::spawn`] starts K decoders, [`DecodePool::connect`] uses sidecars.
//! - [`DecodePool::request`] queues indices; [`DecodePool::next_sample`] yields them in
//!   that order, each exactly once, as [`SharedSample`]s (payload in shared memory).
//! - `scipad_train::batch::HostBatch::from_shared` stacks them into a batch (the one copy
//!   out of shared memory; a u8 payload is converted to f32 during it).
//!
//! See [`pool`] for flow control and faults, [`wire`] for the services and the header,
//! [`layout`] for the payload.

pub mod cli;
pub mod config;
pub mod decoder;
pub mod error;
pub mod layout;
pub mod pool;
pub mod wire;

pub use config::{DecodeConfig, IntrinsicsConfig, KindConfig};
pub use decoder::{run_decoder, DecoderArgs, Exit};
pub use error::{DecodeError, Result};
pub use layout::{Element, Layout};
pub use pool::{
    resolve_program, set_default_program, DecodePool, Plane, PoolOptions, PoolStats, SharedSample,
    SkippedSnippet,
};
pub use wire::SampleHeader;
