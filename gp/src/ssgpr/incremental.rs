//! An incremental SSGPR posterior over a sliding window of points, at fixed hyperparameters
//! (spectral points, length-scales, sf^2, sn^2, mean): SSGPR's pixel path.
//!
//! At fixed hyperparameters SSGPR is Bayesian linear regression on the 2m features
//! `phi(x) = [cos(W x); sin(W x)]`: with `lambda = m sn^2 / sf^2`,
//! `A = sum_i phi_i phi_i^T + lambda I = L L^T` and `b = sum_i phi_i (y_i - mean)`, exactly as
//! [`super::SsgprPosterior`] (the one fresh-conditioning code path, used for every refactor).
//! Adding or dropping a point is a rank-one update or downdate of `L` by `phi_i` (faer's
//! `rank_r_update_clobber`, O(m^2)) and an O(m) change of `b`; a pixel in with the oldest out is
//! one rank-two change. Predictions are `mean + (L^-1 phi*)^T (L^-1 b)` and
//! `sn^2 |L^-1 phi*|^2`.
//!
//! A downdate that would lose positive definiteness (`1 - phi^T A^-1 phi <= tol`; in exact
//! arithmetic `A - phi phi^T >= lambda I`), a failed faer update or a pivot below
//! `sqrt(lambda)` (every Schur complement of `A >= lambda I` is at least lambda) refactors from
//! the window; so do [`IncrementalOptions::max_updates`] rank-one changes (rounding accumulates)
//! and new hyperparameters.
//!
//! A *tracked* test set (the rest of a scan line and the next line) keeps its features `Phi_s`,
//! `q_j = phi_j^T A^-1 phi_j` and the means `phi_j^T A^-1 b` current by Woodbury at
//! O(m^2 + m ns) per change, so its predictions cost no solve per pixel.

use std::collections::VecDeque;

use faer::linalg::matmul::matmul;
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::{Accum, Mat, MatRef, Par};

use super::{Core, features, frequencies, unpack};
use crate::error::{GpError, Result};
use crate::linalg::{
    TrackedChange, check_data, check_inputs, check_point, check_tracked_range, col_mut, col_ref,
    dot, rank_change,
};
use crate::types::{Hyperparameters, IncrementalOptions, Predictive, RefactorCounts};

/// The factor of the current window (absent while the window is empty).
#[derive(Debug, Clone)]
struct Factor {
    /// Lower Cholesky factor of `A` (2m x 2m).
    l: Mat<f64>,
    /// `Phi^T (y - mean)`.
    b: Vec<f64>,
    /// `A^-1 b`, kept while a test set is tracked (its means are `mean + phi_j^T beta`).
    beta: Option<Vec<f64>>,
}

/// The tracked test set.
#[derive(Debug, Clone)]
struct Tracked {
    xs: Mat<f64>,
    /// `Phi_s^T` (2m x ns): one column of features per test point.
    phi: Mat<f64>,
    /// `phi_j^T A^-1 phi_j` (the latent variance over sn^2).
    q: Vec<f64>,
    /// `phi_j^T A^-1 b` (the mean less the constant).
    m: Vec<f64>,
}

/// SSGPR conditioned on a sliding window of at most `capacity` points, updated one point at a
/// time in O(m^2).
#[derive(Debug, Clone)]
pub struct IncrementalSsgpr {
    hyp: Hyperparameters,
    /// Angular frequencies `W = s ./ ell` (m x d).
    w: Mat<f64>,
    sf2: f64,
    sn2: f64,
    lambda: f64,
    capacity: usize,
    opts: IncrementalOptions,
    window: VecDeque<(Vec<f64>, f64)>,
    factor: Option<Factor>,
    tracked: Option<Tracked>,
    updates: usize,
    generation: u64,
    counts: RefactorCounts,
}

impl IncrementalSsgpr {
    /// An empty window of at most `capacity` points for the model `hyp` (its `points` are the
    /// spectral points, m x d). Predictions of an empty window are the prior.
    pub fn new(hyp: &Hyperparameters, capacity: usize, opts: IncrementalOptions) -> Result<Self> {
        let d = hyp
            .points
            .as_ref()
            .map(|p| p.ncols())
            .ok_or_else(|| GpError::InvalidInput("SSGPR needs spectral points".into()))?;
        if capacity == 0 {
            return Err(GpError::InvalidInput("window capacity is 0".into()));
        }
        if d == 0 {
            return Err(GpError::InvalidInput(
                "spectral points have 0 columns".into(),
            ));
        }
        let (ell, sf2, sn2, s) = unpack(hyp, d)?;
        let m = s.nrows();
        let w = frequencies(s, &ell);
        let lambda = m as f64 * sn2 / sf2;
        if !(lambda.is_finite() && lambda > 0.0) {
            return Err(GpError::NonFinite("SSGPR lambda = m sn^2 / sf^2"));
        }
        Ok(Self {
            hyp: hyp.clone(),
            w,
            sf2,
            sn2,
            lambda,
            capacity,
            opts,
            window: VecDeque::with_capacity(capacity + 1),
            factor: None,
            tracked: None,
            updates: 0,
            generation: 0,
            counts: RefactorCounts::default(),
        })
    }

