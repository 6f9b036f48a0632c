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
//! Measured (`cargo bench --bench gp_fitc`, 2-core AVX-512 machine, thread CPU time): one NLML +
//! gradient at R2 (n = 1000, m = 333) 21 ms, 3.0x the time faer's GEMM takes for `4 n m^2`
//! flops (6.9 ms); at R1 (n = 315, m = 105) 1.05 ms. faer's triangular solves and half-GEMMs
//! run at ~48 GFLOP/s here against ~67 for a full GEMM, which with the m^3 and O(n m) terms is
//! the gap.
//!
//! # Jitter
//! Default `eps = 1e-6 sf^2`, which is GPML 4's `1e-6 trace(Kuu)/m` for the SE kernel; on a
//! failed Cholesky it is raised tenfold, up to `1e4` times its start (then `Err`). GPy's absolute
//! `1e-6` is available as [`Jitter::Absolute`] for comparisons.

use std::sync::{Arc, Mutex};
use std::time::Instant;

use faer::linalg::matmul::triangular::{BlockStructure, matmul as tri_matmul};
use faer::linalg::triangular_inverse::invert_lower_triangular;
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::{Accum, Mat, MatRef, Par};

use super::error::{GpError, Result};
use super::exact::LN_2PI;
use super::exact::minimize_hyperparameters;
use super::kernel::initial_se;
use super::kernel::{
    Jitter, SeKernel, check_inputs, cholesky_lower_in_place, cholesky_with_jitter, col_major,
    col_mut, col_ref, half_logdet,
};
use super::minimize::Objective;
use super::model::{
    CheckedSpec, Dataset, FitBudget, FitReport, Hyperparameters, ParamLayout, Posterior, Predictive,
};
use super::prior::Priors;

/// Numerical options of a FITC evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitcOptions {
    /// Jitter added to `Kuu` before its first factorisation attempt.
    pub jitter: Jitter,
    /// The jitter may grow tenfold per failed attempt up to this factor times its start.
    pub max_escalation: f64,
    /// faer parallelism. The service runs many sessions at once, so one thread per fit is the
    /// default: in `benches/gp_fitc.rs` `Par::rayon(2)` was slower at R1 (1.35 vs 1.05 ms) and
    /// at best level at R2 while occupying both cores.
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

/// Preallocated buffers of one FITC model: reused across evaluations so the per-line update does
/// not reallocate in the optimiser's loop (they are resized only when n or m change).
#[derive(Debug)]
pub struct FitcWorkspace {
    kuu: Mat<f64>,
    luu: Mat<f64>,
    la: Mat<f64>,
    guu: Mat<f64>,
    ainv: Mat<f64>,
    kuf: Mat<f64>,
    v: Mat<f64>,
    c: Mat<f64>,
    t: Mat<f64>,
    g: Vec<f64>,
    r: Vec<f64>,
    al: Vec<f64>,
    u: Vec<f64>,
    /// `w = Kuu^-1 Kuf al`, which is also the predictive weight vector `alpha`.
    w: Mat<f64>,
    s: Mat<f64>,
    jitter: f64,
}

impl Default for FitcWorkspace {
    fn default() -> Self {
        let e = || Mat::zeros(0, 0);
        Self {
            kuu: e(),
            luu: e(),
            la: e(),
            guu: e(),
            ainv: e(),
            kuf: e(),
            v: e(),
            c: e(),
            t: e(),
            g: Vec::new(),
            r: Vec::new(),
            al: Vec::new(),
            u: Vec::new(),
            w: e(),
            s: e(),
            jitter: 0.0,
        }
    }
}

fn ensure(mat: &mut Mat<f64>, r: usize, c: usize) {
    if mat.nrows() != r || mat.ncols() != c {
        *mat = Mat::zeros(r, c);
    }
}

