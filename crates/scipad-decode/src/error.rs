//! Errors of the decode workers and of the pool that drives them.

use std::path::PathBuf;

/// Everything that can go wrong between the trainer and its decoders. Messages name the
/// service, the decoder slot or the snippet (and, for decode failures, the decoder's own
/// message, which names the frame's path).
#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    /// An iceoryx2 call failed (node, service, port creation; send; receive).
    #[error("shared memory ({what}): {message}")]
    Ipc { what: String, message: String },
    /// Configuration that cannot work (sizes, windows, service names).
    #[error("invalid decode configuration: {0}")]
    Config(String),
    /// The data layer failed in this process (opening the dataset, the in-process check).
    #[error(transparent)]
    Data(#[from] scipad_data::DataError),
    /// A decoder could not decode snippet `index`; `message` is the decoder's error (it names
    /// the frame's path). Returned by [`crate::DecodePool::next_sample`] once the error
    /// budget is spent.
    #[error("snippet {index}: {message} (decoder {slot}; {skipped} snippet(s) skipped before, budget {budget})")]
    Snippet {
        index: usize,
        slot: u32,
        message: String,
        skipped: usize,
        budget: usize,
    },
    /// A decoder process could not be started, or died more often than allowed.
    #[error("decoder {slot}: {message}")]
    Decoder { slot: u32, message: String },
    /// Nothing arrived for too long.
    #[error("no snippet arrived for {waited_s:.1} s while waiting for snippet {index}: {detail}")]
    Stalled {
        index: usize,
        waited_s: f64,
        detail: String,
    },
    /// A decoder runs with other options than this pool (a sidecar started differently).
    #[error("decoder {slot} runs another configuration: {message}")]
    Mismatch { slot: u32, message: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

pub type Result<T, E = DecodeError> = std::result::Result<T, E>;

pub(crate) fn ipc(what: impl Into<String>, e: impl std::fmt::Debug) -> DecodeError {
    DecodeError::Ipc {
        what: what.into(),
        message: format!("{e:?}"),
    }
}
