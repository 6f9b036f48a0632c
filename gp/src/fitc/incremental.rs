//! An incremental FITC posterior over a sliding window of points, at fixed hyperparameters and
//! inducing inputs: the pixel path of a scan, where one point arrives (and the oldest leaves)
//! per pixel.
//!
//! With `Kuu + eps I = Luu Luu^T` fixed, a point `x_i` contributes `v_i = Luu^-1 k_u(x_i)`,
//! `g_i = k(x_i, x_i) + sn^2 - |v_i|^2` (clamped like [`super::FitcEvaluator`]) and
//! `A = I + sum_i v_i v_i^T / g_i = La La^T`, `b = sum_i v_i (y_i - mean) / g_i`. Adding or
//! dropping a point is a rank-one update or downdate of `La` by `w = v_i / sqrt(g_i)` (faer's
//! `rank_r_update_clobber`, O(m^2)) and an O(m) change of `b`; predictions are
//! `mean + (La^-1 t)^T (La^-1 b)` and `k** - |t|^2 + |La^-1 t|^2` with `t = Luu^-1 k_u(x*)`.
//!
//! Rounding accumulates in `La` and `b`, so after [`IncrementalOptions::max_updates`] rank-one
//! changes the window is conditioned afresh with the evaluator (the one code path of a fresh
//! conditioning). A downdate that would lose positive definiteness (`1 - |La^-1 w|^2 <= tol`;
//! in exact arithmetic it is at least `1 / lambda_max(A)`, since `A - w w^T >= I`), a failed faer
//! update, or a pivot below 1 (every Schur complement of `A >= I` is at least 1) also refactors.
//!
//! A *tracked* test set (the rest of a scan line and the next line) keeps `T = Luu^-1 Ks`, the
//! Nyström part `k** - |t_j|^2`, `q_j = t_j^T A^-1 t_j` and the means `t_j^T A^-1 b` up to
//! date by Woodbury at O(m ns) per change, so its predictions cost no solve per pixel.
//!
//! A pixel in with the oldest out is one rank-two change (`+w_new w_new^T - w_old w_old^T`):
//! one triangular solve with two right-hand sides, one pass of faer's update over `La`, where
//! two rank-one changes read the m x m factor (larger than the cache at m = 333) twice as often.

use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use std::ops::Range;

use faer::{Mat, MatRef, Par};

use super::evaluator::FitcEvaluator;
use crate::error::{GpError, Result};
use crate::incremental::{Entry, IncrementalOptions, Window, WindowFactors, WindowPosterior};
use crate::kernel::{SeKernel, se_and_noise};
use crate::linalg::{
    TrackedChange, check_inputs, check_tracked_range, col_mut, col_ref, dot, rank_change,
};
use crate::types::{Hyperparameters, Predictive};

/// What the model keeps of a window point.
#[derive(Debug, Clone, Default)]
pub struct Projection {
    /// `Luu^-1 k_u(x)`.
    v: Vec<f64>,
    /// The FITC diagonal `g`.
    g: f64,
}

type Point = Entry<Projection>;

/// The factors of the current window (absent while it is empty and nothing was factored).
#[derive(Debug, Clone)]
struct Factor {
    luu: Mat<f64>,
    la: Mat<f64>,
    /// `sum_i v_i r_i / g_i`.
    b: Vec<f64>,
    /// `A^-1 b`, kept while a test set is tracked (its means are `mean + t_j^T alpha`).
    alpha: Option<Vec<f64>>,
}

/// The tracked test set.
#[derive(Debug, Clone)]
struct Tracked {
    xs: Mat<f64>,
    /// `Luu^-1 K(Z, xs)` (m x ns).
    t: Mat<f64>,
    /// `k** - |t_j|^2`.
    nystrom: Vec<f64>,
    /// `t_j^T A^-1 t_j`.
    q: Vec<f64>,
    /// `t_j^T A^-1 b` (the mean less the constant).
    m: Vec<f64>,
}

impl Tracked {
    fn unfilled(xs: Mat<f64>) -> Self {
        Self {
            xs,
            t: Mat::zeros(0, 0),
            nystrom: Vec::new(),
            q: Vec::new(),
            m: Vec::new(),
        }
    }
}

/// FITC conditioned on a sliding window of at most `capacity` points, updated one point at a
/// time in O(m^2) (see [`crate::incremental::IncrementalModel`]).
#[derive(Debug, Clone)]
pub struct IncrementalFitc {
    hyp: Hyperparameters,
    z: Mat<f64>,
    kern: SeKernel,
    sn2: f64,
    window: Window<Projection>,
    factor: Option<Factor>,
    tracked: Option<Tracked>,
}

