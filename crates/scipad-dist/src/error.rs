//! Errors of the distributed layer.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum DistError {
    #[error("cannot reach {address}: {message}")]
    Connect { address: String, message: String },
    #[error("the coordinator refused: {0}")]
    Refused(String),
    #[error("ring all-reduce: {0}")]
    Ring(String),
    #[error("the run failed: {0}")]
    RunFailed(String),
    #[error("launcher environment: {0}")]
    Environment(String),
    #[error("cannot listen on {address}: {message}")]
    Listen { address: String, message: String },
    #[error(transparent)]
    Train(#[from] scipad_train::error::TrainError),
    #[error("{0}")]
    Security(String),
    /// A server refused this client's credentials (gRPC `Unauthenticated`).
    #[error("unauthenticated: {0}")]
    Unauthenticated(String),
    #[error("{0}")]
    Io(String),
}

pub type Result<T> = std::result::Result<T, DistError>;

impl From<tonic::Status> for DistError {
    fn from(s: tonic::Status) -> Self {
        match s.code() {
            tonic::Code::InvalidArgument
            | tonic::Code::AlreadyExists
            | tonic::Code::FailedPrecondition => DistError::Refused(s.message().to_string()),
            tonic::Code::Unauthenticated => DistError::Unauthenticated(s.message().to_string()),
            _ => DistError::RunFailed(s.message().to_string()),
        }
    }
}