/// Accumulators of the gradient reductions over `E = G .* K`, one column of `E` at a time, kept
/// per inducing input `k` so the loops are elementwise (SIMD) rather than serial sums. Slot 0 is
/// for `Kuf` (columns are training points), slot 1 for `Kuu` (columns are inducing inputs).
struct Reduction {
    /// The current column of `E`.
    e: Vec<f64>,
    /// `sum_cols E` per slot.
    rows: [Vec<f64>; 2],
    /// `sum_cols E (z_j - p_j)^2` per slot and axis (index `slot * d + j`).
    ell: Vec<Vec<f64>>,
    /// `sum_cols E p_j` per slot and axis.
    pz: Vec<Vec<f64>>,
}

impl Reduction {
    fn new(m: usize, d: usize) -> Self {
        Self {
            e: vec![0.0; m],
            rows: [vec![0.0; m], vec![0.0; m]],
            ell: vec![vec![0.0; m]; 2 * d],
            pz: vec![vec![0.0; m]; 2 * d],
        }
    }

    /// Adds the column in `self.e`, whose point has coordinates `p(j)`.
    #[inline(always)]
    fn accumulate(&mut self, zc: &[&[f64]], p: impl Fn(usize) -> f64, slot: usize) {
        let d = zc.len();
        for (r, e) in self.rows[slot].iter_mut().zip(&self.e) {
            *r += e;
        }
        for (j, zj) in zc.iter().enumerate() {
            let pj = p(j);
            let ell = &mut self.ell[slot * d + j];
            let pz = &mut self.pz[slot * d + j];
            for (((l, q), e), zk) in ell
                .iter_mut()
                .zip(pz.iter_mut())
                .zip(&self.e)
                .zip(zj.iter())
            {
                let t = zk - pj;
                *l += e * t * t;
                *q += e * pj;
            }
        }
    }
}

/// Whether the CPU has AVX2 and FMA (cached by std).
#[cfg(target_arch = "x86_64")]
fn has_avx2_fma() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

