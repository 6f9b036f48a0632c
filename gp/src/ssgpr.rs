//! Sparse spectrum GP regression (Lazaro-Gredilla, Quinonero-Candela, Rasmussen, Figueiras-Vidal,
//! JMLR 2010), with a constant mean.
//!
//! Parametrisation (as the authors' `ssgpr.m`): the learned points `s_r` (the layout's `points`,
//! m x d) are the spectral points *scaled by the length-scales*; the angular frequencies are
//! `w_r = s_r ./ ell`. For the SE kernel the spectral density in these units is N(0, I), so the
//! initial draws do not depend on ell, and changing ell rescales every frequency at once.
//!
//! Model: `f(x) = sum_r a_r cos(w_r^T x) + b_r sin(w_r^T x)`, `a_r, b_r ~ N(0, sf^2/m)`, i.e. the
//! covariance `k(a, b) = sf^2/m sum_r cos(w_r^T (a - b))`. With `Phi = [cos(X W^T) sin(X W^T)]`
//! (n x 2m), `lambda = m sn^2 / sf^2` and `A = Phi^T Phi + lambda I` (2m x 2m), everything is
//! O(n m^2):
//! ```text
//! beta = A^-1 Phi^T r,  e = r - Phi beta,  alpha = K^-1 r = e / sn^2      (r = y - c)
//! NLML = (e^T e + lambda beta^T beta) / (2 sn^2) + 1/2 log|A| - m log lambda + n/2 log(2 pi sn^2)
//! ```
//! (`e^T e + lambda beta^T beta = r^T r - r^T Phi beta`, written as a sum of squares so it cannot
//! go negative by cancellation). Gradients, with `t = tr(A^-1)`:
//! ```text
//! d/dlog sn = n - 2m + lambda t - sn^2 alpha^T alpha
//! d/dlog sf = 2m - lambda t - r^T alpha + sn^2 alpha^T alpha
//! d/dc      = -sum(alpha)
//! d/dPhi    = G = Phi A^-1 - (sf^2/m) alpha (Phi^T alpha)^T      (from K^-1 Phi = Phi A^-1 / sigma)
//! d/dW      = H^T X,  H = -G_cos .* sin(X W^T) + G_sin .* cos(X W^T)
//! d/ds_rk   = (d/dW)_rk / ell_k,    d/dlog ell_k = -sum_r (d/dW)_rk W_rk
//! ```

pub mod incremental;

use std::time::Instant;

use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::{Accum, Mat, MatRef, Par};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::error::{GpError, Result};
use super::kernel::initial_se;
use super::linalg::{cholesky_with_jitter, half_logdet};
use super::method::GpMethod;
use super::minimize::{MinimizeOptions, Objective, minimize};
use super::prior::Priors;
use super::spec::CheckedSpec;
use super::types::{
    Dataset, FitBudget, FitReport, Hyperparameters, ParamLayout, Posterior, PosteriorSummary,
    Predictive,
};

pub use incremental::IncrementalSsgpr;

/// Random draws of the spectral points tried by [`initial_hyperparameters`] (the reference
/// implementation's initialisation keeps the best NLML of several draws).
pub const INIT_DRAWS: usize = 10;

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

/// Checks `hyp` against inputs of dimension `d`; returns (ell, sf^2, sn^2, the points s).
fn unpack(hyp: &Hyperparameters, d: usize) -> Result<(Vec<f64>, f64, f64, MatRef<'_, f64>)> {
    let s = hyp.points.as_ref().ok_or_else(|| {
        GpError::InvalidInput("SSGPR needs spectral points (hyperparameters.points)".into())
    })?;
    if s.nrows() == 0 || s.ncols() != d {
        return Err(GpError::InvalidInput(format!(
            "SSGPR spectral points are {} x {}, need m x {d} with m >= 1",
            s.nrows(),
            s.ncols()
        )));
    }
    if hyp.log_ell.len() != 1 && hyp.log_ell.len() != d {
        return Err(GpError::InvalidInput(format!(
            "{} length-scales for inputs of dimension {d}",
            hyp.log_ell.len()
        )));
    }
    if hyp.to_vec().iter().any(|v| !v.is_finite()) {
        return Err(GpError::InvalidInput(
            "non-finite SSGPR hyperparameter".into(),
        ));
    }
    let ell: Vec<f64> = (0..d)
        .map(|k| hyp.log_ell[k.min(hyp.log_ell.len() - 1)].exp())
        .collect();
    let sf2 = (2.0 * hyp.log_sf).exp();
    let sn2 = (2.0 * hyp.log_sn).exp();
    let ok = |v: f64| v.is_finite() && v > 0.0;
    if !(ell.iter().all(|&l| ok(l)) && ok(sf2) && ok(sn2)) {
        return Err(GpError::NonFinite(
            "SSGPR ell, sf^2 or sn^2 (log parameter out of range)",
        ));
    }
    Ok((ell, sf2, sn2, s.as_ref()))
}

