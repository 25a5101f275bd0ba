//! Why training could not start or go on.

use std::path::PathBuf;

/// Everything the training crate can fail with. Each message names the file, key or part.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The configuration file could not be read.
    #[error("{path}: {source}")]
    ConfigIo {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The configuration is not valid TOML, has an unknown key or a value of the wrong type
    /// (`origin` is the file or `--set`; the message carries the line and column).
    #[error("{origin}: {message}")]
    ConfigParse { origin: String, message: String },
    /// A configuration value is out of range.
    #[error("config key `{key}`: {message}")]
    ConfigValue { key: String, message: String },
    /// The backend was not compiled into this binary, or has no device.
    #[error("backend `{backend}`: {message}")]
    Backend { backend: String, message: String },
    /// The dataset could not be opened or a sample could not be loaded.
    #[error("data: {0}")]
    Data(scipad_data::error::DataError),
    /// A network refused its input.
    #[error("model: {0}")]
    Model(String),
    /// Samples could not be put into one batch.
    #[error("batch: {0}")]
    Batch(String),
    /// A thread or other runtime resource could not be started.
    #[error("runtime: {0}")]
    Runtime(String),
    /// The objective refused its input.
    #[error("objective: {0}")]
    Objective(scipad_objective::ObjectiveError),
    /// The loss became NaN or infinite.
    #[error("step {step}: the loss is {value} (photometric {photometric}, smoothness {smoothness}); stopping (the weights may already hold NaN: resume from the last checkpoint, e.g. with a lower learning rate)")]
    NonFiniteLoss {
        step: u64,
        value: f32,
        photometric: f32,
        smoothness: f32,
    },
    /// The step's gradients held NaN or infinity (`optim.non_finite_gradients`): with `stop`
    /// at the first such step, with `skip` after `optim.max_consecutive_skips` in a row.
    #[error("step {step}: the gradients hold NaN or infinity ({in_a_row} step(s) in a row, {skipped} skipped in this run); stopping with the weights of step {applied} (resume from a checkpoint, e.g. with a lower learning rate)")]
    NonFiniteGradients {
        step: u64,
        in_a_row: u32,
        skipped: u64,
        applied: u64,
    },
    /// The checkpoint store could not be opened or answered with an error.
    #[error("store: {0}")]
    Store(String),
    /// A run cannot resume (or must not start over) as `run.resume` asks.
    #[error("resume: {0}")]
    Resume(String),
    /// A checkpoint could not be written or read.
    #[error("checkpoint {path}: {message}")]
    Checkpoint { path: PathBuf, message: String },
}

// Not `#[from]`: that would also make them the `source`, and error reports would print the
// message twice.
impl From<scipad_data::error::DataError> for TrainError {
    fn from(e: scipad_data::error::DataError) -> Self {
        TrainError::Data(e)
    }
}

impl From<scipad_objective::ObjectiveError> for TrainError {
    fn from(e: scipad_objective::ObjectiveError) -> Self {
        TrainError::Objective(e)
    }
}

pub type Result<T, E = TrainError> = std::result::Result<T, E>;
