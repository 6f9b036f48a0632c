//! FITC on targets seen through the ESC's lag (see [`crate::lag`]): conditioning, and the fit
//! with `log tau` learned beside the hyperparameters ([`crate::lagfit`]).

use std::time::Instant;

use faer::MatRef;

use super::evaluator::{FitcEvaluator, LagInput};
use super::posterior::FitcPosterior;
use super::{Fitc, inducing_of, learned_view, prior_nlml};
use crate::error::{GpError, Result};
use crate::lag::{LagData, LagOperator};
use crate::lagfit::{LaggedFit, LaggedNlml, TauSpec, minimize_with_tau};
use crate::spec::CheckedSpec;
use crate::types::{Dataset, FitBudget, FitReport, Hyperparameters, Posterior};

struct LaggedFitc<'a> {
    x: MatRef<'a, f64>,
    y: &'a [f64],
    fixed: Option<MatRef<'a, f64>>,
    feedforward: &'a [f64],
    ev: FitcEvaluator,
}

impl LaggedNlml for LaggedFitc<'_> {
    fn nlml(
        &mut self,
        h: &Hyperparameters,
        op: &LagOperator,
        grad: Option<&mut [f64]>,
    ) -> Result<f64> {
        let z = match (self.fixed, &h.points) {
            (Some(z), _) => z,
            (None, Some(z)) => z.as_ref(),
            (None, None) => return Err(GpError::InvalidInput("no inducing inputs".into())),
        };
        let lag = LagInput {
            op,
            feedforward: self.feedforward,
        };
        self.ev.nlml_lagged(self.x, self.y, z, h, lag, grad)
    }
}

impl Fitc {
    /// The posterior of `data` seen through the lag `lag` at fixed hyperparameters and time
    /// constant. Its NLML includes `tau.prior`.
    pub fn condition_lagged(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        hyp: &Hyperparameters,
        lag: &LagData,
        tau: &TauSpec,
    ) -> Result<FitcPosterior> {
        lag.check(data.len())?;
        let d = data.dim();
        let z = inducing_of(spec, hyp, d)?;
        let h = learned_view(spec, hyp);
        let log_tau = tau.start()?;
        let pn = prior_nlml(&spec.priors, &h.layout(d), &h) + tau.prior_nlml(log_tau);
        let op = LagOperator::new(&lag.lines, log_tau)?;
        let input = LagInput {
            op: &op,
            feedforward: &lag.feedforward,
        };
        FitcEvaluator::default().posterior_lagged(
            data.x.as_ref(),
            &data.y,
            z.as_ref(),
            &h,
            input,
            pn,
        )
    }

    /// Fits the hyperparameters, the inducing inputs (unless fixed) and `log tau` from `init`
    /// and `tau.log_tau` within `budget`, then conditions.
    pub fn fit_lagged(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        init: &Hyperparameters,
        lag: &LagData,
        tau: &TauSpec,
        budget: &FitBudget,
    ) -> Result<LaggedFit<FitcPosterior>> {
        let start = Instant::now();
        lag.check(data.len())?;
        let d = data.dim();
        inducing_of(spec, init, d)?;
        let init = learned_view(spec, init);
        let layout = init.layout(d);
        let mut obj = LaggedFitc {
            x: data.x.as_ref(),
            y: &data.y,
            fixed: spec.fixed_inducing.as_ref().map(|z| z.as_ref()),
            feedforward: &lag.feedforward,
            ev: FitcEvaluator::default(),
        };
        let (opt, log_tau) = minimize_with_tau(
            &mut obj,
            layout,
            &spec.priors,
            &lag.lines,
            &init,
            tau,
            budget,
        )?;
        let z = inducing_of(spec, &opt.hyp, d)?;
        let pn = prior_nlml(&spec.priors, &layout, &opt.hyp) + tau.prior_nlml(log_tau);
        let op = LagOperator::new(&lag.lines, log_tau)?;
        let input = LagInput {
            op: &op,
            feedforward: &lag.feedforward,
        };
        let posterior =
            obj.ev
                .posterior_lagged(data.x.as_ref(), &data.y, z.as_ref(), &opt.hyp, input, pn)?;
        let report = FitReport {
            factors_reused: obj.ev.last_posterior_reused(),
            ..opt.report(posterior.nlml(), start)
        };
        Ok(LaggedFit {
            posterior,
            report,
            log_tau,
        })
    }
}
