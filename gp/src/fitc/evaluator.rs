//! The FITC evaluator: the forward pass (factorisations and the NLML, formulas in the doc of
//! [`super`]) on a preallocated workspace, and the posterior built from its last forward pass.
//! The gradient is the backward pass in [`super::gradient`].

use std::sync::{Arc, Mutex};

use faer::linalg::matmul::triangular::{BlockStructure, matmul as tri_matmul};
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::{Accum, Mat, MatRef};

use super::FitcOptions;
use super::posterior::{FitcFactor, FitcPosterior};
use super::workspace::{FitcWorkspace, ensure};
use crate::error::{GpError, Result};
use crate::kernel::{SeKernel, se_and_noise};
use crate::lag::{FilteredDiagonal, LagOperator};
use crate::linalg::{
    LN_2PI, check_data, check_inputs, cholesky_lower_in_place, cholesky_with_jitter, col_major,
    col_mut, col_ref, half_logdet, tenfold_jitters,
};
use crate::types::{Hyperparameters, PosteriorSummary};

/// Whether the CPU has AVX2 and FMA (cached by std).
#[cfg(target_arch = "x86_64")]
pub(super) fn has_avx2_fma() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

/// Dot product with eight accumulators, so it vectorises (a serial sum cannot be reordered).
#[inline(always)]
pub(super) fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0f64; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let tail: f64 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    acc.iter().sum::<f64>() + tail
}

/// Targets seen through the ESC's lag (see [`crate::lag`]): the operator at the evaluated `tau`
/// and the feedforward of every row.
#[derive(Debug, Clone, Copy)]
pub struct LagInput<'a> {
    /// `L` at the evaluated time constant.
    pub op: &'a LagOperator,
    /// The feedforward per row.
    pub feedforward: &'a [f64],
}

/// Evaluates FITC's NLML (without priors) and its gradient.
#[derive(Debug, Default)]
pub struct FitcEvaluator {
    /// Numerical options.
    pub opts: FitcOptions,
    pub(super) ws: FitcWorkspace,
    /// What the workspace's factors were computed for.
    last: Option<LastForward>,
    reused: bool,
}

/// The inputs and NLML of the last successful forward pass. A fit's final conditioning is most
/// often at the optimiser's last evaluated point, whose factors the workspace still holds (the
/// gradient pass only reads them): [`FitcEvaluator::posterior`] then skips the O(n m^2)
/// refactorisation, which is time a deadline-bound fit's tail would otherwise reserve.
#[derive(Debug)]
struct LastForward {
    x: Mat<f64>,
    y: Vec<f64>,
    z: Mat<f64>,
    hyp: (Vec<f64>, f64, f64, f64),
    lag: Option<(LagOperator, Vec<f64>)>,
    nlml: f64,
}

impl LastForward {
    fn new(
        x: MatRef<'_, f64>,
        y: &[f64],
        z: MatRef<'_, f64>,
        h: &Hyperparameters,
        lag: Option<LagInput<'_>>,
        nlml: f64,
    ) -> Self {
        Self {
            x: x.to_owned(),
            y: y.to_vec(),
            z: z.to_owned(),
            hyp: (h.log_ell.clone(), h.log_sf, h.log_sn, h.mean),
            lag: lag.map(|l| (l.op.clone(), l.feedforward.to_vec())),
            nlml,
        }
    }

    /// Bitwise the same inputs (so the same factors).
    fn is(
        &self,
        x: MatRef<'_, f64>,
        y: &[f64],
        z: MatRef<'_, f64>,
        h: &Hyperparameters,
        lag: Option<LagInput<'_>>,
    ) -> bool {
        let same = |a: MatRef<'_, f64>, b: MatRef<'_, f64>| {
            a.nrows() == b.nrows()
                && a.ncols() == b.ncols()
                && (0..a.ncols())
                    .all(|j| (0..a.nrows()).all(|i| a[(i, j)].to_bits() == b[(i, j)].to_bits()))
        };
        let bits = |a: &[f64], b: &[f64]| {
            a.len() == b.len() && a.iter().zip(b).all(|(p, q)| p.to_bits() == q.to_bits())
        };
        let (ell, sf, sn, mean) = &self.hyp;
        let same_lag = match (&self.lag, lag) {
            (None, None) => true,
            (Some((op, ff)), Some(l)) => op == l.op && bits(ff, l.feedforward),
            _ => false,
        };
        same_lag
            && bits(ell, &h.log_ell)
            && bits(&[*sf, *sn, *mean], &[h.log_sf, h.log_sn, h.mean])
            && bits(&self.y, y)
            && same(self.x.as_ref(), x)
            && same(self.z.as_ref(), z)
    }
}

/// The hyperparameters of one FITC evaluation, unpacked.
pub(super) struct Params {
    pub(super) kern: SeKernel,
    pub(super) sn2: f64,
    pub(super) mean: f64,
}

