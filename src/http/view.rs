//! What the HTTP handlers share ([`HttpState`]) and the JSON views they serve, from domain
//! types (the live page's handlers use them too).

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use serde::Serialize;
use tokio::sync::Semaphore;

use crate::proto::convert::policy_name;
use crate::proto::wire::Wire;
use crate::service::Service;
use crate::session::{FitSummary, Predictor, SessionInfo, epoch_seconds};

/// What the handlers share.
#[derive(Debug, Clone)]
pub struct HttpState {
    /// The service.
    pub svc: Service,
    /// False once shutdown began: `/readyz` answers 503.
    pub ready: Arc<AtomicBool>,
    /// Permits of the whole-grid views (PNG, GSF): at most [`VIEW_CONCURRENCY`] are built at
    /// once, so their memory is that many sessions' largest view, however many requests come.
    pub views: Arc<Semaphore>,
}

/// Whole-grid views built at once; the rest wait their turn.
pub const VIEW_CONCURRENCY: usize = 2;

impl HttpState {
    /// The state of a fresh router.
    pub fn new(svc: Service, ready: Arc<AtomicBool>) -> Self {
        Self {
            svc,
            ready,
            views: Arc::new(Semaphore::new(VIEW_CONCURRENCY)),
        }
    }
}

/// One hyperparameter fit, as JSON.
#[derive(Debug, Serialize)]
pub struct FitView {
    /// Name -> value, physical units (ell or ell_x/ell_y nm, sf/sn/mean V).
    pub hyperparameters: std::collections::BTreeMap<String, f64>,
    /// NLML, `null` if it could not be evaluated.
    pub nlml: Option<f64>,
    /// CG evaluations.
    pub evaluations: u32,
    /// Seconds.
    pub fit_seconds: f64,
    /// The deadline ended the fit.
    pub deadline_hit: bool,
    /// The optimiser converged.
    pub converged: bool,
    /// Why it failed; empty on success.
    pub failure: String,
    /// How it ended against its line's deadline: none, complete, cut, shared, skipped, late.
    pub status: &'static str,
    /// Why it was cut, shared, skipped or late.
    pub reason: String,
}

impl From<&FitSummary> for FitView {
    fn from(f: &FitSummary) -> Self {
        Self {
            hyperparameters: f.hyperparameters.iter().cloned().collect(),
            nlml: f.finite_nlml(),
            evaluations: f.evaluations,
            fit_seconds: f.fit_seconds,
            deadline_hit: f.deadline_hit,
            converged: f.converged,
            failure: f.failure.clone(),
            status: f.status.name(),
            reason: f.reason.clone(),
        }
    }
}

/// A session, as JSON (no token, no data). The enum names are the API's (`METHOD_FITC`), so a
/// person reads the same words in both views.
#[derive(Debug, Serialize)]
pub struct SessionView {
    /// Id.
    pub session_id: String,
    /// Free-form label.
    pub label: String,
    /// e.g. "METHOD_FITC".
    pub method: &'static str,
    /// e.g. "DIP_V_MINUS".
    pub dip: &'static str,
    /// e.g. "SESSION_STATE_ACTIVE".
    pub state: &'static str,
    /// Pixels per line.
    pub pixels_per_line: u32,
    /// Lines of the grid.
    pub lines: u32,
    /// Lines received.
    pub lines_received: u32,
    /// Index of the line received last, -1 if none.
    pub last_line_index: i64,
    /// Lines the model's training points come from (for the evolving GP: its scan-long set).
    pub active_lines: Vec<u32>,
    /// Training points of the current model (for the evolving GP: its set size).
    pub active_points: u32,
    /// Increases with every model built.
    pub model_version: u64,
    /// A fit is queued or running.
    pub fitting: bool,
    /// The last fit.
    pub last_fit: FitView,
    /// Seconds since the epoch.
    pub created_at: f64,
    /// Seconds since the epoch.
    pub updated_at: f64,
    /// e.g. "FEEDFORWARD_POLICY_SELECT".
    pub feedforward: &'static str,
    /// Which predictor made the last prediction ("gp", "previous_line", "linear",
    /// "measured_line").
    pub last_predictor: Option<&'static str>,
    /// Predictions served per predictor.
    pub predictor_lines: BTreeMap<&'static str, u64>,
    /// Each predictor's recent RMS one-line-ahead error, V.
    pub predictor_rms_error: BTreeMap<&'static str, f64>,
    /// Refined predictions of this session by timeliness: on_time, late (withheld), skipped,
    /// and fits cut to a fair share under load (shared).
    pub refined: BTreeMap<&'static str, u64>,
    /// The guard on served values: its bounds in force and the predictions it replaced.
    pub guard: GuardView,
}

