//! Subset of data (SoD): the exact GP ([`super::exact`], ARD SE kernel) on an active set of
//! n_I << n points, chosen by one of the paper's three policies. Cost O(n_I^3) per NLML +
//! gradient instead of O(n^3).
//!
//! - **Sliding window** (Van Vaerenbergh 2006): the n_I most recent points. Data come in
//!   acquisition order, the most recent last.
//! - **Evolving GP** (Kocijan 2016): a new point enters only if its absolute prediction error or
//!   its latent predictive standard deviation under the current GP exceeds a threshold
//!   ([`SodSpec::error_threshold`], [`SodSpec::std_threshold`]); once the set holds n_I points,
//!   each admission evicts the oldest ("for simplification, we just remove the oldest data
//!   point"). While the set is empty the prior (mean `c`, std `sf`) judges. The latent std is
//!   used, not the measurement std: the latter never drops below `sn`, so a threshold below `sn`
//!   would admit every point. Points are judged one at a time, each under the GP that includes
//!   the points admitted before it (so a line's neighbours are not all admitted); each admission
//!   updates the exact GP's Cholesky factor instead of refactoring it (one row appended, and
//!   evicting the oldest is a rank-one update: [`ExactPosterior::updated`]), O(n_I^2), i.e.
//!   O(a n_I^2) for a line with a admissions.
//!   [`EvolvingActiveSet`] is the stateful form a session keeps for the whole scan (fed line by
//!   line; [`fit_active_set`] fits on it as it is); [`SubsetOfData`] with
//!   `Method::SodEvolving` run the same policy from scratch over the data they are given.
//! - **Clustering** (Sigaud 2010): k-means with the covariance as similarity (a point belongs to
//!   the centroid of highest `k(x, c)`, centroids are the members' means, k-means++ seeding with
//!   the kernel-induced distance `|phi(x) - phi(c)|^2 = 2 (sf^2 - k(x, c))`, seeded by
//!   `spec.seed`), one local exact GP per cluster. A test point is predicted by the local GP of
//!   its responsible cluster, the one whose centroid has the highest covariance with it (no
//!   mixing: the paper's local models are disjoint). The hyperparameters are shared: the
//!   objective is the sum of the local NLMLs (the NLML of the block-diagonal model), with the
//!   clusters held fixed during the optimisation.
//!
//! Every policy selects its active set at the given hyperparameters; [`SubsetOfData`]'s `fit`
//! selects at `init`, optimises on that active set with [`super::minimize`], then conditions
//! afresh at the result (so its posterior is exactly what its `condition` returns at the fitted
//! hyperparameters).

mod clustered;
mod evolving;
mod sliding;

use std::time::Instant;

use faer::{Mat, MatRef};

use super::error::{GpError, Result};
// The one arrow between methods: SoD is the exact GP on a chosen subset.
use super::exact::{self, ExactPosterior};
use super::kernel::SeKernel;
use super::method::GpMethod;
use super::minimize::{Objective, Optimised, minimize_hyperparameters};
use super::prior::Priors;
use super::spec::{CheckedSpec, SodSpec};
use super::types::{
    Dataset, FitBudget, FitReport, Hyperparameters, Method, ParamLayout, Posterior,
    PosteriorSummary, Predictive,
};

pub use clustered::{ClusteredPosterior, Clustering, kmeans_covariance};
pub use evolving::{Admission, EvolvingActiveSet, evolving_active_set, fit_active_set};
pub use sliding::sliding_window;

/// The active-set size: `spec.active_size`, or two lines' worth (twice the largest number of
/// points sharing one y value, column 1), or all points for 1-D inputs.
pub fn active_size(spec: &SodSpec, data: &Dataset) -> usize {
    if spec.active_size > 0 {
        return spec.active_size;
    }
    if data.dim() < 2 {
        return data.len();
    }
    let mut ys: Vec<f64> = (0..data.len()).map(|i| data.x[(i, 1)]).collect();
    ys.sort_by(f64::total_cmp);
    let mut best = 0;
    let mut run = 0;
    for (i, y) in ys.iter().enumerate() {
        run = if i > 0 && *y == ys[i - 1] { run + 1 } else { 1 };
        best = best.max(run);
    }
    2 * best
}

/// Rows `idx` of `data`.
pub(super) fn rows(data: &Dataset, idx: &[usize]) -> (Mat<f64>, Vec<f64>) {
    let x = Mat::from_fn(idx.len(), data.dim(), |i, j| data.x[(idx[i], j)]);
    (x, idx.iter().map(|&i| data.y[i]).collect())
}

/// The exact GP on an active set, with the indices (into the conditioning dataset) of its points.
#[derive(Debug, Clone)]
pub struct ActiveSetPosterior {
    exact: ExactPosterior,
    indices: Vec<usize>,
}

impl ActiveSetPosterior {
    /// The exact GP on rows `indices` of `data`.
    pub fn new(
        data: &Dataset,
        indices: Vec<usize>,
        hyp: &Hyperparameters,
        priors: &Priors,
    ) -> Result<Self> {
        if indices.is_empty() {
            return Err(GpError::InvalidInput("empty active set".into()));
        }
        let (x, y) = rows(data, &indices);
        let exact = ExactPosterior::new(x.as_ref(), &y, hyp, priors)?;
        Ok(Self { exact, indices })
    }

