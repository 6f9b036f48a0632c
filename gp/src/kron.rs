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

use std::time::Instant;

use faer::diag::Diag;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::evd::{ComputeEigenvectors, self_adjoint_evd, self_adjoint_evd_scratch};
use faer::linalg::matmul::matmul;
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::{Accum, Mat, MatRef, Par};

use super::error::{GpError, Result};
use super::linalg::{LN_2PI, cholesky_lower_in_place, half_logdet};
use super::method::GpMethod;
use super::minimize::{Objective, minimize_hyperparameters};
use super::prior::Priors;
use super::spec::CheckedSpec;
use super::types::{
    Dataset, FitBudget, FitReport, Hyperparameters, ParamLayout, Posterior, PosteriorSummary,
    Predictive,
};

/// Training data on a 2-D grid: line `i` at `ys[i]`, pixel `j` at `xs[j]`.
#[derive(Debug, Clone, PartialEq)]
pub struct GridData {
    /// Pixel positions (the x axis), n_x, strictly increasing.
    pub xs: Vec<f64>,
    /// Line positions (the y axis), n_y, strictly increasing.
    pub ys: Vec<f64>,
    /// Targets, n_y x n_x; entries of invalid cells are ignored.
    pub values: Mat<f64>,
    /// Validity mask, line-major (`valid[i * n_x + j]`): false for a pixel the ESC lost.
    pub valid: Vec<bool>,
}

impl GridData {
    /// Checks shapes, order and finiteness; at least one cell must be valid.
    pub fn new(xs: Vec<f64>, ys: Vec<f64>, values: Mat<f64>, valid: Vec<bool>) -> Result<Self> {
        let (ny, nx) = (ys.len(), xs.len());
        if nx == 0 || ny == 0 {
            return Err(GpError::InvalidInput("empty grid axis".into()));
        }
        if values.nrows() != ny || values.ncols() != nx || valid.len() != nx * ny {
            return Err(GpError::InvalidInput(format!(
                "grid values are {}x{} with {} mask entries, axes need {ny}x{nx}",
                values.nrows(),
                values.ncols(),
                valid.len()
            )));
        }
        for axis in [&xs, &ys] {
            if axis.iter().any(|v| !v.is_finite()) || axis.windows(2).any(|w| w[1] <= w[0]) {
                return Err(GpError::InvalidInput(
                    "grid axes must be finite and strictly increasing".into(),
                ));
            }
        }
        if !valid.iter().any(|&v| v) {
            return Err(GpError::InvalidInput("no valid grid cell".into()));
        }
        for i in 0..ny {
            for j in 0..nx {
                if valid[i * nx + j] && !values[(i, j)].is_finite() {
                    return Err(GpError::InvalidInput("non-finite grid value".into()));
                }
            }
        }
        Ok(Self {
            xs,
            ys,
            values,
            valid,
        })
    }

    /// A full grid (no lost pixels).
    pub fn full(xs: Vec<f64>, ys: Vec<f64>, values: Mat<f64>) -> Result<Self> {
        let n = xs.len() * ys.len();
        Self::new(xs, ys, values, vec![true; n])
    }

    /// Reconstructs the grid from points `(x, y)` (columns 0 and 1 of `data.x`) in any order,
    /// typically line-major with lost pixels left out. The axes are the distinct x and y values
    /// (merged within 1e-9 of the axis scale); absent cells are marked invalid.
    ///
    /// Errors if a cell appears twice, or if fewer than half the cells are observed (then the
    /// points are not a grid with a few lost pixels, and the Schur-complement cost would exceed
    /// a dense exact GP's).
    pub fn from_dataset(data: &Dataset) -> Result<Self> {
        if data.dim() != 2 {
            return Err(GpError::Unsupported(format!(
                "the Kronecker method needs 2-D inputs, got {}",
                data.dim()
            )));
        }
        let col = |c: usize| (0..data.len()).map(|i| data.x[(i, c)]).collect::<Vec<_>>();
        let (px, py) = (col(0), col(1));
        let xs = distinct(&px);
        let ys = distinct(&py);
        let (nx, ny) = (xs.len(), ys.len());
        if data.len() * 2 < nx * ny {
            return Err(GpError::Unsupported(format!(
                "{} points on a {ny}x{nx} grid: not a grid with a few lost pixels",
                data.len()
            )));
        }
        let mut values = Mat::zeros(ny, nx);
        let mut valid = vec![false; nx * ny];
        for k in 0..data.len() {
            let j = locate(&xs, px[k]);
            let i = locate(&ys, py[k]);
            if valid[i * nx + j] {
                return Err(GpError::InvalidInput(format!(
                    "grid cell (line {i}, pixel {j}) appears twice"
                )));
            }
            valid[i * nx + j] = true;
            values[(i, j)] = data.y[k];
        }
        Self::new(xs, ys, values, valid)
    }

