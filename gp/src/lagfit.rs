//! Fitting a model of lagged targets (see [`crate::lag`]): `log tau` is learned beside the
//! hyperparameters, under its own prior. The flat vector the optimiser works on is the
//! hyperparameters' ([`ParamLayout`]) followed by `log tau`; the methods supply the NLML.

use std::time::Instant;

use super::error::{GpError, Result};
use super::lag::{LagLine, LagOperator};
use super::minimize::{MinimizeOptions, Objective, Optimised, minimize};
use super::prior::{Prior, Priors};
use super::types::{FitReport, Hyperparameters, ParamLayout};

/// The time constant of a lagged model: where it starts and its prior.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TauSpec {
    /// `log tau` (tau in s) to condition at, or to start the fit from.
    pub log_tau: f64,
    /// Prior on `log tau`; [`Prior::Clamped`] holds it at its value.
    pub prior: Prior,
}

impl TauSpec {
    /// The `log tau` a model conditions at, or a fit starts from: the clamped value if clamped.
    pub fn start(&self) -> Result<f64> {
        let t = match self.prior {
            Prior::Clamped(v) => v,
            _ => self.log_tau,
        };
        if !t.is_finite() {
            return Err(GpError::InvalidInput(format!("log tau {t} is not finite")));
        }
        Ok(t)
    }

    /// `-log p(log tau)`.
    pub fn prior_nlml(&self, log_tau: f64) -> f64 {
        self.prior.neg_log(log_tau).0
    }
}

/// A lagged fit's result: the posterior, the report and the time constant it found.
#[derive(Debug)]
pub struct LaggedFit<P> {
    /// The posterior at the fitted hyperparameters and time constant.
    pub posterior: P,
    /// The report; its NLML includes the prior on `log tau`.
    pub report: FitReport,
    /// The fitted `log tau`.
    pub log_tau: f64,
}

/// A method's NLML (without priors) of lagged targets and its gradient, in the layout of its
/// hyperparameters followed by `d/d log tau`.
pub(crate) trait LaggedNlml {
    fn nlml(
        &mut self,
        hyp: &Hyperparameters,
        op: &LagOperator,
        grad: Option<&mut [f64]>,
    ) -> Result<f64>;
}

struct WithTau<'a, O> {
    inner: &'a mut O,
    layout: ParamLayout,
    priors: &'a Priors,
    lines: &'a [LagLine],
    tau_prior: Prior,
}

impl<O: LaggedNlml> Objective for WithTau<'_, O> {
    fn eval(&mut self, v: &[f64], grad: &mut [f64]) -> Result<f64> {
        let k = self.layout.len();
        let h = Hyperparameters::from_vec(&self.layout, &v[..k])?;
        let op = LagOperator::new(self.lines, v[k])?;
        let mut f = self.inner.nlml(&h, &op, Some(grad))?;
        let (hg, tg) = grad.split_at_mut(k);
        self.priors.apply(&self.layout, &v[..k], &mut f, hg);
        match self.tau_prior {
            Prior::Clamped(_) => tg[0] = 0.0,
            p => {
                let (pf, pg) = p.neg_log(v[k]);
                f += pf;
                tg[0] += pg;
            }
        }
        Ok(f)
    }
}

/// Runs CG on the hyperparameters and `log tau` from `init` and `tau` within `max_evals` and
/// `deadline` (clamped parameters set first). A deadline already past returns the start.
pub(crate) fn minimize_with_tau<O: LaggedNlml>(
    obj: &mut O,
    layout: ParamLayout,
    priors: &Priors,
    lines: &[LagLine],
    init: &Hyperparameters,
    tau: &TauSpec,
    budget: &super::types::FitBudget,
) -> Result<(Optimised, f64)> {
    let mut x0 = init.to_vec();
    priors.clamp(&layout, &mut x0);
    x0.push(tau.start()?);
    let k = layout.len();
    let expired = budget.deadline.is_some_and(|d| Instant::now() >= d);
    if expired || budget.max_evals == 0 {
        return Ok((
            Optimised {
                hyp: Hyperparameters::from_vec(&layout, &x0[..k])?,
                evals: 0,
                converged: false,
                deadline_hit: expired,
                trace: Vec::new(),
                finished: Instant::now(),
            },
            x0[k],
        ));
    }
    let mut wrapped = WithTau {
        inner: obj,
        layout,
        priors,
        lines,
        tau_prior: tau.prior,
    };
    let opts = MinimizeOptions {
        max_evals: budget.max_evals,
        deadline: budget.deadline,
    };
    let out = minimize(&mut wrapped, &x0, &opts).map_err(|e| GpError::FitFailed(e.to_string()))?;
    if !out.f.is_finite() || out.x.iter().any(|v| !v.is_finite()) {
        return Err(GpError::FitFailed(
            "optimiser returned a non-finite point".into(),
        ));
    }
    Ok((
        Optimised {
            hyp: Hyperparameters::from_vec(&layout, &out.x[..k])?,
            evals: out.evals,
            converged: out.converged,
            deadline_hit: out.deadline_hit,
            trace: out.trace,
            finished: Instant::now(),
        },
        out.x[k],
    ))
}
