//! The line path: a line taken, the active set conditioned on (or the evolving GP's set offered
//! the line), the next line predicted through the feedforward policy and the guard.

use std::sync::Arc;
use std::time::{Instant, SystemTime};

use super::Session;
use crate::gp::GpError;
use crate::gp::model;
use crate::gp::types::{Dataset, Hyperparameters, Method, Posterior};
use crate::session::conditioning::{Conditioned, WarmStart, predict_line};
use crate::session::error::SessionError;
use crate::session::evolving::EvolvingState;
use crate::session::forecast::Predictor;
use crate::session::guard::ServedPath;
use crate::session::line::ScanLine;
use crate::session::outcome::{LineOutcome, LinePrediction, PredictionKind};

impl Session {
    /// The hyperparameters to condition the active set on, and its lowest line
    /// ([`WarmStart::hyperparameters`]).
    pub(super) fn hyperparameters_for(
        &self,
        data: &Dataset,
    ) -> Result<(Hyperparameters, u32), GpError> {
        let anchor = self.active_lines().first().copied().unwrap_or(0);
        let warm = WarmStart {
            spec: &self.spec,
            checked: &self.checked,
            current: self.hyp.as_ref(),
            points_anchor: self.points_anchor,
            points_n: self.points_n,
        };
        Ok((warm.hyperparameters(data, anchor)?, anchor))
    }

    /// Conditions the active set at the hyperparameters for it. The window slid by a line at
    /// unchanged hyperparameters: FITC reuses the previous factorisation (O(n m) instead of
    /// O(n m^2)).
    fn condition_active_set(&self) -> Result<Conditioned, SessionError> {
        let (data, lag) = self.active_training().ok_or(SessionError::NoValidPixel)?;
        let (h, anchor) = self.hyperparameters_for(&data)?;
        let (posterior, reused) = match (lag, self.esc_tau_spec()) {
            (Some(lag), Some(tau)) => (
                model::condition_lagged(&self.checked, &data, &h, &lag, &tau)?,
                false,
            ),
            _ => model::condition_reusing(self.posterior.as_deref(), &self.checked, &data, &h)?,
        };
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
    pub(super) fn install(&mut self, c: Conditioned, clear_failure: bool) {
        self.fit
            .model_built(&c.hyperparameters, c.posterior.nlml(), clear_failure);
        self.hyp = Some(c.hyperparameters);
        self.points_anchor = Some(c.anchor);
        self.points_n = c.points_n;
        self.posterior = Some(Arc::from(c.posterior));
        self.model_version += 1;
    }

    /// Evolving GP: offers the valid pixels of line `index` (just stored; `rescan`: stored
    /// before) to the scan-long active set ([`EvolvingState::offer_line`]), judged under the
    /// current hyperparameters, or before any under those for the active set.
    pub(super) fn evolve(&mut self, index: u32, rescan: bool) -> Result<Conditioned, SessionError> {
        let anchor = self.active_lines().first().copied().unwrap_or(0);
        let h = match &self.hyp {
            Some(h) => h.clone(),
            None => match self.active_dataset() {
                Some(d) => self.hyperparameters_for(&d)?.0,
                None => return Err(SessionError::NoValidPixel),
            },
        };
        let line = &self.lines[&index];
        EvolvingState::offer_line(
            &mut self.evolving,
            &self.spec,
            &self.checked,
            line,
            h,
            rescan,
            anchor,
        )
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
        self.selector.observe_at(
            index,
            &line.values,
            &line.valid,
            feedforward,
            line.pixel_dwell_s,
        );
        if line.pixel_dwell_s.is_some() {
            self.lines_other_dwell += 1;
        }
        if let Some(p) = self.prior.as_mut() {
            p.scored(
                self.selector.recent_mse(Predictor::Prior),
                self.selector.baseline_mse(),
            );
        }
        self.observe_guard(&line);
        let pixel_line = self.pixels.in_use().then(|| line.clone());
        self.fit
            .line_arrived(arrived, line.budget, self.spec.fit_budget_fraction);
        let rescan = self.lines.insert(index, line).is_some();
        self.newest = Some(index);
        self.data_version += 1;
        self.updated_at = SystemTime::now();
        self.refit_prior();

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
            self.fit
                .fail(format!("conditioning on line {index} failed: {e}"));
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
            let why = self.fit.failure().to_string();
            return if self.active_dataset().is_none() {
                LineOutcome::NoData(why)
            } else {
                LineOutcome::NoModel(why)
            };
        };
        let predicted = predict_line(&self.spec.grid, post.as_ref(), target)
            .and_then(|p| self.make_prediction(PredictionKind::Provisional, index, p, &*post));
        match predicted {
            Ok(pred) => {
                self.last_prediction = Some(pred.clone());
                LineOutcome::Predicted(pred)
            }
            Err(e) => {
                self.fit
                    .fail(format!("predicting line {target} failed: {e}"));
                LineOutcome::NoModel(self.fit.failure().to_string())
            }
        }
    }

    /// The prediction of line `source + 1`: the feedforward policy chooses its mean from the
    /// GP's `p` and the measured lines `source` and `source - 1`.
    pub(super) fn make_prediction(
        &mut self,
        kind: PredictionKind,
        source: u32,
        p: crate::gp::types::Predictive,
        post: &dyn Posterior,
    ) -> Result<LinePrediction, SessionError> {
        let line = |k: Option<u32>| {
            k.and_then(|k| self.lines.get(&k))
                .map(|l| l.values.as_slice())
        };
        let (previous, before) = (line(Some(source)), line(source.checked_sub(1)));
        let target = source + 1;
        // The prior extrapolates the line as the GP trains on it (the lag undone where known).
        let prior = self.prior.as_ref().and_then(|m| {
            self.lines
                .contains_key(&source)
                .then(|| m.predict_line(target, self.training_values(source)))
                .flatten()
        });
        let (mut mean, mut predictor) = self
            .selector
            .choose_with_prior(target, p.mean, previous, before, prior);
        if predictor == Predictor::Prior
            && let Some(m) = self.prior.as_mut()
        {
            m.served();
        }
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
        // The ESC's time constant in force (the stated one unless the lines said otherwise).
        let dwell = self.spec.dwell.map(|limits| {
            let tau = self
                .selector
                .lag()
                .or(self.spec.esc_lag)
                .map_or(0.0, |l| l.tau_s);
            crate::session::dwell::recommend(&mean, &variance, &reference, tau, limits)
        });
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
            fit: self.fit.summary().clone(),
            dwell,
            prior: self.prior_report(),
        })
    }

    /// Widens the guard's measured range with a stored line (and its line-to-line change from
    /// the line before, if stored).
    pub(super) fn observe_guard(&mut self, line: &ScanLine) {
        let before = line
            .index
            .checked_sub(1)
            .and_then(|k| self.lines.get(&k))
            .map(|l| (l.values.as_slice(), l.valid.as_slice()));
        self.guard.observe(&line.values, &line.valid, before);
    }
}