    /// The observed cells as a dataset, line-major (x in column 0, y in column 1).
    pub fn to_dataset(&self) -> Result<Dataset> {
        let nx = self.xs.len();
        let cells: Vec<(usize, usize)> = (0..self.ys.len())
            .flat_map(|i| (0..nx).map(move |j| (i, j)))
            .filter(|&(i, j)| self.valid[i * nx + j])
            .collect();
        let x = Mat::from_fn(cells.len(), 2, |r, c| {
            let (i, j) = cells[r];
            if c == 0 { self.xs[j] } else { self.ys[i] }
        });
        let y = cells.iter().map(|&(i, j)| self.values[(i, j)]).collect();
        Dataset::new(x, y)
    }

    /// Observed cells.
    pub fn n_observed(&self) -> usize {
        self.valid.iter().filter(|&&v| v).count()
    }
}

/// Sorted distinct values, merging those within 1e-9 of the axis scale (positions computed as
/// `x0 + j dx` on different lines may differ in the last bits).
fn distinct(v: &[f64]) -> Vec<f64> {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let scale = s.iter().fold(0.0f64, |m, x| m.max(x.abs())).max(1.0);
    let tol = 1e-9 * scale;
    let mut out: Vec<f64> = Vec::new();
    for x in s {
        match out.last() {
            Some(&l) if x - l <= tol => {}
            _ => out.push(x),
        }
    }
    out
}

/// Index of the axis value nearest `x` (`x` is within tolerance of one by construction).
fn locate(axis: &[f64], x: f64) -> usize {
    let p = axis.partition_point(|&a| a < x);
    if p == 0 {
        0
    } else if p == axis.len() || (x - axis[p - 1]) <= (axis[p] - x) {
        p - 1
    } else {
        p
    }
}

/// `(ell_x, ell_y)` from the isotropic (one) or ARD (two) log length-scales.
fn length_scales(hyp: &Hyperparameters) -> Result<(f64, f64)> {
    match hyp.log_ell.as_slice() {
        [l] => Ok((l.exp(), l.exp())),
        [lx, ly] => Ok((lx.exp(), ly.exp())),
        other => Err(GpError::InvalidInput(format!(
            "the Kronecker method needs 1 or 2 length-scales, got {}",
            other.len()
        ))),
    }
}

/// Unit-amplitude SE correlation between two sets of 1-D positions.
fn se_1d(a: &[f64], b: &[f64], ell: f64) -> Mat<f64> {
    if let Some(k) = se_1d_lattice(a, b, ell) {
        return k;
    }
    Mat::from_fn(a.len(), b.len(), |i, j| {
        let d = (a[i] - b[j]) / ell;
        (-0.5 * d * d).exp()
    })
}

/// [`se_1d`] when `a` is evenly spaced and every point of `b` lies on its lattice (a pixel row
/// and the next line's pixels): the correlation depends only on the integer lag, so
/// n_a + n_b `exp` calls replace n_a n_b (the `exp` calls were most of a Kronecker
/// conditioning at R2). Positions within 1e-9 of a lattice step count as on it.
fn se_1d_lattice(a: &[f64], b: &[f64], ell: f64) -> Option<Mat<f64>> {
    let n = a.len();
    if n < 2 || b.is_empty() {
        return None;
    }
    let h = (a[n - 1] - a[0]) / (n - 1) as f64;
    if !(h > 0.0 && h.is_finite()) {
        return None;
    }
    let on = |v: f64| -> Option<i64> {
        let t = (v - a[0]) / h;
        let r = t.round();
        ((t - r).abs() < 1e-9 && r.abs() < 1e9).then_some(r as i64)
    };
    let ia: Vec<i64> = a.iter().map(|&v| on(v)).collect::<Option<_>>()?;
    let ib: Vec<i64> = b.iter().map(|&v| on(v)).collect::<Option<_>>()?;
    let lo = ia.iter().min()? - ib.iter().max()?;
    let hi = ia.iter().max()? - ib.iter().min()?;
    let span = (hi - lo + 1) as usize;
    if span > n * b.len() {
        return None;
    }
    let table: Vec<f64> = (0..span)
        .map(|k| {
            let d = (lo + k as i64) as f64 * h / ell;
            (-0.5 * d * d).exp()
        })
        .collect();
    Some(Mat::from_fn(n, b.len(), |i, j| {
        table[(ia[i] - ib[j] - lo) as usize]
    }))
}