/// Dot product with eight accumulators, so it vectorises (a serial sum cannot be reordered).
#[inline(always)]
fn dot(a: &[f64], b: &[f64]) -> f64 {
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

/// Evaluates FITC's NLML (without priors) and its gradient.
#[derive(Debug, Default)]
pub struct FitcEvaluator {
    /// Numerical options.
    pub opts: FitcOptions,
    ws: FitcWorkspace,
}

/// The hyperparameters of one FITC evaluation, unpacked.
struct Params {
    kern: SeKernel,
    sn2: f64,
    mean: f64,
}

impl FitcEvaluator {
    /// An evaluator with these options.
    pub fn new(opts: FitcOptions) -> Self {
        Self {
            opts,
            ws: FitcWorkspace::default(),
        }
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
        let (mut xs, mut zs) = (None, None);
        let (x, z) = (col_major(x, &mut xs), col_major(z, &mut zs));
        let p = self.forward(x, y, z, hyp)?;
        let Some(grad) = grad else {
            return Ok(p.1);
        };
        let n_ell = hyp.log_ell.len();
        let (m, d) = (z.nrows(), z.ncols());
        let base = n_ell + 3;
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
        self.backward(x, z, &p.0, n_ell, grad, with_z)?;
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
    ) -> Result<(Params, f64)> {
        #[cfg(target_arch = "x86_64")]
        if has_avx2_fma() {
            // SAFETY: the CPU supports the features `forward_avx2` is compiled for.
            return unsafe { self.forward_avx2(x, y, z, hyp) };
        }
        self.forward_body(x, y, z, hyp)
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
    ) -> Result<(Params, f64)> {
        self.forward_body(x, y, z, hyp)
    }

    #[inline(always)]
    fn forward_body(
        &mut self,
        x: MatRef<'_, f64>,
        y: &[f64],
        z: MatRef<'_, f64>,
        hyp: &Hyperparameters,
    ) -> Result<(Params, f64)> {
        let (n, d, m) = (x.nrows(), x.ncols(), z.nrows());
        if n != y.len() || n == 0 {
            return Err(GpError::InvalidInput(format!(
                "x has {n} rows, y has {} values",
                y.len()
            )));
        }
        if m == 0 {
            return Err(GpError::InvalidInput("no inducing inputs".into()));
        }
        check_inputs(x, d, "x")?;
        check_inputs(z, d, "inducing inputs")?;
        if y.iter().any(|v| !v.is_finite()) {
            return Err(GpError::InvalidInput("non-finite target".into()));
        }
        let kern = SeKernel::from_log(&hyp.log_ell, hyp.log_sf, d)?;
        let sn2 = (2.0 * hyp.log_sn).exp();
        if !(sn2.is_finite() && sn2 > 0.0 && hyp.mean.is_finite()) {
            return Err(GpError::NonFinite("noise or mean hyperparameter"));
        }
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

        kern.cross_into(z, z, ws.kuu.as_mut());
        let jit0 = self.opts.jitter.absolute(kern.sf2);
        ws.jitter = cholesky_with_jitter(
            ws.kuu.as_ref(),
            ws.luu.as_mut(),
            jit0,
            jit0 * self.opts.max_escalation,
            "Kuu",
            par,
        )?;
        kern.cross_into(z, x, ws.kuf.as_mut());
        ws.v.copy_from(&ws.kuf);
        solve_lower_triangular_in_place(ws.luu.as_ref(), ws.v.as_mut(), par);

        // g and the scaled columns V Lambda^-1/2 (into c).
        #[allow(clippy::needless_range_loop)]
        for i in 0..n {
            let vi = col_ref(ws.v.as_ref(), i);
            let q = dot(vi, vi);
            let gi = (kern.sf2 - q).max(0.0) + sn2;
            ws.g[i] = gi;
            ws.r[i] = y[i] - hyp.mean;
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

    /// The gradient, from the state [`Self::forward`] left (see the module doc for the formulas).
    fn backward(
        &mut self,
        x: MatRef<'_, f64>,
        z: MatRef<'_, f64>,
        p: &Params,
        n_ell: usize,
        grad: &mut [f64],
        with_z: bool,
    ) -> Result<()> {
        #[cfg(target_arch = "x86_64")]
        if has_avx2_fma() {
            // SAFETY: the CPU supports the features `backward_avx2` is compiled for.
            return unsafe { self.backward_avx2(x, z, p, n_ell, grad, with_z) };
        }
        self.backward_body(x, z, p, n_ell, grad, with_z)
    }

    /// [`Self::backward`] compiled for AVX2 (see [`Self::forward_avx2`]).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn backward_avx2(
        &mut self,
        x: MatRef<'_, f64>,
        z: MatRef<'_, f64>,
        p: &Params,
        n_ell: usize,
        grad: &mut [f64],
        with_z: bool,
    ) -> Result<()> {
        self.backward_body(x, z, p, n_ell, grad, with_z)
    }

    #[inline(always)]
    fn backward_body(
        &mut self,
        x: MatRef<'_, f64>,
        z: MatRef<'_, f64>,
        p: &Params,
        n_ell: usize,
        grad: &mut [f64],
        with_z: bool,
    ) -> Result<()> {
        let (n, d, m) = (x.nrows(), x.ncols(), z.nrows());
        let par = self.opts.par;
        let ws = &mut self.ws;
        ensure(&mut ws.t, m, n);
        ensure(&mut ws.guu, m, m);
        ensure(&mut ws.ainv, m, m);

        // al = (r - V^T s) / g.
        let s = col_ref(ws.s.as_ref(), 0);
        for i in 0..n {
            let vs = dot(col_ref(ws.v.as_ref(), i), s);
            ws.al[i] = (ws.r[i] - vs) / ws.g[i];
        }
        // c <- La^-1 V Lambda^-1/2; u = al^2 + colsum(c.^2) / g.
        solve_lower_triangular_in_place(ws.la.as_ref(), ws.c.as_mut(), par);
        for i in 0..n {
            let ci = col_ref(ws.c.as_ref(), i);
            let q = dot(ci, ci);
            ws.u[i] = ws.al[i] * ws.al[i] + q / ws.g[i];
        }
        // c <- A^-1 V Lambda^-1 + V diag(u - 1/g);  t = V diag(u - 1/g).
        solve_upper_triangular_in_place(ws.la.transpose(), ws.c.as_mut(), par);
        for i in 0..n {
            let gi = ws.g[i];
            let sc = 1.0 / gi.sqrt();
            let d2 = ws.u[i] - 1.0 / gi;
            let vi = col_ref(ws.v.as_ref(), i);
            let ti = col_mut(ws.t.as_mut(), i);
            for (tk, vk) in ti.iter_mut().zip(vi) {
                *tk = vk * d2;
            }
            for (ck, tk) in col_mut(ws.c.as_mut(), i).iter_mut().zip(ti.iter()) {
                *ck = *ck * sc + tk;
            }
        }
        // Guf + w al^T = Luu^-T c.
        solve_upper_triangular_in_place(ws.luu.transpose(), ws.c.as_mut(), par);

        // Guu = 1/2 [w w^T + Luu^-T (A^-1 - I - V D V^T) Luu^-1].
        tri_matmul(
            ws.guu.as_mut(),
            BlockStructure::TriangularLower,
            Accum::Replace,
            ws.t.as_ref(),
            BlockStructure::Rectangular,
            ws.v.transpose(),
            BlockStructure::Rectangular,
            -1.0,
            par,
        );
        // + A^-1 = La^-T La^-1 (lower half), with La^-1 in `ainv`.
        ws.ainv.fill(0.0);
        invert_lower_triangular(ws.ainv.as_mut(), ws.la.as_ref(), par);
        tri_matmul(
            ws.guu.as_mut(),
            BlockStructure::TriangularLower,
            Accum::Add,
            ws.ainv.transpose(),
            BlockStructure::TriangularUpper,
            ws.ainv.as_ref(),
            BlockStructure::TriangularLower,
            1.0,
            par,
        );
        for j in 0..m {
            ws.guu[(j, j)] -= 1.0;
            for i in 0..j {
                ws.guu[(i, j)] = ws.guu[(j, i)];
            }
        }
        solve_upper_triangular_in_place(ws.luu.transpose(), ws.guu.as_mut(), par);
        solve_upper_triangular_in_place(ws.luu.transpose(), ws.guu.as_mut().transpose_mut(), par);
        let w = col_ref(ws.w.as_ref(), 0);
        for j in 0..m {
            for i in 0..m {
                ws.guu[(i, j)] = 0.5 * (ws.guu[(i, j)] + w[i] * w[j]);
            }
        }
        // Symmetrise (rounding in the two solves).
        for j in 0..m {
            for i in 0..j {
                let a = 0.5 * (ws.guu[(i, j)] + ws.guu[(j, i)]);
                ws.guu[(i, j)] = a;
                ws.guu[(j, i)] = a;
            }
        }

        // Reductions: <Guf, dKuf> and <Guu, dKuu> for every parameter at once.
        let inv_ell2 = &p.kern.inv_ell2;
        let zc: Vec<&[f64]> = (0..d).map(|j| col_ref(z, j)).collect();
        let mut red = Reduction::new(m, d);
        for i in 0..n {
            let ali = ws.al[i];
            let ci = col_ref(ws.c.as_ref(), i);
            let ki = col_ref(ws.kuf.as_ref(), i);
            for k in 0..m {
                red.e[k] = (ci[k] - w[k] * ali) * ki[k];
            }
            red.accumulate(&zc, |j| x[(i, j)], 0);
        }
        let mut trace_guu = 0.0;
        for l in 0..m {
            trace_guu += ws.guu[(l, l)];
            let gl = col_ref(ws.guu.as_ref(), l);
            let kl = col_ref(ws.kuu.as_ref(), l);
            for k in 0..m {
                red.e[k] = gl[k] * kl[k];
            }
            red.accumulate(&zc, |j| zc[j][l], 1);
        }
        let ell: Vec<f64> = (0..d)
            .map(|j| red.ell[j].iter().sum::<f64>() + red.ell[d + j].iter().sum::<f64>())
            .collect();
        let sum_uf: f64 = red.rows[0].iter().sum();
        let sum_uu: f64 = red.rows[1].iter().sum();
        let (rows_p, rows_s) = (&red.rows[0], &red.rows[1]);
        let mut sum_gd = 0.0;
        let mut sum_al = 0.0;
        for i in 0..n {
            sum_gd += 0.5 * (1.0 / ws.g[i] - ws.u[i]);
            sum_al += ws.al[i];
        }

        grad.fill(0.0);
        if n_ell == 1 {
            grad[0] = (0..d).map(|j| ell[j] * inv_ell2[j]).sum();
        } else {
            for j in 0..d {
                grad[j] = ell[j] * inv_ell2[j];
            }
        }
        let jitter_term = match self.opts.jitter {
            Jitter::Relative(_) => 2.0 * ws.jitter * trace_guu,
            Jitter::Absolute(_) => 0.0,
        };
        grad[n_ell] = 2.0 * (sum_uf + sum_uu) + 2.0 * p.kern.sf2 * sum_gd + jitter_term;
        grad[n_ell + 1] = 2.0 * p.sn2 * sum_gd;
        grad[n_ell + 2] = -sum_al;
        if with_z {
            let base = n_ell + 3;
            for k in 0..m {
                for j in 0..d {
                    let zk = z[(k, j)];
                    grad[base + k * d + j] = -inv_ell2[j]
                        * (zk * rows_p[k] - red.pz[j][k]
                            + 2.0 * (zk * rows_s[k] - red.pz[d + j][k]));
                }
            }
        }
        if grad.iter().any(|v| !v.is_finite()) {
            return Err(GpError::NonFinite("FITC gradient"));
        }
        Ok(())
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
        let (mut xs, mut zs) = (None, None);
        let (x, z) = (col_major(x, &mut xs), col_major(z, &mut zs));
        let (p, nlml) = self.forward(x, y, z, hyp)?;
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
            test: Mutex::new(None),
        };
        Ok(FitcPosterior {
            factor: Arc::new(factor),
            z: z.to_owned(),
            offset: vec![0.0; x.ncols()],
            mean: p.mean,
            alpha: col_ref(ws.w.as_ref(), 0).to_vec(),
            hyp: hyp.clone(),
            nlml: nlml + prior_nlml,
            prior_nlml,
            jitter: ws.jitter,
        })
    }
}

/// The part of a FITC posterior that does not depend on the targets, in the frame of the inputs
/// it was built on. A stationary kernel sees a rigidly moved problem as the same one, so when the
/// active window slides by a line and the inducing inputs slide with it (hyperparameters
/// unchanged), this factor serves the new window as is: only the O(n m) solve for the new targets
/// remains (see [`FitcPosterior::translated`]). Shared by `Arc` between the posteriors it serves.
#[derive(Debug)]
struct FitcFactor {
    x: Mat<f64>,
    z: Mat<f64>,
    hyp: Hyperparameters,
    /// `Luu^-1 Kuf` (m x n).
    v: Mat<f64>,
    /// The diagonal of `Lambda`.
    g: Vec<f64>,
    half_logdet_la: f64,
    sum_log_g: f64,
    luu: Mat<f64>,
    la: Mat<f64>,
    kern: SeKernel,
    sn2: f64,
    /// The last test inputs predicted (in this factor's frame) with their `K(Z, xs)` and latent
    /// variance, which do not depend on the targets either: the next line of a scan is the same
    /// test set moved with the window.
    test: Mutex<Option<TestCache>>,
}

#[derive(Debug)]
struct TestCache {
    xs: Mat<f64>,
    ks: Mat<f64>,
    var: Vec<f64>,
}

/// Whether `a - b` is the vector `shift` in every row, to `tol` per coordinate.
fn rigid_shift(a: MatRef<'_, f64>, b: MatRef<'_, f64>, shift: &[f64], tol: f64) -> bool {
    a.nrows() == b.nrows()
        && a.ncols() == b.ncols()
        && (0..a.ncols())
            .all(|j| (0..a.nrows()).all(|i| (a[(i, j)] - b[(i, j)] - shift[j]).abs() <= tol))
}

/// FITC conditioned on data: predicts with O(m^2) per test point.
#[derive(Debug, Clone)]
pub struct FitcPosterior {
    factor: Arc<FitcFactor>,
    /// Inducing inputs where this posterior has them: the factor's, moved by `offset`.
    z: Mat<f64>,
    /// This posterior's inputs minus the factor's (zero unless [`Self::translated`]).
    offset: Vec<f64>,
    mean: f64,
    alpha: Vec<f64>,
    hyp: Hyperparameters,
    nlml: f64,
    prior_nlml: f64,
    jitter: f64,
}

impl FitcPosterior {
    /// The inducing inputs.
    pub fn inducing(&self) -> MatRef<'_, f64> {
        self.z.as_ref()
    }

    /// The jitter that made `Kuu` factor.
    pub fn jitter(&self) -> f64 {
        self.jitter
    }

    /// Tolerance of the rigid-motion test, per coordinate: `1e-9` of the shortest length scale,
    /// which moves no kernel value by more than about `1e-9` of itself.
    fn motion_tol(&self) -> f64 {
        1e-9 * self
            .hyp
            .log_ell
            .iter()
            .map(|l| l.exp())
            .fold(f64::INFINITY, f64::min)
    }

    /// The posterior of `(x, y)` at `hyp`, from this one's factorisation, if that problem is this
    /// one's training problem moved rigidly: every row of `x` and every inducing input of `hyp`
    /// shifted by one vector (to [`Self::motion_tol`]), all other hyperparameters bit-equal, and
    /// the same priors (`prior_nlml` is carried over: priors are on kernel parameters, which do
    /// not move). Costs O(n m + m^2) instead of O(n m^2). `None` if it is not such a problem; the
    /// caller conditions afresh.
    pub fn translated(&self, x: MatRef<'_, f64>, y: &[f64], hyp: &Hyperparameters) -> Option<Self> {
        let f = &*self.factor;
        let (n, d) = (f.x.nrows(), f.x.ncols());
        let z = hyp.points.as_ref()?;
        if x.nrows() != n
            || x.ncols() != d
            || y.len() != n
            || z.nrows() != f.z.nrows()
            || z.ncols() != d
            || hyp.log_ell != f.hyp.log_ell
            || hyp.log_sf.to_bits() != f.hyp.log_sf.to_bits()
            || hyp.log_sn.to_bits() != f.hyp.log_sn.to_bits()
            || !hyp.mean.is_finite()
            || y.iter().any(|v| !v.is_finite())
        {
            return None;
        }
        let shift: Vec<f64> = (0..d).map(|j| x[(0, j)] - f.x[(0, j)]).collect();
        let tol = self.motion_tol();
        if !rigid_shift(x, f.x.as_ref(), &shift, tol)
            || !rigid_shift(z.as_ref(), f.z.as_ref(), &shift, tol)
        {
            return None;
        }
        // s = A^-1 V Lambda^-1 r, alpha = Luu^-T s; NLML as in `forward`.
        let m = f.z.nrows();
        let mut s = Mat::<f64>::zeros(m, 1);
        let mut fit = 0.0;
        for (i, (&yi, &gi)) in y.iter().zip(&f.g).enumerate() {
            let r = yi - hyp.mean;
            fit += r * r / gi;
            let c = r / gi;
            for (sk, vk) in col_mut(s.as_mut(), 0)
                .iter_mut()
                .zip(col_ref(f.v.as_ref(), i))
            {
                *sk += vk * c;
            }
        }
        solve_lower_triangular_in_place(f.la.as_ref(), s.as_mut(), Par::Seq);
        let be2: f64 = col_ref(s.as_ref(), 0).iter().map(|t| t * t).sum();
        solve_upper_triangular_in_place(f.la.transpose(), s.as_mut(), Par::Seq);
        solve_upper_triangular_in_place(f.luu.transpose(), s.as_mut(), Par::Seq);
        let nlml = f.half_logdet_la + 0.5 * (f.sum_log_g + n as f64 * LN_2PI + fit - be2);
        if !nlml.is_finite() {
            return None;
        }
        Some(Self {
            factor: Arc::clone(&self.factor),
            z: z.clone(),
            offset: shift,
            mean: hyp.mean,
            alpha: col_ref(s.as_ref(), 0).to_vec(),
            hyp: hyp.clone(),
            nlml: nlml + self.prior_nlml,
            prior_nlml: self.prior_nlml,
            jitter: self.jitter,
        })
    }

    /// `xs` moved into the factor's frame.
    fn to_factor_frame(&self, xs: MatRef<'_, f64>) -> Mat<f64> {
        Mat::from_fn(xs.nrows(), xs.ncols(), |i, j| xs[(i, j)] - self.offset[j])
    }
}