impl FitcEvaluator {
    /// An evaluator with these options.
    pub fn new(opts: FitcOptions) -> Self {
        Self {
            opts,
            ws: FitcWorkspace::default(),
            last: None,
            reused: false,
        }
    }

    /// Whether the last [`Self::posterior`] reused the factors of the evaluation before it.
    pub fn last_posterior_reused(&self) -> bool {
        self.reused
    }

    /// The jitter the last evaluation's `Kuu` factored with.
    pub fn last_jitter(&self) -> f64 {
        self.ws.jitter
    }

    /// NLML of FITC on `(x, y)` with inducing inputs `z` at `hyp` (`hyp.points` is ignored: `z`
    /// is used). If `grad` is given it receives the gradient in the layout
    /// `[log_ell.., log_sf, log_sn, mean]`, followed by `dNLML/dZ` (m x d row-major) if it is
    /// long enough for it.
    pub fn nlml(
        &mut self,
        x: MatRef<'_, f64>,
        y: &[f64],
        z: MatRef<'_, f64>,
        hyp: &Hyperparameters,
        grad: Option<&mut [f64]>,
    ) -> Result<f64> {
        self.nlml_with(x, y, z, hyp, None, grad)
    }

    /// [`Self::nlml`] for targets seen through the ESC's lag: `y = ff + L (f - ff) + noise`
    /// (see [`crate::lag`]); FITC's inducing variables stay values of `f`, so the
    /// cross-covariances are `Kuf L^T` and the diagonal correction is that of `L Kff L^T`. The
    /// gradient layout is [`Self::nlml`]'s followed by `dNLML / d log tau`.
    pub fn nlml_lagged(
        &mut self,
        x: MatRef<'_, f64>,
        y: &[f64],
        z: MatRef<'_, f64>,
        hyp: &Hyperparameters,
        lag: LagInput<'_>,
        grad: Option<&mut [f64]>,
    ) -> Result<f64> {
        check_lag(lag, y.len())?;
        self.nlml_with(x, y, z, hyp, Some(lag), grad)
    }

    fn nlml_with(
        &mut self,
        x: MatRef<'_, f64>,
        y: &[f64],
        z: MatRef<'_, f64>,
        hyp: &Hyperparameters,
        lag: Option<LagInput<'_>>,
        grad: Option<&mut [f64]>,
    ) -> Result<f64> {
        let (mut xs, mut zs) = (None, None);
        let (x, z) = (col_major(x, &mut xs), col_major(z, &mut zs));
        let p = self.forward(x, y, z, hyp, lag)?;
        let Some(grad) = grad else {
            return Ok(p.1);
        };
        let n_ell = hyp.log_ell.len();
        let (m, d) = (z.nrows(), z.ncols());
        let extra = usize::from(lag.is_some());
        let base = n_ell + 3 + extra;
        let with_z = match grad.len() {
            l if l == base => false,
            l if l == base + m * d => true,
            l => {
                return Err(GpError::InvalidInput(format!(
                    "gradient buffer has {l} entries, need {base} or {}",
                    base + m * d
                )));
            }
        };
        self.backward(x, z, &p.0, n_ell, grad, with_z, lag)?;
        Ok(p.1)
    }

    /// Factorisations and the NLML; leaves `Kuu`, `Kuf`, `V`, `Luu`, `La`, `g`, `r`, `s`, `w` in
    /// the workspace.
    fn forward(
        &mut self,
        x: MatRef<'_, f64>,
        y: &[f64],
        z: MatRef<'_, f64>,
        hyp: &Hyperparameters,
        lag: Option<LagInput<'_>>,
    ) -> Result<(Params, f64)> {
        self.last = None;
        #[cfg(target_arch = "x86_64")]
        let out = if has_avx2_fma() {
            // SAFETY: the CPU supports the features `forward_avx2` is compiled for.
            unsafe { self.forward_avx2(x, y, z, hyp, lag) }
        } else {
            self.forward_body(x, y, z, hyp, lag)
        };
        #[cfg(not(target_arch = "x86_64"))]
        let out = self.forward_body(x, y, z, hyp, lag);
        let out = out?;
        self.last = Some(LastForward::new(x, y, z, hyp, lag, out.1));
        Ok(out)
    }