    /// Points in the window.
    pub fn len(&self) -> usize {
        self.window.len()
    }

    /// Whether the window is empty.
    pub fn is_empty(&self) -> bool {
        self.window.is_empty()
    }

    /// The most points the window holds.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// The hyperparameters in use.
    pub fn hyperparameters(&self) -> &Hyperparameters {
        &self.hyp
    }

    /// Rank-one changes since the last refactorisation.
    pub fn updates_since_refactor(&self) -> usize {
        self.updates
    }

    /// Refactorisations so far, by cause.
    pub fn refactors(&self) -> RefactorCounts {
        self.counts
    }

    /// Increments on every refactorisation.
    pub fn generation(&self) -> u64 {
        self.generation
    }

    /// The window's points (oldest first) as `(x, y)`: what a fresh conditioning would use.
    pub fn window(&self) -> (Mat<f64>, Vec<f64>) {
        let d = self.w.ncols();
        let x = Mat::from_fn(self.window.len(), d, |i, j| self.window[i].0[j]);
        (x, self.window.iter().map(|p| p.1).collect())
    }

    /// Bytes held by the window, the factor and the tracked set: O(capacity d + m^2 + m ns)
    /// (a point's features are recomputed when it leaves, not stored).
    pub fn memory_bytes(&self) -> usize {
        let (m, d) = (self.w.nrows(), self.w.ncols());
        let f = std::mem::size_of::<f64>();
        let points = self.window.len() * ((d + 1) * f + std::mem::size_of::<(Vec<f64>, f64)>());
        let factor = self.factor.as_ref().map_or(0, |_| (4 * m * m + 4 * m) * f);
        let tracked = self
            .tracked
            .as_ref()
            .map_or(0, |t| t.xs.nrows() * (d + 2 * m + 2) * f);
        points + factor + tracked + m * d * f
    }

    /// New hyperparameters after a fit: the window is conditioned afresh on them. On error
    /// nothing changes.
    pub fn set_hyperparameters(&mut self, hyp: &Hyperparameters) -> Result<()> {
        let mut next = Self::new(hyp, self.capacity, self.opts)?;
        next.window = self.window.clone();
        next.tracked = self
            .tracked
            .as_ref()
            .map(|t| Tracked::unfilled(t.xs.clone()));
        next.generation = self.generation;
        next.counts = self.counts;
        next.rebuild()?;
        next.counts.requested += 1;
        *self = next;
        Ok(())
    }

    /// Replaces the window by the last `capacity` rows of `(x, y)` and conditions it afresh. On
    /// error the window is empty.
    pub fn reset_window(&mut self, x: MatRef<'_, f64>, y: &[f64]) -> Result<()> {
        let d = self.w.ncols();
        check_data(x, y, d)?;
        let skip = y.len().saturating_sub(self.capacity);
        self.window = (skip..y.len())
            .map(|i| ((0..d).map(|j| x[(i, j)]).collect(), y[i]))
            .collect();
        let r = self.rebuild();
        if r.is_err() {
            self.window.clear();
            self.factor = None;
        }
        self.counts.requested += 1;
        r
    }

    /// Conditions the window afresh (same hyperparameters).
    pub fn refactor(&mut self) -> Result<()> {
        self.rebuild()?;
        self.counts.requested += 1;
        Ok(())
    }

    /// Adds `(x, y)` and, if the window is then over capacity, drops its oldest point. Refuses a
    /// non-finite value or a wrong dimension without changing anything.
    pub fn push(&mut self, x: &[f64], y: f64) -> Result<()> {
        check_point(x, y, self.w.ncols())?;
        self.window.push_back((x.to_vec(), y));
        if self.factor.is_none() {
            self.trim();
            return self.rebuild();
        }
        let last = self.window.len() - 1;
        let ok = if self.window.len() > self.capacity {
            self.rank_change(&[(last, 1.0), (0, -1.0)])
        } else {
            self.rank_change(&[(last, 1.0)])
        };
        self.trim();
        if !ok {
            self.counts.fallback += 1;
            return self.rebuild();
        }
        if self.updates >= self.opts.max_updates {
            self.counts.stability += 1;
            return self.rebuild();
        }
        Ok(())
    }

