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

use super::error::Result;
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