    /// [`Self::forward`] with our own elementwise loops compiled for AVX2 (faer dispatches its
    /// kernels itself). No FMA contraction happens implicitly, so both paths round alike.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn forward_avx2(
        &mut self,
        x: MatRef<'_, f64>,
        y: &[f64],
        z: MatRef<'_, f64>,
        hyp: &Hyperparameters,
        lag: Option<LagInput<'_>>,
    ) -> Result<(Params, f64)> {
        self.forward_body(x, y, z, hyp, lag)
    }

    #[inline(always)]
    fn forward_body(
        &mut self,
        x: MatRef<'_, f64>,
        y: &[f64],
        z: MatRef<'_, f64>,
        hyp: &Hyperparameters,
        lag: Option<LagInput<'_>>,
    ) -> Result<(Params, f64)> {
        let (n, d, m) = (x.nrows(), x.ncols(), z.nrows());
        if n == 0 {
            return Err(GpError::InvalidInput("no training points".into()));
        }
        if m == 0 {
            return Err(GpError::InvalidInput("no inducing inputs".into()));
        }
        check_data(x, y, d)?;
        check_inputs(z, d, "inducing inputs")?;
        let (kern, sn2) = se_and_noise(hyp, d)?;
        let par = self.opts.par;
        let ws = &mut self.ws;
        for (mat, r, c) in [
            (&mut ws.kuu, m, m),
            (&mut ws.luu, m, m),
            (&mut ws.la, m, m),
            (&mut ws.kuf, m, n),
            (&mut ws.v, m, n),
            (&mut ws.c, m, n),
            (&mut ws.w, m, 1),
            (&mut ws.s, m, 1),
        ] {
            ensure(mat, r, c);
        }
        for v in [&mut ws.g, &mut ws.r, &mut ws.al, &mut ws.u] {
            v.resize(n, 0.0);
        }
        // Under the lag: the prior diagonal diag(L Kff L^T), the residual
        // y - E[y] = y - ff - L (mean - ff), and L 1 (what the mean's gradient needs).
        if let Some(lag) = lag {
            ws.diag = FilteredDiagonal::diag(lag.op, &kern, x);
            let mut t: Vec<f64> = lag.feedforward.iter().map(|f| f - hyp.mean).collect();
            lag.op.apply(&mut t);
            for (i, ri) in ws.r.iter_mut().enumerate() {
                *ri = y[i] - lag.feedforward[i] + t[i];
            }
            ws.lone.clear();
            ws.lone.resize(n, 1.0);
            lag.op.apply(&mut ws.lone);
        }

        kern.cross_into(z, z, ws.kuu.as_mut());
        let jit0 = self.opts.jitter.absolute(kern.sf2);
        ws.jitter = cholesky_with_jitter(
            ws.kuu.as_ref(),
            ws.luu.as_mut(),
            tenfold_jitters(jit0, jit0 * self.opts.max_escalation),
            "Kuu",
            par,
        )?;
        kern.cross_into(z, x, ws.kuf.as_mut());
        ws.v.copy_from(&ws.kuf);
        if let Some(lag) = lag {
            lag.op.filter_columns(ws.v.as_mut());
        }
        solve_lower_triangular_in_place(ws.luu.as_ref(), ws.v.as_mut(), par);

        // g and the scaled columns V Lambda^-1/2 (into c).
        #[allow(clippy::needless_range_loop)]
        for i in 0..n {
            let vi = col_ref(ws.v.as_ref(), i);
            let q = dot(vi, vi);
            let prior = if lag.is_some() { ws.diag[i] } else { kern.sf2 };
            let gi = (prior - q).max(0.0) + sn2;
            ws.g[i] = gi;
            if lag.is_none() {
                ws.r[i] = y[i] - hyp.mean;
            }
            let sc = 1.0 / gi.sqrt();
            for (o, t) in col_mut(ws.c.as_mut(), i).iter_mut().zip(vi) {
                *o = t * sc;
            }
        }
        if ws.g.iter().any(|g| !g.is_finite()) {
            return Err(GpError::NonFinite("FITC diagonal"));
        }
        tri_matmul(
            ws.la.as_mut(),
            BlockStructure::TriangularLower,
            Accum::Replace,
            ws.c.as_ref(),
            BlockStructure::Rectangular,
            ws.c.transpose(),
            BlockStructure::Rectangular,
            1.0,
            par,
        );
        for i in 0..m {
            ws.la[(i, i)] += 1.0;
        }
        cholesky_lower_in_place(ws.la.as_mut(), par).map_err(|index| {
            GpError::NotPositiveDefinite {
                matrix: "I + V diag(1/g) V^T",
                index,
                jitter: 0.0,
            }
        })?;
        for j in 1..m {
            for i in 0..j {
                ws.la[(i, j)] = 0.0;
            }
        }

        // s = A^-1 V (r/g); the data fit term is r^T Lambda^-1 r - |La^-1 V (r/g)|^2.
        let s = col_mut(ws.s.as_mut(), 0);
        s.fill(0.0);
        for i in 0..n {
            let f = ws.r[i] / ws.g[i];
            for (sk, vk) in s.iter_mut().zip(col_ref(ws.v.as_ref(), i)) {
                *sk += vk * f;
            }
        }
        solve_lower_triangular_in_place(ws.la.as_ref(), ws.s.as_mut(), par);
        let be2: f64 = col_ref(ws.s.as_ref(), 0).iter().map(|t| t * t).sum();
        solve_upper_triangular_in_place(ws.la.transpose(), ws.s.as_mut(), par);
        let mut fit = 0.0;
        let mut logg = 0.0;
        for i in 0..n {
            fit += ws.r[i] * ws.r[i] / ws.g[i];
            logg += ws.g[i].ln();
        }
        let nlml = half_logdet(ws.la.as_ref()) + 0.5 * (logg + n as f64 * LN_2PI + fit - be2);
        if !nlml.is_finite() {
            return Err(GpError::NonFinite("FITC NLML"));
        }
        // w = alpha = Luu^-T s.
        ws.w.copy_from(&ws.s);
        solve_upper_triangular_in_place(ws.luu.transpose(), ws.w.as_mut(), par);
        Ok((
            Params {
                kern,
                sn2,
                mean: hyp.mean,
            },
            nlml,
        ))
    }

    /// The posterior at `hyp` with inducing inputs `z`; its NLML is this evaluation's plus
    /// `prior_nlml` (the `-log p(theta)` term the caller computed).
    pub fn posterior(
        &mut self,
        x: MatRef<'_, f64>,
        y: &[f64],
        z: MatRef<'_, f64>,
        hyp: &Hyperparameters,
        prior_nlml: f64,
    ) -> Result<FitcPosterior> {
        self.posterior_with(x, y, z, hyp, None, prior_nlml)
    }

    /// [`Self::posterior`] of targets seen through the ESC's lag ([`Self::nlml_lagged`]). It
    /// predicts `f` itself, not the lagged measurement: the line the ESC should be fed.
    pub fn posterior_lagged(
        &mut self,
        x: MatRef<'_, f64>,
        y: &[f64],
        z: MatRef<'_, f64>,
        hyp: &Hyperparameters,
        lag: LagInput<'_>,
        prior_nlml: f64,
    ) -> Result<FitcPosterior> {
        check_lag(lag, y.len())?;
        self.posterior_with(x, y, z, hyp, Some(lag), prior_nlml)
    }

    fn posterior_with(
        &mut self,
        x: MatRef<'_, f64>,
        y: &[f64],
        z: MatRef<'_, f64>,
        hyp: &Hyperparameters,
        lag: Option<LagInput<'_>>,
        prior_nlml: f64,
    ) -> Result<FitcPosterior> {
        let (mut xs, mut zs) = (None, None);
        let (x, z) = (col_major(x, &mut xs), col_major(z, &mut zs));
        let cached = self
            .last
            .as_ref()
            .filter(|l| l.is(x, y, z, hyp, lag))
            .map(|l| l.nlml);
        self.reused = cached.is_some();
        let (p, nlml) = match cached {
            Some(nlml) => {
                let (kern, sn2) = se_and_noise(hyp, x.ncols())?;
                let mean = hyp.mean;
                (Params { kern, sn2, mean }, nlml)
            }
            None => self.forward(x, y, z, hyp, lag)?,
        };
        let ws = &self.ws;
        let factor = FitcFactor {
            x: x.to_owned(),
            z: z.to_owned(),
            hyp: hyp.clone(),
            v: ws.v.clone(),
            g: ws.g.clone(),
            half_logdet_la: half_logdet(ws.la.as_ref()),
            sum_log_g: ws.g.iter().map(|g| g.ln()).sum(),
            luu: ws.luu.clone(),
            la: ws.la.clone(),
            kern: p.kern,
            sn2: p.sn2,
            lag_log_tau: lag.map(|l| l.op.log_tau()),
            test: Mutex::new(None),
        };
        Ok(FitcPosterior {
            factor: Arc::new(factor),
            z: z.to_owned(),
            offset: vec![0.0; x.ncols()],
            mean: p.mean,
            alpha: col_ref(ws.w.as_ref(), 0).to_vec(),
            prior_nlml,
            jitter: ws.jitter,
            summary: PosteriorSummary {
                hyperparameters: hyp.clone(),
                nlml: nlml + prior_nlml,
                points_used: x.nrows(),
            },
        })
    }
}

/// The operator and the feedforward must cover the targets.
fn check_lag(lag: LagInput<'_>, n: usize) -> Result<()> {
    if lag.op.len() != n || lag.feedforward.len() != n {
        return Err(GpError::InvalidInput(format!(
            "the lag covers {} rows and the feedforward {}, the data has {n}",
            lag.op.len(),
            lag.feedforward.len()
        )));
    }
    if lag.feedforward.iter().any(|v| !v.is_finite()) {
        return Err(GpError::InvalidInput("non-finite feedforward".into()));
    }
    Ok(())
}
