//! The Kronecker GP conditioned on a grid: NLML, its gradient, and the predictive
//! distribution, with lost cells handled exactly by a Schur complement.

use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::{Mat, MatRef, Par};

use super::eigen::{Eigenbasis, dot, length_scales, mul, mul3, se_1d, se_1d_dlog_ell};
use super::grid::GridData;
use crate::error::{GpError, Result};
use crate::linalg::{LN_2PI, cholesky_lower_in_place, half_logdet};
use crate::prior::Priors;
use crate::types::{Hyperparameters, Posterior, PosteriorSummary, Predictive};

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
    pub(super) summary: PosteriorSummary,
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

    pub(super) fn likelihood_gradient(&self, grid: &GridData) -> Vec<f64> {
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
