//! One error type for the data layer. Every variant names the file it came from, so a
//! user with 180 GB of KITTI can find the one bad frame without a debugger.

use std::path::PathBuf;

pub type Result<T, E = DataError> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The file could not be opened or read (missing, permissions, short read).
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A text file has a line that does not parse (split files, poses, calibration values).
    #[error("{path}:{line}: {message}")]
    Parse {
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        message: String,
    },
    /// A calibration (or intrinsics) file lacks a key we need.
    #[error("{path}: missing key `{key}`")]
    MissingKey { path: PathBuf, key: String },
    /// An image that is truncated, corrupt or in an unexpected format.
    #[error("{path}: cannot decode image: {message}")]
    Image { path: PathBuf, message: String },
    /// A binary file with the wrong size or content (e.g. a LiDAR scan whose size is not
    /// a multiple of 16 bytes).
    #[error("{path}: {message}")]
    Format { path: PathBuf, message: String },
    /// A frame that a snippet needs (a neighbour, usually) does not exist.
    #[error("{path}: frame not found (needed as offset {offset} of snippet `{snippet}`)")]
    MissingFrame {
        path: PathBuf,
        offset: i32,
        snippet: String,
    },
    /// Object storage (S3 or other) failed for this location.
    #[error("{location}: object store: {message}")]
    Store { location: String, message: String },
    /// Invalid options given by the caller (not tied to a file).
    #[error("invalid option: {0}")]
    Invalid(String),
}

impl DataError {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.into(),
            source,
        }
    }
    pub fn parse(path: impl Into<PathBuf>, line: usize, message: impl Into<String>) -> Self {
        DataError::Parse {
            path: path.into(),
            line,
            message: message.into(),
        }
    }
    pub fn image(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        DataError::Image {
            path: path.into(),
            message: message.into(),
        }
    }
    pub fn format(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        DataError::Format {
            path: path.into(),
            message: message.into(),
        }
    }
}
