//! Hyperparameter fits: the job copied out of a session (so the fit runs without its lock), and
//! the fit's side of a session ([`FitState`]): what the next job runs against and how the last
//! fit ended. The session applies a fit's result to its model (`Session::apply_fit`).

use std::time::{Duration, Instant};

use faer::Par;

use super::outcome::{FitStatus, FitSummary};
use crate::gp::GpError;
use crate::gp::lag::LagData;
use crate::gp::lagfit::TauSpec;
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
    /// faer's parallelism for the fit's large products (the pool's: `Par::Seq` unless cores
    /// are idle).
    pub par: Par,
    /// With `esc_likelihood`: how `data`'s rows were seen through the ESC's lag, and its time
    /// constant's start and prior; the fit learns it.
    pub lag: Option<(LagData, TauSpec)>,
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
        } else if let Some((lag, tau)) = &self.lag {
            model::fit_lagged(&self.spec, &self.data, &self.init, lag, tau, &budget)?
        } else {
            model::fit_par(&self.spec, &self.data, &self.init, &budget, self.par)?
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

    /// The summary of a fit of this job that ended with `report`.
    pub(super) fn summary(&self, report: &FitReport) -> FitSummary {
        let mut summary = FitSummary::from_report(report);
        if let Some(why) = self.early_end(report) {
            summary.reason = why;
        }
        summary
    }
}

/// The fit's side of a session: what the next fit job runs against (the newest line's deadline
/// and the session's cap on it) and how the last fit ended (before the first fit: the first
/// model's hyperparameters).
#[derive(Debug, Default)]
pub(super) struct FitState {
    /// When the newest line arrived and its budget: the fit deadline.
    deadline: Option<Instant>,
    /// `fit_budget_fraction` of the newest line's budget, and the budget (`None` for a
    /// fraction of 1): how long the session's own cap lets a fit's optimiser run.
    cap: Option<(Duration, Duration)>,
    /// Summary of the last fit.
    last: FitSummary,
    /// Optimiser time per evaluation of the session's last fit that ran one.
    eval_cost: Option<Duration>,
}

impl FitState {
    /// A line with `budget` arrived at `arrived`: the next fit runs against its deadline, capped
    /// at `fraction` of its budget.
    pub(super) fn line_arrived(&mut self, arrived: Instant, budget: Duration, fraction: f64) {
        self.deadline = Some(arrived + budget);
        self.cap = (fraction < 1.0).then(|| (budget.mul_f64(fraction), budget));
    }

    /// The next job's budget: `max_evals` evaluations, the newest line's deadline.
    pub(super) fn budget(&self, max_evals: u32) -> FitBudget {
        FitBudget {
            max_evals: max_evals as usize,
            deadline: self.deadline,
        }
    }

    /// The session's own cap on the next job ([`FitJob::cap`]), long enough for
    /// `min_evals` evaluations at the last fit's cost per evaluation (none before a fit ran
    /// one), never beyond the line's budget.
    pub(super) fn cap(&self, min_evals: u32) -> Option<(Duration, Duration)> {
        self.cap.map(|(share, budget)| {
            let floor = self
                .eval_cost
                .map_or(Duration::ZERO, |c| c.saturating_mul(min_evals));
            (share.max(floor).min(budget), budget)
        })
    }

    /// A fit ended with `report`: its cost per evaluation sizes the next cap.
    pub(super) fn measured(&mut self, report: &FitReport) {
        if report.evals > 0 {
            let optimiser = report.elapsed.saturating_sub(report.conditioning);
            self.eval_cost = Some(optimiser / report.evals as u32);
        }
    }

    /// Summary of the last fit.
    pub(super) fn summary(&self) -> &FitSummary {
        &self.last
    }

    /// A fit ended with `summary`.
    pub(super) fn ended(&mut self, summary: FitSummary) {
        self.last = summary;
    }

    /// Why the last fit, conditioning or prediction failed.
    pub(super) fn failure(&self) -> &str {
        &self.last.failure
    }

    /// Records a failure; the model stays as it is.
    pub(super) fn fail(&mut self, why: String) {
        self.last.failure = why;
    }

    /// A model was built at `hyperparameters` with `nlml`: before the first fit they are what
    /// the summary reports; after one, `clear_failure` clears the last failure.
    pub(super) fn model_built(
        &mut self,
        hyperparameters: &Hyperparameters,
        nlml: f64,
        clear_failure: bool,
    ) {
        if self.last.hyperparameters.is_empty() {
            self.last = FitSummary {
                hyperparameters: hyperparameters.named(),
                nlml,
                ..FitSummary::default()
            };
        } else if clear_failure {
            self.last.failure.clear();
        }
    }

    /// Restored with stored `hyperparameters`: the summary reports them.
    pub(super) fn restored(&mut self, hyperparameters: &Hyperparameters) {
        self.last.hyperparameters = hyperparameters.named();
    }

    /// Records how the last fit ended with respect to its deadline.
    pub(super) fn mark(&mut self, status: FitStatus, reason: String) {
        self.last.status = status;
        self.last.reason = reason;
    }

    /// Records a fit that panicked.
    pub(super) fn panicked(&mut self, why: &str) {
        self.last.failure = format!("the fit panicked: {why}");
    }

    /// Records a fit that was not run.
    pub(super) fn skip(&mut self, reason: String) {
        self.last.evaluations = 0;
        self.last.fit_seconds = 0.0;
        self.last.deadline_hit = true;
        self.last.converged = false;
        self.mark(FitStatus::Skipped, reason);
    }
}