impl IncrementalFitc {
    /// An empty window of at most `capacity` points for the model `hyp` with inducing inputs `z`
    /// (m x d). Predictions of an empty window are the prior.
    pub fn new(
        hyp: &Hyperparameters,
        z: MatRef<'_, f64>,
        capacity: usize,
        opts: IncrementalOptions,
    ) -> Result<Self> {
        let d = z.ncols();
        if z.nrows() == 0 || d == 0 {
            return Err(GpError::InvalidInput("no inducing inputs".into()));
        }
        if capacity == 0 {
            return Err(GpError::InvalidInput("window capacity is 0".into()));
        }
        check_inputs(z, d, "inducing inputs")?;
        let (kern, sn2) = se_and_noise(hyp, d)?;
        Ok(Self {
            hyp: hyp.clone(),
            z: z.to_owned(),
            kern,
            sn2,
            window: Window::new(capacity, d, opts),
            factor: None,
            tracked: None,
        })
    }

    /// The inducing inputs in use.
    pub fn inducing(&self) -> MatRef<'_, f64> {
        self.z.as_ref()
    }

    fn prior(&self, ns: usize) -> Result<Predictive> {
        Predictive::checked(
            vec![self.hyp.mean; ns],
            vec![self.kern.sf2; ns],
            self.sn2,
            "incremental FITC prior",
        )
    }

    /// The point's `v` and `g`; a tracked test input (the pixel the scan predicted before it
    /// came) already has its `v = Luu^-1 k_u(x)` as a column of `T`.
    fn point(&self, luu: &Mat<f64>, x: &[f64], y: f64) -> Point {
        let tracked = self.tracked.as_ref().and_then(|tr| {
            let d = x.len();
            (0..tr.xs.nrows())
                .find(|&j| (0..d).all(|c| tr.xs[(j, c)] == x[c]))
                .filter(|_| tr.t.ncols() == tr.xs.nrows())
                .map(|j| col_ref(tr.t.as_ref(), j).to_vec())
        });
        let v = tracked.unwrap_or_else(|| {
            let xm = Mat::from_fn(1, x.len(), |_, j| x[j]);
            let mut v = Mat::zeros(self.z.nrows(), 1);
            self.kern
                .cross_into(self.z.as_ref(), xm.as_ref(), v.as_mut());
            solve_lower_triangular_in_place(luu.as_ref(), v.as_mut(), Par::Seq);
            col_ref(v.as_ref(), 0).to_vec()
        });
        let g = (self.kern.sf2 - sq(&v)).max(0.0) + self.sn2;
        Point {
            x: x.to_vec(),
            y,
            extra: Projection { v, g },
        }
    }

    /// `La La^T += sum_c sign_c w_c w_c^T` and `b += sum_c sign_c v_c r_c / g_c` for the
    /// window points `changes` (one, or an add then a drop), in one pass of faer's update over
    /// `La`, with the tracked set and `alpha` by Woodbury. `false` if the result would not be
    /// positive definite (the caller refactors; `La` may then be clobbered).
    fn rank_change(&mut self, changes: &[(usize, f64)]) -> bool {
        let f = self.factor.as_mut().expect("rank_change needs a factor");
        let r = changes.len();
        debug_assert!((1..=2).contains(&r));
        let m = f.luu.nrows();
        let scale: Vec<f64> = changes
            .iter()
            .map(|&(i, _)| 1.0 / self.window[i].extra.g.sqrt())
            .collect();
        let w = Mat::from_fn(m, r, |k, c| self.window[changes[c].0].extra.v[k] * scale[c]);
        // rho_c = (y - mean) / sqrt(g): b changes by sum_c sign_c w_c rho_c.
        let rho: Vec<f64> = changes
            .iter()
            .zip(&scale)
            .map(|(&(i, _), sc)| (self.window[i].y - self.hyp.mean) * sc)
            .collect();
        let sign: Vec<f64> = changes.iter().map(|c| c.1).collect();
        let tracked = match (self.tracked.as_mut(), f.alpha.as_mut()) {
            (Some(tr), Some(alpha)) => Some(TrackedChange {
                weights: alpha,
                t: tr.t.as_ref(),
                q: &mut tr.q,
                mean: &mut tr.m,
            }),
            _ => None,
        };
        let tol = self.window.options().downdate_tol;
        if !rank_change(f.la.as_mut(), w, &sign, &rho, tol, tracked) {
            return false;
        }
        // `is_nan` too: a NaN pivot fails every comparison.
        if (0..m).any(|k| f.la[(k, k)].is_nan() || f.la[(k, k)] < 1.0 - 1e-8) {
            return false;
        }
        for (c, &(i, _)) in changes.iter().enumerate() {
            let coef = sign[c] * rho[c] * scale[c];
            for (bk, vk) in f.b.iter_mut().zip(&self.window[i].extra.v) {
                *bk += vk * coef;
            }
        }
        self.window.count_updates(r);
        true
    }

    /// `T`, the Nyström part and `q` of the tracked set from scratch: O(m^2 ns).
    fn fill_tracked(&self, f: &Factor, tr: &mut Tracked) {
        let ns = tr.xs.nrows();
        let mut t = Mat::zeros(self.z.nrows(), ns);
        self.kern
            .cross_into(self.z.as_ref(), tr.xs.as_ref(), t.as_mut());
        solve_lower_triangular_in_place(f.luu.as_ref(), t.as_mut(), Par::Seq);
        tr.nystrom = (0..ns)
            .map(|j| self.kern.sf2 - sq(col_ref(t.as_ref(), j)))
            .collect();
        let mut u = t.clone();
        solve_lower_triangular_in_place(f.la.as_ref(), u.as_mut(), Par::Seq);
        tr.q = (0..ns).map(|j| sq(col_ref(u.as_ref(), j))).collect();
        let alpha = f.alpha.as_deref().expect("alpha while tracking");
        tr.m = (0..ns)
            .map(|j| dot(col_ref(t.as_ref(), j), alpha))
            .collect();
        tr.t = t;
    }
}

