//! The ground floor: the data types every GP method and the dispatcher share (the method
//! enum, hyperparameters and their flat layout, datasets, budgets and reports, predictions) and
//! the [`Posterior`] trait. Nothing here knows a method.

use std::time::{Duration, Instant};

use faer::{Mat, MatRef};

use super::error::{GpError, Result};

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
/// the next-line prediction in `gp/benches/gp_fitc.rs`'s data. A cold start (the first lines of a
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
    /// The part of `elapsed` after the optimiser: conditioning on the fitted hyperparameters
    /// (what a caller budgeting a deadline must reserve after the last evaluation).
    pub conditioning: Duration,
    /// The conditioning reused the factors of the optimiser's last evaluation (it was at the
    /// fitted point), so `conditioning` was not a fresh factorisation: a caller estimating what
    /// to reserve for one should skip this sample.
    pub factors_reused: bool,
    /// The deadline stopped the optimiser.
    pub deadline_hit: bool,
    /// The optimiser stopped by its own convergence test rather than by the budget.
    pub converged: bool,
    /// The best NLML (+ -log prior) after each evaluation, the first at the warm start: what
    /// each evaluation gained (empty when nothing was evaluated).
    pub nlml_trace: Vec<f64>,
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

/// What every posterior reports besides its predictions: held by each method's posterior, so
/// the [`Posterior`] accessors are written once (here) rather than once per method.
#[derive(Debug, Clone, PartialEq)]
pub struct PosteriorSummary {
    /// The hyperparameters the posterior was built with.
    pub hyperparameters: Hyperparameters,
    /// NLML (+ -log prior) of the training data at them.
    pub nlml: f64,
    /// Training points the model uses (after any active-set selection).
    pub points_used: usize,
}

/// A model conditioned on data at fixed hyperparameters.
pub trait Posterior: Send + Sync + std::fmt::Debug {
    /// Predicts at the rows of `xs` (n* x d). Never returns NaN: a non-finite result is an error.
    fn predict(&self, xs: MatRef<'_, f64>) -> Result<Predictive>;
    /// Hyperparameters, NLML and size of this posterior; the three accessors below read it.
    fn summary(&self) -> &PosteriorSummary;
    /// NLML (+ -log prior) of the training data at these hyperparameters.
    fn nlml(&self) -> f64 {
        self.summary().nlml
    }
    /// The hyperparameters this posterior was built with.
    fn hyperparameters(&self) -> &Hyperparameters {
        &self.summary().hyperparameters
    }
    /// Training points the model uses (after any active-set selection).
    fn points_used(&self) -> usize {
        self.summary().points_used
    }
    /// `log tau` of the ESC's lag its targets were seen through (see [`crate::lag`]); `None`
    /// for a model of unlagged targets.
    fn lag_log_tau(&self) -> Option<f64> {
        None
    }
    /// The posterior of `data` at `hyp` built from this one's factorisation, when the method can
    /// do that cheaper than conditioning afresh: for FITC, when `data` and the inducing inputs
    /// are this model's training problem moved rigidly (the active window of a raster scan
    /// sliding by a line at unchanged hyperparameters). `None` means "condition afresh".
    fn reconditioned(&self, data: &Dataset, hyp: &Hyperparameters) -> Option<Box<dyn Posterior>> {
        let _ = (data, hyp);
        None
    }
}

/// Options of the incremental (sliding-window) posteriors: FITC's, SSGPR's and the exact GP's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IncrementalOptions {
    /// Rank-one changes (an add is one, a drop another) after which the window is conditioned
    /// afresh. At R2 a refactorisation costs about as much as a few hundred updates, so a bound
    /// of a few thousand keeps its amortised cost small while rounding stays near 1e-12.
    pub max_updates: usize,
    /// A downdate whose `1 - |La^-1 w|^2` is at most this refactors instead.
    pub downdate_tol: f64,
}

impl Default for IncrementalOptions {
    fn default() -> Self {
        Self {
            max_updates: 2000,
            downdate_tol: 1e-10,
        }
    }
}

/// Why the last refactorisation happened (counted, for the metrics and the tests).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RefactorCounts {
    /// After [`IncrementalOptions::max_updates`] rank-one changes.
    pub stability: u64,
    /// A downdate that would have lost positive definiteness (or a failed update).
    pub fallback: u64,
    /// New hyperparameters or inducing inputs, or an explicit `refactor`.
    pub requested: u64,
}
