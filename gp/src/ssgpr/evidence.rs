//! The SSGPR evidence: the shared O(n m^2) factorisation at one set of hyperparameters, the
//! NLML and its gradient, and the objective the optimiser minimises.

use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::{Accum, Mat, MatRef, Par};

use super::features::{features, frequencies, unpack};
use crate::error::{GpError, Result};
use crate::linalg::{cholesky_with_jitter, half_logdet};
use crate::minimize::Objective;
use crate::prior::Priors;
use crate::types::{Dataset, Hyperparameters, ParamLayout};

/// Relative jitters (times the mean diagonal of A) tried after a plain Cholesky fails. A is
/// `Phi^T Phi + lambda I` with lambda > 0, so this only triggers when lambda is negligible
/// against `Phi^T Phi`; the formulas then hold up to the jitter.
const JITTERS: [f64; 4] = [1e-10, 1e-8, 1e-6, 1e-4];

/// Lower Cholesky factor of the SPD matrix `a`: plain, then with the [`JITTERS`] (relative to
/// its mean diagonal) on failure.
fn cholesky(a: &Mat<f64>) -> Result<Mat<f64>> {
    const WHAT: &str = "SSGPR A = Phi^T Phi + lambda I";
    let n = a.nrows();
    let scale = (0..n).map(|i| a[(i, i)]).sum::<f64>() / n.max(1) as f64;
    if !scale.is_finite() {
        return Err(GpError::NonFinite(WHAT));
    }
    let jitters = std::iter::once(0.0).chain(JITTERS.iter().map(|j| j * scale));
    let mut l = Mat::zeros(n, n);
    cholesky_with_jitter(a.as_ref(), l.as_mut(), jitters, WHAT, Par::Seq)?;
    Ok(l)
}

/// The shared factorisation at one set of hyperparameters.
pub(super) struct Core {
    pub(super) w: Mat<f64>,
    pub(super) phi: Mat<f64>,
    /// Lower Cholesky factor of A.
    pub(super) l: Mat<f64>,
    pub(super) lambda: f64,
    pub(super) sn2: f64,
    pub(super) sf2: f64,
    pub(super) ell: Vec<f64>,
    /// y - c.
    pub(super) r: Vec<f64>,
    /// A^-1 Phi^T r.
    pub(super) beta: Vec<f64>,
    /// K^-1 r.
    pub(super) alpha: Vec<f64>,
    pub(super) nlml: f64,
}

impl Core {
    pub(super) fn new(x: MatRef<'_, f64>, y: &[f64], hyp: &Hyperparameters) -> Result<Self> {
        let (n, d) = (x.nrows(), x.ncols());
        if y.len() != n || n == 0 {
            return Err(GpError::InvalidInput(format!(
                "{n} inputs but {} targets",
                y.len()
            )));
        }
        let (ell, sf2, sn2, s) = unpack(hyp, d)?;
        let m = s.nrows();
        let w = frequencies(s, &ell);
        let phi = features(x, w.as_ref());
        let lambda = m as f64 * sn2 / sf2;
        if !(lambda.is_finite() && lambda > 0.0) {
            return Err(GpError::NonFinite("SSGPR lambda = m sn^2 / sf^2"));
        }
        // Only the lower half of the symmetric Phi^T Phi: the Cholesky reads no more.
        let mut a = Mat::<f64>::zeros(2 * m, 2 * m);
        triangular::matmul(
            a.as_mut(),
            BlockStructure::TriangularLower,
            Accum::Replace,
            phi.transpose(),
            BlockStructure::Rectangular,
            phi.as_ref(),
            BlockStructure::Rectangular,
            1.0,
            Par::Seq,
        );
        for i in 0..2 * m {
            a[(i, i)] += lambda;
        }
        let l = cholesky(&a)?;
        let r: Vec<f64> = y.iter().map(|v| v - hyp.mean).collect();
        let rm = Mat::from_fn(n, 1, |i, _| r[i]);
        let mut b = Mat::<f64>::zeros(2 * m, 1);
        matmul(
            b.as_mut(),
            Accum::Replace,
            phi.transpose(),
            rm.as_ref(),
            1.0,
            Par::Seq,
        );
        solve_lower_triangular_in_place(l.as_ref(), b.as_mut(), Par::Seq);
        solve_upper_triangular_in_place(l.transpose(), b.as_mut(), Par::Seq);
        let mut pb = Mat::<f64>::zeros(n, 1);
        matmul(
            pb.as_mut(),
            Accum::Replace,
            phi.as_ref(),
            b.as_ref(),
            1.0,
            Par::Seq,
        );
        let beta: Vec<f64> = (0..2 * m).map(|i| b[(i, 0)]).collect();
        let e: Vec<f64> = (0..n).map(|i| r[i] - pb[(i, 0)]).collect();
        let alpha: Vec<f64> = e.iter().map(|v| v / sn2).collect();
        let quad = (e.iter().map(|v| v * v).sum::<f64>()
            + lambda * beta.iter().map(|v| v * v).sum::<f64>())
            / sn2;
        let half_logdet_a = half_logdet(l.as_ref());
        let nlml = 0.5 * quad + half_logdet_a - m as f64 * lambda.ln()
            + 0.5 * n as f64 * (2.0 * std::f64::consts::PI * sn2).ln();
        if !nlml.is_finite() {
            return Err(GpError::NonFinite("SSGPR NLML"));
        }
        Ok(Self {
            w,
            phi,
            l,
            lambda,
            sn2,
            sf2,
            ell,
            r,
            beta,
            alpha,
            nlml,
        })
    }