/// `dK/d log ell` for [`se_1d`] on one axis: `K .* D^2 / ell^2`.
fn se_1d_dlog_ell(a: &[f64], k: &Mat<f64>, ell: f64) -> Mat<f64> {
    Mat::from_fn(a.len(), a.len(), |i, j| {
        let d = (a[i] - a[j]) / ell;
        k[(i, j)] * d * d
    })
}

/// `a b`, single-threaded. faer's `*` operator and high-level solvers use its global
/// parallelism; fits run on a fixed pool of one thread per session, so every product and
/// factorisation here passes `Par::Seq` explicitly.
fn mul(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
    let mut out = Mat::zeros(a.nrows(), b.ncols());
    matmul(out.as_mut(), Accum::Replace, a, b, 1.0, Par::Seq);
    out
}

/// `a b c`, single-threaded.
fn mul3(a: MatRef<'_, f64>, b: MatRef<'_, f64>, c: MatRef<'_, f64>) -> Mat<f64> {
    mul(mul(a, b).as_ref(), c)
}

/// Eigendecomposition of a correlation factor (lower triangle read); eigenvalues clamped at 0
/// (an SE Gram matrix is PSD, rounding makes the smallest ones slightly negative).
fn eigen(k: &Mat<f64>, what: &'static str) -> Result<(Mat<f64>, Vec<f64>)> {
    let n = k.nrows();
    let mut u = Mat::zeros(n, n);
    let mut s = Diag::zeros(n);
    let mut buf = MemBuffer::new(self_adjoint_evd_scratch::<f64>(
        n,
        ComputeEigenvectors::Yes,
        Par::Seq,
        Default::default(),
    ));
    self_adjoint_evd(
        k.as_ref(),
        s.as_mut(),
        Some(u.as_mut()),
        Par::Seq,
        MemStack::new(&mut buf),
        Default::default(),
    )
    .map_err(|_| GpError::NonFinite(what))?;
    let s = s.column_vector();
    let e = (0..n).map(|i| s[i].max(0.0)).collect();
    Ok((u, e))
}

fn dot(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> f64 {
    let mut s = 0.0;
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            s += a[(i, j)] * b[(i, j)];
        }
    }
    s
}

/// The eigenbasis of `A = sf^2 K_y (x) K_x + sn^2 I` on a grid.
#[derive(Debug, Clone)]
struct Eigenbasis {
    ky: Mat<f64>,
    kx: Mat<f64>,
    qy: Mat<f64>,
    qx: Mat<f64>,
    ey: Vec<f64>,
    ex: Vec<f64>,
    /// `L_ij = sf^2 e_y,i e_x,j + sn^2`.
    lam: Mat<f64>,
    sf2: f64,
    sn2: f64,
}

impl Eigenbasis {
    fn new(grid: &GridData, ell_x: f64, ell_y: f64, sf2: f64, sn2: f64) -> Result<Self> {
        let kx = se_1d(&grid.xs, &grid.xs, ell_x);
        let ky = se_1d(&grid.ys, &grid.ys, ell_y);
        let (qx, ex) = eigen(&kx, "eigendecomposition of K_x")?;
        let (qy, ey) = eigen(&ky, "eigendecomposition of K_y")?;
        let lam = Mat::from_fn(ey.len(), ex.len(), |i, j| sf2 * ey[i] * ex[j] + sn2);
        Ok(Self {
            ky,
            kx,
            qy,
            qx,
            ey,
            ex,
            lam,
            sf2,
            sn2,
        })
    }

