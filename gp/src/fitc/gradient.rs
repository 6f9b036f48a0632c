//! The backward pass of the FITC evaluator: the NLML gradient w.r.t. the hyperparameters and
//! the inducing inputs, from the factors the forward pass left (formulas in the doc of [`super`]).

use faer::linalg::matmul::triangular::{BlockStructure, matmul as tri_matmul};
use faer::linalg::triangular_inverse::invert_lower_triangular;
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::{Accum, MatRef};

#[cfg(target_arch = "x86_64")]
use super::evaluator::has_avx2_fma;
use super::evaluator::{FitcEvaluator, LagInput, Params, dot};
use super::workspace::ensure;
use crate::error::{GpError, Result};
use crate::kernel::Jitter;
use crate::lag::FilteredDiagonal;
use crate::linalg::{col_mut, col_ref};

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

impl FitcEvaluator {
    /// The gradient, from the state [`Self::forward`] left (see the module doc for the formulas).
    pub(super) fn backward(
        &mut self,
        x: MatRef<'_, f64>,
        z: MatRef<'_, f64>,
        p: &Params,
        n_ell: usize,
        grad: &mut [f64],
        with_z: bool,
        lag: Option<LagInput<'_>>,
    ) -> Result<()> {
        #[cfg(target_arch = "x86_64")]
        if has_avx2_fma() {
            // SAFETY: the CPU supports the features `backward_avx2` is compiled for.
            return unsafe { self.backward_avx2(x, z, p, n_ell, grad, with_z, lag) };
        }
        self.backward_body(x, z, p, n_ell, grad, with_z, lag)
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
        lag: Option<LagInput<'_>>,
    ) -> Result<()> {
        self.backward_body(x, z, p, n_ell, grad, with_z, lag)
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
        lag: Option<LagInput<'_>>,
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

        // Under the lag `c - w al^T` is the gradient w.r.t. `Kuf L^T`: `tau` moves it through
        // `Kuf dL^T`, and the gradient w.r.t. `Kuf` itself is it times `L`.
        let mut tau_grad = 0.0;
        if let Some(lag) = lag {
            for i in 0..n {
                let ali = ws.al[i];
                for (ck, wk) in col_mut(ws.c.as_mut(), i).iter_mut().zip(w) {
                    *ck -= wk * ali;
                }
            }
            tau_grad += lag.op.tangent_columns_dot(ws.c.as_ref(), ws.kuf.as_ref());
            lag.op.filter_columns_transpose(ws.c.as_mut());
        }
        let w_al = if lag.is_some() { 0.0 } else { 1.0 };

        // Reductions: <Guf, dKuf> and <Guu, dKuu> for every parameter at once.
        let inv_ell2 = &p.kern.inv_ell2;
        let zc: Vec<&[f64]> = (0..d).map(|j| col_ref(z, j)).collect();
        let mut red = Reduction::new(m, d);
        for i in 0..n {
            let ali = ws.al[i] * w_al;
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
        // The prior diagonal's share: sf^2 everywhere without the lag (no length-scale in it),
        // diag(L Kff L^T) under it ([`FilteredDiagonal::gradient`]); the mean enters the residual
        // as L 1, the time constant also as dL (ff - mean).
        let mut diag_ell = vec![0.0; d];
        let diag_sf;
        if let Some(lag) = lag {
            let gd: Vec<f64> = (0..n).map(|i| 0.5 * (1.0 / ws.g[i] - ws.u[i])).collect();
            let (e, sf, t) = FilteredDiagonal::gradient(lag.op, &p.kern, x, &gd, &ws.diag);
            diag_ell = e;
            diag_sf = sf;
            tau_grad += t;
            sum_al = ws.al.iter().zip(&ws.lone).map(|(a, l)| a * l).sum();
            let dm: Vec<f64> = lag.feedforward.iter().map(|f| f - p.mean).collect();
            let dr = lag.op.tangent(&dm);
            tau_grad += ws.al.iter().zip(&dr).map(|(a, r)| a * r).sum::<f64>();
        } else {
            diag_sf = 2.0 * p.kern.sf2 * sum_gd;
        }

        grad.fill(0.0);
        if n_ell == 1 {
            grad[0] = (0..d).map(|j| ell[j] * inv_ell2[j] + diag_ell[j]).sum();
        } else {
            for j in 0..d {
                grad[j] = ell[j] * inv_ell2[j] + diag_ell[j];
            }
        }
        let jitter_term = match self.opts.jitter {
            Jitter::Relative(_) => 2.0 * ws.jitter * trace_guu,
            Jitter::Absolute(_) => 0.0,
        };
        grad[n_ell] = 2.0 * (sum_uf + sum_uu) + diag_sf + jitter_term;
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
        if lag.is_some() {
            let last = grad.len() - 1;
            grad[last] = tau_grad;
        }
        if grad.iter().any(|v| !v.is_finite()) {
            return Err(GpError::NonFinite("FITC gradient"));
        }
        Ok(())
    }
}
