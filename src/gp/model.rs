//! The one interface the session layer uses: a checked model spec, a dataset, hyperparameters in,
//! a posterior (for predictions) and a fit report out. Each method lives in its own module; this
//! file only dispatches.

use std::time::{Duration, Instant};

use faer::{Mat, MatRef};

use super::error::{GpError, Result};
use super::prior::Priors;

/// The GP approximation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Method {
    /// Exact GP on all given points, O(n^3).
    Exact,
    /// Fully independent training conditional, inducing inputs learned, O(n m^2).
    Fitc,
    /// Sparse spectrum GP regression, spectral points learned, O(n m^2).
    Ssgpr,
    /// Subset of data, sliding window of the most recent points.
    SodSlidingWindow,
    /// Subset of data, evolving active set.
    SodEvolving,
    /// Subset of data, k-means clusters with one local GP each.
    SodClustered,
    /// Kronecker method on a full grid (active lines x pixels).
    Kronecker,
}

/// Length-scale structure of the SE kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum KernelForm {
    /// One length-scale shared by all axes.
    Isotropic,
    /// One length-scale per axis.
    Ard,
}

/// Where each hyperparameter sits in the flat vector the optimiser works on:
/// `[log_ell (n_ell), log_sf, log_sn, mean, points (m x d, row-major)]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ParamLayout {
    /// 1 (isotropic) or d (ARD).
    pub n_ell: usize,
    /// Input dimension.
    pub d: usize,
    /// Rows of the learned point set (inducing inputs or spectral points), 0 if none.
    pub m: usize,
}

impl ParamLayout {
    /// Index of `log_sf`.
    pub fn log_sf(&self) -> usize {
        self.n_ell
    }
    /// Index of `log_sn`.
    pub fn log_sn(&self) -> usize {
        self.n_ell + 1
    }
    /// Index of the constant mean.
    pub fn mean(&self) -> usize {
        self.n_ell + 2
    }
    /// Index of the first learned point coordinate.
    pub fn points(&self) -> usize {
        self.n_ell + 3
    }
    /// Length of the flat vector.
    pub fn len(&self) -> usize {
        self.n_ell + 3 + self.m * self.d
    }
    /// Never true: every layout has at least sf, sn and the mean.
    pub fn is_empty(&self) -> bool {
        false
    }
}

/// Hyperparameters of one model. Positive ones in log space.
#[derive(Debug, Clone, PartialEq)]
pub struct Hyperparameters {
    /// Log length-scales: one (isotropic) or one per input axis (ARD).
    pub log_ell: Vec<f64>,
    /// Log signal standard deviation.
    pub log_sf: f64,
    /// Log noise standard deviation.
    pub log_sn: f64,
    /// Constant mean.
    pub mean: f64,
    /// FITC inducing inputs or SSGPR spectral points (m x d); `None` for the other methods.
    pub points: Option<Mat<f64>>,
}

impl Hyperparameters {
    /// The layout of [`Self::to_vec`] for inputs of dimension `d`.
    pub fn layout(&self, d: usize) -> ParamLayout {
        ParamLayout {
            n_ell: self.log_ell.len(),
            d,
            m: self.points.as_ref().map_or(0, |p| p.nrows()),
        }
    }

    /// The flat vector the optimiser works on.
    pub fn to_vec(&self) -> Vec<f64> {
        let mut v = self.log_ell.clone();
        v.extend([self.log_sf, self.log_sn, self.mean]);
        if let Some(p) = &self.points {
            for i in 0..p.nrows() {
                for j in 0..p.ncols() {
                    v.push(p[(i, j)]);
                }
            }
        }
        v
    }

    /// Inverse of [`Self::to_vec`].
    pub fn from_vec(layout: &ParamLayout, v: &[f64]) -> Result<Self> {
        if v.len() != layout.len() {
            return Err(GpError::InvalidInput(format!(
                "parameter vector has {} entries, layout needs {}",
                v.len(),
                layout.len()
            )));
        }
        let p0 = layout.points();
        let points = (layout.m > 0)
            .then(|| Mat::from_fn(layout.m, layout.d, |i, j| v[p0 + i * layout.d + j]));
        Ok(Self {
            log_ell: v[..layout.n_ell].to_vec(),
            log_sf: v[layout.log_sf()],
            log_sn: v[layout.log_sn()],
            mean: v[layout.mean()],
            points,
        })
    }

