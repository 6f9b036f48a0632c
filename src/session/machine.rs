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

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

use faer::Mat;

use super::error::SessionError;
use super::evolving::EvolvingState;
use super::forecast::{Predictor, Selector};
use super::guard::{Bounds, Guard, GuardReason, ServedPath, measured_reference};
use super::line::{LineInput, ScanLine, check_line};
use super::outcome::{
    FitSummary, LineOutcome, LinePrediction, Phase, PredictionKind, SessionInfo, SessionState,
};
use super::pixels::{PixelRebuild, PixelState, PixelsInput, PixelsOutcome, SessionView};
use super::spec::{SessionDefaults, SessionSpec};
use crate::gp::GpError;
use crate::gp::incremental::RefactorCounts;
use crate::gp::model;
use crate::gp::spec::CheckedSpec;
use crate::gp::types::{Dataset, Hyperparameters, Method, Posterior, Predictive};

/// A model conditioned on the active set, with what it was built from.
pub(super) struct Conditioned {
    pub(super) posterior: Box<dyn Posterior>,
    /// It reused the previous model's factorisation.
    pub(super) reused: bool,
    pub(super) hyperparameters: Hyperparameters,
    /// The active-set line its point set was placed for.
    pub(super) anchor: u32,
    /// The training points its point count was chosen for.
    pub(super) points_n: usize,
}

/// One scan's learner.
#[derive(Debug)]
pub struct Session {
    pub(super) spec: SessionSpec,
    pub(super) checked: CheckedSpec,
    pub(super) lines: BTreeMap<u32, ScanLine>,
    /// Index of the line received last (not necessarily the highest).
    pub(super) newest: Option<u32>,
    /// When the newest line arrived and its budget: the fit deadline.
    pub(super) newest_deadline: Option<Instant>,
    /// `fit_budget_fraction` of the newest line's budget, and the budget (`None` for a
    /// fraction of 1): how long the session's own cap lets a fit's optimiser run.
    pub(super) newest_cap: Option<(Duration, Duration)>,
    pub(super) hyp: Option<Hyperparameters>,
    /// Lowest line of the active set the learned point set (FITC inducing inputs) was placed for.
    pub(super) points_anchor: Option<u32>,
    /// Training points the current point set's size was chosen for.
    pub(super) points_n: usize,
    pub(super) posterior: Option<Arc<dyn Posterior>>,
    /// `Some` once a `SodEvolving` session has data.
    pub(super) evolving: Option<EvolvingState>,
    pub(super) model_version: u64,
    pub(super) data_version: u64,
    pub(super) last_fit: FitSummary,
    pub(super) last_prediction: Option<LinePrediction>,
    /// Whether the last line's conditioning reused the previous factorisation (`None`: it
    /// failed).
    pub(super) last_conditioning_reused: Option<bool>,
    /// Why replaying the stored lines failed at a restart (evolving GP), for `resume`.
    pub(super) replay_failure: Option<SessionError>,
    pub(super) created_at: SystemTime,
    pub(super) updated_at: SystemTime,
    /// The feedforward policy's one-line-ahead scores (not persisted: a restart scores afresh).
    pub(super) selector: Selector,
    /// The pixel path (partial lines); idle until the first chunk.
    pub(super) pixels: PixelState,
    /// The last check of everything served (not persisted: rebuilt from the stored lines).
    pub(super) guard: Guard,
}

fn finite_prediction(p: &Predictive) -> bool {
    p.noise_var.is_finite()
        && p.mean.iter().all(|v| v.is_finite())
        && p.var.iter().all(|v| v.is_finite())
}

