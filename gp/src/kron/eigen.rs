//! Per-axis SE correlations, their eigendecompositions, and the algebra on grid vectors they
//! give: Kronecker solves and products in `O(N (n_x + n_y))`.

use faer::diag::Diag;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::evd::{ComputeEigenvectors, self_adjoint_evd, self_adjoint_evd_scratch};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};

use super::grid::GridData;
use crate::error::{GpError, Result};
use crate::types::Hyperparameters;

/// `(ell_x, ell_y)` from the isotropic (one) or ARD (two) log length-scales.
pub(super) fn length_scales(hyp: &Hyperparameters) -> Result<(f64, f64)> {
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
pub(super) fn se_1d(a: &[f64], b: &[f64], ell: f64) -> Mat<f64> {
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
pub(super) fn se_1d_dlog_ell(a: &[f64], k: &Mat<f64>, ell: f64) -> Mat<f64> {
    Mat::from_fn(a.len(), a.len(), |i, j| {
        let d = (a[i] - a[j]) / ell;
        k[(i, j)] * d * d
    })
}

/// `a b`, single-threaded. faer's `*` operator and high-level solvers use its global
/// parallelism; fits run on a fixed pool of one thread per session, so every product and
/// factorisation here passes `Par::Seq` explicitly.
pub(super) fn mul(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
    let mut out = Mat::zeros(a.nrows(), b.ncols());
    matmul(out.as_mut(), Accum::Replace, a, b, 1.0, Par::Seq);
    out
}

/// `a b c`, single-threaded.
pub(super) fn mul3(a: MatRef<'_, f64>, b: MatRef<'_, f64>, c: MatRef<'_, f64>) -> Mat<f64> {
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

pub(super) fn dot(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> f64 {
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
pub(super) struct Eigenbasis {
    pub(super) ky: Mat<f64>,
    pub(super) kx: Mat<f64>,
    pub(super) qy: Mat<f64>,
    pub(super) qx: Mat<f64>,
    pub(super) ey: Vec<f64>,
    pub(super) ex: Vec<f64>,
    /// `L_ij = sf^2 e_y,i e_x,j + sn^2`.
    pub(super) lam: Mat<f64>,
    pub(super) sf2: f64,
    pub(super) sn2: f64,
}

impl Eigenbasis {
    pub(super) fn new(grid: &GridData, ell_x: f64, ell_y: f64, sf2: f64, sn2: f64) -> Result<Self> {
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
    pub(super) fn solve(&self, v: MatRef<'_, f64>) -> Mat<f64> {
        let mut t = mul3(self.qy.transpose(), v, self.qx.as_ref());
        for j in 0..t.ncols() {
            for i in 0..t.nrows() {
                t[(i, j)] /= self.lam[(i, j)];
            }
        }
        mul3(self.qy.as_ref(), t.as_ref(), self.qx.transpose())
    }

    /// `K v = sf^2 K_y V K_x`.
    pub(super) fn k_mul(&self, v: MatRef<'_, f64>) -> Mat<f64> {
        let mut t = mul3(self.ky.as_ref(), v, self.kx.as_ref());
        t *= faer::Scale(self.sf2);
        t
    }
}