    /// Hyperparameters by name in physical units: `ell` or `ell_x`, `ell_y`, ...; `sf`, `sn`, `mean`.
    pub fn named(&self) -> Vec<(String, f64)> {
        const AXES: [&str; 3] = ["x", "y", "z"];
        let mut out = Vec::with_capacity(self.log_ell.len() + 3);
        if self.log_ell.len() == 1 {
            out.push(("ell".to_string(), self.log_ell[0].exp()));
        } else {
            for (k, l) in self.log_ell.iter().enumerate() {
                let axis = AXES.get(k).map_or_else(|| k.to_string(), |a| a.to_string());
                out.push((format!("ell_{axis}"), l.exp()));
            }
        }
        out.push(("sf".to_string(), self.log_sf.exp()));
        out.push(("sn".to_string(), self.log_sn.exp()));
        out.push(("mean".to_string(), self.mean));
        out
    }
}

/// Training data: `x` is n x d (rows are points), `y` has n finite values.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// Inputs, n x d.
    pub x: Mat<f64>,
    /// Targets, n.
    pub y: Vec<f64>,
}

impl Dataset {
    /// Checks shapes and finiteness.
    pub fn new(x: Mat<f64>, y: Vec<f64>) -> Result<Self> {
        if x.nrows() != y.len() {
            return Err(GpError::InvalidInput(format!(
                "x has {} rows but y has {} values",
                x.nrows(),
                y.len()
            )));
        }
        if y.is_empty() || x.ncols() == 0 {
            return Err(GpError::InvalidInput("empty dataset".into()));
        }
        if y.iter().any(|v| !v.is_finite()) {
            return Err(GpError::InvalidInput("non-finite target".into()));
        }
        for j in 0..x.ncols() {
            for i in 0..x.nrows() {
                if !x[(i, j)].is_finite() {
                    return Err(GpError::InvalidInput("non-finite input".into()));
                }
            }
        }
        Ok(Self { x, y })
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.y.len()
    }

    /// Never true for a dataset made by [`Dataset::new`].
    pub fn is_empty(&self) -> bool {
        self.y.is_empty()
    }

    /// Input dimension.
    pub fn dim(&self) -> usize {
        self.x.ncols()
    }
}

/// What a model is, before it has data: the user's choices, unchecked.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelSpec {
    /// The approximation.
    pub method: Method,
    /// Isotropic or ARD length-scales.
    pub kernel: KernelForm,
    /// Inducing inputs (FITC) or spectral points (SSGPR) per training point, in (0, 1].
    pub inducing_ratio: f64,
    /// Fixed FITC inducing inputs (m x d); `None` = a subset of the training inputs, learned.
    pub fixed_inducing: Option<Mat<f64>>,
    /// Priors on the hyperparameters.
    pub priors: Priors,
    /// Seeds every random choice.
    pub seed: u64,
    /// Subset-of-data options.
    pub sod: SodSpec,
}

/// Options of the subset-of-data policies.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SodSpec {
    /// Evolving GP: a point enters if its absolute prediction error exceeds this.
    pub error_threshold: f64,
    /// Evolving GP: ... or its predictive standard deviation exceeds this.
    pub std_threshold: f64,
    /// Clustering: number of clusters.
    pub clusters: usize,
    /// Sliding window and evolving GP: active-set size n_I. 0 = the paper's two lines' worth,
    /// taken from the data as twice the largest number of points sharing one y (column 1).
    pub active_size: usize,
}

impl Default for SodSpec {
    fn default() -> Self {
        Self {
            error_threshold: 1e-3,
            std_threshold: 1e-3,
            clusters: 4,
            active_size: 0,
        }
    }
}

impl ModelSpec {
    /// The paper's defaults for `method`: isotropic SE for FITC and SSGPR, ARD for the others,
    /// m = n/3 inducing inputs or spectral points.
    pub fn new(method: Method) -> Self {
        let kernel = match method {
            Method::Fitc | Method::Ssgpr => KernelForm::Isotropic,
            _ => KernelForm::Ard,
        };
        Self {
            method,
            kernel,
            inducing_ratio: 1.0 / 3.0,
            fixed_inducing: None,
            priors: Priors::default(),
            seed: 0,
            sod: SodSpec::default(),
        }
    }

