//! An incremental exact GP over a sliding window of points at fixed hyperparameters: the pixel
//! path of the sliding-window subset of data (SoD).
//!
//! With `K + (sn^2 + jitter) I = L L^T` over the window (oldest first) and `u = L^-1 (y - c)`,
//! predictions are `c + (L^-1 k*)^T u` and `sf^2 - |L^-1 k*|^2` (as [`super::ExactPosterior`]).
//! Appending a point grows `L` by one row (`l = L^-1 k`, pivot `sqrt(k** + sn^2 + jitter -
//! |l|^2)`, as [`super::ExactPosterior::updated`]), O(n^2); dropping the oldest leaves
//! `L22 L22^T + l21 l21^T` to factor, a rank-one *update* by Givens rotations `G`
//! (`[L22, l21] G = [L', 0]`), O(n^2). That never loses definiteness; an appended pivot that
//! is mostly rounding (a near-duplicate input at tiny noise) refactors from the window instead,
//! with jitter as a fresh conditioning would pick. So do
//! [`IncrementalOptions::max_updates`] rank-one changes and new hyperparameters.
//!
//! The factor lives in a square store a little larger than the window: the active block slides
//! down the diagonal as the oldest point leaves (no O(n^2) copy per pixel) and is moved back
//! to the corner once every `slack` drops; the window's inputs slide the same way in a store of
//! rows, so no change copies the window. The pixel a one-point prediction asked for keeps its
//! `L^-1 k(X, x)` for when it arrives (the append's solve), so a pixel reads the factor twice:
//! the drop's rotations and the prediction's solve.
//!
//! A *tracked* test set keeps `V = L^-1 K(X, xs)` (stored transposed, one contiguous column per
//! window point): an append adds a row `(k(x, xs) - V^T l) / pivot`, a drop applies the same
//! rotations to the rows of `[V_2..; V_1]` (since `K(X_2.., xs) = [L22, l21] [V_2..; V_1]`), and
//! `u` the same way; O(n ns) per change. A tracked prediction is then O(n) per point, no solve.

use std::ops::Range;
use std::sync::Mutex;

use faer::linalg::matmul::matmul;
use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
use faer::{Accum, Mat, MatRef, Par};

use super::factor;
use crate::error::{GpError, Result};
use crate::incremental::{IncrementalOptions, Window, WindowFactors, WindowPosterior};
use crate::kernel::{SeKernel, se_and_noise};
use crate::linalg::{check_inputs, check_tracked_range, col_mut, col_ref, dot};
use crate::types::{Hyperparameters, Predictive};

/// The tracked test set.
#[derive(Debug, Clone)]
struct Tracked {
    xs: Mat<f64>,
    /// `V^T` (ns x store size): column `off + i` is row `i` of `L^-1 K(X, xs)`; empty while not
    /// filled.
    vt: Mat<f64>,
}

/// The exact GP conditioned on a sliding window of at most `capacity` points, updated one
/// point at a time in O(n^2) (plus O(n ns) for a tracked test set; see
/// [`crate::incremental::IncrementalModel`]).
#[derive(Debug, Clone)]
pub struct IncrementalExact {
    hyp: Hyperparameters,
    kern: SeKernel,
    sn2: f64,
    d: usize,
    window: Window,
    /// Lower factor in `store[off..off + n, off..off + n]`, zeros above its diagonal; 0 x 0 while
    /// nothing is factored.
    store: Mat<f64>,
    off: usize,
    /// The jitter of the last refactorisation (kept by the updates).
    jitter: f64,
    /// `L^-1 (y - c)` at `u[off..off + n]`.
    u: Vec<f64>,
    /// The window's inputs at rows `off..off + n` (store size x d).
    xstore: Mat<f64>,
    tracked: Option<Tracked>,
    /// The last one-point prediction: its input, the factor's generation and offset and
    /// window length it was made at, and `L^-1 k(X, x)`.
    memo: Memo,
}

