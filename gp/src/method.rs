//! The one interface of a GP method: every approximation (exact, FITC, SSGPR, Kronecker, subset
//! of data) implements [`GpMethod`]; the dispatcher (`model`, one layer up) picks the
//! implementation by [`Method`](super::types::Method).

use faer::Par;

use super::error::Result;
use super::kernel::initial_se;
use super::spec::CheckedSpec;
use super::types::{Dataset, FitBudget, FitReport, Hyperparameters, Posterior};

/// One GP approximation, with one signature for every method: a checked spec and a dataset in,
/// hyperparameters or a boxed [`Posterior`] out. Implementors are stateless unit structs; what a
/// method keeps between lines lives in its posterior (see [`Self::condition_reusing`]).
pub trait GpMethod: Sync {
    /// A data-driven starting point: by default the SE kernel's [`initial_se`] (ell from the
    /// spread of the inputs, sf from the spread of the targets, sn a tenth of sf, mean the target
    /// mean), no points; FITC and SSGPR add their inducing inputs or spectral points (seeded by
    /// `spec.seed`).
    fn initial_hyperparameters(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
    ) -> Result<Hyperparameters> {
        Ok(initial_se(spec.kernel, data))
    }

    /// The posterior of `data` at fixed hyperparameters (no optimisation).
    fn condition(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        hyp: &Hyperparameters,
    ) -> Result<Box<dyn Posterior>>;

    /// [`Self::condition`], reusing `previous`'s factorisation where the method can (by default
    /// it cannot and conditions afresh); the flag says whether it did. Both paths give the same
    /// posterior to rounding.
    fn condition_reusing(
        &self,
        previous: Option<&dyn Posterior>,
        spec: &CheckedSpec,
        data: &Dataset,
        hyp: &Hyperparameters,
    ) -> Result<(Box<dyn Posterior>, bool)> {
        let _ = previous;
        Ok((self.condition(spec, data, hyp)?, false))
    }

    /// Optimises the hyperparameters from `init` (a warm start) within `budget`, then conditions.
    /// On failure the caller keeps its previous model.
    fn fit(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        init: &Hyperparameters,
        budget: &FitBudget,
    ) -> Result<(Box<dyn Posterior>, FitReport)>;

    /// [`Self::fit`] with faer's parallelism `par` for the large products and factorisations
    /// (by default a method ignores it and runs single-threaded).
    fn fit_par(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        init: &Hyperparameters,
        budget: &FitBudget,
        par: Par,
    ) -> Result<(Box<dyn Posterior>, FitReport)> {
        let _ = par;
        self.fit(spec, data, init, budget)
    }
}
