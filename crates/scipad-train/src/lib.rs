//! Training SCIPaD in one process: the step, its configuration and the loop.
//!
//! - [`config`]: the TOML configuration (every hyperparameter, documented defaults).
//! - [`backend`]: flex / ndarray / wgpu / cuda chosen at run time.
//! - [`model`]: DepthNet + the chosen PoseNet as one module.
//! - [`batch`]: samples → host batches → device tensors; [`batch_source`]: batches loaded
//!   ahead, in-process or by decode workers through shared memory.
//! - [`sampler`]: the data order (DistributedSampler semantics); [`schedule`]: the rate.
//! - [`step`]: forward, objective, gradients; [`trainer`]: Adam, the loop, resume.
//! - [`checkpoint`]: checkpoints in the run's store (scipad-store), retention, resume.
//! - [`probe`]: depth predictions and errors against KITTI-layout ground-truth PNGs.

pub mod backend;
pub mod batch;
pub mod batch_source;
pub mod checkpoint;
pub mod config;
pub mod cross_check;
pub mod error;
pub mod evaluate;
pub mod infer;
pub mod model;
pub mod probe;
pub mod sampler;
pub mod schedule;
pub mod step;
pub mod trainer;
pub mod watch;

pub use config::TrainConfig;
pub use error::{Result, TrainError};
