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
//! A pixel in with the oldest out is one rank-two change (`+w_new w_new^T - w_old w_old^T`)
//! in one pass over `La` ([`crate::cholupdate`]), which also keeps `s = La^-1 b` (so a
//! prediction solves for its own columns only) and yields the drop's `|La^-1 w|^2`; two
//! rank-one changes would read the m x m factor (larger than L2 at m = 333) twice. The pixel a
//! one-point prediction asked for keeps its `Luu^-1 k_u(x)` for when it arrives, the leaving
//! point's buffers hold the next one, and the change's columns live in the model: no solve with
//! `Luu` and no allocation on the way in.

use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use std::ops::Range;

use std::sync::Mutex;

use faer::{Mat, MatMut, MatRef, Par};

use super::evaluator::FitcEvaluator;
use crate::cholupdate::{TrackedChange, rank_change};
use crate::error::{GpError, Result};
use crate::incremental::{Entry, IncrementalOptions, Window, WindowFactors, WindowPosterior};
use crate::kernel::{SeKernel, se_and_noise};
use crate::linalg::{check_inputs, check_tracked_range, col_mut, col_ref, dot};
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
    /// `La^-1 b`, moved by every rank change.
    s: Vec<f64>,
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

/// The last one-point prediction's input and `Luu^-1 k_u(x)`: on a scan that pixel comes next.
#[derive(Debug, Default)]
struct Memo(Mutex<Option<(Vec<f64>, Vec<f64>)>>);

impl Memo {
    fn put(&self, x: impl Iterator<Item = f64>, v: &[f64]) {
        if let Ok(mut g) = self.0.lock() {
            let (gx, gv) = g.get_or_insert_with(Default::default);
            gx.clear();
            gx.extend(x);
            gv.clear();
            gv.extend_from_slice(v);
        }
    }

    /// Writes the memo's `v` into `out` if it is for `x`.
    fn take_for(&self, x: &[f64], out: &mut [f64]) -> bool {
        let Ok(g) = self.0.lock() else { return false };
        match g.as_ref() {
            Some((gx, gv)) if gx == x && gv.len() == out.len() => {
                out.copy_from_slice(gv);
                true
            }
            _ => false,
        }
    }

    fn clear(&self) {
        if let Ok(mut g) = self.0.lock() {
            *g = None;
        }
    }
}

