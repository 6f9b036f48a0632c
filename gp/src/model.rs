//! The one interface the session layer uses: a checked model spec, a dataset, hyperparameters in,
//! a posterior (for predictions) and a fit report out. Each method lives in its own module and
//! implements [`GpMethod`]; this file only picks the implementation (the top of the crate's
//! layers). The types it speaks live in [`crate::types`] and [`crate::spec`].

use faer::Par;

use super::exact::Exact;
use super::fitc::Fitc;
use super::kron::Kronecker;
use super::sod::SubsetOfData;
use super::ssgpr::Ssgpr;

use super::error::{GpError, Result};
use super::lag::LagData;
use super::lagfit::TauSpec;
use super::method::GpMethod;
use super::spec::CheckedSpec;
use super::types::{Dataset, FitBudget, FitReport, Hyperparameters, Method, Posterior};

/// The implementation of `method`.
pub fn implementation(method: Method) -> &'static dyn GpMethod {
    match method {
        Method::Exact => &Exact,
        Method::Fitc => &Fitc,
        Method::Ssgpr => &Ssgpr,
        Method::Kronecker => &Kronecker,
        Method::SodSlidingWindow | Method::SodEvolving | Method::SodClustered => &SubsetOfData,
    }
}

/// A data-driven starting point (see [`GpMethod::initial_hyperparameters`]).
pub fn initial_hyperparameters(spec: &CheckedSpec, data: &Dataset) -> Result<Hyperparameters> {
    implementation(spec.method).initial_hyperparameters(spec, data)
}

/// The posterior at fixed hyperparameters (no optimisation).
pub fn condition(
    spec: &CheckedSpec,
    data: &Dataset,
    hyp: &Hyperparameters,
) -> Result<Box<dyn Posterior>> {
    implementation(spec.method).condition(spec, data, hyp)
}

/// [`condition`], reusing `previous`'s factorisation where the method can (FITC with learned
/// inducing inputs, through [`Posterior::reconditioned`]); the flag says whether it did. Both
/// paths give the same posterior to rounding.
pub fn condition_reusing(
    previous: Option<&dyn Posterior>,
    spec: &CheckedSpec,
    data: &Dataset,
    hyp: &Hyperparameters,
) -> Result<(Box<dyn Posterior>, bool)> {
    implementation(spec.method).condition_reusing(previous, spec, data, hyp)
}

/// Optimises the hyperparameters from `init` (a warm start) within `budget`, then conditions.
/// On failure the caller keeps its previous model.
pub fn fit(
    spec: &CheckedSpec,
    data: &Dataset,
    init: &Hyperparameters,
    budget: &FitBudget,
) -> Result<(Box<dyn Posterior>, FitReport)> {
    implementation(spec.method).fit(spec, data, init, budget)
}

/// Whether `method` can condition on targets seen through the ESC's lag
/// ([`condition_lagged`], [`fit_lagged`]): FITC and the exact GP. The subset-of-data methods
/// pick rows and would cut the lines the lag runs along; SSGPR and Kronecker are not built yet.
pub fn supports_lag(method: Method) -> bool {
    matches!(method, Method::Fitc | Method::Exact)
}

fn unsupported(method: Method) -> GpError {
    GpError::Unsupported(format!("{method:?} on lagged targets"))
}

/// The posterior of `data` seen through the ESC's lag (see [`crate::lag`]) at fixed
/// hyperparameters and `tau.log_tau`. It predicts `f` itself.
pub fn condition_lagged(
    spec: &CheckedSpec,
    data: &Dataset,
    hyp: &Hyperparameters,
    lag: &LagData,
    tau: &TauSpec,
) -> Result<Box<dyn Posterior>> {
    match spec.method {
        Method::Fitc => Ok(Box::new(Fitc.condition_lagged(spec, data, hyp, lag, tau)?)),
        Method::Exact => Ok(Box::new(Exact.condition_lagged(spec, data, hyp, lag, tau)?)),
        m => Err(unsupported(m)),
    }
}

/// Fits the hyperparameters and `log tau` (under `tau.prior`) from `init` and `tau.log_tau`
/// within `budget`, then conditions; the posterior's [`Posterior::lag_log_tau`] is the fitted
/// time constant.
pub fn fit_lagged(
    spec: &CheckedSpec,
    data: &Dataset,
    init: &Hyperparameters,
    lag: &LagData,
    tau: &TauSpec,
    budget: &FitBudget,
) -> Result<(Box<dyn Posterior>, FitReport)> {
    match spec.method {
        Method::Fitc => {
            let f = Fitc.fit_lagged(spec, data, init, lag, tau, budget)?;
            Ok((Box::new(f.posterior), f.report))
        }
        Method::Exact => {
            let f = Exact.fit_lagged(spec, data, init, lag, tau, budget)?;
            Ok((Box::new(f.posterior), f.report))
        }
        m => Err(unsupported(m)),
    }
}

/// [`fit`] with faer's parallelism `par` where the method uses it (FITC).
pub fn fit_par(
    spec: &CheckedSpec,
    data: &Dataset,
    init: &Hyperparameters,
    budget: &FitBudget,
    par: Par,
) -> Result<(Box<dyn Posterior>, FitReport)> {
    implementation(spec.method).fit_par(spec, data, init, budget, par)
}
