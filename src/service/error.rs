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
    /// The store failed, or a worker thread died: the server's fault, never a client's
    /// (INTERNAL).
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
    /// A bad field is the client's to fix; a limit reached is RESOURCE_EXHAUSTED; a model that
    /// cannot be built or used on the data so far (no model yet, no valid pixel, the GP failed
    /// on these data or predicted non-finite values) is a matter of the session's state, which
    /// the client changes with more lines: FAILED_PRECONDITION. Only a restart's replay is ours.
    fn from(e: SessionError) -> Self {
        match e {
            SessionError::Invalid(m) => Self::InvalidArgument(m),
            SessionError::RateLimited(m) | SessionError::Limit(m) => Self::ResourceExhausted(m),
            SessionError::NoModel
            | SessionError::NoValidPixel
            | SessionError::EmptyActiveSet
            | SessionError::NonFinite => Self::FailedPrecondition(e.to_string()),
            SessionError::Gp(g) => Self::FailedPrecondition(format!(
                "the model could not be built on the data so far: {g}"
            )),
            SessionError::Prediction(g) => Self::FailedPrecondition(format!(
                "the model could not predict at these points: {g}"
            )),
            e @ SessionError::Replay { .. } => Self::Internal(e.to_string()),
        }
    }
}

impl From<crate::store::StoreError> for ServiceError {
    fn from(e: crate::store::StoreError) -> Self {
        Self::Internal(e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gp::GpError;

    /// What the session reports about the data a client sent is never INTERNAL.
    #[test]
    fn client_caused_session_errors_map_to_client_codes() {
        let gp = || GpError::NotPositiveDefinite {
            matrix: "K",
            index: 0,
            jitter: 1e-6,
        };
        for (e, kind) in [
            (SessionError::Invalid("x".into()), "invalid_argument"),
            (SessionError::NoModel, "failed_precondition"),
            (SessionError::NoValidPixel, "failed_precondition"),
            (SessionError::EmptyActiveSet, "failed_precondition"),
            (SessionError::Gp(gp()), "failed_precondition"),
            (SessionError::Prediction(gp()), "failed_precondition"),
            (SessionError::NonFinite, "failed_precondition"),
            (SessionError::RateLimited("r".into()), "resource_exhausted"),
            (SessionError::Limit("l".into()), "resource_exhausted"),
        ] {
            assert_eq!(ServiceError::from(e.clone()).kind(), kind, "{e:?}");
        }
        let replay = SessionError::Replay {
            line: 3,
            source: Box::new(SessionError::Gp(gp())),
        };
        assert_eq!(ServiceError::from(replay).kind(), "internal");
    }
}
