//! The state machine: one scan's learner with its lines, active set, hyperparameters and
//! posterior. Lines in, predictions out; no async, no I/O, so every rule is unit-tested without
//! a network.
//!
//! Pixel `(i, line)` sits at `(origin_x + i * pitch_x, origin_y + line * pitch_y)`. The active set
//! is the `active_lines` received lines with the highest indices not above the line received last
//! (the paper's "last five scanned lines"); invalid pixels (ESC lost the dip) are left out.
//!
//! The evolving GP (`Method::SodEvolving`) is the exception: its active set lives for the whole
//! scan (see `super::evolving` and [`Session::accept_line`]).
//!
//! The session composes its parts, each owning its state behind narrow methods: the fit's
//! (`super::fit::FitState`), the evolving GP's (`super::evolving::EvolvingState`), the
//! feedforward policy's ([`Selector`]), the guard's ([`Guard`]) and the pixel path's; the
//! conditioning (`super::conditioning`) and the memory budget ([`super::budget`]) are computed
//! from borrowed state.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::SystemTime;

use faer::Mat;

mod accept;
mod fitting;
mod pixels;
mod restore;

use super::budget::{Footprint, Holding, SessionLimits};
use super::conditioning::predict_with;
use super::config::SessionDefaults;
use super::error::SessionError;
use super::evolving::EvolvingState;
use super::fit::FitState;
use super::forecast::{Predictor, Selector};
use super::guard::{self, Bounds, Guard, GuardReason, ServedPath};
use super::line::{LineInput, ScanLine, check_line};
use super::outcome::{FitSummary, LinePrediction, Phase, SessionInfo, SessionState};
use super::pixels::PixelState;
use super::prior::{PriorModel, PriorReport};
use super::spec::SessionSpec;
use crate::gp::lag::{LagData, LagLine};
use crate::gp::lagfit::TauSpec;
use crate::gp::prior::Prior;
use crate::gp::spec::CheckedSpec;
use crate::gp::types::{Dataset, Hyperparameters, Posterior};

/// One scan's learner.
#[derive(Debug)]
pub struct Session {
    pub(super) spec: SessionSpec,
    pub(super) checked: CheckedSpec,
    pub(super) lines: BTreeMap<u32, ScanLine>,
    /// Index of the line received last (not necessarily the highest).
    newest: Option<u32>,
    pub(super) hyp: Option<Hyperparameters>,
    /// Lowest line of the active set the learned point set (FITC inducing inputs) was placed for.
    points_anchor: Option<u32>,
    /// Training points the current point set's size was chosen for.
    points_n: usize,
    pub(super) posterior: Option<Arc<dyn Posterior>>,
    /// `Some` once a `SodEvolving` session has data.
    evolving: Option<EvolvingState>,
    pub(super) model_version: u64,
    data_version: u64,
    /// The next fit's deadline and cap, and how the last fit ended.
    fit: FitState,
    last_prediction: Option<LinePrediction>,
    /// Whether the last line's conditioning reused the previous factorisation (`None`: it
    /// failed).
    last_conditioning_reused: Option<bool>,
    /// Why replaying the stored lines failed at a restart (evolving GP), for `resume`.
    replay_failure: Option<SessionError>,
    created_at: SystemTime,
    pub(super) updated_at: SystemTime,
    /// The feedforward policy's one-line-ahead scores (not persisted: a restart scores afresh).
    pub(super) selector: Selector,
    /// The pixel path (partial lines); idle until the first chunk.
    pub(super) pixels: PixelState,
    /// The last check of everything served (not persisted: rebuilt from the stored lines).
    pub(super) guard: Guard,
    /// Lines received at a pixel dwell of their own (not persisted, as their dwells).
    pub(super) lines_other_dwell: u32,
    /// With `esc_likelihood`: `log tau` of the lag in the GP's likelihood, the stated one until
    /// a fit learns it (not persisted: a restart starts from the stated one).
    pub(super) esc_log_tau: Option<f64>,
    /// The prior map and what was learned of it (not persisted: refitted from the stored
    /// lines, judged afresh).
    pub(super) prior: Option<PriorModel>,
}