/// See [`IncrementalExact::memo`].
#[derive(Debug, Default)]
struct Memo(Mutex<Option<(Vec<f64>, (u64, usize, usize), Vec<f64>)>>);

impl Clone for Memo {
    fn clone(&self) -> Self {
        Self(Mutex::new(self.0.lock().ok().and_then(|g| g.clone())))
    }
}

impl IncrementalExact {
    /// An empty window of at most `capacity` points of dimension `d` for the exact GP at `hyp`
    /// (`hyp.points` is ignored). Predictions of an empty window are the prior.
    pub fn new(
        hyp: &Hyperparameters,
        d: usize,
        capacity: usize,
        opts: IncrementalOptions,
    ) -> Result<Self> {
        if capacity == 0 || d == 0 {
            return Err(GpError::InvalidInput(format!(
                "window capacity {capacity}, input dimension {d}: both must be > 0"
            )));
        }
        let (kern, sn2) = se_and_noise(hyp, d)?;
        Ok(Self {
            hyp: Hyperparameters {
                points: None,
                ..hyp.clone()
            },
            kern,
            sn2,
            d,
            window: Window::new(capacity, d, opts),
            store: Mat::zeros(0, 0),
            off: 0,
            jitter: 0.0,
            u: Vec::new(),
            xstore: Mat::zeros(0, 0),
            tracked: None,
            memo: Memo::default(),
        })
    }