/// Mean and latent variance at `xs` (in the factor's frame) from `ks = K(Z, xs)`; the variance
/// is `k** - |Luu^-1 k*|^2 + |La^-1 Luu^-1 k*|^2`.
fn predict_in_frame(p: &FitcPosterior, xs: MatRef<'_, f64>) -> Predictive {
    let f = &*p.factor;
    let mut cache = f.test.lock().unwrap_or_else(|e| e.into_inner());
    let tol = p.motion_tol();
    let zero = vec![0.0; xs.ncols()];
    let hit = cache
        .as_ref()
        .is_some_and(|c| rigid_shift(xs, c.xs.as_ref(), &zero, tol));
    if !hit {
        let mut ks = Mat::zeros(f.z.nrows(), xs.nrows());
        f.kern.cross_into(f.z.as_ref(), xs, ks.as_mut());
        let mut t = ks.clone();
        solve_lower_triangular_in_place(f.luu.as_ref(), t.as_mut(), Par::Seq);
        let mut var: Vec<f64> = (0..xs.nrows())
            .map(|j| f.kern.sf2 - col_ref(t.as_ref(), j).iter().map(|t| t * t).sum::<f64>())
            .collect();
        solve_lower_triangular_in_place(f.la.as_ref(), t.as_mut(), Par::Seq);
        for (j, vj) in var.iter_mut().enumerate() {
            *vj = (*vj + col_ref(t.as_ref(), j).iter().map(|t| t * t).sum::<f64>()).max(0.0);
        }
        let fresh = TestCache {
            xs: xs.to_owned(),
            ks,
            var,
        };
        if xs.nrows() > TEST_CACHE_MAX_POINTS {
            // A large one-off request: answer it without evicting the scan line's entry.
            return prediction(p, &fresh, xs.nrows());
        }
        *cache = Some(fresh);
    }
    prediction(p, cache.as_ref().expect("filled above"), xs.nrows())
}