    /// Rows of the conditioning dataset in the active set, oldest first.
    pub fn indices(&self) -> &[usize] {
        &self.indices
    }
}

impl Posterior for ActiveSetPosterior {
    fn predict(&self, xs: MatRef<'_, f64>) -> Result<Predictive> {
        self.exact.predict(xs)
    }
    /// The exact GP's: it holds exactly the active set's points.
    fn summary(&self) -> &PosteriorSummary {
        self.exact.summary()
    }
}

/// The sum of the exact-GP NLMLs of `parts` (one part: the active set; k parts: the clusters,
/// i.e. the block-diagonal model), plus `-log p(theta)` once.
struct SubsetObjective<'a> {
    parts: &'a [Dataset],
    layout: ParamLayout,
    priors: &'a Priors,
    scratch: Vec<f64>,
}

impl Objective for SubsetObjective<'_> {
    fn eval(&mut self, v: &[f64], grad: &mut [f64]) -> Result<f64> {
        let h = Hyperparameters::from_vec(&self.layout, v)?;
        grad.fill(0.0);
        let mut f = 0.0;
        for p in self.parts {
            f += exact::nlml_and_grad(p.x.as_ref(), &p.y, &h, Some(&mut self.scratch))?;
            for (a, b) in grad.iter_mut().zip(&self.scratch) {
                *a += b;
            }
        }
        self.priors.apply(&self.layout, v, &mut f, grad);
        Ok(f)
    }
}

/// Minimises the summed exact-GP NLML (+ priors) of `parts` from `init` within `budget`.
pub(super) fn fit_exact_on(
    parts: &[Dataset],
    init: &Hyperparameters,
    priors: &Priors,
    budget: &FitBudget,
) -> Result<Optimised> {
    let d = parts.first().map_or(0, Dataset::dim);
    let init = Hyperparameters {
        points: None,
        ..init.clone()
    };
    let layout = init.layout(d);
    let mut obj = SubsetObjective {
        parts,
        layout,
        priors,
        scratch: vec![0.0; layout.len()],
    };
    minimize_hyperparameters(&mut obj, &layout, priors, &init, budget)
}

/// The three subset-of-data policies; `spec.method` picks one.
#[derive(Debug, Clone, Copy, Default)]
pub struct SubsetOfData;

impl GpMethod for SubsetOfData {
    /// The SoD posterior of `spec.method` on `data` (acquisition order) at `hyp`.
    fn condition(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        hyp: &Hyperparameters,
    ) -> Result<Box<dyn Posterior>> {
        let (sod, priors) = (&spec.sod, &spec.priors);
        match spec.method {
            Method::SodSlidingWindow => {
                let idx = sliding_window(data.len(), active_size(sod, data)).collect();
                Ok(Box::new(ActiveSetPosterior::new(data, idx, hyp, priors)?))
            }
            Method::SodEvolving => {
                let idx = evolving_active_set(data, active_size(sod, data), sod, hyp, priors)?;
                Ok(Box::new(ActiveSetPosterior::new(data, idx, hyp, priors)?))
            }
            Method::SodClustered => Ok(Box::new(ClusteredPosterior::new(
                data,
                sod.clusters,
                spec.seed,
                hyp,
                priors,
            )?)),
            other => Err(GpError::Unsupported(format!(
                "{other:?} is not a subset-of-data method"
            ))),
        }
    }

    /// Selects the active set (or clusters) at `init`, optimises the hyperparameters on it within
    /// `budget`, then conditions at the result with [`Self::condition`].
    fn fit(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        init: &Hyperparameters,
        budget: &FitBudget,
    ) -> Result<(Box<dyn Posterior>, FitReport)> {
        let start = Instant::now();
        let (method, sod, priors) = (spec.method, &spec.sod, &spec.priors);
        let out = match method {
            Method::SodSlidingWindow | Method::SodEvolving => {
                let idx: Vec<usize> = if method == Method::SodSlidingWindow {
                    sliding_window(data.len(), active_size(sod, data)).collect()
                } else {
                    evolving_active_set(data, active_size(sod, data), sod, init, priors)?
                };
                let (x, y) = rows(data, &idx);
                fit_exact_on(&[Dataset::new(x, y)?], init, priors, budget)?
            }
            Method::SodClustered => {
                let d = data.dim();
                let kern = SeKernel::from_log(&init.log_ell, init.log_sf, d)?;
                let parts: Vec<Dataset> =
                    kmeans_covariance(data.x.as_ref(), sod.clusters, &kern, spec.seed)?
                        .members()
                        .iter()
                        .map(|idx| {
                            let (x, y) = rows(data, idx);
                            Dataset::new(x, y)
                        })
                        .collect::<Result<_>>()?;
                fit_exact_on(&parts, init, priors, budget)?
            }
            other => {
                return Err(GpError::Unsupported(format!(
                    "{other:?} is not a subset-of-data method"
                )));
            }
        };
        let post = self.condition(spec, data, &out.hyp)?;
        let report = out.report(post.nlml(), start);
        Ok((post, report))
    }
}