    /// The window's inputs, oldest first (n x d).
    fn xw(&self) -> MatRef<'_, f64> {
        self.xstore.as_ref().subrows(self.off, self.window.len())
    }

    /// Where the factor is now: a memo made elsewhere is not for it.
    fn state(&self) -> (u64, usize, usize) {
        (self.window.generation(), self.off, self.window.len())
    }

    /// The active block of the factor.
    fn l(&self) -> MatRef<'_, f64> {
        let n = self.window.len();
        self.store.as_ref().submatrix(self.off, self.off, n, n)
    }

    fn prior(&self, ns: usize) -> Result<Predictive> {
        Predictive::checked(
            vec![self.hyp.mean; ns],
            vec![self.kern.sf2; ns],
            self.sn2,
            "incremental exact prior",
        )
    }

    /// Size of the factor store: the window plus room for `slack` drops before the block is
    /// moved back to the corner.
    fn store_size(&self) -> usize {
        let c = self.window.capacity();
        c + (c / 8).max(8)
    }

    /// Appends `(x, y)` to the factor (the window not yet): `false` if the new pivot is not
    /// safely positive (nothing changed then).
    fn append(&mut self, x: &[f64], y: f64) -> bool {
        let n = self.window.len();
        if self.off + n + 1 > self.store.nrows() {
            self.compact();
        }
        let o = self.off;
        let xm = MatRef::from_row_major_slice(x, 1, self.d);
        let memo = self.memo.0.lock().ok().and_then(|mut g| {
            g.take()
                .filter(|(mx, st, v)| mx == x && *st == self.state() && v.len() == n)
        });
        let l = match memo {
            Some((_, _, v)) => Mat::from_fn(n, 1, |i, _| v[i]),
            None => {
                let mut l = self.kern.cross(self.xw(), xm);
                solve_lower_triangular_in_place(self.l(), l.as_mut(), Par::Seq);
                l
            }
        };
        let lv = col_ref(l.as_ref(), 0);
        let d2 = self.kern.sf2 + self.sn2 + self.jitter - sq(lv);
        // Below this (or NaN) the pivot is mostly rounding: refactor instead.
        let scale = self.kern.sf2 + self.sn2;
        if d2.is_nan() || d2 <= self.window.options().downdate_tol * scale {
            return false;
        }
        let piv = d2.sqrt();
        for (j, &lj) in lv.iter().enumerate() {
            self.store[(o + n, o + j)] = lj;
            self.store[(o + j, o + n)] = 0.0;
        }
        self.store[(o + n, o + n)] = piv;
        for j in 0..self.d {
            self.xstore[(o + n, j)] = x[j];
        }
        let r = y - self.hyp.mean;
        self.u[o + n] = (r - dot(lv, &self.u[o..o + n])) / piv;
        if let Some(tr) = self.tracked.as_mut().filter(|t| t.vt.ncols() > 0) {
            // New row of V: (k(x, xs) - V^T l) / pivot.
            let ns = tr.xs.nrows();
            let mut row = self.kern.cross(tr.xs.as_ref(), xm.as_ref());
            matmul(
                row.as_mut(),
                Accum::Add,
                tr.vt.as_ref().subcols(o, n),
                l.as_ref(),
                -1.0,
                Par::Seq,
            );
            let dst = col_mut(tr.vt.as_mut(), o + n);
            for (t, s) in dst.iter_mut().zip(col_ref(row.as_ref(), 0)).take(ns) {
                *t = s / piv;
            }
        }
        self.window.count_updates(1);
        true
    }

    /// Drops the oldest point: the trailing block takes the rank-one update by its column
    /// below the pivot, by Givens rotations applied to `V` and `u` too. Needs a factored
    /// window of at least two points.
    fn drop_oldest(&mut self) {
        let n = self.window.len();
        let o = self.off;
        let mut v: Vec<f64> = (1..n).map(|i| self.store[(o + i, o)]).collect();
        let mut ue = self.u[o];
        let mut tracked = self.tracked.as_mut().filter(|t| t.vt.ncols() > 0);
        let mut ve: Vec<f64> = tracked
            .as_ref()
            .map(|t| col_ref(t.vt.as_ref(), o).to_vec())
            .unwrap_or_default();
        for k in 0..n - 1 {
            let kk = o + 1 + k;
            let lkk = self.store[(kk, kk)];
            let r = lkk.hypot(v[k]);
            let (c, s) = (lkk / r, v[k] / r);
            self.store[(kk, kk)] = r;
            let col = &mut col_mut(self.store.as_mut(), kk)[kk + 1..o + n];
            rotate(col, &mut v[k + 1..], c, s);
            let a = self.u[kk];
            self.u[kk] = c * a + s * ue;
            ue = c * ue - s * a;
            if let Some(tr) = tracked.as_mut() {
                for (t, e) in col_mut(tr.vt.as_mut(), kk).iter_mut().zip(&mut ve) {
                    let (a, b) = (*t, *e);
                    *t = c * a + s * b;
                    *e = c * b - s * a;
                }
            }
        }
        // The dropped point's row and column leave the block.
        for i in 0..n {
            self.store[(o + i, o)] = 0.0;
        }
        self.off += 1;
        self.window.pop_front();
        self.window.count_updates(1);
    }

    /// Moves the active block back to the store's corner (columns in increasing order: a
    /// destination column is never a source column still to be read).
    fn compact(&mut self) {
        let (n, o) = (self.window.len(), self.off);
        if o == 0 {
            return;
        }
        for j in 0..n {
            for i in 0..n {
                self.store[(i, j)] = self.store[(o + i, o + j)];
            }
        }
        for j in n..self.store.ncols() {
            col_mut(self.store.as_mut(), j).fill(0.0);
        }
        for j in 0..n {
            for i in n..self.store.nrows() {
                self.store[(i, j)] = 0.0;
            }
        }
        self.u.copy_within(o..o + n, 0);
        for j in 0..self.d {
            col_mut(self.xstore.as_mut(), j).copy_within(o..o + n, 0);
        }
        if let Some(tr) = self.tracked.as_mut().filter(|t| t.vt.ncols() > 0) {
            for j in 0..n {
                let src = col_ref(tr.vt.as_ref(), o + j).to_vec();
                col_mut(tr.vt.as_mut(), j).copy_from_slice(&src);
            }
        }
        self.off = 0;
    }

    /// `V^T` of the tracked set from scratch: O(n^2 ns).
    fn fill_tracked(&self, tr: &mut Tracked) {
        let n = self.window.len();
        let mut v = self.kern.cross(self.xw(), tr.xs.as_ref());
        solve_lower_triangular_in_place(self.l(), v.as_mut(), Par::Seq);
        let mut vt = Mat::zeros(tr.xs.nrows(), self.store.nrows());
        vt.as_mut()
            .subcols_mut(self.off, n)
            .copy_from(v.transpose());
        tr.vt = vt;
    }
}

