//! The one error type of the GP maths.

use thiserror::Error;

/// What can go wrong in the GP maths. Never a panic: a failed evaluation is reported to the
/// optimiser (which backs off) or to the caller (which keeps its previous model).
#[derive(Debug, Clone, PartialEq, Error)]
pub enum GpError {
    /// A matrix that must be symmetric positive definite was not, even with the largest jitter.
    #[error("{matrix} is not positive definite (pivot {index}, jitter {jitter:e})")]
    NotPositiveDefinite {
        /// Which matrix, e.g. "Kuu".
        matrix: &'static str,
        /// The failing pivot.
        index: usize,
        /// The last jitter tried.
        jitter: f64,
    },
    /// An intermediate result was NaN or infinite.
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
    /// Inputs or parameters of inconsistent shape or out of range.
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// The requested method is not available for this configuration.
    #[error("unsupported: {0}")]
    Unsupported(String),
    /// The optimiser found no point at which the objective could be evaluated.
    #[error("fit failed: {0}")]
    FitFailed(String),
}

/// `Result` with [`GpError`].
pub type Result<T> = std::result::Result<T, GpError>;