impl Session {
    /// A fresh session.
    pub fn new(spec: SessionSpec) -> Result<Self, SessionError> {
        let checked = spec.checked()?;
        let now = SystemTime::now();
        let selector = Selector::new(spec.feedforward, spec.esc_lag)
            .with_linear_margin(spec.selection_linear_margin);
        let guard = Guard::new(spec.guard);
        let esc_log_tau = spec
            .esc_lag
            .filter(|_| spec.esc_likelihood)
            .map(|l| l.tau_s.ln());
        let prior = spec.prior.clone().map(|m| {
            PriorModel::new(
                m,
                spec.grid.pixels_per_line as usize,
                spec.grid.lines as usize,
            )
        });
        Ok(Self {
            prior,
            spec,
            checked,
            lines: BTreeMap::new(),
            newest: None,
            hyp: None,
            points_anchor: None,
            points_n: 0,
            posterior: None,
            evolving: None,
            model_version: 0,
            data_version: 0,
            fit: FitState::default(),
            last_prediction: None,
            last_conditioning_reused: None,
            replay_failure: None,
            created_at: now,
            updated_at: now,
            selector,
            pixels: PixelState::default(),
            guard,
            lines_other_dwell: 0,
            esc_log_tau,
        })
    }

    /// The validated config.
    pub fn spec(&self) -> &SessionSpec {
        &self.spec
    }

    /// The lines received, by index.
    pub fn lines(&self) -> &BTreeMap<u32, ScanLine> {
        &self.lines
    }

    /// Index of the line received last.
    pub fn newest_line(&self) -> Option<u32> {
        self.newest
    }

    /// Increases with every model built.
    pub fn model_version(&self) -> u64 {
        self.model_version
    }

    /// Increases with every line taken; a fit job made at one version is stale at another.
    pub fn data_version(&self) -> u64 {
        self.data_version
    }

    /// Each predictor's recent RMS one-line-ahead error, V: what the feedforward policy
    /// chooses by.
    pub fn predictor_rms_errors(&self) -> Vec<(Predictor, f64)> {
        self.selector.rms_errors()
    }

    /// Summary of the last fit.
    pub fn last_fit(&self) -> &FitSummary {
        self.fit.summary()
    }

    /// The current hyperparameters.
    pub fn hyperparameters(&self) -> Option<&Hyperparameters> {
        self.hyp.as_ref()
    }

    /// The current posterior.
    pub fn posterior(&self) -> Option<Arc<dyn Posterior>> {
        self.posterior.clone()
    }

    /// The most recent prediction of any kind (for the image).
    pub fn last_prediction(&self) -> Option<&LinePrediction> {
        self.last_prediction.as_ref()
    }

    /// Whether the last accepted line was conditioned on by reusing the previous model's
    /// factorisation (`Some(false)`: afresh; `None`: conditioning failed).
    pub fn last_conditioning_reused(&self) -> Option<bool> {
        self.last_conditioning_reused
    }

    /// Creation time.
    pub fn created_at(&self) -> SystemTime {
        self.created_at
    }

    /// Time of the last change.
    pub fn updated_at(&self) -> SystemTime {
        self.updated_at
    }

    /// Waiting, active or complete.
    pub fn phase(&self) -> Phase {
        if self.lines.is_empty() {
            Phase::Waiting
        } else if self.lines.len() as u32 == self.spec.grid.lines {
            Phase::Complete
        } else {
            Phase::Active
        }
    }

    /// Checks a line against the grid. Errors name the field and, for a bad value, the pixel.
    pub fn validate_line(
        &self,
        line: LineInput,
        defaults: &SessionDefaults,
    ) -> Result<ScanLine, SessionError> {
        check_line(&self.spec.grid, line, defaults)
    }

    /// The lines of the active set, ascending.
    pub fn active_lines(&self) -> Vec<u32> {
        let Some(newest) = self.newest else {
            return Vec::new();
        };
        let mut v: Vec<u32> = self
            .lines
            .range(..=newest)
            .rev()
            .take(self.spec.active_lines as usize)
            .map(|(&k, _)| k)
            .collect();
        v.reverse();
        v
    }

    /// What stored line `k` trains on: with the ESC's lag undone where it was (by the pixel
    /// path, with the feedforward the client sent; or under SELECT with the mean served),
    /// else as measured. Panics if `k` is not stored.
    pub(super) fn training_values(&self, k: u32) -> &[f64] {
        self.pixels.training_values(&self.lines[&k], &self.selector)
    }

    /// The training data: the valid pixels of the active set. `None` if there is none.
    pub fn active_dataset(&self) -> Option<Dataset> {
        self.active_training().map(|(d, _)| d)
    }