/// Test sets larger than this are not kept (an m x n* matrix each).
const TEST_CACHE_MAX_POINTS: usize = 4096;

fn prediction(p: &FitcPosterior, c: &TestCache, ns: usize) -> Predictive {
    let mean = (0..ns)
        .map(|j| {
            p.mean
                + col_ref(c.ks.as_ref(), j)
                    .iter()
                    .zip(&p.alpha)
                    .map(|(a, b)| a * b)
                    .sum::<f64>()
        })
        .collect();
    Predictive {
        mean,
        var: c.var.clone(),
        noise_var: p.factor.sn2,
    }
}

impl Posterior for FitcPosterior {
    fn predict(&self, xs: MatRef<'_, f64>) -> Result<Predictive> {
        check_inputs(xs, self.z.ncols(), "test inputs")?;
        let (mut cm, mut frame) = (None, None);
        let xs = col_major(xs, &mut cm);
        let xs = if self.offset.iter().all(|&o| o == 0.0) {
            xs
        } else {
            frame.insert(self.to_factor_frame(xs)).as_ref()
        };
        let out = predict_in_frame(self, xs);
        Predictive::checked(out.mean, out.var, out.noise_var, "FITC prediction")
    }

    fn nlml(&self) -> f64 {
        self.nlml
    }

