//! One scan's learner as a plain state machine: validated config, the lines received, the active
//! set, the current hyperparameters and posterior. Lines in, predictions out; no async, no I/O,
//! no transport types, so every rule here is unit-tested without a network. A transport decodes
//! its messages into the domain types here ([`SessionConfig`], [`LineInput`]) at its own edge.
//!
//! Parts, bottom up:
//! - [`error`]: [`SessionError`], what a config, a line or the GP can fail with.
//! - [`config`]: the config as asked for ([`SessionConfig`]), the server's defaults and the
//!   operator's limits on a session ([`SessionLimits`]).
//! - [`line`]: line checks ([`LineInput`] -> [`ScanLine`]).
//! - [`forecast`]: the feedforward policy: per line the GP, the previous line or linear
//!   extrapolation, by their one-line-ahead errors on the lines measured.
//! - [`prior`]: a prior map (the other dip's scan) as one more candidate, and its rejection.
//! - [`guard`]: the last check of every value served (finite, within the envelope, a bounded
//!   step from the line measured last), with the measured line as the fallback.
//! - [`spec`]: the config as run ([`SessionSpec`]).
//! - [`budget`]: the memory a session can grow to ([`budget::Footprint`]).
//! - [`outcome`]: predictions, fit summaries, line and fit outcomes, the [`SessionInfo`] view.
//! - `conditioning`: the hyperparameters an active set is conditioned at, predictions from a
//!   model.
//! - `evolving`: the evolving GP's scan-long active set.
//! - [`fit`]: the fit job copied out of a session, and the session's fit state.
//! - [`rate`]: the token bucket of every rate limit (the chunk rate here, `auth`'s request
//!   rates).
//! - [`pixels`]: the pixel path (chunks of a line in progress, a window sliding pixel by pixel),
//!   its state behind narrow methods that take what they read of the session as arguments.
//! - [`machine`]: the [`Session`] itself, composing the parts (each owns its state): the line
//!   path, fits applied, restoring.

pub mod budget;
mod conditioning;
pub mod config;
pub mod dwell;
pub mod error;
mod evolving;
pub mod fit;
pub mod forecast;
pub mod guard;
pub mod line;
pub mod machine;
pub mod outcome;
pub mod pixels;
pub mod prior;
pub mod rate;
pub mod spec;

pub use conditioning::predict_with;
pub use config::SessionLimits;
pub use config::{
    DEFAULT_FIT_BUDGET_FRACTION, Dip, Grid, InitialHyperparameters, MAX_GRID_SIDE, MAX_LABEL_BYTES,
    PriorConfig, PriorMap, SessionConfig, SessionDefaults, SodConfig,
};
pub use error::SessionError;
pub use fit::{FitJob, FitResult};
pub use forecast::{DEFAULT_LINEAR_MARGIN, EscLag, FeedforwardPolicy, Policy, Predictor, Selector};
pub use guard::{Bounds, Guard, GuardLimits, GuardReason, ServedPath};
pub use line::{LineInput, ScanLine, check_line};
pub use machine::Session;
pub use outcome::{
    FitOutcome, FitStatus, FitSummary, LineOutcome, LinePrediction, Phase, PredictionKind,
    SessionInfo, SessionState, Timeliness, epoch_seconds,
};
pub use pixels::{PixelPrediction, PixelsInput, PixelsOutcome};
pub use prior::{PriorModel, PriorReport, PriorStatus};
pub use spec::{NamedPrior, SessionSpec};

#[cfg(test)]
mod durable_tests;
#[cfg(test)]
mod tests;