    /// Validates the spec (params -> checked params, as linfa does).
    pub fn check(self) -> Result<CheckedSpec> {
        if !(self.inducing_ratio > 0.0 && self.inducing_ratio <= 1.0) {
            return Err(GpError::InvalidInput(format!(
                "inducing_ratio {} is not in (0, 1]",
                self.inducing_ratio
            )));
        }
        for (_, p) in &self.priors.0 {
            match *p {
                super::prior::Prior::Gaussian { mean, std }
                    if !(mean.is_finite() && std.is_finite() && std > 0.0) =>
                {
                    return Err(GpError::InvalidInput(format!(
                        "Gaussian prior needs finite mean and std > 0, got ({mean}, {std})"
                    )));
                }
                super::prior::Prior::Clamped(v) if !v.is_finite() => {
                    return Err(GpError::InvalidInput(
                        "clamped prior value is not finite".into(),
                    ));
                }
                _ => {}
            }
        }
        if let Some(z) = &self.fixed_inducing
            && z.nrows() == 0
        {
            return Err(GpError::InvalidInput(
                "fixed inducing inputs are empty".into(),
            ));
        }
        if self.sod.clusters == 0 {
            return Err(GpError::InvalidInput("sod.clusters must be >= 1".into()));
        }
        Ok(CheckedSpec(self))
    }
}

/// A [`ModelSpec`] that passed [`ModelSpec::check`].
#[derive(Debug, Clone, PartialEq)]
pub struct CheckedSpec(ModelSpec);

impl std::ops::Deref for CheckedSpec {
    type Target = ModelSpec;
    fn deref(&self) -> &ModelSpec {
        &self.0
    }
}

/// How much a fit may spend.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitBudget {
    /// Function (NLML + gradient) evaluations, like minimize.m's negative length.
    pub max_evals: usize,
    /// Wall-clock deadline: at it the optimiser stops and keeps the best point seen.
    pub deadline: Option<Instant>,
}

/// The default budget is for the warm-started per-line update: 12 NLML + gradient evaluations.
/// One FITC evaluation at R2 (n = 1000, m = 333) takes ~20 ms single-threaded on the 2-core
/// reference machine, so 12 plus the final conditioning fit the 0.35 s per-line target with
/// margin (R1: ~15 ms); warm-started from the previous line, more evaluations did not improve
/// the next-line prediction in `benches/gp_fitc.rs`'s data. A cold start (the first lines of a
/// scan) wants more, e.g. GPML's 100.
impl Default for FitBudget {
    fn default() -> Self {
        Self {
            max_evals: 12,
            deadline: None,
        }
    }
}

/// What a fit did.
#[derive(Debug, Clone, PartialEq)]
pub struct FitReport {
    /// The hyperparameters the fit returned.
    pub hyperparameters: Hyperparameters,
    /// NLML (+ -log prior) at them.
    pub nlml: f64,
    /// Function evaluations used.
    pub evals: usize,
    /// Wall-clock time of the fit.
    pub elapsed: Duration,
    /// The deadline stopped the optimiser.
    pub deadline_hit: bool,
    /// The optimiser stopped by its own convergence test rather than by the budget.
    pub converged: bool,
}

/// Predictive distribution at test points.
#[derive(Debug, Clone, PartialEq)]
pub struct Predictive {
    /// Mean per point.
    pub mean: Vec<f64>,
    /// Variance of the latent function per point (>= 0).
    pub var: Vec<f64>,
    /// The noise variance sn^2: add it for the variance of a measurement.
    pub noise_var: f64,
}

impl Predictive {
    /// The one exit of every method's `predict`: refuses non-finite values (never NaN to a
    /// client), naming the method in the error.
    pub fn checked(
        mean: Vec<f64>,
        var: Vec<f64>,
        noise_var: f64,
        what: &'static str,
    ) -> Result<Self> {
        if mean
            .iter()
            .chain(&var)
            .chain([&noise_var])
            .any(|v| !v.is_finite())
        {
            return Err(GpError::NonFinite(what));
        }
        Ok(Self {
            mean,
            var,
            noise_var,
        })
    }
}