/// Angular frequencies `W = s ./ ell` (m x d).
fn frequencies(s: MatRef<'_, f64>, ell: &[f64]) -> Mat<f64> {
    Mat::from_fn(s.nrows(), s.ncols(), |r, k| s[(r, k)] / ell[k])
}

/// Above this |x| the Cody-Waite reduction of [`sin_cos`] loses bits: defer to libm.
const SINCOS_FAST_MAX: f64 = 1.0e5;

/// sin and cos of `x` to within a few ulp: fdlibm's medium-range reduction by pi/2 (a 33-bit
/// leading part of pi/2, so `k * PIO2_1` is exact for |k| < 2^20) and its kernel polynomials on
/// [-pi/4, pi/4]. About 5x faster than `f64::sin_cos` here, where the features dominated the
/// NLML cost (n m sin_cos per evaluation).
#[inline]
#[allow(clippy::excessive_precision)] // fdlibm's constants, as published
fn sin_cos(x: f64) -> (f64, f64) {
    const PIO2_1: f64 = 1.570_796_326_734_125_614_17e0;
    const PIO2_1T: f64 = 6.077_100_506_506_192_249_32e-11;
    const S: [f64; 6] = [
        -1.666_666_666_666_663_243_48e-1,
        8.333_333_333_322_489_461_24e-3,
        -1.984_126_982_985_794_931_34e-4,
        2.755_731_370_707_006_767_89e-6,
        -2.505_076_025_340_686_341_95e-8,
        1.589_690_995_211_550_102_21e-10,
    ];
    const C: [f64; 6] = [
        4.166_666_666_666_660_190_37e-2,
        -1.388_888_888_887_410_957_49e-3,
        2.480_158_728_947_672_941_78e-5,
        -2.755_731_435_139_066_330_35e-7,
        2.087_572_321_298_174_827_90e-9,
        -1.135_964_755_778_819_482_65e-11,
    ];
    if x.is_nan() || x.abs() > SINCOS_FAST_MAX {
        return x.sin_cos();
    }
    let k = (x * std::f64::consts::FRAC_2_PI).round();
    let r = (x - k * PIO2_1) - k * PIO2_1T;
    let z = r * r;
    let sp = S[1] + z * (S[2] + z * (S[3] + z * (S[4] + z * S[5])));
    let sn = r + r * z * (S[0] + z * sp);
    let cp = C[0] + z * (C[1] + z * (C[2] + z * (C[3] + z * (C[4] + z * C[5]))));
    let cs = 1.0 - 0.5 * z + z * z * cp;
    match (k as i64) & 3 {
        0 => (sn, cs),
        1 => (cs, -sn),
        2 => (-sn, -cs),
        _ => (-cs, sn),
    }
}

/// `Phi = [cos(X W^T) sin(X W^T)]`, n x 2m.
fn features(x: MatRef<'_, f64>, w: MatRef<'_, f64>) -> Mat<f64> {
    let (n, m) = (x.nrows(), w.nrows());
    let mut z = Mat::<f64>::zeros(n, m);
    matmul(z.as_mut(), Accum::Replace, x, w.transpose(), 1.0, Par::Seq);
    let mut phi = Mat::<f64>::zeros(n, 2 * m);
    for r in 0..m {
        for i in 0..n {
            let (sin, cos) = sin_cos(z[(i, r)]);
            phi[(i, r)] = cos;
            phi[(i, m + r)] = sin;
        }
    }
    phi
}

/// The shared factorisation at one set of hyperparameters.
struct Core {
    w: Mat<f64>,
    phi: Mat<f64>,
    /// Lower Cholesky factor of A.
    l: Mat<f64>,
    lambda: f64,
    sn2: f64,
    sf2: f64,
    ell: Vec<f64>,
    /// y - c.
    r: Vec<f64>,
    /// A^-1 Phi^T r.
    beta: Vec<f64>,
    /// K^-1 r.
    alpha: Vec<f64>,
    nlml: f64,
}

