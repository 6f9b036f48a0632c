//! The one error type of the service layer. Every variant maps to one gRPC status code, and its
//! message names the offending field, so a client can fix its request without reading our logs.

use thiserror::Error;

/// What a request can fail with.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum ServiceError {
    /// A field of the request is malformed (INVALID_ARGUMENT).
    #[error("{0}")]
    InvalidArgument(String),
    /// Unknown or closed session (NOT_FOUND).
    #[error("{0}")]
    NotFound(String),
    /// The token does not match the session (PERMISSION_DENIED).
    #[error("{0}")]
    PermissionDenied(String),
    /// A server limit is reached (RESOURCE_EXHAUSTED).
    #[error("{0}")]
    ResourceExhausted(String),
    /// The session id asked for is taken (ALREADY_EXISTS).
    #[error("{0}")]
    AlreadyExists(String),
    /// The request is valid but not in this state of the stream (FAILED_PRECONDITION).
    #[error("{0}")]
    FailedPrecondition(String),
    /// The server is shutting down (UNAVAILABLE).
    #[error("{0}")]
    Unavailable(String),
    /// The model could not be built, or the store failed (INTERNAL).
    #[error("{0}")]
    Internal(String),
}

impl ServiceError {
    /// A short label for the `sqdm_errors_total{kind=...}` counter.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::InvalidArgument(_) => "invalid_argument",
            Self::NotFound(_) => "not_found",
            Self::PermissionDenied(_) => "permission_denied",
            Self::ResourceExhausted(_) => "resource_exhausted",
            Self::AlreadyExists(_) => "already_exists",
            Self::FailedPrecondition(_) => "failed_precondition",
            Self::Unavailable(_) => "unavailable",
            Self::Internal(_) => "internal",
        }
    }

    /// The gRPC status code.
    pub fn code(&self) -> tonic::Code {
        match self {
            Self::InvalidArgument(_) => tonic::Code::InvalidArgument,
            Self::NotFound(_) => tonic::Code::NotFound,
            Self::PermissionDenied(_) => tonic::Code::PermissionDenied,
            Self::ResourceExhausted(_) => tonic::Code::ResourceExhausted,
            Self::AlreadyExists(_) => tonic::Code::AlreadyExists,
            Self::FailedPrecondition(_) => tonic::Code::FailedPrecondition,
            Self::Unavailable(_) => tonic::Code::Unavailable,
            Self::Internal(_) => tonic::Code::Internal,
        }
    }
}

/// Longest status message sent. Messages quote client input (an id, a label); unbounded they
/// would make a `grpc-message` header larger than clients accept (h2 resets the stream).
pub const MAX_MESSAGE_CHARS: usize = 512;

impl From<ServiceError> for tonic::Status {
    fn from(e: ServiceError) -> Self {
        let mut m = e.to_string();
        if let Some((cut, _)) = m.char_indices().nth(MAX_MESSAGE_CHARS) {
            m.truncate(cut);
            m.push_str("...");
        }
        tonic::Status::new(e.code(), m)
    }
}