/// The guard on served values, as the session view shows it.
#[derive(Debug, Clone, Serialize)]
pub struct GuardView {
    /// Lowest and highest mean the session may serve, V (absent before the first line).
    pub envelope_v: Option<(f64, f64)>,
    /// Largest served change from the line measured last, V.
    pub max_step_v: Option<f64>,
    /// Whether the envelope is the config's bias limits (else derived from the lines).
    pub bias_limits_set: bool,
    /// Predictions replaced by the measured line, by reason.
    pub replacements: BTreeMap<&'static str, u64>,
    /// Noise amplification of the ESC-lag correction (absent when the lag is unknown).
    pub esc_lag_gain: Option<f64>,
    /// The ESC time constant the lag is undone with, s (the stated one unless the measured
    /// lines contradict it).
    pub esc_tau_in_force_s: Option<f64>,
    /// With `esc_likelihood`: the ESC time constant in the GP's likelihood (learned), s.
    pub esc_tau_learned_s: Option<f64>,
}

impl From<&SessionInfo> for SessionView {
    fn from(i: &SessionInfo) -> Self {
        Self {
            session_id: i.session_id.clone(),
            label: i.spec.label.clone(),
            method: i.spec.method.wire_name(),
            dip: i.spec.dip.wire_name(),
            state: i.state.wire_name(),
            pixels_per_line: i.spec.grid.pixels_per_line,
            lines: i.spec.grid.lines,
            lines_received: i.lines_received,
            last_line_index: i.last_line.map_or(-1, i64::from),
            active_lines: i.model_lines.clone(),
            active_points: i.active_points,
            model_version: i.model_version,
            fitting: i.fitting,
            last_fit: (&i.last_fit).into(),
            created_at: epoch_seconds(i.created_at),
            updated_at: epoch_seconds(i.updated_at),
            feedforward: policy_name(i.spec.feedforward),
            last_predictor: i.last_predictor.map(Predictor::name),
            predictor_lines: i
                .predictor_lines
                .iter()
                .map(|(p, n)| (p.name(), *n))
                .collect(),
            predictor_rms_error: i
                .predictor_rms_error
                .iter()
                .map(|(p, e)| (p.name(), *e))
                .collect(),
            refined: BTreeMap::from([
                ("on_time", i.timeliness.on_time),
                ("late", i.timeliness.late),
                ("skipped", i.timeliness.skipped),
                ("shared", i.timeliness.shared),
            ]),
            guard: GuardView {
                envelope_v: i.guard_bounds.map(|b| (b.lo, b.hi)),
                max_step_v: i.guard_bounds.map(|b| b.max_step),
                bias_limits_set: i.spec.guard.bias.is_some(),
                replacements: i
                    .guard_replacements
                    .iter()
                    .map(|(r, n)| (r.name(), *n))
                    .collect(),
                esc_lag_gain: i.esc_lag_gain,
                esc_tau_in_force_s: i.esc_tau_in_force_s,
                esc_tau_learned_s: i.esc_tau_learned_s,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gp::types::Method;
    use crate::session::{Dip, Policy, SessionState};

    /// The JSON view spells every enum as the gRPC API does.
    #[test]
    fn view_names_are_the_api_enum_names() {
        assert_eq!(
            Method::SodSlidingWindow.wire_name(),
            "METHOD_SOD_SLIDING_WINDOW"
        );
        assert_eq!(Dip::VMinus.wire_name(), "DIP_V_MINUS");
        assert_eq!(SessionState::Fitting.wire_name(), "SESSION_STATE_FITTING");
        assert_eq!(policy_name(Policy::Gp), "FEEDFORWARD_POLICY_GP");
        assert_eq!(
            policy_name(Policy::Select {
                lines: 2,
                margin: 0.5
            }),
            "FEEDFORWARD_POLICY_SELECT"
        );
    }
}