    /// The training data and, with `esc_likelihood`, how its rows were seen through the ESC's
    /// lag. A served line whose every pixel is valid enters as measured, with the feedforward
    /// it was scanned with; any other (the scan's first line, fed forward with a constant far
    /// from the surface; a line with invalid pixels, which cuts the ESC's recursion) enters as
    /// today, with the lag undone where it was, as observations of the surface itself.
    pub(super) fn active_training(&self) -> Option<(Dataset, Option<LagData>)> {
        let g = &self.spec.grid;
        let dwell = self
            .spec
            .esc_lag
            .filter(|_| self.esc_log_tau.is_some())
            .map(|l| l.pixel_dwell_s);
        let (mut xs, mut ys) = (Vec::new(), Vec::new());
        let (mut lines, mut feedforward) = (Vec::new(), Vec::new());
        for k in self.active_lines() {
            let line = &self.lines[&k];
            let lagged = dwell
                .filter(|_| line.valid.iter().all(|&v| v))
                .and_then(|d| {
                    let (m, f) = self.selector.measured_with_feedforward(k)?;
                    (m.len() == line.values.len() && f.len() == m.len()).then_some((d, f))
                });
            if let Some((d, f)) = lagged {
                for (i, &v) in line.values.iter().enumerate() {
                    xs.push(g.position(i as u32, k));
                    ys.push(v);
                }
                feedforward.extend_from_slice(f);
                // A line scanned at a dwell of its own lags by that dwell.
                lines.push(LagLine {
                    len: f.len(),
                    pixel_dwell_s: line.pixel_dwell_s.unwrap_or(d),
                });
                continue;
            }
            let before = ys.len();
            for (i, (&v, &ok)) in self.training_values(k).iter().zip(&line.valid).enumerate() {
                if ok {
                    xs.push(g.position(i as u32, k));
                    ys.push(v);
                }
            }
            let count = ys.len() - before;
            feedforward.resize(ys.len(), 0.0);
            lines.push(LagLine::unlagged(count));
        }
        if ys.is_empty() {
            return None;
        }
        let x = Mat::from_fn(xs.len(), 2, |i, j| if j == 0 { xs[i].0 } else { xs[i].1 });
        let data = Dataset::new(x, ys).ok()?;
        let lag = dwell.map(|_| LagData { lines, feedforward });
        Some((data, lag))
    }

    /// The lag's time constant in the GP's likelihood and its prior, with `esc_likelihood`:
    /// log-normal around the stated value, one factor of 2 per standard deviation (nobody knows
    /// an ESC's effective time constant better; a quarter or four times the stated value is 2
    /// standard deviations out, 2 nats, which a few lines of data outweigh).
    pub(super) fn esc_tau_spec(&self) -> Option<TauSpec> {
        let log_tau = self.esc_log_tau?;
        let stated = self.spec.esc_lag?.tau_s.ln();
        Some(TauSpec {
            log_tau,
            prior: Prior::Gaussian {
                mean: stated,
                std: std::f64::consts::LN_2,
            },
        })
    }

    /// Lines the current training points come from, ascending: the evolving GP's set (which can
    /// reach far below the newest line), or the active lines.
    pub fn model_lines(&self) -> Vec<u32> {
        match &self.evolving {
            Some(ev) => ev.lines(),
            None => self.active_lines(),
        }
    }

    /// Training points of the current model: the evolving GP's set size, or what the posterior
    /// uses; 0 before a model.
    pub fn model_points(&self) -> usize {
        match &self.evolving {
            Some(ev) => ev.len(),
            None => self.posterior.as_ref().map_or(0, |p| p.points_used()),
        }
    }

    /// The training data of the next fit: the evolving GP's set (oldest first) or the valid
    /// pixels of the active lines.
    pub fn training_dataset(&self) -> Option<Dataset> {
        match &self.evolving {
            Some(ev) => ev.dataset(),
            None => self.active_dataset(),
        }
    }

    /// The newest stored line at or below `upto` with a valid pixel, as measured, its invalid
    /// pixels filled ([`guard::measured_reference`]).
    pub(super) fn measured_reference(&self, upto: u32) -> Option<Vec<f64>> {
        guard::measured_reference(&self.lines, upto)
    }

    /// The guard's bounds in force (`None` before a valid pixel, without bias limits).
    pub fn guard_bounds(&self) -> Option<Bounds> {
        self.guard.bounds()
    }

    /// What `Predict` at `points` is checked against: the bounds, and per point the measured
    /// value at the nearest pixel of the nearest stored line ([`guard::point_references`]).
    /// Taken under the session's lock; the prediction itself runs outside it.
    pub fn point_references(&self, points: &[(f64, f64)]) -> Option<(Option<Bounds>, Vec<f64>)> {
        let refs = guard::point_references(&self.spec.grid, &self.lines, points)?;
        Some((self.guard.bounds(), refs))
    }

    /// Counts replacements the service's guard made on `Predict` points outside the lock.
    pub fn count_point_replacements(&mut self, reasons: &[Option<GuardReason>]) {
        for r in reasons.iter().flatten() {
            self.guard.count(ServedPath::Points, *r);
        }
    }

    /// Predicts at arbitrary points from the current model.
    pub fn predict_points(
        &self,
        points: &[(f64, f64)],
    ) -> Result<crate::gp::types::Predictive, SessionError> {
        let post = self.posterior.clone().ok_or(SessionError::NoModel)?;
        predict_with(post.as_ref(), points)
    }

