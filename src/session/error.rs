//! The session's own error: what a config, a line or the GP can fail with. The service maps it
//! onto its status-like `ServiceError`; the session knows nothing above it.

use thiserror::Error;

use crate::gp::GpError;

/// What the session can fail with. Messages that name a field use the wire's field names
/// (`config.grid.pitch_x`, `line.values`): clients and tests read them.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum SessionError {
    /// A field of a config or a line is malformed; the message names the field.
    #[error("{0}")]
    Invalid(String),
    /// A prediction was asked for before the first model.
    #[error("the session has no model yet: send a line first")]
    NoModel,
    /// The active set holds no valid pixel (the ESC lost every pixel so far).
    #[error("the active set has no valid pixel")]
    NoValidPixel,
    /// The evolving GP's active set is empty.
    #[error("the evolving active set is empty")]
    EmptyActiveSet,
    /// The GP failed while conditioning or predicting a line.
    #[error("{0}")]
    Gp(#[from] GpError),
    /// The GP failed at a client's points (`Predict`).
    #[error("prediction failed: {0}")]
    Prediction(GpError),
    /// The model predicted NaN or infinity; never sent to a client.
    #[error("the model predicted non-finite values")]
    NonFinite,
    /// Over a per-session rate (the pixel path's chunk rate); the message gives the limit.
    #[error("{0}")]
    RateLimited(String),
    /// Over an operator limit (points per line, grid, inducing set, the session's memory
    /// budget); the message names the limit and the server flag that sets it.
    #[error("{0}")]
    Limit(String),
    /// Replaying the stored lines at a restart failed at `line`.
    #[error("replaying line {line} failed: {source}")]
    Replay {
        /// The stored line.
        line: u32,
        /// Why.
        source: Box<SessionError>,
    },
}

/// A [`SessionError::Limit`] with `msg`.
pub(crate) fn over_limit(msg: impl Into<String>) -> SessionError {
    SessionError::Limit(msg.into())
}

/// A [`SessionError::Invalid`] with `msg`.
pub(crate) fn invalid(msg: impl Into<String>) -> SessionError {
    SessionError::Invalid(msg.into())
}
