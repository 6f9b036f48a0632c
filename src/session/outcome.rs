//! What the session hands back: predictions, fit summaries, the outcome of a line and of a fit,
//! and the read-only view of a session ([`SessionInfo`]).

use std::time::SystemTime;

use super::forecast::Predictor;
use super::guard::{Bounds, GuardReason};
use super::spec::SessionSpec;
use crate::gp::GpError;
use crate::gp::types::FitReport;

/// Whether a prediction came before or after retraining.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PredictionKind {
    /// Current hyperparameters, conditioned on the new line.
    Provisional,
    /// After the hyperparameter fit.
    Refined,
}

/// How the last fit ended with respect to its line's deadline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FitStatus {
    /// No fit yet (the initial guess).
    #[default]
    None,
    /// The optimiser converged or spent its evaluation budget.
    Complete,
    /// Stopped early so the refined prediction is sent before the line's deadline.
    Cut,
    /// Under load: stopped at a fair share of the time to the deadline, other fits waiting.
    Shared,
    /// Not run: the time left before the deadline could not buy one evaluation; the
    /// provisional prediction stands.
    Skipped,
    /// Finished after the deadline: its model was taken up, its prediction withheld.
    Late,
}

impl FitStatus {
    /// A short name for views and metric labels.
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Complete => "complete",
            Self::Cut => "cut",
            Self::Shared => "shared",
            Self::Skipped => "skipped",
            Self::Late => "late",
        }
    }
}

/// What the last fit (or, before any fit, the initial guess) produced.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FitSummary {
    /// Hyperparameters by name, physical units.
    pub hyperparameters: Vec<(String, f64)>,
    /// NLML at them (NaN if it could not be evaluated; transports must not send it as such).
    pub nlml: f64,
    /// CG function evaluations.
    pub evaluations: u32,
    /// Wall-clock seconds.
    pub fit_seconds: f64,
    /// The deadline ended the fit.
    pub deadline_hit: bool,
    /// The optimiser converged.
    pub converged: bool,
    /// Why the fit or the conditioning failed; empty on success.
    pub failure: String,
    /// How the fit ended with respect to its line's deadline.
    pub status: FitStatus,
    /// Why it was cut, shared, skipped or late; empty otherwise.
    pub reason: String,
    /// The ESC time constant the fit learned, s (with `esc_likelihood`).
    pub esc_tau_s: Option<f64>,
}

impl FitSummary {
    pub(crate) fn from_report(r: &FitReport) -> Self {
        Self {
            hyperparameters: r.hyperparameters.named(),
            nlml: r.nlml,
            evaluations: r.evals as u32,
            fit_seconds: r.elapsed.as_secs_f64(),
            deadline_hit: r.deadline_hit,
            converged: r.converged,
            failure: String::new(),
            status: if r.deadline_hit {
                FitStatus::Cut
            } else {
                FitStatus::Complete
            },
            reason: if r.deadline_hit {
                format!(
                    "stopped after {} evaluations so the prediction is sent before the deadline",
                    r.evals
                )
            } else {
                String::new()
            },
            esc_tau_s: None,
        }
    }

    /// The NLML if it is finite.
    pub fn finite_nlml(&self) -> Option<f64> {
        self.nlml.is_finite().then_some(self.nlml)
    }
}

/// A prediction of one line.
#[derive(Debug, Clone, PartialEq)]
pub struct LinePrediction {
    /// The line predicted.
    pub target_line: u32,
    /// The line whose arrival triggered it.
    pub source_line: u32,
    /// Provisional or refined.
    pub kind: PredictionKind,
    /// Mean per pixel, volts.
    pub mean: Vec<f64>,
    /// Latent variance per pixel, V^2.
    pub variance: Vec<f64>,
    /// sigma_n^2.
    pub noise_variance: f64,
    /// The model that made it.
    pub model_version: u64,
    /// Training points the model used.
    pub points_used: u32,
    /// The fit behind the hyperparameters.
    pub fit: FitSummary,
    /// Which predictor made `mean` (the session's feedforward policy chose it; `variance` is
    /// the GP's whichever it is).
    pub predictor: Predictor,
    /// Why the guard replaced the prediction by the measured line, if it did.
    pub guard: Option<GuardReason>,
    /// The pixel dwell recommended for the target line, when the session's config asks for it.
    pub dwell: Option<super::dwell::DwellAdvice>,
    /// How the prior map fares, if the session has one.
    pub prior: Option<super::prior::PriorReport>,
}