impl WindowPosterior for IncrementalExact {
    /// Without points.
    fn hyperparameters(&self) -> &Hyperparameters {
        &self.hyp
    }

    /// O(capacity^2 + capacity ns).
    fn memory_bytes(&self) -> usize {
        let f = std::mem::size_of::<f64>();
        let points =
            self.window.len() * ((self.d + 1) * f + std::mem::size_of::<(Vec<f64>, f64)>());
        let s = self.store.nrows();
        let tracked = self.tracked.as_ref().map_or(0, |t| {
            (t.xs.nrows() * self.d + t.vt.nrows() * t.vt.ncols()) * f
        });
        points + (s * s + self.u.len()) * f + tracked
    }

    /// O(n^2 ns).
    fn predict(&self, xs: MatRef<'_, f64>) -> Result<Predictive> {
        check_inputs(xs, self.d, "test inputs")?;
        let ns = xs.nrows();
        if !self.factored() {
            return self.prior(ns);
        }
        let n = self.window.len();
        let mut v = self.kern.cross(self.xw(), xs);
        solve_lower_triangular_in_place(self.l(), v.as_mut(), Par::Seq);
        if ns == 1
            && let Ok(mut g) = self.memo.0.lock()
        {
            let x = (0..self.d).map(|j| xs[(0, j)]).collect();
            *g = Some((x, self.state(), col_ref(v.as_ref(), 0).to_vec()));
        }
        let u = &self.u[self.off..self.off + n];
        let (mut mean, mut var) = (Vec::with_capacity(ns), Vec::with_capacity(ns));
        for j in 0..ns {
            let c = col_ref(v.as_ref(), j);
            mean.push(self.hyp.mean + dot(c, u));
            var.push((self.kern.sf2 - sq(c)).max(0.0));
        }
        Predictive::checked(mean, var, self.sn2, "incremental exact prediction")
    }

    /// Afterwards O(n |range|) per prediction after an O(n ns) update per change.
    fn track(&mut self, xs: MatRef<'_, f64>) -> Result<()> {
        check_inputs(xs, self.d, "test inputs")?;
        let mut tr = Tracked {
            xs: xs.to_owned(),
            vt: Mat::zeros(0, 0),
        };
        if self.factored() {
            self.fill_tracked(&mut tr);
        }
        self.tracked = Some(tr);
        Ok(())
    }

    fn tracked_inputs(&self) -> Option<MatRef<'_, f64>> {
        self.tracked.as_ref().map(|t| t.xs.as_ref())
    }

    /// O(n |range|).
    fn predict_tracked(&self, range: Range<usize>) -> Result<Predictive> {
        let tr = self
            .tracked
            .as_ref()
            .ok_or_else(|| GpError::InvalidInput("no tracked test set".into()))?;
        check_tracked_range(&range, tr.xs.nrows())?;
        if !self.factored() {
            return self.prior(range.len());
        }
        let n = self.window.len();
        let mut mean = vec![0.0; range.len()];
        let mut q = vec![0.0; range.len()];
        for i in 0..n {
            let col = &col_ref(tr.vt.as_ref(), self.off + i)[range.clone()];
            let ui = self.u[self.off + i];
            for ((m, qq), v) in mean.iter_mut().zip(q.iter_mut()).zip(col) {
                *m += v * ui;
                *qq += v * v;
            }
        }
        let mean = mean.into_iter().map(|m| self.hyp.mean + m).collect();
        let var = q
            .into_iter()
            .map(|q| (self.kern.sf2 - q).max(0.0))
            .collect();
        Predictive::checked(mean, var, self.sn2, "incremental exact prediction")
    }

    fn untrack(&mut self) {
        self.tracked = None;
    }
}