    fn hyperparameters(&self) -> &Hyperparameters {
        &self.hyp
    }

    fn points_used(&self) -> usize {
        self.factor.x.nrows()
    }

    fn reconditioned(&self, data: &Dataset, hyp: &Hyperparameters) -> Option<Box<dyn Posterior>> {
        Some(Box::new(self.translated(data.x.as_ref(), &data.y, hyp)?))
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

/// The number of inducing inputs for `n` training points: `round(n * ratio)`, at least 1.
pub fn inducing_count(n: usize, ratio: f64) -> usize {
    ((n as f64 * ratio).round() as usize).clamp(1, n.max(1))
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
    let v = hyp.to_vec();
    let mut f = 0.0;
    let mut g = vec![0.0; v.len()];
    priors.apply(layout, &v, &mut f, &mut g);
    f
}

/// The FITC initial hyperparameters: [`initial_se`] plus `round(n * inducing_ratio)` evenly
/// spread training inputs as `Z` (none if `spec.fixed_inducing` holds them).
pub fn initial_hyperparameters(spec: &CheckedSpec, data: &Dataset) -> Result<Hyperparameters> {
    let mut h = initial_se(spec.kernel, data);
    if spec.fixed_inducing.is_some() {
        inducing_of(spec, &h, data.dim())?;
    } else {
        let m = inducing_count(data.len(), spec.inducing_ratio);
        h.points = Some(evenly_spread_subset(data.x.as_ref(), m));
    }
    Ok(h)
}

/// The FITC posterior at fixed hyperparameters.
pub fn condition(
    spec: &CheckedSpec,
    data: &Dataset,
    hyp: &Hyperparameters,
) -> Result<FitcPosterior> {
    let d = data.dim();
    let z = inducing_of(spec, hyp, d)?;
    let h = learned_view(spec, hyp);
    let pn = prior_nlml(&spec.priors, &h.layout(d), &h);
    FitcEvaluator::default().posterior(data.x.as_ref(), &data.y, z.as_ref(), &h, pn)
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

/// Fits FITC's hyperparameters and (unless fixed) inducing inputs from `init` within `budget`,
/// then conditions. The workspace is allocated once per fit and reused by every evaluation.
pub fn fit(
    spec: &CheckedSpec,
    data: &Dataset,
    init: &Hyperparameters,
    budget: &FitBudget,
) -> Result<(FitcPosterior, FitReport)> {
    let start = Instant::now();
    let d = data.dim();
    inducing_of(spec, init, d)?;
    let init = learned_view(spec, init);
    let layout = init.layout(d);
    let mut obj = FitcObjective {
        x: data.x.as_ref(),
        y: &data.y,
        fixed: spec.fixed_inducing.as_ref().map(|z| z.as_ref()),
        layout,
        priors: &spec.priors,
        ev: FitcEvaluator::default(),
    };
    let opt = minimize_hyperparameters(&mut obj, &layout, &spec.priors, &init, budget)?;
    let z = inducing_of(spec, &opt.hyp, d)?;
    let pn = prior_nlml(&spec.priors, &layout, &opt.hyp);
    let post = obj
        .ev
        .posterior(data.x.as_ref(), &data.y, z.as_ref(), &opt.hyp, pn)?;
    let report = opt.report(post.nlml(), start);
    Ok((post, report))
}
