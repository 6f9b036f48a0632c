//! The one error type of the service layer. Every variant is one status a transport reports (the
//! gRPC adapter maps each to one status code), and its message names the offending field, so a
//! client can fix its request without reading our logs.

use thiserror::Error;

use crate::session::SessionError;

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
}

impl From<SessionError> for ServiceError {
    /// A bad field is the client's to fix; asking before the first model is a matter of state;
    /// anything the GP did is ours.
    fn from(e: SessionError) -> Self {
        match e {
            SessionError::Invalid(m) => Self::InvalidArgument(m),
            SessionError::NoModel => Self::FailedPrecondition(e.to_string()),
            SessionError::RateLimited(m) => Self::ResourceExhausted(m),
            other => Self::Internal(other.to_string()),
        }
    }
}

impl From<crate::store::StoreError> for ServiceError {
    fn from(e: crate::store::StoreError) -> Self {
        Self::Internal(e.to_string())
    }
}
