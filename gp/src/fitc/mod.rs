//! FITC (Snelson & Ghahramani 2006; GPML `infFITC`): NLML, its analytic gradient w.r.t. every
//! hyperparameter and the inducing inputs `Z`, and the posterior. O(n m^2) per evaluation.
//!
//! Notation (lower Cholesky factors throughout): `Kuu + eps I = Luu Luu^T`, `V = Luu^-1 Kuf`,
//! `g = diag(Kff) + sn^2 - colsum(V.^2)` (`Lambda = diag(g)`), `A = I + V Lambda^-1 V^T = La La^T`,
//! `r = y - c` (`diag(Kff) - colsum(V.^2)` is clamped at 0 against rounding; the gradient treats
//! the clamp as inactive). The FITC covariance is `K~ = V^T V + Lambda` and
//! `NLML = 1/2 log|K~| + 1/2 r^T K~^-1 r + n/2 log 2 pi` via Woodbury.
//!
//! # Gradient
//! The NLML depends on the kernel only through `Kuu`, `Kuf` and `diag(Kff)`; its gradient w.r.t.
//! those three is formed once and every parameter is then a reduction against them:
//! `dNLML = <Guu, dKuu> + <Guf, dKuf> + <Gd, d diag(Kff)>`. Starting from GPML's per-parameter
//! formula (with `al = K~^-1 r`, `B = Kuu^-1 Kuf`, `w = B al`, `W = La^-1 V Lambda^-1`,
//! `u = al.^2 + colsum(W.^2)`) and using `V Lambda^-1 V^T = A - I` to turn the n-sized products
//! into m x m ones:
//! ```text
//! Gd  = 1/2 (1/g - u)
//! Guf = Luu^-T [ V diag(u - 1/g) + A^-1 V Lambda^-1 ] - w al^T
//! Guu = 1/2 [ w w^T + Luu^-T (A^-1 - I - V diag(u - 1/g) V^T) Luu^-1 ]
//! ```
//! Cost: six O(n m^2) products (the `V` solve, the `A` and `V D V^T` half-GEMMs, three
//! triangular solves with n right-hand sides) plus O(m^3) factorisations. Because
//! `dKuf[k, i] / dZ[k, j] = -Kuf[k, i] (Z[k, j] - X[i, j]) / ell_j^2` touches one row only, the
//! whole Z-gradient is two O(n m d) reductions: with `P = Guf .* Kuf`, `S = Guu .* Kuu`,
//! `dZ[:, j] = -(Z[:, j] .* rowsum(P) - P X[:, j] + 2 (Z[:, j] .* rowsum(S) - S Z[:, j])) / ell_j^2`.
//!
//! Measured (`cargo bench -p sqdm-gp --bench gp_fitc`, 2-core AVX-512 machine, thread CPU time): one NLML +
//! gradient at R2 (n = 1000, m = 333) 21 ms, 3.0x the time faer's GEMM takes for `4 n m^2`
//! flops (6.9 ms); at R1 (n = 315, m = 105) 1.05 ms. faer's triangular solves and half-GEMMs
//! run at ~48 GFLOP/s here against ~67 for a full GEMM, which with the m^3 and O(n m) terms is
//! the gap.
//!
//! # Jitter
//! Default `eps = 1e-6 sf^2`, which is GPML 4's `1e-6 trace(Kuu)/m` for the SE kernel; on a
//! failed Cholesky it is raised tenfold, up to `1e4` times its start (then `Err`). GPy's absolute
//! `1e-6` is available as [`Jitter::Absolute`] for comparisons.

mod evaluator;
mod gradient;
mod incremental;
mod lagged;
mod posterior;
mod update;
mod workspace;

use std::time::Instant;

use faer::{Mat, MatRef, Par};

pub use evaluator::{FitcEvaluator, LagInput};
pub use incremental::IncrementalFitc;
pub use posterior::FitcPosterior;
pub use workspace::FitcWorkspace;

use crate::error::{GpError, Result};
use crate::kernel::{Jitter, initial_se};
use crate::method::GpMethod;
use crate::minimize::{Objective, minimize_hyperparameters};
use crate::prior::Priors;
use crate::spec::CheckedSpec;
use crate::types::{Dataset, FitBudget, FitReport, Hyperparameters, ParamLayout, Posterior};

