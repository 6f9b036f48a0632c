//! The Kronecker method (Saatci 2011; Wilson et al. 2015) on the grid of active lines x pixels.
//!
//! # Model
//! Inputs are the points of a 2-D Cartesian grid: the x axis holds the pixel positions
//! `xs` (n_x), the y axis the active lines' positions `ys` (n_y); N = n_y n_x. The kernel is the
//! product ARD SE kernel `k = sf^2 k_x(x, x') k_y(y, y')` with unit-amplitude factors, constant
//! mean `c`, Gaussian noise `sn^2`. Grid vectors are stored line-major (`values[(i, j)]` is line
//! `i`, pixel `j`), so `K = sf^2 K_y (x) K_x` and `(A (x) B) vec(V) = vec(A V B^T)`.
//!
//! The paper notes that "each grid dimension has a separate sf". Only the product
//! `sf_x^2 sf_y^2` enters the covariance, so the two are not separately identifiable: we keep a
//! single `sf^2` over the product, which spans the same models and keeps the
//! [`Hyperparameters`] layout (`[log ell_x, log ell_y, log sf, log sn, mean]`, or one shared
//! `log ell` for the isotropic form).
//!
//! # Full grid: exact
//! With `K_x = Q_x E_x Q_x^T`, `K_y = Q_y E_y Q_y^T` (faer's self-adjoint eigendecomposition),
//! `A = K + sn^2 I = Q (L) Q^T` with `Q = Q_y (x) Q_x`, `L_ij = sf^2 e_y,i e_x,j + sn^2`.
//! `A^-1 v = vec(Q_y ((Q_y^T V Q_x) ./ L) Q_x^T)` and `log det A = sum log L_ij`. The NLML, its
//! gradient (the trace terms `tr(A^-1 dK)` are sums over the eigenvalues and the diagonals of
//! `Q^T dK_d Q`), the predictive mean and the latent predictive variance
//! `k** - k*^T A^-1 k*` (with `Q^T k* = sf^2 (Q_y^T k_y*) (x) (Q_x^T k_x*)`) are all exact.
//!
//! # Lost pixels: still exact, by a Schur complement
//! Pixels the ESC lost are marked invalid. The usual trick (Wilson et al. 2014) gives them a huge
//! noise variance and solves with preconditioned CG and an approximate log det. We take the
//! limit exactly instead: with `P = A^-1` over the full grid (Kronecker-exact) and `u` the m
//! missing cells, the GP on the observed cells `o` has
//! `A_oo^-1 = P_oo - P_ou P_uu^-1 P_uo` and `log det A_oo = log det A + log det P_uu`
//! (block inverse / Schur complement). `P_:u` costs m Kronecker solves, `P_uu` one m x m
//! Cholesky. Every quantity (NLML, gradient, mean, variance) is then the exact GP on the observed
//! points, up to rounding; nothing is approximated. Only the cost grows with m.
//!
//! # Complexity
//! Eigendecompositions O(n_x^3 + n_y^3); each Kronecker solve or matrix-vector product
//! O(N (n_x + n_y)), i.e. O(D N^(1+1/D)) on a square grid; NLML + gradient
//! O(n_x^3 + n_y^3 + (1 + m) N (n_x + n_y) + m^2 N + m^3); predictions O(n* N (1 + m)).
//! For the paper's active set of two 200-pixel lines (N = 400, n_y = 2) the grid is far from
//! square: the 200 x 200 eigendecomposition dominates, and one NLML + gradient measured only
//! ~1.4x cheaper than the exact GP on the same 400 points (`benches/gp_kron_sod.rs`); the
//! asymptotic gain needs many lines. The session must pass the active lines only: every line
//! given becomes a grid row.
//!
//! Single-threaded: every product, eigendecomposition and Cholesky passes `Par::Seq` (never
//! faer's `*` operator or high-level solvers, which use its global parallelism), because fits run
//! on a fixed pool of one thread per session and more threads would oversubscribe the cores.

mod eigen;
mod grid;
mod posterior;

use std::time::Instant;

use super::error::{GpError, Result};
use super::method::GpMethod;
use super::minimize::{Objective, minimize_hyperparameters};
use super::prior::Priors;
use super::spec::CheckedSpec;
use super::types::{Dataset, FitBudget, FitReport, Hyperparameters, ParamLayout, Posterior};

pub use grid::GridData;
pub use posterior::KronPosterior;

/// NLML (+ -log prior) and, if asked, its gradient in the [`Hyperparameters::to_vec`] layout.
pub fn nlml_and_gradient(
    grid: &GridData,
    hyp: &Hyperparameters,
    priors: &Priors,
    gradient: bool,
) -> Result<(KronPosterior, Option<Vec<f64>>)> {
    let post = KronPosterior::new(grid, hyp, priors)?;
    if !gradient {
        return Ok((post, None));
    }
    let mut g = post.likelihood_gradient(grid);
    // The prior's value is already in post.nlml; take only its gradient here.
    let mut unused = 0.0;
    priors.apply(
        &post.summary.hyperparameters.layout(2),
        &post.summary.hyperparameters.to_vec(),
        &mut unused,
        &mut g,
    );
    if g.iter().any(|v| !v.is_finite()) {
        return Err(GpError::NonFinite("Kronecker NLML gradient"));
    }
    Ok((post, Some(g)))
}

/// The Kronecker NLML (+ priors) as a function of the flat parameter vector.
struct KronObjective<'a> {
    grid: &'a GridData,
    layout: ParamLayout,
    priors: &'a Priors,
}

impl Objective for KronObjective<'_> {
    fn eval(&mut self, v: &[f64], grad: &mut [f64]) -> Result<f64> {
        let h = Hyperparameters::from_vec(&self.layout, v)?;
        let (post, g) = nlml_and_gradient(self.grid, &h, self.priors, true)?;
        let g = g.ok_or(GpError::NonFinite("Kronecker gradient"))?;
        grad.copy_from_slice(&g);
        Ok(post.summary.nlml)
    }
}

/// The Kronecker method on the grid the data form ([`GridData::from_dataset`]).
#[derive(Debug, Clone, Copy, Default)]
pub struct Kronecker;

impl GpMethod for Kronecker {
    fn condition(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        hyp: &Hyperparameters,
    ) -> Result<Box<dyn Posterior>> {
        let grid = GridData::from_dataset(data)?;
        Ok(Box::new(KronPosterior::new(&grid, hyp, &spec.priors)?))
    }

    /// Optimises the hyperparameters on the data's grid from `init` within `budget`, then
    /// conditions.
    fn fit(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        init: &Hyperparameters,
        budget: &FitBudget,
    ) -> Result<(Box<dyn Posterior>, FitReport)> {
        let grid = GridData::from_dataset(data)?;
        let start = Instant::now();
        let priors = &spec.priors;
        let init = Hyperparameters {
            points: None,
            ..init.clone()
        };
        let layout = init.layout(2);
        let mut obj = KronObjective {
            grid: &grid,
            layout,
            priors,
        };
        let out = minimize_hyperparameters(&mut obj, &layout, priors, &init, budget)?;
        let post = KronPosterior::new(&grid, &out.hyp, priors)?;
        let report = out.report(post.summary.nlml, start);
        Ok((Box::new(post), report))
    }
}