    /// Drops the oldest point (no-op on an empty window).
    pub fn pop_oldest(&mut self) -> Result<()> {
        if self.window.is_empty() {
            return Ok(());
        }
        if self.factor.is_none() || !self.rank_change(&[(0, -1.0)]) {
            self.window.pop_front();
            if self.factor.is_some() {
                self.counts.fallback += 1;
            }
            return self.rebuild();
        }
        self.window.pop_front();
        Ok(())
    }

    /// Mean and latent variance at `xs` (ns x d) from the current factor: O(m^2 ns).
    pub fn predict(&self, xs: MatRef<'_, f64>) -> Result<Predictive> {
        check_inputs(xs, self.w.ncols(), "test inputs")?;
        let ns = xs.nrows();
        let Some(f) = self.factor.as_ref() else {
            return self.prior(ns);
        };
        // Columns 0..ns: phi*, then L^-1 phi*; column ns: b, then L^-1 b (one solve).
        let mm = 2 * self.w.nrows();
        let mut t = Mat::zeros(mm, ns + 1);
        t.as_mut()
            .subcols_mut(0, ns)
            .copy_from(features(xs, self.w.as_ref()).transpose());
        col_mut(t.as_mut(), ns).copy_from_slice(&f.b);
        solve_lower_triangular_in_place(f.l.as_ref(), t.as_mut(), Par::Seq);
        let s = col_ref(t.as_ref(), ns);
        let (mut mean, mut var) = (Vec::with_capacity(ns), Vec::with_capacity(ns));
        for j in 0..ns {
            let u = col_ref(t.as_ref(), j);
            mean.push(self.hyp.mean + dot(u, s));
            var.push((self.sn2 * sq(u)).max(0.0));
        }
        Predictive::checked(mean, var, self.sn2, "incremental SSGPR prediction")
    }

    /// Tracks `xs` (ns x d): [`Self::predict_tracked`] then answers for any range of its rows
    /// in O(|range|) after an O(m^2 + m ns) update per change. Replaces the previous set.
    pub fn track(&mut self, xs: MatRef<'_, f64>) -> Result<()> {
        check_inputs(xs, self.w.ncols(), "test inputs")?;
        let mut tracked = Tracked::unfilled(xs.to_owned());
        if let Some(mut f) = self.factor.take() {
            if f.beta.is_none() {
                f.beta = Some(beta_of(&f));
            }
            self.fill_tracked(&f, &mut tracked);
            self.factor = Some(f);
        }
        self.tracked = Some(tracked);
        Ok(())
    }