/// Numerical options of a FITC evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitcOptions {
    /// Jitter added to `Kuu` before its first factorisation attempt.
    pub jitter: Jitter,
    /// The jitter may grow tenfold per failed attempt up to this factor times its start.
    pub max_escalation: f64,
    /// faer parallelism. One thread is the default; the service's fit pool hands a fit
    /// `Par::rayon` only while cores are idle, and [`Fitc`] uses it only for evaluations large
    /// enough to pay (see `worth_parallel`).
    pub par: Par,
}

impl Default for FitcOptions {
    fn default() -> Self {
        Self {
            jitter: Jitter::Relative(1e-6),
            max_escalation: 1e4,
            par: Par::Seq,
        }
    }
}

/// `m` rows of `x` spread evenly through it (row `floor((k + 1/2) n / m)` for `k < m`): on a
/// raster that is every `n/m`-th pixel, deterministic, and never two copies of one row.
pub fn evenly_spread_subset(x: MatRef<'_, f64>, m: usize) -> Mat<f64> {
    let n = x.nrows();
    let m = m.clamp(1, n.max(1));
    Mat::from_fn(m, x.ncols(), |k, j| {
        let i = ((2 * k + 1) * n) / (2 * m);
        x[(i.min(n - 1), j)]
    })
}

/// The inducing inputs a FITC model uses: `spec.fixed_inducing` if set, else `hyp.points`.
fn inducing_of<'a>(
    spec: &'a CheckedSpec,
    hyp: &'a Hyperparameters,
    d: usize,
) -> Result<&'a Mat<f64>> {
    let z = match (&spec.fixed_inducing, &hyp.points) {
        (Some(z), _) => z,
        (None, Some(z)) => z,
        (None, None) => {
            return Err(GpError::InvalidInput(
                "FITC needs inducing inputs (hyperparameters have no points)".into(),
            ));
        }
    };
    if z.ncols() != d || z.nrows() == 0 {
        return Err(GpError::InvalidInput(format!(
            "inducing inputs are {} x {}, inputs have dimension {d}",
            z.nrows(),
            z.ncols()
        )));
    }
    Ok(z)
}

/// The hyperparameters as the optimiser sees them: with fixed inducing inputs the points are not
/// part of the vector (layout m = 0).
fn learned_view(spec: &CheckedSpec, hyp: &Hyperparameters) -> Hyperparameters {
    Hyperparameters {
        points: if spec.fixed_inducing.is_some() {
            None
        } else {
            hyp.points.clone()
        },
        ..hyp.clone()
    }
}

/// `-log p(theta)` of the priors at `hyp`.
fn prior_nlml(priors: &Priors, layout: &ParamLayout, hyp: &Hyperparameters) -> f64 {
    let mut f = 0.0;
    priors.add_nlml(layout, &hyp.to_vec(), &mut f);
    f
}

/// FITC's NLML + gradient + priors as a function of the flat parameter vector.
struct FitcObjective<'a> {
    x: MatRef<'a, f64>,
    y: &'a [f64],
    fixed: Option<MatRef<'a, f64>>,
    layout: ParamLayout,
    priors: &'a Priors,
    ev: FitcEvaluator,
}

impl Objective for FitcObjective<'_> {
    fn eval(&mut self, v: &[f64], grad: &mut [f64]) -> Result<f64> {
        let h = Hyperparameters::from_vec(&self.layout, v)?;
        let z = match (self.fixed, &h.points) {
            (Some(z), _) => z,
            (None, Some(z)) => z.as_ref(),
            (None, None) => return Err(GpError::InvalidInput("no inducing inputs".into())),
        };
        let mut f = self.ev.nlml(self.x, self.y, z, &h, Some(grad))?;
        self.priors.apply(&self.layout, v, &mut f, grad);
        Ok(f)
    }
}