impl WindowFactors for IncrementalExact {
    type Extra = ();

    fn window_state(&self) -> &Window {
        &self.window
    }

    fn window_state_mut(&mut self) -> &mut Window {
        &mut self.window
    }

    /// `inducing` is ignored.
    fn at(&self, hyp: &Hyperparameters, _inducing: Option<MatRef<'_, f64>>) -> Result<Self> {
        Self::new(hyp, self.d, self.window.capacity(), self.window.options())
    }

    fn factored(&self) -> bool {
        self.store.nrows() > 0 && !self.window.is_empty()
    }

    /// With the exact GP's own factorisation (the fresh conditioning's code path, its jitter
    /// included); refills the tracked set.
    fn condition(&mut self) -> Result<()> {
        let (x, y) = self.window.points();
        let f = factor(x.as_ref(), &y, &self.hyp)?;
        let n = y.len();
        let s = self.store_size();
        if self.store.nrows() != s {
            self.store = Mat::zeros(s, s);
        } else {
            self.store.fill(0.0);
        }
        self.store
            .as_mut()
            .submatrix_mut(0, 0, n, n)
            .copy_from(&f.l);
        if self.xstore.nrows() != s {
            self.xstore = Mat::zeros(s, self.d);
        }
        self.xstore.as_mut().subrows_mut(0, n).copy_from(&x);
        self.off = 0;
        self.jitter = f.jitter;
        let mut u = Mat::from_fn(n, 1, |i, _| y[i] - self.hyp.mean);
        solve_lower_triangular_in_place(f.l.as_ref(), u.as_mut(), Par::Seq);
        self.u = vec![0.0; s];
        self.u[..n].copy_from_slice(col_ref(u.as_ref(), 0));
        if let Some(mut tr) = self.tracked.take() {
            self.fill_tracked(&mut tr);
            self.tracked = Some(tr);
        }
        Ok(())
    }

    fn unfactor(&mut self) {
        self.store = Mat::zeros(0, 0);
        self.u.clear();
        self.off = 0;
        if let Some(tr) = self.tracked.as_mut() {
            tr.vt = Mat::zeros(0, 0);
        }
    }

    /// The factor grows by a row; over capacity the oldest leaves by Givens rotations.
    fn push_update(&mut self, x: &[f64], y: f64) -> bool {
        let appended = self.append(x, y);
        self.window.push(x, y);
        if appended && self.window.len() > self.window.capacity() {
            self.drop_oldest();
        }
        appended
    }

    /// Never fails (a rank-one update keeps definiteness); the last point leaves an empty
    /// window, unfactored.
    fn pop_update(&mut self) -> bool {
        if self.window.len() == 1 {
            self.window.pop_front();
            self.window.start_refactor();
            self.unfactor();
        } else {
            self.drop_oldest();
        }
        true
    }
}

/// `[col, v] <- [c col + s v, c v - s col]` elementwise: the drop's rotation of one column.
fn rotate(col: &mut [f64], v: &mut [f64], c: f64, s: f64) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU supports the features `rotate_avx2` is compiled for.
        return unsafe { rotate_avx2(col, v, c, s) };
    }
    rotate_body(col, v, c, s)
}

/// [`rotate`] compiled for AVX2 (no FMA contraction happens implicitly).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn rotate_avx2(col: &mut [f64], v: &mut [f64], c: f64, s: f64) {
    rotate_body(col, v, c, s)
}

#[inline(always)]
fn rotate_body(col: &mut [f64], v: &mut [f64], c: f64, s: f64) {
    for (li, vi) in col.iter_mut().zip(v.iter_mut()) {
        let (a, b) = (*li, *vi);
        *li = c * a + s * b;
        *vi = c * b - s * a;
    }
}

fn sq(a: &[f64]) -> f64 {
    a.iter().map(|t| t * t).sum()
}