impl WindowPosterior for IncrementalFitc {
    fn hyperparameters(&self) -> &Hyperparameters {
        &self.hyp
    }

    /// O(capacity (m + d) + m^2 + m ns).
    fn memory_bytes(&self) -> usize {
        let (m, d) = (self.z.nrows(), self.z.ncols());
        let f = std::mem::size_of::<f64>();
        let points = self.window.len() * ((m + d + 2) * f + std::mem::size_of::<Point>());
        let factor = self.factor.as_ref().map_or(0, |_| (2 * m * m + m) * f);
        let tracked = self
            .tracked
            .as_ref()
            .map_or(0, |t| (t.xs.nrows() * (d + m + 2)) * f);
        points + factor + tracked + m * d * f
    }

    /// O(m^2 ns).
    fn predict(&self, xs: MatRef<'_, f64>) -> Result<Predictive> {
        let d = self.z.ncols();
        check_inputs(xs, d, "test inputs")?;
        let ns = xs.nrows();
        let Some(f) = self.factor.as_ref() else {
            return self.prior(ns);
        };
        // Columns 0..ns: t = Luu^-1 k*, then La^-1 t; column ns: b, then s = La^-1 b (one
        // solve with ns + 1 right-hand sides reads La once).
        let m = self.z.nrows();
        let mut t = Mat::zeros(m, ns + 1);
        self.kern
            .cross_into(self.z.as_ref(), xs, t.as_mut().subcols_mut(0, ns));
        solve_lower_triangular_in_place(f.luu.as_ref(), t.as_mut().subcols_mut(0, ns), Par::Seq);
        let mut var: Vec<f64> = (0..ns)
            .map(|j| self.kern.sf2 - sq(col_ref(t.as_ref(), j)))
            .collect();
        col_mut(t.as_mut(), ns).copy_from_slice(&f.b);
        solve_lower_triangular_in_place(f.la.as_ref(), t.as_mut(), Par::Seq);
        let s = col_ref(t.as_ref(), ns);
        let mean = (0..ns)
            .map(|j| {
                let u = col_ref(t.as_ref(), j);
                var[j] = (var[j] + sq(u)).max(0.0);
                self.hyp.mean + dot(u, s)
            })
            .collect();
        Predictive::checked(mean, var, self.sn2, "incremental FITC prediction")
    }

    /// Afterwards O(m + m ns) per rank-one change instead of O(m^2 ns) per prediction.
    fn track(&mut self, xs: MatRef<'_, f64>) -> Result<()> {
        check_inputs(xs, self.z.ncols(), "test inputs")?;
        let mut tracked = Tracked::unfilled(xs.to_owned());
        if let Some(mut f) = self.factor.take() {
            if f.alpha.is_none() {
                f.alpha = Some(alpha_of(&f));
            }
            self.fill_tracked(&f, &mut tracked);
            self.factor = Some(f);
        }
        self.tracked = Some(tracked);
        Ok(())
    }

