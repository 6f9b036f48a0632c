//! Hyperparameter fits: the job copied out of a session (so the fit runs without its lock) and
//! applying the result when it comes back.

use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

use super::machine::Session;
use super::outcome::{FitOutcome, FitStatus, FitSummary, PredictionKind};
use crate::gp::GpError;
use crate::gp::model;
use crate::gp::sod;
use crate::gp::spec::CheckedSpec;
use crate::gp::types::{Dataset, FitBudget, FitReport, Hyperparameters, Posterior};

/// A finished fit: the fitted posterior and its report, or why it failed.
pub type FitResult = Result<(Box<dyn Posterior>, FitReport), GpError>;

/// Everything a hyperparameter fit needs, copied out of the session so the fit runs without its
/// lock.
#[derive(Debug, Clone)]
pub struct FitJob {
    /// The model spec.
    pub spec: CheckedSpec,
    /// The active set at the time the job was made.
    pub data: Dataset,
    /// Warm start.
    pub init: Hyperparameters,
    /// Evaluations and deadline.
    pub budget: FitBudget,
    /// The session's own cap (`fit_budget_fraction` of the line's budget) and the line's
    /// budget: the optimiser stops that long after the fit starts, if before `budget.deadline`.
    /// Counted from the start, not the line's arrival, so a fit queued behind other sessions'
    /// fits still gets its share.
    pub cap: Option<(Duration, Duration)>,
    /// `Session::data_version` the job saw; a newer one at the end means the data moved on.
    pub data_version: u64,
    /// The active-set line the job's inducing inputs were placed for.
    pub points_anchor: Option<u32>,
    /// The training-set size the job's point count was chosen for.
    pub points_n: usize,
    /// `data` is already the active set (the evolving GP's): fit on all of it instead of
    /// letting the method select from it again.
    pub preselected: bool,
}

impl FitJob {
    /// Runs the fit (blocking, CPU-bound: call it from a fit worker thread).
    pub fn run(&self) -> FitResult {
        let mut budget = self.budget;
        let cap_at = self.cap.map(|(share, _)| Instant::now() + share);
        let capped = match (cap_at, budget.deadline) {
            (None, _) => false,
            (Some(_), None) => true,
            (Some(c), Some(d)) => c < d,
        };
        if capped {
            budget.deadline = cap_at;
        }
        let (post, mut report): (Box<dyn Posterior>, FitReport) = if self.preselected {
            let (post, report) =
                sod::fit_active_set(&self.data, &self.init, &self.spec.priors, &budget)?;
            (Box::new(post), report)
        } else {
            model::fit(&self.spec, &self.data, &self.init, &budget)?
        };
        if capped {
            // The session's own cap, not the line's deadline, stopped it: not a cut fit.
            report.deadline_hit = false;
        }
        Ok((post, report))
    }

    /// Why a fit with `report` ended before its evaluations ran out, if it did and neither the
    /// line's deadline nor a shared pool cut it (the service says those). Not converged, not
    /// cut and evaluations left: only the session's cap stops the optimiser so ([`Self::run`]).
    fn early_end(&self, report: &FitReport) -> Option<String> {
        if report.deadline_hit || report.evals >= self.budget.max_evals {
            return None;
        }
        if report.converged {
            return Some(format!("converged after {} evaluations", report.evals));
        }
        let (_, line_budget) = self.cap?;
        Some(format!(
            "stopped after {} evaluations at the session's fit_budget_fraction: {:.1} ms of the \
             line's {:.1} ms budget (warm-started fits gain little more; set \
             fit_budget_fraction 1 or max_evaluations for the whole budget)",
            report.evals,
            report
                .elapsed
                .saturating_sub(report.conditioning)
                .as_secs_f64()
                * 1e3,
            line_budget.as_secs_f64() * 1e3
        ))
    }
}

impl Session {
    /// A fit of the current active set, warm-started from the current hyperparameters. `None` if
    /// the session does not optimise or has no model yet.
    pub fn fit_job(&self) -> Option<FitJob> {
        if !self.spec.optimize {
            return None;
        }
        let init = self.hyp.clone()?;
        let data = self.training_dataset()?;
        Some(FitJob {
            spec: self.checked.clone(),
            data,
            init,
            budget: FitBudget {
                max_evals: self.spec.max_evaluations as usize,
                deadline: self.newest_deadline,
            },
            cap: self.newest_cap,
            data_version: self.data_version,
            points_anchor: self.points_anchor,
            points_n: self.points_n,
            preselected: self.evolving.is_some(),
        })
    }

    /// Records how the last fit ended with respect to its deadline (the service's scheduling
    /// decides it): the next prediction's and the view's `last_fit` carry it.
    pub fn mark_fit(&mut self, status: FitStatus, reason: String) {
        self.last_fit.status = status;
        self.last_fit.reason = reason;
    }

    /// Records a fit that panicked: the model and its hyperparameters stay as they are.
    pub fn fit_panicked(&mut self, why: &str) {
        self.last_fit.failure = format!("the fit panicked: {why}");
    }

    /// Records a fit that was not run: the model and its hyperparameters stay as they are.
    pub fn skip_fit(&mut self, reason: String) {
        self.last_fit.evaluations = 0;
        self.last_fit.fit_seconds = 0.0;
        self.last_fit.deadline_hit = true;
        self.last_fit.converged = false;
        self.mark_fit(FitStatus::Skipped, reason);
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
                self.last_fit.failure = format!("fit failed: {e}");
                return FitOutcome::Failed(e);
            }
        };
        let stale = self.is_stale(job);
        let mut summary = FitSummary::from_report(&report);
        if let Some(why) = job.early_end(&report) {
            summary.reason = why;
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
            self.last_fit = summary;
            return FitOutcome::Stale;
        }
        if target >= self.spec.grid.lines {
            self.hyp = Some(report.hyperparameters);
            self.posterior = Some(Arc::from(post));
            self.model_version += 1;
            self.last_fit = summary;
            return FitOutcome::Fitted(None);
        }
        match self.predict_line(post.as_ref(), target) {
            Ok(p) => {
                self.hyp = Some(report.hyperparameters);
                let post: Arc<dyn Posterior> = Arc::from(post);
                self.posterior = Some(post.clone());
                self.model_version += 1;
                self.last_fit = summary;
                match self.make_prediction(PredictionKind::Refined, newest, p, &*post) {
                    Ok(pred) => {
                        self.last_prediction = Some(pred.clone());
                        FitOutcome::Fitted(Some(pred))
                    }
                    Err(e) => {
                        self.last_fit.failure =
                            format!("fitted model failed to predict line {target}: {e}");
                        FitOutcome::Fitted(None)
                    }
                }
            }
            Err(e) => {
                summary.failure = format!("fitted model failed to predict line {target}: {e}");
                self.last_fit.failure = summary.failure;
                FitOutcome::Fitted(None)
            }
        }
    }
}