/// Whether an evaluation of `n` points and `m` inducing inputs is large enough for faer's
/// threads to pay: at R1 (n m^2 = 3.5e6) `Par::rayon(2)` was slower than one thread
/// (`benches/gp_fitc.rs`), at R2 (1.1e8) faster.
fn worth_parallel(n: usize, m: usize) -> bool {
    (n as f64) * (m as f64).powi(2) >= 2e7
}

/// FITC, inducing inputs learned (or fixed by `spec.fixed_inducing`).
#[derive(Debug, Clone, Copy, Default)]
pub struct Fitc;

impl GpMethod for Fitc {
    /// [`initial_se`] plus `round(n * inducing_ratio)` (at most `max_inducing`) evenly spread
    /// training inputs as `Z` (none if `spec.fixed_inducing` holds them).
    fn initial_hyperparameters(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
    ) -> Result<Hyperparameters> {
        let mut h = initial_se(spec.kernel, data);
        if spec.fixed_inducing.is_some() {
            inducing_of(spec, &h, data.dim())?;
        } else {
            let m = spec.inducing_count(data.len());
            h.points = Some(evenly_spread_subset(data.x.as_ref(), m));
        }
        Ok(h)
    }

    fn condition(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        hyp: &Hyperparameters,
    ) -> Result<Box<dyn Posterior>> {
        let d = data.dim();
        let z = inducing_of(spec, hyp, d)?;
        let h = learned_view(spec, hyp);
        let pn = prior_nlml(&spec.priors, &h.layout(d), &h);
        let post =
            FitcEvaluator::default().posterior(data.x.as_ref(), &data.y, z.as_ref(), &h, pn)?;
        Ok(Box::new(post))
    }

    /// Reuses `previous`'s factor when the window moved rigidly ([`FitcPosterior::translated`]);
    /// never with fixed inducing inputs, which do not move with the window.
    fn condition_reusing(
        &self,
        previous: Option<&dyn Posterior>,
        spec: &CheckedSpec,
        data: &Dataset,
        hyp: &Hyperparameters,
    ) -> Result<(Box<dyn Posterior>, bool)> {
        let reused = match &spec.fixed_inducing {
            None => previous.and_then(|p| p.reconditioned(data, hyp)),
            Some(_) => None,
        };
        match reused {
            Some(post) => Ok((post, true)),
            None => Ok((self.condition(spec, data, hyp)?, false)),
        }
    }

    /// Fits the hyperparameters and (unless fixed) inducing inputs from `init` within `budget`,
    /// then conditions. The workspace is allocated once per fit and reused by every evaluation.
    fn fit(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        init: &Hyperparameters,
        budget: &FitBudget,
    ) -> Result<(Box<dyn Posterior>, FitReport)> {
        self.fit_par(spec, data, init, budget, Par::Seq)
    }

    /// [`Self::fit`] with every evaluation's products, solves and factorisations at `par`.
    fn fit_par(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        init: &Hyperparameters,
        budget: &FitBudget,
        par: Par,
    ) -> Result<(Box<dyn Posterior>, FitReport)> {
        let start = Instant::now();
        let d = data.dim();
        let m = inducing_of(spec, init, d)?.nrows();
        let init = learned_view(spec, init);
        let layout = init.layout(d);
        let mut obj = FitcObjective {
            x: data.x.as_ref(),
            y: &data.y,
            fixed: spec.fixed_inducing.as_ref().map(|z| z.as_ref()),
            layout,
            priors: &spec.priors,
            ev: FitcEvaluator::new(FitcOptions {
                par: if worth_parallel(data.len(), m) {
                    par
                } else {
                    Par::Seq
                },
                ..Default::default()
            }),
        };
        let opt = minimize_hyperparameters(&mut obj, &layout, &spec.priors, &init, budget)?;
        let z = inducing_of(spec, &opt.hyp, d)?;
        let pn = prior_nlml(&spec.priors, &layout, &opt.hyp);
        let post = obj
            .ev
            .posterior(data.x.as_ref(), &data.y, z.as_ref(), &opt.hyp, pn)?;
        let report = FitReport {
            factors_reused: obj.ev.last_posterior_reused(),
            ..opt.report(post.nlml(), start)
        };
        Ok((Box::new(post), report))
    }
}