    /// The active-set line the learned point set was placed for (saved with the model, so a
    /// restored FITC session slides its inducing inputs exactly as an uninterrupted one).
    pub fn points_anchor(&self) -> Option<u32> {
        self.points_anchor
    }

    /// What the session holds now ([`SessionSpec::footprint_of`]): its lines with `extra_lines`
    /// more, `store_lines` lines in the store, the model of its current training set.
    pub fn footprint(
        &self,
        limits: &SessionLimits,
        extra_lines: u64,
        store_lines: u64,
    ) -> Footprint {
        self.spec
            .footprint_of(limits, self.holding(), extra_lines, store_lines)
    }

    /// Checks that taking one more line keeps the session within its memory budget
    /// ([`SessionSpec::check_growth`]).
    pub fn check_growth(
        &self,
        limits: &SessionLimits,
        new_line: bool,
        store_lines: u64,
    ) -> Result<(), SessionError> {
        self.spec
            .check_growth(limits, self.holding(), new_line, store_lines)
    }

    /// What the session holds, as the memory budget counts it.
    fn holding(&self) -> Holding {
        Holding {
            lines: self.lines.len() as u64,
            model_points: self.model_points(),
            points: self
                .hyp
                .as_ref()
                .and_then(|h| h.points.as_ref())
                .map(|p| p.nrows()),
        }
    }

    /// The evolving GP's set, if the session has one.
    #[cfg(test)]
    pub(super) fn evolving(&self) -> Option<&EvolvingState> {
        self.evolving.as_ref()
    }

    /// What a client sees of the session (no token, no data). `fitting`: a fit is queued or
    /// running (the service knows, the session does not).
    pub fn info(&self, id: &str, fitting: bool) -> SessionInfo {
        SessionInfo {
            session_id: id.to_string(),
            spec: self.spec.clone(),
            state: self.state(fitting),
            fitting,
            lines_received: self.lines.len() as u32,
            last_line: self.newest,
            model_version: self.model_version,
            last_fit: self.fit.summary().clone(),
            inducing_inputs: self
                .hyp
                .as_ref()
                .and_then(|h| h.points.as_ref())
                .map(|p| {
                    (0..p.nrows())
                        .map(|i| (p[(i, 0)], if p.ncols() > 1 { p[(i, 1)] } else { 0.0 }))
                        .collect()
                })
                .unwrap_or_default(),
            created_at: self.created_at,
            updated_at: self.updated_at,
            active_points: self.model_points() as u32,
            model_lines: self.model_lines(),
            last_predictor: self.last_prediction.as_ref().map(|p| p.predictor),
            timeliness: Default::default(),
            predictor_lines: self
                .selector
                .served()
                .iter()
                .map(|(p, n)| (*p, *n))
                .collect(),
            predictor_rms_error: self.selector.rms_errors(),
            guard_replacements: self.guard.replacements(),
            guard_bounds: self.guard.bounds(),
            esc_lag_gain: self.selector.lag().map(|l| l.gain()),
            esc_tau_in_force_s: self.selector.lag().map(|l| l.tau_s),
            lines_other_dwell: self.lines_other_dwell,
            esc_tau_learned_s: self.esc_log_tau.map(f64::exp),
            prior: self.prior_report(),
        }
    }

    /// How the prior map fares, if the session has one.
    pub fn prior_report(&self) -> Option<PriorReport> {
        self.prior.as_ref().map(PriorModel::report)
    }

    /// Refits the prior's scale on the recent stored lines up to the newest, as the session
    /// trains on them.
    pub(super) fn refit_prior(&mut self) {
        let Some(newest) = self.newest else { return };
        if self.prior.is_none() {
            return;
        }
        let keys: Vec<u32> = self
            .lines
            .range(..=newest)
            .rev()
            .take(5)
            .map(|(&k, _)| k)
            .collect();
        let owned: Vec<(u32, Vec<f64>, Vec<bool>)> = keys
            .into_iter()
            .rev()
            .map(|k| {
                (
                    k,
                    self.training_values(k).to_vec(),
                    self.lines[&k].valid.clone(),
                )
            })
            .collect();
        let recent: Vec<(u32, &[f64], &[bool])> = owned
            .iter()
            .map(|(k, v, ok)| (*k, v.as_slice(), ok.as_slice()))
            .collect();
        if let Some(p) = self.prior.as_mut() {
            p.refit(&recent);
        }
    }

    /// The state a client sees.
    pub fn state(&self, fitting: bool) -> SessionState {
        match self.phase() {
            Phase::Waiting => SessionState::Waiting,
            _ if fitting => SessionState::Fitting,
            Phase::Active => SessionState::Active,
            Phase::Complete => SessionState::Complete,
        }
    }
}
