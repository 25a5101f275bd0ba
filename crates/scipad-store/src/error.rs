//! The crate's error type. Every variant names the URL of what it is about.

/// Errors of the storage layer.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The store URL could not be understood or the store could not be opened.
    #[error("store `{url}`: {message}")]
    Open { url: String, message: String },
    /// An object-store request failed (network, permissions, missing object, ...).
    #[error("{location}: {source}")]
    Request {
        location: String,
        #[source]
        source: object_store::Error,
    },
    /// A conditional create found the object already there: the checkpoint (or the
    /// evaluation result) was committed before, by this process or another.
    #[error("{location} already exists (conditional create refused to overwrite it)")]
    AlreadyExists { location: String },
    /// No checkpoint with a manifest at this location.
    #[error("no checkpoint at {location} (no manifest.json: never committed, or deleted)")]
    NotFound { location: String },
    /// A manifest (or another JSON document of the store) that cannot be used.
    #[error("{location}: {message}")]
    Invalid { location: String, message: String },
    /// A stored part does not match its manifest entry (size or SHA-256).
    #[error("checkpoint {checkpoint} is corrupt: part `{part}`: {reason}")]
    Corrupt {
        /// URL of the checkpoint folder.
        checkpoint: String,
        /// Part name, e.g. `model.bpk`.
        part: String,
        reason: String,
    },
    /// The caller passed something unusable (a bad part name, a duplicate part, ...).
    #[error("{0}")]
    Usage(String),
}

impl StoreError {
    /// True for [`StoreError::AlreadyExists`]: a conditional create lost (an idempotent
    /// writer treats this as "somebody already did it").
    pub fn is_already_exists(&self) -> bool {
        matches!(self, StoreError::AlreadyExists { .. })
    }

    /// True for [`StoreError::Corrupt`].
    pub fn is_corrupt(&self) -> bool {
        matches!(self, StoreError::Corrupt { .. })
    }

    pub(crate) fn request(location: impl Into<String>, source: object_store::Error) -> Self {
        let location = location.into();
        match source {
            object_store::Error::AlreadyExists { .. } => StoreError::AlreadyExists { location },
            source => StoreError::Request { location, source },
        }
    }
}

/// Result with [`StoreError`].
pub type Result<T, E = StoreError> = std::result::Result<T, E>;
