//! The fit's side of the session: a fit job copied out, how a fit ended, and its result applied
//! to the model (the refined prediction of the next line).

use std::sync::Arc;
use std::time::SystemTime;

use super::Session;
use crate::gp::types::Posterior;
use crate::session::conditioning::predict_line;
use crate::session::fit::{FitJob, FitResult};
use crate::session::outcome::{FitOutcome, FitStatus, PredictionKind};

impl Session {
    /// A fit of the current active set, warm-started from the current hyperparameters. `None` if
    /// the session does not optimise or has no model yet.
    pub fn fit_job(&self) -> Option<FitJob> {
        if !self.spec.optimize {
            return None;
        }
        let init = self.hyp.clone()?;
        let (data, lag) = match self.esc_tau_spec() {
            Some(tau) => {
                let (d, lag) = self.active_training()?;
                (d, lag.map(|l| (l, tau)))
            }
            None => (self.training_dataset()?, None),
        };
        Some(FitJob {
            lag,
            spec: self.checked.clone(),
            data,
            init,
            budget: self.fit.budget(self.spec.max_evaluations),
            cap: self.fit.cap(self.spec.fit_min_evaluations),
            data_version: self.data_version,
            points_anchor: self.points_anchor,
            points_n: self.points_n,
            preselected: self.evolving.is_some(),
            par: faer::Par::Seq,
        })
    }

    /// Records how the last fit ended with respect to its deadline (the service's scheduling
    /// decides it): the next prediction's and the view's `last_fit` carry it.
    pub fn mark_fit(&mut self, status: FitStatus, reason: String) {
        self.fit.mark(status, reason);
    }

    /// Records a fit that panicked: the model and its hyperparameters stay as they are.
    pub fn fit_panicked(&mut self, why: &str) {
        self.fit.panicked(why);
    }

    /// Records a fit that was not run: the model and its hyperparameters stay as they are.
    pub fn skip_fit(&mut self, reason: String) {
        self.fit.skip(reason);
    }

    /// Whether lines arrived since `job` was made.
    pub fn is_stale(&self, job: &FitJob) -> bool {
        job.data_version != self.data_version
    }

    /// Applies a finished fit. On success the fitted hyperparameters become the warm start; if
    /// the data did not move on meanwhile they also become the model and the refined prediction
    /// of the next line comes back in [`FitOutcome::Fitted`]. On failure the previous model stays
    /// and `last_fit.failure` says why.
    pub fn apply_fit(&mut self, job: &FitJob, result: FitResult) -> FitOutcome {
        self.updated_at = SystemTime::now();
        let (post, report) = match result {
            Ok(ok) => ok,
            Err(e) => {
                self.fit.fail(format!("fit failed: {e}"));
                return FitOutcome::Failed(e);
            }
        };
        self.fit.measured(&report);
        let stale = self.is_stale(job);
        let mut summary = job.summary(&report);
        if let Some(t) = post.lag_log_tau().filter(|t| t.is_finite()) {
            self.esc_log_tau = Some(t);
            summary.esc_tau_s = Some(t.exp());
        }
        let Some(newest) = self.newest else {
            // A job is only made once a line arrived; nothing to apply it to otherwise.
            return FitOutcome::Fitted(None);
        };
        let target = newest + 1;
        if stale {
            // Newer lines are waiting for the coalesced fit: keep only the warm start. Its point
            // set was placed for the job's active set, so the next conditioning slides it from
            // the job's anchor.
            self.hyp = Some(report.hyperparameters);
            self.points_anchor = job.points_anchor;
            self.points_n = job.points_n;
            self.fit.ended(summary);
            return FitOutcome::Stale;
        }
        if target >= self.spec.grid.lines {
            self.hyp = Some(report.hyperparameters);
            self.posterior = Some(Arc::from(post));
            self.model_version += 1;
            self.fit.ended(summary);
            return FitOutcome::Fitted(None);
        }
        match predict_line(&self.spec.grid, post.as_ref(), target) {
            Ok(p) => {
                self.hyp = Some(report.hyperparameters);
                let post: Arc<dyn Posterior> = Arc::from(post);
                self.posterior = Some(post.clone());
                self.model_version += 1;
                self.fit.ended(summary);
                match self.make_prediction(PredictionKind::Refined, newest, p, &*post) {
                    Ok(pred) => {
                        self.last_prediction = Some(pred.clone());
                        FitOutcome::Fitted(Some(pred))
                    }
                    Err(e) => {
                        self.fit
                            .fail(format!("fitted model failed to predict line {target}: {e}"));
                        FitOutcome::Fitted(None)
                    }
                }
            }
            Err(e) => {
                summary.failure = format!("fitted model failed to predict line {target}: {e}");
                self.fit.fail(summary.failure);
                FitOutcome::Fitted(None)
            }
        }
    }
}