/// What happened to a received line.
#[derive(Debug, Clone, PartialEq)]
pub enum LineOutcome {
    /// The provisional prediction of the next line.
    Predicted(LinePrediction),
    /// The line was the grid's last: there is no next line to predict. What its
    /// acknowledgement reports.
    EndOfGrid {
        /// Distinct lines held.
        lines_received: u32,
        /// The model version after the line.
        model_version: u64,
    },
    /// No valid pixel in the active set yet (the ESC lost every pixel so far), so no model: a
    /// state the client can change by sending valid lines. Why.
    NoData(String),
    /// The GP failed on the data (and there was no earlier model to fall back on): why.
    NoModel(String),
}

/// What applying a finished fit did.
#[derive(Debug, Clone, PartialEq)]
pub enum FitOutcome {
    /// The fit succeeded on the session's current data and its hyperparameters were taken up;
    /// the refined prediction of the next line, unless the grid is complete or the fitted model
    /// could not predict (then `last_fit.failure` says why and the previous model stays).
    Fitted(Option<LinePrediction>),
    /// Lines arrived during the fit: its result is only the next fit's warm start.
    Stale,
    /// The fit failed; the previous model stays.
    Failed(GpError),
}

impl FitOutcome {
    /// The `outcome` label of the `sqdm_fits_total` counter.
    pub fn label(&self) -> &'static str {
        match self {
            Self::Fitted(_) => "ok",
            Self::Stale => "stale",
            Self::Failed(_) => "failed",
        }
    }
}

/// Coarse state for the views.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// No line yet.
    Waiting,
    /// Receiving lines.
    Active,
    /// Every line of the grid received.
    Complete,
}

/// What a client sees of a session's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SessionState {
    /// No line yet.
    Waiting,
    /// Receiving lines, no fit queued or running.
    Active,
    /// A fit is queued or running.
    Fitting,
    /// Every line of the grid received.
    Complete,
}

/// A read-only picture of one session (no token, no data): what the gRPC `GetSession` and the
/// HTTP views show, each in its own encoding.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionInfo {
    /// The session id.
    pub session_id: String,
    /// The config with every default filled in.
    pub spec: SessionSpec,
    /// The state.
    pub state: SessionState,
    /// A fit is queued or running.
    pub fitting: bool,
    /// Distinct lines held.
    pub lines_received: u32,
    /// The line received last.
    pub last_line: Option<u32>,
    /// Increases with every model built.
    pub model_version: u64,
    /// The last fit.
    pub last_fit: FitSummary,
    /// The learned point set (FITC inducing inputs), nm.
    pub inducing_inputs: Vec<(f64, f64)>,
    /// Creation time.
    pub created_at: SystemTime,
    /// Time of the last change.
    pub updated_at: SystemTime,
    /// Training points of the current model.
    pub active_points: u32,
    /// Lines the model's training points come from, ascending.
    pub model_lines: Vec<u32>,
    /// Which predictor made the last prediction.
    pub last_predictor: Option<Predictor>,
    /// The session's refined predictions by timeliness (filled in by the service).
    pub timeliness: Timeliness,
    /// Predictions served per predictor, this scan (not kept across a restart).
    pub predictor_lines: Vec<(Predictor, u64)>,
    /// Each predictor's RMS one-line-ahead error over the last `selection_lines` lines measured,
    /// V (what the select policy chooses by; kept under the GP policy too).
    pub predictor_rms_error: Vec<(Predictor, f64)>,
    /// Predictions the guard replaced this scan, by reason (every reason listed).
    pub guard_replacements: Vec<(GuardReason, u64)>,
    /// The guard's bounds in force (`None` before the first valid pixel, without bias limits).
    pub guard_bounds: Option<Bounds>,
    /// Noise amplification of the ESC-lag correction in force, when the lag is known.
    pub esc_lag_gain: Option<f64>,
    /// The ESC time constant the session corrects with: the stated one unless the measured
    /// lines contradict it, s.
    pub esc_tau_in_force_s: Option<f64>,
    /// Lines received at a pixel dwell of their own, this scan.
    pub lines_other_dwell: u32,
    /// With `esc_likelihood`: the ESC time constant in the GP's likelihood, s.
    pub esc_tau_learned_s: Option<f64>,
    /// How the prior map fares, if the session has one.
    pub prior: Option<super::prior::PriorReport>,
}

/// A session's refined predictions by how they met their lines' deadlines.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Timeliness {
    /// Sent before the deadline.
    pub on_time: u64,
    /// Ready after it, withheld.
    pub late: u64,
    /// Not fitted: no evaluation fitted before the deadline.
    pub skipped: u64,
    /// Fits cut to a fair share of their window because other fits waited.
    pub shared: u64,
}

/// Seconds since the epoch (0 before it).
pub fn epoch_seconds(t: SystemTime) -> f64 {
    t.duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}