impl Session {
    /// A fresh session.
    pub fn new(spec: SessionSpec) -> Result<Self, SessionError> {
        let checked = spec.checked()?;
        let now = SystemTime::now();
        let selector = Selector::new(spec.feedforward, spec.esc_lag)
            .with_linear_margin(spec.selection_linear_margin);
        let guard = Guard::new(spec.guard);
        Ok(Self {
            spec,
            checked,
            lines: BTreeMap::new(),
            newest: None,
            newest_deadline: None,
            newest_cap: None,
            hyp: None,
            points_anchor: None,
            points_n: 0,
            posterior: None,
            evolving: None,
            model_version: 0,
            data_version: 0,
            last_fit: FitSummary::default(),
            last_prediction: None,
            last_conditioning_reused: None,
            replay_failure: None,
            created_at: now,
            updated_at: now,
            selector,
            pixels: PixelState::default(),
            guard,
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
        &self.last_fit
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
        let g = &self.spec.grid;
        let mut xs = Vec::new();
        let mut ys = Vec::new();
        for k in self.active_lines() {
            let line = &self.lines[&k];
            for (i, (&v, &ok)) in self.training_values(k).iter().zip(&line.valid).enumerate() {
                if ok {
                    xs.push(g.position(i as u32, k));
                    ys.push(v);
                }
            }
        }
        if ys.is_empty() {
            return None;
        }
        let x = Mat::from_fn(xs.len(), 2, |i, j| if j == 0 { xs[i].0 } else { xs[i].1 });
        Dataset::new(x, ys).ok()
    }

    /// The hyperparameters to condition the active set on: the session's current ones (warm
    /// start), or a data-driven guess overridden by the user's `initial`. The learned point set
    /// follows the active set: when the method would now place a different number of points it is
    /// re-initialised; FITC inducing inputs (positions) slide in y with the active window, so the
    /// learned layout carries over from line to line.
    pub(super) fn hyperparameters_for(
        &self,
        data: &Dataset,
    ) -> Result<(Hyperparameters, u32), GpError> {
        let anchor = self.active_lines().first().copied().unwrap_or(0);
        let fresh = || model::initial_hyperparameters(&self.checked, data);
        let Some(cur) = &self.hyp else {
            let mut h = fresh()?;
            if let Some(init) = &self.spec.initial {
                h.log_ell = init.length_scales.iter().map(|l| l.ln()).collect();
                h.log_sf = init.signal_std.ln();
                h.log_sn = init.noise_std.ln();
                h.mean = init.mean;
            }
            return Ok((h, anchor));
        };
        let mut h = cur.clone();
        if cur.points.is_some() {
            // The method's point count depends on n only: ask it (SSGPR's initialisation is a
            // best-of-several search, too dear for every line) only when n changed.
            let m_cur = cur.points.as_ref().map_or(0, |p| p.nrows());
            let replace = if self.points_n == data.len() {
                None
            } else {
                let init = fresh()?;
                let m_new = init.points.as_ref().map_or(0, |p| p.nrows());
                (m_new != m_cur).then_some(init.points)
            };
            if let Some(points) = replace {
                h.points = points;
            } else if self.spec.method == Method::Fitc {
                let shift = (f64::from(anchor) - f64::from(self.points_anchor.unwrap_or(anchor)))
                    * self.spec.grid.pitch_y;
                if shift != 0.0
                    && let Some(p) = &mut h.points
                {
                    for i in 0..p.nrows() {
                        p[(i, 1)] += shift;
                    }
                }
            }
        }
        Ok((h, anchor))
    }

    pub(super) fn predict_line(
        &self,
        post: &dyn Posterior,
        target: u32,
    ) -> Result<Predictive, SessionError> {
        let xs = self.spec.grid.line_inputs(target);
        let p = post.predict(xs.as_ref())?;
        // Non-finite values are the guard's to replace (`make_prediction`); a wrong shape is a
        // model that cannot be served at all.
        if p.mean.len() != self.spec.grid.pixels_per_line as usize || p.var.len() != p.mean.len() {
            return Err(SessionError::NonFinite);
        }
        Ok(p)
    }

    /// Conditions the active set at the hyperparameters for it. The window slid by a line at
    /// unchanged hyperparameters: FITC reuses the previous factorisation (O(n m) instead of
    /// O(n m^2)).
    fn condition_active_set(&self) -> Result<Conditioned, SessionError> {
        let data = self.active_dataset().ok_or(SessionError::NoValidPixel)?;
        let (h, anchor) = self.hyperparameters_for(&data)?;
        let (posterior, reused) =
            model::condition_reusing(self.posterior.as_deref(), &self.checked, &data, &h)?;
        Ok(Conditioned {
            posterior,
            reused,
            hyperparameters: h,
            anchor,
            points_n: data.len(),
        })
    }

    /// Makes `c` the session's model (a new version). Before the first fit its hyperparameters
    /// are what `last_fit` reports; after one, `clear_failure` clears the last failure.
    fn install(&mut self, c: Conditioned, clear_failure: bool) {
        if self.last_fit.hyperparameters.is_empty() {
            self.last_fit = FitSummary {
                hyperparameters: c.hyperparameters.named(),
                nlml: c.posterior.nlml(),
                ..FitSummary::default()
            };
        } else if clear_failure {
            self.last_fit.failure.clear();
        }
        self.hyp = Some(c.hyperparameters);
        self.points_anchor = Some(c.anchor);
        self.points_n = c.points_n;
        self.posterior = Some(Arc::from(c.posterior));
        self.model_version += 1;
    }

    /// Takes a validated line (already committed to the store): the active set moves, the current
    /// hyperparameters are conditioned on it and the next line is predicted. If the GP fails the
    /// previous model stays in use (and predicts), and `fit.failure` says why.
    ///
    /// Evolving GP: instead of taking the last lines, the line's valid pixels are offered in
    /// pixel order to the scan-long active set (see [`Self::evolve`]), and the provisional
    /// prediction is the exact GP on that set.
    pub fn accept_line(&mut self, line: ScanLine, arrived: Instant) -> LineOutcome {
        let index = line.index;
        let feedforward = (!line.feedforward.is_empty()).then_some(line.feedforward.as_slice());
        self.selector
            .observe(index, &line.values, &line.valid, feedforward);
        self.observe_guard(&line);
        let pixel_line = self.pixels.in_use().then(|| line.clone());
        self.newest_deadline = Some(arrived + line.budget);
        let fraction = self.spec.fit_budget_fraction;
        self.newest_cap = (fraction < 1.0).then(|| (line.budget.mul_f64(fraction), line.budget));
        let rescan = self.lines.insert(index, line).is_some();
        self.newest = Some(index);
        self.data_version += 1;
        self.updated_at = SystemTime::now();

        let target = index + 1;
        self.last_conditioning_reused = None;
        let built = if self.spec.method == Method::SodEvolving {
            self.evolve(index, rescan)
        } else {
            self.condition_active_set()
        };
        let failure = match built {
            Ok(c) => {
                self.last_conditioning_reused = Some(c.reused);
                self.install(c, true);
                None
            }
            Err(e) => Some(e),
        };
        if let Some(e) = &failure {
            self.last_fit.failure = format!("conditioning on line {index} failed: {e}");
        }
        if let Some(l) = &pixel_line {
            let (pixels, view) = self.pixel_parts();
            pixels.after_line(l, rescan, &view);
        }
        if target >= self.spec.grid.lines {
            return LineOutcome::EndOfGrid {
                lines_received: self.lines.len() as u32,
                model_version: self.model_version,
            };
        }
        let Some(post) = self.posterior.clone() else {
            let why = self.last_fit.failure.clone();
            return if self.active_dataset().is_none() {
                LineOutcome::NoData(why)
            } else {
                LineOutcome::NoModel(why)
            };
        };
        match self.predict_line(post.as_ref(), target) {
            Ok(p) => match self.make_prediction(PredictionKind::Provisional, index, p, &*post) {
                Ok(pred) => {
                    self.last_prediction = Some(pred.clone());
                    LineOutcome::Predicted(pred)
                }
                Err(e) => {
                    self.last_fit.failure = format!("predicting line {target} failed: {e}");
                    LineOutcome::NoModel(self.last_fit.failure.clone())
                }
            },
            Err(e) => {
                self.last_fit.failure = format!("predicting line {target} failed: {e}");
                LineOutcome::NoModel(self.last_fit.failure.clone())
            }
        }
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
            Some(ev) => ev.set.len(),
            None => self.posterior.as_ref().map_or(0, |p| p.points_used()),
        }
    }

    /// The training data of the next fit: the evolving GP's set (oldest first) or the valid
    /// pixels of the active lines.
    pub fn training_dataset(&self) -> Option<Dataset> {
        match &self.evolving {
            Some(ev) if !ev.set.is_empty() => ev.set.active().ok(),
            Some(_) => None,
            None => self.active_dataset(),
        }
    }

    /// The prediction of line `source + 1`: the feedforward policy chooses its mean from the
    /// GP's `p` and the measured lines `source` and `source - 1`.
    pub(super) fn make_prediction(
        &mut self,
        kind: PredictionKind,
        source: u32,
        p: Predictive,
        post: &dyn Posterior,
    ) -> Result<LinePrediction, SessionError> {
        let line = |k: Option<u32>| {
            k.and_then(|k| self.lines.get(&k))
                .map(|l| l.values.as_slice())
        };
        let (previous, before) = (line(Some(source)), line(source.checked_sub(1)));
        let target = source + 1;
        let (mut mean, mut predictor) = self.selector.choose(target, p.mean, previous, before);
        let mut variance = p.var;
        // A model was conditioned on valid pixels of stored lines, so there is a reference;
        // without one nothing is served.
        let reference = self
            .measured_reference(source)
            .ok_or(SessionError::NoValidPixel)?;
        let fallback = self.selector.baseline_mse();
        let guard = self.guard.apply(
            ServedPath::Line,
            &mut mean,
            &mut variance,
            &reference,
            fallback,
        );
        if guard.is_some() {
            predictor = Predictor::MeasuredLine;
            self.selector.guard_replaced(target, &mean);
        }
        Ok(LinePrediction {
            target_line: target,
            source_line: source,
            kind,
            predictor,
            guard,
            mean,
            variance,
            noise_variance: p.noise_var,
            model_version: self.model_version,
            points_used: post.points_used() as u32,
            fit: self.last_fit.clone(),
        })
    }

    /// Widens the guard's measured range with a stored line (and its line-to-line change from
    /// the line before, if stored).
    fn observe_guard(&mut self, line: &ScanLine) {
        let before = line
            .index
            .checked_sub(1)
            .and_then(|k| self.lines.get(&k))
            .map(|l| (l.values.as_slice(), l.valid.as_slice()));
        self.guard.observe(&line.values, &line.valid, before);
    }

    /// The newest stored line at or below `upto` with a valid pixel, as measured, its invalid
    /// pixels filled from their neighbours: what the guard holds a prediction against and falls
    /// back to.
    pub(super) fn measured_reference(&self, upto: u32) -> Option<Vec<f64>> {
        measured_reference(&self.lines, upto)
    }

    /// The guard's bounds in force (`None` before a valid pixel, without bias limits).
    pub fn guard_bounds(&self) -> Option<Bounds> {
        self.guard.bounds()
    }

    /// What `Predict` at `points` is checked against: the bounds, and per point the measured
    /// value at the nearest pixel of the nearest stored line (in y; the newer on a tie). Taken
    /// under the session's lock; the prediction itself runs outside it.
    pub fn point_references(&self, points: &[(f64, f64)]) -> Option<(Option<Bounds>, Vec<f64>)> {
        let g = &self.spec.grid;
        let mut cache: BTreeMap<u32, Vec<f64>> = BTreeMap::new();
        let mut refs = Vec::with_capacity(points.len());
        for &(x, y) in points {
            let row = ((y - g.origin_y) / g.pitch_y).round();
            let col = ((x - g.origin_x) / g.pitch_x).round();
            let row = row.clamp(0.0, f64::from(g.lines - 1)) as u32;
            let col = col.clamp(0.0, f64::from(g.pixels_per_line - 1)) as usize;
            let below = self.lines.range(..=row).next_back().map(|(k, _)| *k);
            let above = self.lines.range(row..).next().map(|(k, _)| *k);
            let k = match (below, above) {
                (Some(b), Some(a)) if a - row <= row - b => a,
                (Some(b), _) => b,
                (None, Some(a)) => a,
                (None, None) => return None,
            };
            if !cache.contains_key(&k) {
                cache.insert(k, self.measured_reference(k)?);
            }
            refs.push(cache[&k][col]);
        }
        Some((self.guard.bounds(), refs))
    }

    /// Counts replacements the service's guard made on `Predict` points outside the lock.
    pub fn count_point_replacements(&mut self, reasons: &[Option<GuardReason>]) {
        for r in reasons.iter().flatten() {
            self.guard.count(ServedPath::Points, *r);
        }
    }

    /// Predicts at arbitrary points from the current model.
    pub fn predict_points(&self, points: &[(f64, f64)]) -> Result<Predictive, SessionError> {
        let post = self.posterior.clone().ok_or(SessionError::NoModel)?;
        predict_with(post.as_ref(), points)
    }

    /// Restores a session from the store: its lines (in commit order) and latest
    /// hyperparameters. The posterior is rebuilt by [`Self::resume`].
    ///
    /// The evolving GP's active set is not stored: it is rebuilt deterministically by replaying
    /// the lines in commit order through `evolve` (rescans included) under the stored
    /// hyperparameters, so the same store always gives the same set. It equals the set before
    /// the restart when the hyperparameters did not change during the scan (`optimize` false);
    /// after refits it can differ, since the original set judged early lines under earlier
    /// hyperparameters, which the store does not keep. Cost: one offer per stored valid pixel,
    /// O(n_I^2) per admission.
    pub fn restore(
        spec: SessionSpec,
        lines: Vec<ScanLine>,
        hyp: Option<Hyperparameters>,
    ) -> Result<Self, SessionError> {
        let mut s = Self::new(spec)?;
        if let Some(h) = &hyp {
            s.last_fit.hyperparameters = h.named();
        }
        s.hyp = hyp;
        for l in lines {
            let index = l.index;
            s.observe_guard(&l);
            let rescan = s.lines.insert(index, l).is_some();
            s.newest = Some(index);
            s.data_version += 1;
            if s.spec.method == Method::SodEvolving {
                match s.evolve(index, rescan) {
                    // As in accept_line: the first model's guess becomes the hyperparameters.
                    Ok(c) => {
                        s.hyp.get_or_insert(c.hyperparameters);
                    }
                    Err(e) => {
                        let e = SessionError::Replay {
                            line: index,
                            source: Box::new(e),
                        };
                        s.last_fit.failure = e.to_string();
                        s.replay_failure = Some(e);
                    }
                }
            }
        }
        s.points_anchor = s.active_lines().first().copied();
        Ok(s)
    }

    /// The active-set line the learned point set was placed for (saved with the model, so a
    /// restored FITC session slides its inducing inputs exactly as an uninterrupted one).
    pub fn points_anchor(&self) -> Option<u32> {
        self.points_anchor
    }

    /// After [`Self::restore`]: takes the stored model version and point anchor and conditions
    /// the active set at the stored hyperparameters (or the initial ones if none were saved) at
    /// once, so a restarted server predicts before the next line arrives. The new model's version
    /// is above `version`, which bounds every version the session had before the restart.
    pub fn resume(&mut self, version: u64, points_anchor: Option<u32>) -> Result<(), SessionError> {
        self.model_version = self.model_version.max(version);
        if self.hyp.is_some() && points_anchor.is_some() {
            self.points_anchor = points_anchor;
        }
        let c = if let Some(ev) = &self.evolving {
            // Already replayed by restore: the set's GP is the model.
            let Some(p) = ev.set.posterior() else {
                return match self.replay_failure.clone() {
                    None => Ok(()),
                    Some(e) => Err(e),
                };
            };
            Conditioned {
                posterior: Box::new(p.clone()),
                reused: false,
                hyperparameters: ev.set.hyperparameters().clone(),
                anchor: self.active_lines().first().copied().unwrap_or(0),
                points_n: ev.set.len(),
            }
        } else {
            let Some(data) = self.active_dataset() else {
                return Ok(());
            };
            let (h, anchor) = self.hyperparameters_for(&data)?;
            Conditioned {
                posterior: model::condition(&self.checked, &data, &h)?,
                reused: false,
                hyperparameters: h,
                anchor,
                points_n: data.len(),
            }
        };
        self.install(c, false);
        Ok(())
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
            last_fit: self.last_fit.clone(),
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

    /// The pixel path's state and what it reads of the session (disjoint borrows).
    fn pixel_parts(&mut self) -> (&mut PixelState, SessionView<'_>) {
        let active_lines = self.active_lines();
        let view = SessionView {
            spec: &self.spec,
            fixed_inducing: self.checked.fixed_inducing.as_ref(),
            hyp: self.hyp.as_ref(),
            lines: &self.lines,
            active_lines,
            selector: &mut self.selector,
            guard: &mut self.guard,
            has_posterior: self.posterior.is_some(),
            model_version: self.model_version,
        };
        (&mut self.pixels, view)
    }

    /// Takes a chunk of pixels (see [`PixelState`]'s rules in `pixels`): stored on the line in
    /// progress, pushed into the pixel window, the rest of the line and the next one predicted.
    /// A bad chunk is `Err` and changes nothing.
    pub fn accept_pixels(
        &mut self,
        chunk: PixelsInput,
        arrived: Instant,
        defaults: &SessionDefaults,
    ) -> Result<PixelsOutcome, SessionError> {
        let (pixels, mut view) = self.pixel_parts();
        let outcome = pixels.accept(chunk, arrived, defaults, &mut view)?;
        self.updated_at = SystemTime::now();
        Ok(outcome)
    }

    /// The line in progress on the pixel path: its index and pixels received.
    pub fn line_in_progress(&self) -> Option<(u32, u32)> {
        self.pixels.line_in_progress()
    }

    /// Whether the pixel path is in use (a chunk was received).
    pub fn pixel_path_in_use(&self) -> bool {
        self.pixels.in_use()
    }

    /// Points in the pixel path's window (0 if it is not in use).
    pub fn pixel_window_points(&self) -> usize {
        self.pixels.window_points()
    }

    /// Bytes the pixel path holds: bounded by the window (O(n (m + d) + m^2 + m ns)).
    pub fn pixel_memory_bytes(&self) -> usize {
        self.pixels.memory_bytes()
    }

    /// Refactorisations of the pixel path's model so far (`None` if it is not in use).
    pub fn pixel_refactors(&self) -> Option<RefactorCounts> {
        self.pixels.refactors()
    }

    /// After a fit moved the hyperparameters: a copy of the pixel window to condition afresh
    /// off the lock ([`PixelRebuild::run`]). `None` if the pixel path is not in use or already
    /// at them.
    pub fn pixel_rebuild_job(&mut self) -> Option<PixelRebuild> {
        let (pixels, view) = self.pixel_parts();
        pixels.rebuild_job(&view)
    }

    /// Swaps in a rebuilt pixel model; `false` if the session moved on meanwhile.
    pub fn install_pixel_rebuild(&mut self, rebuilt: PixelRebuild) -> bool {
        self.pixels.install(rebuilt, self.hyp.as_ref())
    }
}

/// Predicts at `points` with `post`, refusing non-finite output.
pub fn predict_with(
    post: &dyn Posterior,
    points: &[(f64, f64)],
) -> Result<Predictive, SessionError> {
    if points.is_empty() {
        return Ok(Predictive {
            mean: Vec::new(),
            var: Vec::new(),
            noise_var: (2.0 * post.hyperparameters().log_sn).exp(),
        });
    }
    let xs = Mat::from_fn(points.len(), 2, |i, j| {
        if j == 0 { points[i].0 } else { points[i].1 }
    });
    let p = post
        .predict(xs.as_ref())
        .map_err(SessionError::Prediction)?;
    if !finite_prediction(&p) {
        return Err(SessionError::NonFinite);
    }
    Ok(p)
}
