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
    /// The coordinator is re-forming the world (a peer was lost) as generation `.0`: the
    /// step in flight is void, and the worker rejoins rather than fails.
    #[error("the world is being re-formed as generation {0}")]
    Reformed(u64),
    /// A call to the coordinator found it gone (UNAVAILABLE, or the connection broke under
    /// the call): a worker reconnects and joins the restarted coordinator's run.
    #[error("the coordinator is unreachable: {0}")]
    CoordinatorLost(String),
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

/// The metadata key of an ABORTED status that means "the world is being re-formed as this
/// generation; rejoin" rather than "the run failed".
pub const REFORMED_METADATA: &str = "scipad-reformed-generation";

/// The status the coordinator answers a survivor's call of a superseded generation with.
pub fn reformed_status(generation: u64) -> tonic::Status {
    let mut s = tonic::Status::aborted(format!(
        "the world is being re-formed as generation {generation} (a worker was lost): rejoin"
    ));
    s.metadata_mut().insert(
        REFORMED_METADATA,
        generation
            .to_string()
            .parse()
            .expect("digits are valid metadata"),
    );
    s
}

impl From<tonic::Status> for DistError {
    fn from(s: tonic::Status) -> Self {
        if let Some(g) = s
            .metadata()
            .get(REFORMED_METADATA)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.parse().ok())
        {
            return DistError::Reformed(g);
        }
        match s.code() {
            tonic::Code::InvalidArgument
            | tonic::Code::AlreadyExists
            | tonic::Code::FailedPrecondition => DistError::Refused(s.message().to_string()),
            tonic::Code::Unauthenticated => DistError::Unauthenticated(s.message().to_string()),
            tonic::Code::Unavailable | tonic::Code::Unknown => {
                DistError::CoordinatorLost(s.message().to_string())
            }
            _ => DistError::RunFailed(s.message().to_string()),
        }
    }
}