impl Core {
    fn new(x: MatRef<'_, f64>, y: &[f64], hyp: &Hyperparameters) -> Result<Self> {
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
    fn gradient(&self, x: MatRef<'_, f64>, layout: &ParamLayout) -> Result<Vec<f64>> {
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
fn with_priors(nlml: f64, data: &Dataset, hyp: &Hyperparameters, priors: &Priors) -> Result<f64> {
    let mut f = nlml;
    priors.add_nlml(&hyp.layout(data.dim()), &hyp.to_vec(), &mut f);
    if !f.is_finite() {
        return Err(GpError::NonFinite("SSGPR NLML with priors"));
    }
    Ok(f)
}

/// The SSGPR NLML as a function of the flat parameter vector, for [`minimize`].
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

/// SSGPR conditioned on data: predicts in O(m^2) per test point.
#[derive(Debug, Clone)]
pub struct SsgprPosterior {
    w: Mat<f64>,
    l: Mat<f64>,
    beta: Vec<f64>,
    sn2: f64,
    summary: PosteriorSummary,
}

impl SsgprPosterior {
    /// Conditions on `data` at `hyp`; `nlml` includes the priors.
    pub fn new(data: &Dataset, hyp: &Hyperparameters, priors: &Priors) -> Result<Self> {
        let core = Core::new(data.x.as_ref(), &data.y, hyp)?;
        let nlml = with_priors(core.nlml, data, hyp, priors)?;
        Ok(Self {
            w: core.w,
            l: core.l,
            beta: core.beta,
            sn2: core.sn2,
            summary: PosteriorSummary {
                hyperparameters: hyp.clone(),
                nlml,
                points_used: data.len(),
            },
        })
    }
}

impl Posterior for SsgprPosterior {
    fn predict(&self, xs: MatRef<'_, f64>) -> Result<Predictive> {
        let d = self.w.ncols();
        if xs.ncols() != d {
            return Err(GpError::InvalidInput(format!(
                "test inputs have {} columns, the model {d}",
                xs.ncols()
            )));
        }
        for j in 0..xs.ncols() {
            for i in 0..xs.nrows() {
                if !xs[(i, j)].is_finite() {
                    return Err(GpError::InvalidInput("non-finite test input".into()));
                }
            }
        }
        let ns = xs.nrows();
        let mm = 2 * self.w.nrows();
        let phis = features(xs, self.w.as_ref());
        let bm = Mat::from_fn(mm, 1, |i, _| self.beta[i]);
        let mut mu = Mat::<f64>::zeros(ns, 1);
        matmul(
            mu.as_mut(),
            Accum::Replace,
            phis.as_ref(),
            bm.as_ref(),
            1.0,
            Par::Seq,
        );
        // Latent variance sn^2 ||L^-1 phi*||^2 (the noisy one adds sn^2).
        let mut v = phis.transpose().to_owned();
        solve_lower_triangular_in_place(self.l.as_ref(), v.as_mut(), Par::Seq);
        let c = self.summary.hyperparameters.mean;
        let mean: Vec<f64> = (0..ns).map(|i| c + mu[(i, 0)]).collect();
        let var: Vec<f64> = (0..ns)
            .map(|j| (self.sn2 * (0..mm).map(|i| v[(i, j)].powi(2)).sum::<f64>()).max(0.0))
            .collect();
        Predictive::checked(mean, var, self.sn2, "SSGPR prediction")
    }

    fn summary(&self) -> &PosteriorSummary {
        &self.summary
    }
}

/// Sparse spectrum GP regression, spectral points learned.
#[derive(Debug, Clone, Copy, Default)]
pub struct Ssgpr;

impl GpMethod for Ssgpr {
    /// The shared data-driven start ([`initial_se`]: ell from the input extent and
    /// spacing, sf = std(y), sn = sf/10, mean = mean(y), as FITC) plus `m = round(n *
    /// inducing_ratio)` (at most `max_inducing`) spectral points drawn from the SE spectral density (N(0, I) in the scaled
    /// parametrisation): the best NLML of [`INIT_DRAWS`] draws from a ChaCha8 stream seeded by
    /// `spec.seed`. Clamped priors are applied before the draws are compared.
    fn initial_hyperparameters(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
    ) -> Result<Hyperparameters> {
        let d = data.dim();
        let base = initial_se(spec.kernel, data);
        let m = spec.inducing_count(data.len());
        let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
        let mut best: Option<(f64, Hyperparameters)> = None;
        let mut last_err = None;
        for _ in 0..INIT_DRAWS {
            let mut hyp = base.clone();
            hyp.points = Some(Mat::from_fn(m, d, |_, _| StandardNormal.sample(&mut rng)));
            let layout = hyp.layout(d);
            let mut v = hyp.to_vec();
            spec.priors.clamp(&layout, &mut v);
            let hyp = Hyperparameters::from_vec(&layout, &v)?;
            match nlml(data, &hyp, &spec.priors) {
                Ok(f) if best.as_ref().is_none_or(|(b, _)| f < *b) => best = Some((f, hyp)),
                Ok(_) => {}
                Err(e) => last_err = Some(e),
            }
        }
        best.map(|(_, h)| h).ok_or_else(|| {
            last_err.unwrap_or_else(|| GpError::FitFailed("no SSGPR initialisation".into()))
        })
    }

    fn condition(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        hyp: &Hyperparameters,
    ) -> Result<Box<dyn Posterior>> {
        Ok(Box::new(SsgprPosterior::new(data, hyp, &spec.priors)?))
    }

    /// Warm-started CG on the NLML (+ priors) from `init`, within `budget`, then conditions at the
    /// best point seen. A budget of 0 evaluations only conditions.
    fn fit(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        init: &Hyperparameters,
        budget: &FitBudget,
    ) -> Result<(Box<dyn Posterior>, FitReport)> {
        let start = Instant::now();
        let d = data.dim();
        // Validate the shape before flattening.
        unpack(init, d)?;
        let layout = init.layout(d);
        let mut x0 = init.to_vec();
        spec.priors.clamp(&layout, &mut x0);
        if budget.max_evals == 0 {
            let hyp = Hyperparameters::from_vec(&layout, &x0)?;
            let post = SsgprPosterior::new(data, &hyp, &spec.priors)?;
            let report = FitReport {
                hyperparameters: hyp,
                nlml: post.summary.nlml,
                evals: 0,
                elapsed: start.elapsed(),
                conditioning: start.elapsed(),
                factors_reused: false,
                deadline_hit: false,
                converged: false,
                nlml_trace: Vec::new(),
            };
            return Ok((Box::new(post), report));
        }
        let mut obj = SsgprObjective::new(data, layout, &spec.priors);
        let out = minimize(
            &mut obj,
            &x0,
            &MinimizeOptions {
                max_evals: budget.max_evals,
                deadline: budget.deadline,
            },
        )
        .map_err(|e| GpError::FitFailed(format!("SSGPR objective fails at the start: {e}")))?;
        let hyp = Hyperparameters::from_vec(&layout, &out.x)?;
        let finished = Instant::now();
        let post = SsgprPosterior::new(data, &hyp, &spec.priors)?;
        let report = FitReport {
            hyperparameters: hyp,
            nlml: post.summary.nlml,
            evals: out.evals,
            elapsed: start.elapsed(),
            conditioning: finished.elapsed(),
            factors_reused: false,
            deadline_hit: out.deadline_hit,
            converged: out.converged,
            nlml_trace: out.trace,
        };
        Ok((Box::new(post), report))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn fast_sin_cos_matches_libm() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut worst: f64 = 0.0;
        for i in 0..200_000 {
            let scale = [1.0, 10.0, 1e3, 1e5, 1e7][i % 5];
            let x: f64 = rng.random_range(-scale..scale);
            let (s, c) = sin_cos(x);
            let (s0, c0) = x.sin_cos();
            worst = worst.max((s - s0).abs()).max((c - c0).abs());
        }
        for x in [0.0, -0.0, std::f64::consts::FRAC_PI_4, 1e5, -1e5, 1e5 + 1.0] {
            let (s, c) = sin_cos(x);
            let (s0, c0) = x.sin_cos();
            worst = worst.max((s - s0).abs()).max((c - c0).abs());
        }
        assert!(worst < 1e-15, "worst abs error {worst:e}");
        let (s, c) = sin_cos(f64::NAN);
        assert!(s.is_nan() && c.is_nan());
    }
}