/// A model conditioned on data at fixed hyperparameters.
pub trait Posterior: Send + Sync + std::fmt::Debug {
    /// Predicts at the rows of `xs` (n* x d). Never returns NaN: a non-finite result is an error.
    fn predict(&self, xs: MatRef<'_, f64>) -> Result<Predictive>;
    /// NLML (+ -log prior) of the training data at these hyperparameters.
    fn nlml(&self) -> f64;
    /// The hyperparameters this posterior was built with.
    fn hyperparameters(&self) -> &Hyperparameters;
    /// Training points the model uses (after any active-set selection).
    fn points_used(&self) -> usize;
    /// The posterior of `data` at `hyp` built from this one's factorisation, when the method can
    /// do that cheaper than [`condition`]: for FITC, when `data` and the inducing inputs are this
    /// model's training problem moved rigidly (the active window of a raster scan sliding by a
    /// line at unchanged hyperparameters). `None` means "condition afresh".
    fn reconditioned(&self, data: &Dataset, hyp: &Hyperparameters) -> Option<Box<dyn Posterior>> {
        let _ = (data, hyp);
        None
    }
}

/// A data-driven starting point: ell from the spread of the inputs, sf from the spread of the
/// targets, sn a tenth of sf, mean the target mean; inducing inputs or spectral points as the
/// method initialises them (seeded by `spec.seed`).
pub fn initial_hyperparameters(spec: &CheckedSpec, data: &Dataset) -> Result<Hyperparameters> {
    match spec.method {
        Method::Exact
        | Method::Kronecker
        | Method::SodSlidingWindow
        | Method::SodEvolving
        | Method::SodClustered => Ok(super::kernel::initial_se(spec.kernel, data)),
        Method::Fitc => super::fitc::initial_hyperparameters(spec, data),
        Method::Ssgpr => super::ssgpr::initial_hyperparameters(spec, data),
    }
}

/// The posterior at fixed hyperparameters (no optimisation).
pub fn condition(
    spec: &CheckedSpec,
    data: &Dataset,
    hyp: &Hyperparameters,
) -> Result<Box<dyn Posterior>> {
    match spec.method {
        Method::Exact => Ok(Box::new(super::exact::ExactPosterior::new(
            data.x.as_ref(),
            &data.y,
            hyp,
            &spec.priors,
        )?)),
        Method::Fitc => Ok(Box::new(super::fitc::condition(spec, data, hyp)?)),
        Method::Ssgpr => super::ssgpr::condition(spec, data, hyp),
        Method::Kronecker => {
            let grid = super::kron::GridData::from_dataset(data)?;
            Ok(Box::new(super::kron::KronPosterior::new(
                &grid,
                hyp,
                &spec.priors,
            )?))
        }
        Method::SodSlidingWindow | Method::SodEvolving | Method::SodClustered => {
            super::sod::condition(spec.method, &spec.sod, spec.seed, data, hyp, &spec.priors)
        }
    }
}

/// [`condition`], reusing `previous`'s factorisation where [`Posterior::reconditioned`] can;
/// the flag says whether it did. Both paths give the same posterior to rounding.
pub fn condition_reusing(
    previous: Option<&dyn Posterior>,
    spec: &CheckedSpec,
    data: &Dataset,
    hyp: &Hyperparameters,
) -> Result<(Box<dyn Posterior>, bool)> {
    let reused = match (spec.method, &spec.fixed_inducing) {
        // Fixed inducing inputs do not move with the window.
        (Method::Fitc, None) => previous.and_then(|p| p.reconditioned(data, hyp)),
        _ => None,
    };
    match reused {
        Some(post) => Ok((post, true)),
        None => Ok((condition(spec, data, hyp)?, false)),
    }
}

/// Optimises the hyperparameters from `init` (a warm start) within `budget`, then conditions.
/// On failure the caller keeps its previous model.
pub fn fit(
    spec: &CheckedSpec,
    data: &Dataset,
    init: &Hyperparameters,
    budget: &FitBudget,
) -> Result<(Box<dyn Posterior>, FitReport)> {
    match spec.method {
        Method::Exact => {
            let (post, report) = super::exact::fit(spec, data, init, budget)?;
            Ok((Box::new(post), report))
        }
        Method::Fitc => {
            let (post, report) = super::fitc::fit(spec, data, init, budget)?;
            Ok((Box::new(post), report))
        }
        Method::Ssgpr => super::ssgpr::fit(spec, data, init, budget),
        Method::Kronecker => {
            let grid = super::kron::GridData::from_dataset(data)?;
            let (post, report) = super::kron::fit(&grid, init, &spec.priors, budget)?;
            Ok((Box::new(post), report))
        }
        Method::SodSlidingWindow | Method::SodEvolving | Method::SodClustered => super::sod::fit(
            spec.method,
            &spec.sod,
            spec.seed,
            data,
            init,
            &spec.priors,
            budget,
        ),
    }
}