    /// `A^-1 v` for a grid vector `v` (n_y x n_x).
    fn solve(&self, v: MatRef<'_, f64>) -> Mat<f64> {
        let mut t = mul3(self.qy.transpose(), v, self.qx.as_ref());
        for j in 0..t.ncols() {
            for i in 0..t.nrows() {
                t[(i, j)] /= self.lam[(i, j)];
            }
        }
        mul3(self.qy.as_ref(), t.as_ref(), self.qx.transpose())
    }

    /// `K v = sf^2 K_y V K_x`.
    fn k_mul(&self, v: MatRef<'_, f64>) -> Mat<f64> {
        let mut t = mul3(self.ky.as_ref(), v, self.kx.as_ref());
        t *= faer::Scale(self.sf2);
        t
    }
}

/// A Kronecker GP conditioned on a grid at fixed hyperparameters.
#[derive(Debug, Clone)]
pub struct KronPosterior {
    xs: Vec<f64>,
    ys: Vec<f64>,
    ell_x: f64,
    ell_y: f64,
    eb: Eigenbasis,
    /// `A_oo^-1 (y - c)` embedded in the grid, zero at lost cells.
    alpha: Mat<f64>,
    /// Columns of `A^-1` at the lost cells, as grid vectors.
    b: Vec<Mat<f64>>,
    /// `P_uu^-1` (m x m).
    puu_inv: Mat<f64>,
    summary: PosteriorSummary,
}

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

impl KronPosterior {
    /// Conditions on `grid` (observed cells only) at `hyp`.
    /// Learned points (`hyp.points`) have no role here and are dropped.
    pub fn new(grid: &GridData, hyp: &Hyperparameters, priors: &Priors) -> Result<Self> {
        let hyp = &Hyperparameters {
            points: None,
            ..hyp.clone()
        };
        let (ell_x, ell_y) = length_scales(hyp)?;
        let (sf2, sn2) = ((2.0 * hyp.log_sf).exp(), (2.0 * hyp.log_sn).exp());
        let finite = [ell_x, ell_y, sf2, sn2, hyp.mean]
            .iter()
            .all(|v| v.is_finite());
        if !finite || sn2 <= 0.0 {
            return Err(GpError::InvalidInput(
                "hyperparameters must be finite with sn > 0".into(),
            ));
        }
        let (ny, nx) = (grid.ys.len(), grid.xs.len());
        let eb = Eigenbasis::new(grid, ell_x, ell_y, sf2, sn2)?;
        let missing: Vec<usize> = (0..nx * ny).filter(|&k| !grid.valid[k]).collect();
        let m = missing.len();

        let r = Mat::from_fn(ny, nx, |i, j| {
            if grid.valid[i * nx + j] {
                grid.values[(i, j)] - hyp.mean
            } else {
                0.0
            }
        });
        let pr = eb.solve(r.as_ref());
        let mut logdet: f64 = (0..nx)
            .flat_map(|j| (0..ny).map(move |i| (i, j)))
            .map(|(i, j)| eb.lam[(i, j)].ln())
            .sum();

        let mut b = Vec::with_capacity(m);
        let mut puu_inv = Mat::zeros(m, m);
        let mut alpha = pr;
        if m > 0 {
            for &k in &missing {
                let mut e = Mat::zeros(ny, nx);
                e[(k / nx, k % nx)] = 1.0;
                b.push(eb.solve(e.as_ref()));
            }
            let puu = Mat::from_fn(m, m, |p, q| {
                let (kp, kq) = (missing[p], missing[q]);
                0.5 * (b[q][(kp / nx, kp % nx)] + b[p][(kq / nx, kq % nx)])
            });
            let mut l = puu;
            cholesky_lower_in_place(l.as_mut(), Par::Seq).map_err(|index| {
                GpError::NotPositiveDefinite {
                    matrix: "P_uu (A^-1 at the lost cells)",
                    index,
                    jitter: 0.0,
                }
            })?;
            logdet += 2.0 * half_logdet(l.as_ref());
            // P_uu^-1 = L^-T L^-1 by two triangular solves on the identity.
            let mut inv = Mat::<f64>::identity(m, m);
            solve_lower_triangular_in_place(l.as_ref(), inv.as_mut(), Par::Seq);
            solve_upper_triangular_in_place(l.transpose(), inv.as_mut(), Par::Seq);
            puu_inv = inv;
            // alpha = P r - P_:u P_uu^-1 (P r)_u
            let pru = Mat::from_fn(m, 1, |p, _| alpha[(missing[p] / nx, missing[p] % nx)]);
            let w = mul(puu_inv.as_ref(), pru.as_ref());
            for (p, bp) in b.iter().enumerate() {
                alpha -= faer::Scale(w[(p, 0)]) * bp;
            }
            for &k in &missing {
                alpha[(k / nx, k % nx)] = 0.0;
            }
        }
        let n_observed = nx * ny - m;
        let fit = dot(r.as_ref(), alpha.as_ref());
        let mut nlml = 0.5 * (fit + logdet + n_observed as f64 * LN_2PI);
        priors.add_nlml(&hyp.layout(2), &hyp.to_vec(), &mut nlml);
        if !nlml.is_finite() {
            return Err(GpError::NonFinite("Kronecker NLML"));
        }
        Ok(Self {
            xs: grid.xs.clone(),
            ys: grid.ys.clone(),
            ell_x,
            ell_y,
            eb,
            alpha,
            b,
            puu_inv,
            summary: PosteriorSummary {
                hyperparameters: hyp.clone(),
                nlml,
                points_used: n_observed,
            },
        })
    }