impl Clone for Memo {
    fn clone(&self) -> Self {
        Self(Mutex::new(self.0.lock().ok().and_then(|g| g.clone())))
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
    memo: Memo,
    /// The columns of a rank change (m x 2).
    cols: Mat<f64>,
    /// The last point to leave the window: its buffers take the next one.
    spare: Option<Point>,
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
            memo: Memo::default(),
            cols: Mat::zeros(z.nrows(), 2),
            spare: None,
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

    /// The point's `v` and `g`, in the spare point's buffers if there is one; a tracked test
    /// input (the pixel the scan predicted before it came) already has its `v = Luu^-1 k_u(x)`
    /// as a column of `T`, and the last one-point prediction's input has it in the memo.
    fn point(&mut self, x: &[f64], y: f64) -> Point {
        let m = self.z.nrows();
        let mut pt = self.spare.take().unwrap_or_default();
        pt.x.clear();
        pt.x.extend_from_slice(x);
        pt.y = y;
        let v = &mut pt.extra.v;
        v.resize(m, 0.0);
        let tracked = self.tracked.as_ref().and_then(|tr| {
            let d = x.len();
            (0..tr.xs.nrows())
                .find(|&j| (0..d).all(|c| tr.xs[(j, c)] == x[c]))
                .filter(|_| tr.t.ncols() == tr.xs.nrows())
                .map(|j| col_ref(tr.t.as_ref(), j))
        });
        if let Some(col) = tracked {
            v.copy_from_slice(col);
        } else if !self.memo.take_for(x, v) {
            let luu = &self.factor.as_ref().expect("point needs a factor").luu;
            let xm = MatRef::from_row_major_slice(x, 1, x.len());
            let vm = MatMut::from_column_major_slice_mut(v, m, 1);
            self.kern.cross_into(self.z.as_ref(), xm, vm);
            let vm = MatMut::from_column_major_slice_mut(v, m, 1);
            solve_lower_triangular_in_place(luu.as_ref(), vm, Par::Seq);
        }
        pt.extra.g = (self.kern.sf2 - sq(v)).max(0.0) + self.sn2;
        pt
    }

    /// `La La^T += sum_c sign_c w_c w_c^T` and `b += sum_c sign_c v_c r_c / g_c` for the
    /// window points `changes` (one, or an add then a drop), in one pass over `La` that moves
    /// `s` too, with the tracked set and `alpha` by Woodbury. `false` if the result would not be
    /// positive definite (the caller refactors; `La` may then be clobbered).
    fn rank_change(&mut self, changes: &[(usize, f64)]) -> bool {
        let f = self.factor.as_mut().expect("rank_change needs a factor");
        let r = changes.len();
        debug_assert!((1..=2).contains(&r));
        let (mut scale, mut rho, mut sign) = ([0.0; 2], [0.0; 2], [0.0; 2]);
        for (c, &(i, sg)) in changes.iter().enumerate() {
            let pt = &self.window[i];
            scale[c] = 1.0 / pt.extra.g.sqrt();
            // rho_c = (y - mean) / sqrt(g): b changes by sum_c sign_c w_c rho_c.
            rho[c] = (pt.y - self.hyp.mean) * scale[c];
            sign[c] = sg;
            for (wk, vk) in col_mut(self.cols.as_mut(), c).iter_mut().zip(&pt.extra.v) {
                *wk = vk * scale[c];
            }
        }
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
        let w = self.cols.as_mut().subcols_mut(0, r);
        if !rank_change(
            f.la.as_mut(),
            w,
            &sign[..r],
            &rho[..r],
            tol,
            Some(f.s.as_mut_slice()),
            tracked,
        ) {
            return false;
        }
        // `is_nan` too: a NaN pivot fails every comparison.
        let m = f.la.nrows();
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
        // t = Luu^-1 k*, then La^-1 t; the mean is (La^-1 t)^T s, s = La^-1 b kept current.
        let m = self.z.nrows();
        let mut t = Mat::zeros(m, ns);
        self.kern.cross_into(self.z.as_ref(), xs, t.as_mut());
        solve_lower_triangular_in_place(f.luu.as_ref(), t.as_mut(), Par::Seq);
        if ns == 1 {
            let x = (0..xs.ncols()).map(|j| xs[(0, j)]);
            self.memo.put(x, col_ref(t.as_ref(), 0));
        }
        let mut var: Vec<f64> = (0..ns)
            .map(|j| self.kern.sf2 - sq(col_ref(t.as_ref(), j)))
            .collect();
        solve_lower_triangular_in_place(f.la.as_ref(), t.as_mut(), Par::Seq);
        let s = &f.s;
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
        self.memo.clear();
        let mut f = Factor {
            luu: fac.luu.clone(),
            la: fac.la.clone(),
            s: la_solve(fac.la.as_ref(), &b),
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
        self.memo.clear();
        if let Some(tr) = self.tracked.as_mut() {
            tr.t = Mat::zeros(0, 0);
        }
    }

    /// In with the oldest out: one rank-two change.
    fn push_update(&mut self, x: &[f64], y: f64) -> bool {
        let point = self.point(x, y);
        self.window.push_entry(point);
        let last = self.window.len() - 1;
        if self.window.len() > self.window.capacity() {
            let ok = self.rank_change(&[(last, 1.0), (0, -1.0)]);
            // The window's trim would drop it; its buffers take the next point.
            self.spare = self.window.pop_front();
            ok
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

/// `La^-1 b`.
fn la_solve(la: MatRef<'_, f64>, b: &[f64]) -> Vec<f64> {
    let mut s = b.to_vec();
    solve_lower_triangular_in_place(
        la,
        MatMut::from_column_major_slice_mut(&mut s, b.len(), 1),
        Par::Seq,
    );
    s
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