    /// The gradient of the NLML (no priors) in `layout` order.
    pub(super) fn gradient(&self, x: MatRef<'_, f64>, layout: &ParamLayout) -> Result<Vec<f64>> {
        let (n, d) = (x.nrows(), x.ncols());
        let m = self.w.nrows();
        let mm = 2 * m;
        // tr(A^-1) = ||L^-1||_F^2.
        let mut linv = Mat::<f64>::identity(mm, mm);
        solve_lower_triangular_in_place(self.l.as_ref(), linv.as_mut(), Par::Seq);
        let tr_ainv: f64 = (0..mm)
            .map(|j| (j..mm).map(|i| linv[(i, j)].powi(2)).sum::<f64>())
            .sum();
        let aa: f64 = self.alpha.iter().map(|v| v * v).sum();
        let ra: f64 = self.r.iter().zip(&self.alpha).map(|(a, b)| a * b).sum();
        let mut g = vec![0.0; layout.len()];
        g[layout.log_sn()] = n as f64 - mm as f64 + self.lambda * tr_ainv - self.sn2 * aa;
        g[layout.log_sf()] = mm as f64 - self.lambda * tr_ainv - ra + self.sn2 * aa;
        g[layout.mean()] = -self.alpha.iter().sum::<f64>();

        // G^T = A^-1 Phi^T - (sf^2/m) (Phi^T alpha) alpha^T   (2m x n).
        let mut gt = self.phi.transpose().to_owned();
        solve_lower_triangular_in_place(self.l.as_ref(), gt.as_mut(), Par::Seq);
        solve_upper_triangular_in_place(self.l.transpose(), gt.as_mut(), Par::Seq);
        let am = Mat::from_fn(n, 1, |i, _| self.alpha[i]);
        let mut pa = Mat::<f64>::zeros(mm, 1);
        matmul(
            pa.as_mut(),
            Accum::Replace,
            self.phi.transpose(),
            am.as_ref(),
            1.0,
            Par::Seq,
        );
        let sigma = self.sf2 / m as f64;
        matmul(
            gt.as_mut(),
            Accum::Add,
            pa.as_ref(),
            am.transpose(),
            -sigma,
            Par::Seq,
        );
        // H^T (m x n): dNLML/dz_ir, z = X W^T.
        let ht = Mat::from_fn(m, n, |r, i| {
            -gt[(r, i)] * self.phi[(i, m + r)] + gt[(m + r, i)] * self.phi[(i, r)]
        });
        let mut dw = Mat::<f64>::zeros(m, d);
        matmul(dw.as_mut(), Accum::Replace, ht.as_ref(), x, 1.0, Par::Seq);
        let p0 = layout.points();
        for r in 0..m {
            for k in 0..d {
                g[p0 + r * d + k] = dw[(r, k)] / self.ell[k];
                let dlog_ell = -dw[(r, k)] * self.w[(r, k)];
                g[k.min(layout.n_ell - 1)] += dlog_ell;
            }
        }
        if g.iter().any(|v| !v.is_finite()) {
            return Err(GpError::NonFinite("SSGPR gradient"));
        }
        Ok(g)
    }
}

/// NLML (+ `-log p(theta)` of `priors`) of `data` under SSGPR at `hyp`, and its gradient in the
/// order of [`Hyperparameters::to_vec`] (clamped parameters get a zero gradient).
pub fn nlml_and_gradient(
    data: &Dataset,
    hyp: &Hyperparameters,
    priors: &Priors,
) -> Result<(f64, Vec<f64>)> {
    let core = Core::new(data.x.as_ref(), &data.y, hyp)?;
    let layout = hyp.layout(data.dim());
    let mut g = core.gradient(data.x.as_ref(), &layout)?;
    let mut f = core.nlml;
    priors.apply(&layout, &hyp.to_vec(), &mut f, &mut g);
    if !f.is_finite() {
        return Err(GpError::NonFinite("SSGPR NLML with priors"));
    }
    Ok((f, g))
}

/// NLML (+ `-log p(theta)`) only, without the O(n m^2) gradient work beyond the factorisation.
pub fn nlml(data: &Dataset, hyp: &Hyperparameters, priors: &Priors) -> Result<f64> {
    let core = Core::new(data.x.as_ref(), &data.y, hyp)?;
    with_priors(core.nlml, data, hyp, priors)
}

/// `nlml + -log p(hyp)`, refused if not finite.
pub(super) fn with_priors(
    nlml: f64,
    data: &Dataset,
    hyp: &Hyperparameters,
    priors: &Priors,
) -> Result<f64> {
    let mut f = nlml;
    priors.add_nlml(&hyp.layout(data.dim()), &hyp.to_vec(), &mut f);
    if !f.is_finite() {
        return Err(GpError::NonFinite("SSGPR NLML with priors"));
    }
    Ok(f)
}

/// The SSGPR NLML as a function of the flat parameter vector, for [`minimize`](crate::minimize::minimize).
#[derive(Debug)]
pub struct SsgprObjective<'a> {
    data: &'a Dataset,
    layout: ParamLayout,
    priors: &'a Priors,
}

impl<'a> SsgprObjective<'a> {
    /// The objective over parameter vectors of `layout`.
    pub fn new(data: &'a Dataset, layout: ParamLayout, priors: &'a Priors) -> Self {
        Self {
            data,
            layout,
            priors,
        }
    }
}

impl Objective for SsgprObjective<'_> {
    fn eval(&mut self, x: &[f64], grad: &mut [f64]) -> Result<f64> {
        let hyp = Hyperparameters::from_vec(&self.layout, x)?;
        let (f, g) = nlml_and_gradient(self.data, &hyp, self.priors)?;
        grad.copy_from_slice(&g);
        Ok(f)
    }
}