    /// `1/2 tr(A_oo^-1 dA) - 1/2 alpha^T dA alpha`, the NLML derivative for one parameter, with
    /// `apply` the grid product `v -> dA v` and `tr_p = tr(A^-1 dA)` precomputed in the
    /// eigenbasis; the lost cells subtract `tr(P_uu^-1 P_u: dA P_:u)`.
    fn term(&self, tr_p: f64, apply: &dyn Fn(MatRef<'_, f64>) -> Mat<f64>) -> f64 {
        let m = self.b.len();
        let quad = dot(self.alpha.as_ref(), apply(self.alpha.as_ref()).as_ref());
        let mut tr = tr_p;
        if m > 0 {
            let db: Vec<Mat<f64>> = self.b.iter().map(|bp| apply(bp.as_ref())).collect();
            let mut s = 0.0;
            for (p, bp) in self.b.iter().enumerate() {
                for (q, dbq) in db.iter().enumerate() {
                    s += self.puu_inv[(p, q)] * dot(bp.as_ref(), dbq.as_ref());
                }
            }
            tr -= s;
        }
        0.5 * (tr - quad)
    }

    fn likelihood_gradient(&self, grid: &GridData) -> Vec<f64> {
        let eb = &self.eb;
        let (ny, nx) = (eb.ey.len(), eb.ex.len());
        let sum_over = |f: &dyn Fn(usize, usize) -> f64| -> f64 {
            let mut s = 0.0;
            for j in 0..nx {
                for i in 0..ny {
                    s += f(i, j);
                }
            }
            s
        };
        let dkx = se_1d_dlog_ell(&grid.xs, &eb.kx, self.ell_x);
        let dky = se_1d_dlog_ell(&grid.ys, &eb.ky, self.ell_y);
        // diag(Q^T D Q)_j = q_j . (D q_j): one product instead of two.
        let diag_q = |q: &Mat<f64>, d: &Mat<f64>| -> Vec<f64> {
            let dq = mul(d.as_ref(), q.as_ref());
            (0..q.ncols())
                .map(|j| (0..q.nrows()).map(|i| q[(i, j)] * dq[(i, j)]).sum())
                .collect()
        };
        let gx_diag = diag_q(&eb.qx, &dkx);
        let gy_diag = diag_q(&eb.qy, &dky);
        let sf2 = eb.sf2;

        let tr_x = sum_over(&|i, j| sf2 * eb.ey[i] * gx_diag[j] / eb.lam[(i, j)]);
        let g_x = self.term(tr_x, &|v| {
            let mut t = mul3(eb.ky.as_ref(), v, dkx.as_ref());
            t *= faer::Scale(sf2);
            t
        });
        let tr_y = sum_over(&|i, j| sf2 * gy_diag[i] * eb.ex[j] / eb.lam[(i, j)]);
        let g_y = self.term(tr_y, &|v| {
            let mut t = mul3(dky.as_ref(), v, eb.kx.as_ref());
            t *= faer::Scale(sf2);
            t
        });
        let tr_sf = sum_over(&|i, j| 2.0 * (eb.lam[(i, j)] - eb.sn2) / eb.lam[(i, j)]);
        let g_sf = self.term(tr_sf, &|v| {
            let mut t = eb.k_mul(v);
            t *= faer::Scale(2.0);
            t
        });
        let tr_sn = sum_over(&|i, j| 2.0 * eb.sn2 / eb.lam[(i, j)]);
        let g_sn = self.term(tr_sn, &|v| {
            let mut t = v.to_owned();
            t *= faer::Scale(2.0 * eb.sn2);
            t
        });
        let g_mean = -self.alpha.sum();

        let mut g = if self.summary.hyperparameters.log_ell.len() == 1 {
            vec![g_x + g_y]
        } else {
            vec![g_x, g_y]
        };
        g.extend([g_sf, g_sn, g_mean]);
        g
    }
}

impl Posterior for KronPosterior {
    fn predict(&self, xs: MatRef<'_, f64>) -> Result<Predictive> {
        if xs.ncols() != 2 {
            return Err(GpError::InvalidInput(format!(
                "test points have {} columns, the grid is 2-D",
                xs.ncols()
            )));
        }
        let ns = xs.nrows();
        let px: Vec<f64> = (0..ns).map(|t| xs[(t, 0)]).collect();
        let py: Vec<f64> = (0..ns).map(|t| xs[(t, 1)]).collect();
        if px.iter().chain(&py).any(|v| !v.is_finite()) {
            return Err(GpError::InvalidInput("non-finite test point".into()));
        }
        let eb = &self.eb;
        let sf2 = eb.sf2;
        let kxs = se_1d(&self.xs, &px, self.ell_x); // n_x x n*
        let kys = se_1d(&self.ys, &py, self.ell_y); // n_y x n*
        // k*^T v = sf^2 sum_i k_y*[i] (V k_x*)[i] for a grid vector V.
        let cross = |v: &Mat<f64>| -> Vec<f64> {
            let t = mul(v.as_ref(), kxs.as_ref()); // n_y x n*
            (0..ns)
                .map(|c| sf2 * (0..t.nrows()).map(|i| kys[(i, c)] * t[(i, c)]).sum::<f64>())
                .collect()
        };
        let mean: Vec<f64> = cross(&self.alpha)
            .into_iter()
            .map(|v| self.summary.hyperparameters.mean + v)
            .collect();

        // k*^T A^-1 k* = sf^4 sum_ij (Q_y^T k_y*)_i^2 (Q_x^T k_x*)_j^2 / L_ij
        let u = mul(eb.qy.transpose(), kys.as_ref()); // n_y x n*
        let mut v = mul(eb.qx.transpose(), kxs.as_ref()); // n_x x n*
        for c in 0..ns {
            for j in 0..v.nrows() {
                v[(j, c)] *= v[(j, c)];
            }
        }
        let inv_lam = Mat::from_fn(eb.lam.nrows(), eb.lam.ncols(), |i, j| 1.0 / eb.lam[(i, j)]);
        let w = mul(inv_lam.as_ref(), v.as_ref()); // n_y x n*
        let mut var: Vec<f64> = (0..ns)
            .map(|c| {
                let q: f64 = (0..u.nrows())
                    .map(|i| u[(i, c)] * u[(i, c)] * w[(i, c)])
                    .sum();
                sf2 - sf2 * sf2 * q
            })
            .collect();
        // + k*^T P_:u P_uu^-1 P_u: k* (the lost cells' correction).
        let m = self.b.len();
        if m > 0 {
            let s: Vec<Vec<f64>> = self.b.iter().map(cross).collect(); // m x n*
            for (c, vc) in var.iter_mut().enumerate() {
                let mut add = 0.0;
                for p in 0..m {
                    for q in 0..m {
                        add += s[p][c] * self.puu_inv[(p, q)] * s[q][c];
                    }
                }
                *vc += add;
            }
        }
        for v in &mut var {
            *v = v.max(0.0);
        }
        Predictive::checked(mean, var, eb.sn2, "Kronecker prediction")
    }

    fn summary(&self) -> &PosteriorSummary {
        &self.summary
    }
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