    fn tracked_inputs(&self) -> Option<MatRef<'_, f64>> {
        self.tracked.as_ref().map(|t| t.xs.as_ref())
    }

    /// O(m^2 + m |range|).
    fn predict_tracked(&self, range: Range<usize>) -> Result<Predictive> {
        let tr = self
            .tracked
            .as_ref()
            .ok_or_else(|| GpError::InvalidInput("no tracked test set".into()))?;
        check_tracked_range(&range, tr.xs.nrows())?;
        if self.factor.is_none() {
            return self.prior(range.len());
        }
        let mean = tr.m[range.clone()]
            .iter()
            .map(|m| self.hyp.mean + m)
            .collect();
        let var = range.map(|j| (tr.nystrom[j] + tr.q[j]).max(0.0)).collect();
        Predictive::checked(mean, var, self.sn2, "incremental FITC prediction")
    }

    fn untrack(&mut self) {
        self.tracked = None;
        if let Some(f) = self.factor.as_mut() {
            f.alpha = None;
        }
    }
}

impl WindowFactors for IncrementalFitc {
    type Extra = Projection;

    fn window_state(&self) -> &Window<Projection> {
        &self.window
    }

    fn window_state_mut(&mut self) -> &mut Window<Projection> {
        &mut self.window
    }

    /// At `inducing`, else `hyp.points`.
    fn at(&self, hyp: &Hyperparameters, inducing: Option<MatRef<'_, f64>>) -> Result<Self> {
        let z = inducing
            .or(hyp.points.as_ref().map(Mat::as_ref))
            .ok_or_else(|| GpError::InvalidInput("FITC needs inducing inputs".into()))?;
        Self::new(hyp, z, self.window.capacity(), self.window.options())
    }

    fn factored(&self) -> bool {
        self.factor.is_some()
    }

    /// With the evaluator (the fresh-conditioning code path); refreshes every point's `v`, `g`
    /// and the tracked set.
    fn condition(&mut self) -> Result<()> {
        let (x, y) = self.window.points();
        let mut ev = FitcEvaluator::default();
        let post = ev.posterior(x.as_ref(), &y, self.z.as_ref(), &self.hyp, 0.0)?;
        let fac = &*post.factor;
        for (i, pt) in self.window.iter_mut().enumerate() {
            pt.extra = Projection {
                v: col_ref(fac.v.as_ref(), i).to_vec(),
                g: fac.g[i],
            };
        }
        let m = self.z.nrows();
        let mut b = vec![0.0; m];
        for pt in self.window.iter() {
            let c = (pt.y - self.hyp.mean) / pt.extra.g;
            for (bk, vk) in b.iter_mut().zip(&pt.extra.v) {
                *bk += vk * c;
            }
        }
        let mut f = Factor {
            luu: fac.luu.clone(),
            la: fac.la.clone(),
            b,
            alpha: None,
        };
        if let Some(mut tr) = self.tracked.take() {
            f.alpha = Some(alpha_of(&f));
            self.fill_tracked(&f, &mut tr);
            self.tracked = Some(tr);
        }
        self.factor = Some(f);
        Ok(())
    }

    fn unfactor(&mut self) {
        self.factor = None;
        if let Some(tr) = self.tracked.as_mut() {
            tr.t = Mat::zeros(0, 0);
        }
    }

    /// In with the oldest out: one rank-two change.
    fn push_update(&mut self, x: &[f64], y: f64) -> bool {
        let f = self.factor.as_ref().expect("push_update needs a factor");
        let point = self.point(&f.luu, x, y);
        self.window.push_entry(point);
        let last = self.window.len() - 1;
        if self.window.len() > self.window.capacity() {
            self.rank_change(&[(last, 1.0), (0, -1.0)])
        } else {
            self.rank_change(&[(last, 1.0)])
        }
    }

    fn pop_update(&mut self) -> bool {
        if !self.rank_change(&[(0, -1.0)]) {
            return false;
        }
        self.window.pop_front();
        true
    }
}

/// `A^-1 b` from the factor: two triangular solves.
fn alpha_of(f: &Factor) -> Vec<f64> {
    let mut a = Mat::from_fn(f.b.len(), 1, |i, _| f.b[i]);
    solve_lower_triangular_in_place(f.la.as_ref(), a.as_mut(), Par::Seq);
    solve_upper_triangular_in_place(f.la.transpose(), a.as_mut(), Par::Seq);
    col_ref(a.as_ref(), 0).to_vec()
}

fn sq(a: &[f64]) -> f64 {
    a.iter().map(|t| t * t).sum()
}