    /// The tracked test inputs, if any.
    pub fn tracked_inputs(&self) -> Option<MatRef<'_, f64>> {
        self.tracked.as_ref().map(|t| t.xs.as_ref())
    }

    /// Mean and latent variance at rows `range` of the tracked set: O(|range|).
    pub fn predict_tracked(&self, range: std::ops::Range<usize>) -> Result<Predictive> {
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
        let var = tr.q[range]
            .iter()
            .map(|q| (self.sn2 * q).max(0.0))
            .collect();
        Predictive::checked(mean, var, self.sn2, "incremental SSGPR prediction")
    }

    /// Takes over `old`'s refactorisation counts and generation, plus one requested
    /// refactorisation (this model was conditioned afresh in its place).
    pub fn carry_counts(&mut self, old: &Self) {
        self.counts = old.counts;
        self.counts.requested += 1;
        self.generation = old.generation + 1;
    }

    /// Stops tracking (a set no one asks for is not updated on the way to the next `track`).
    pub fn untrack(&mut self) {
        self.tracked = None;
        if let Some(f) = self.factor.as_mut() {
            f.beta = None;
        }
    }

    /// The prior: mean `c`, latent variance `sn^2 |phi|^2 / lambda = sf^2`.
    fn prior(&self, ns: usize) -> Result<Predictive> {
        Predictive::checked(
            vec![self.hyp.mean; ns],
            vec![self.sf2; ns],
            self.sn2,
            "incremental SSGPR prior",
        )
    }

    fn trim(&mut self) {
        while self.window.len() > self.capacity {
            self.window.pop_front();
        }
    }

    /// The features of window point `i` (2m).
    fn phi(&self, i: usize) -> Vec<f64> {
        let x = &self.window[i].0;
        let xm = Mat::from_fn(1, x.len(), |_, j| x[j]);
        let p = features(xm.as_ref(), self.w.as_ref());
        (0..p.ncols()).map(|k| p[(0, k)]).collect()
    }

    /// `L L^T += sum_c sign_c phi_c phi_c^T` and `b += sum_c sign_c phi_c r_c` for the window
    /// points `changes` (one, or an add then a drop), in one pass of faer's update, with the
    /// tracked set and `beta` by Woodbury. `false` if the result would not be positive definite
    /// (the caller refactors; `L` may then be clobbered).
    fn rank_change(&mut self, changes: &[(usize, f64)]) -> bool {
        let r = changes.len();
        debug_assert!((1..=2).contains(&r));
        let phis: Vec<Vec<f64>> = changes.iter().map(|&(i, _)| self.phi(i)).collect();
        let rho: Vec<f64> = changes
            .iter()
            .map(|&(i, _)| self.window[i].1 - self.hyp.mean)
            .collect();
        let sign: Vec<f64> = changes.iter().map(|c| c.1).collect();
        let sqrt_lambda = self.lambda.sqrt();
        let tol = self.opts.downdate_tol;
        let f = self.factor.as_mut().expect("rank_change needs a factor");
        let mm = f.l.nrows();
        let w = Mat::from_fn(mm, r, |k, c| phis[c][k]);
        let tracked = match (self.tracked.as_mut(), f.beta.as_mut()) {
            (Some(tr), Some(beta)) => Some(TrackedChange {
                weights: beta,
                t: tr.phi.as_ref(),
                q: &mut tr.q,
                mean: &mut tr.m,
            }),
            _ => None,
        };
        if !rank_change(f.l.as_mut(), w, &sign, &rho, tol, tracked) {
            return false;
        }
        // `is_nan` too: a NaN pivot fails every comparison.
        let floor = sqrt_lambda * (1.0 - 1e-8);
        if (0..mm).any(|k| f.l[(k, k)].is_nan() || f.l[(k, k)] < floor) {
            return false;
        }
        for c in 0..r {
            let coef = sign[c] * rho[c];
            for (bk, pk) in f.b.iter_mut().zip(&phis[c]) {
                *bk += pk * coef;
            }
        }
        self.updates += r;
        true
    }

    /// Conditions the window afresh with SSGPR's own factorisation (the fresh-conditioning code
    /// path) and refreshes the tracked set. On error the window stays and the factor is dropped
    /// (predictions fall back to the prior until the next successful rebuild).
    fn rebuild(&mut self) -> Result<()> {
        self.generation += 1;
        self.updates = 0;
        if self.window.is_empty() {
            self.factor = None;
            if let Some(tr) = self.tracked.as_mut() {
                *tr = Tracked::unfilled(tr.xs.clone());
            }
            return Ok(());
        }
        let (x, y) = self.window();
        let core = match Core::new(x.as_ref(), &y, &self.hyp) {
            Ok(c) => c,
            Err(e) => {
                self.factor = None;
                return Err(e);
            }
        };
        let n = y.len();
        let rm = Mat::from_fn(n, 1, |i, _| core.r[i]);
        let mut b = Mat::<f64>::zeros(core.l.nrows(), 1);
        matmul(
            b.as_mut(),
            Accum::Replace,
            core.phi.transpose(),
            rm.as_ref(),
            1.0,
            Par::Seq,
        );
        let mut f = Factor {
            l: core.l,
            b: col_ref(b.as_ref(), 0).to_vec(),
            beta: None,
        };
        if let Some(mut tr) = self.tracked.take() {
            f.beta = Some(core.beta);
            self.fill_tracked(&f, &mut tr);
            self.tracked = Some(tr);
        }
        self.factor = Some(f);
        Ok(())
    }

    /// Features, `q` and the means of the tracked set from scratch: O(m^2 ns).
    fn fill_tracked(&self, f: &Factor, tr: &mut Tracked) {
        let ns = tr.xs.nrows();
        let phi = features(tr.xs.as_ref(), self.w.as_ref())
            .transpose()
            .to_owned();
        let mut u = phi.clone();
        solve_lower_triangular_in_place(f.l.as_ref(), u.as_mut(), Par::Seq);
        tr.q = (0..ns).map(|j| sq(col_ref(u.as_ref(), j))).collect();
        let beta = f.beta.as_deref().expect("beta while tracking");
        tr.m = (0..ns)
            .map(|j| dot(col_ref(phi.as_ref(), j), beta))
            .collect();
        tr.phi = phi;
    }
}

impl Tracked {
    fn unfilled(xs: Mat<f64>) -> Self {
        Self {
            xs,
            phi: Mat::zeros(0, 0),
            q: Vec::new(),
            m: Vec::new(),
        }
    }
}

/// `A^-1 b` from the factor: two triangular solves.
fn beta_of(f: &Factor) -> Vec<f64> {
    let mut a = Mat::from_fn(f.b.len(), 1, |i, _| f.b[i]);
    solve_lower_triangular_in_place(f.l.as_ref(), a.as_mut(), Par::Seq);
    solve_upper_triangular_in_place(f.l.transpose(), a.as_mut(), Par::Seq);
    col_ref(a.as_ref(), 0).to_vec()
}

fn sq(a: &[f64]) -> f64 {
    a.iter().map(|t| t * t).sum()
}
