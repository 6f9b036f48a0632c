//! An incremental SSGPR posterior over a sliding window of points, at fixed hyperparameters
//! (spectral points, length-scales, sf^2, sn^2, mean): SSGPR's pixel path.
//!
//! At fixed hyperparameters SSGPR is Bayesian linear regression on the 2m features
//! `phi(x) = [cos(W x); sin(W x)]`: with `lambda = m sn^2 / sf^2`,
//! `A = sum_i phi_i phi_i^T + lambda I = L L^T` and `b = sum_i phi_i (y_i - mean)`, exactly as
//! [`super::SsgprPosterior`] (the one fresh-conditioning code path, used for every refactor).
//! Adding or dropping a point is a rank-one update or downdate of `L` by `phi_i` (faer's
//! `rank_r_update_clobber`, O(m^2)) and an O(m) change of `b`; a pixel in with the oldest out is
//! one rank-two change, in one pass over `L` that also keeps `s = L^-1 b`
//! ([`crate::cholupdate`]). Predictions are `mean + (L^-1 phi*)^T s` and `sn^2 |L^-1 phi*|^2`.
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

use std::ops::Range;

use faer::linalg::matmul::matmul;
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::{Accum, Mat, MatRef, Par};

use super::evidence::Core;
use super::features::{features, frequencies, unpack};
use crate::cholupdate::{TrackedChange, rank_change};
use crate::error::{GpError, Result};
use crate::incremental::{IncrementalOptions, Window, WindowFactors, WindowPosterior};
use crate::linalg::{check_inputs, check_tracked_range, col_mut, col_ref, dot};
use crate::types::{Hyperparameters, Predictive};

/// The factor of the current window (absent while the window is empty).
#[derive(Debug, Clone)]
struct Factor {
    /// Lower Cholesky factor of `A` (2m x 2m).
    l: Mat<f64>,
    /// `Phi^T (y - mean)`.
    b: Vec<f64>,
    /// `L^-1 b`, moved by every rank change.
    s: Vec<f64>,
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
/// time in O(m^2) (see [`crate::incremental::IncrementalModel`]).
#[derive(Debug, Clone)]
pub struct IncrementalSsgpr {
    hyp: Hyperparameters,
    /// Angular frequencies `W = s ./ ell` (m x d).
    w: Mat<f64>,
    sf2: f64,
    sn2: f64,
    lambda: f64,
    window: Window,
    factor: Option<Factor>,
    tracked: Option<Tracked>,
    /// The columns of a rank change (2m x 2).
    cols: Mat<f64>,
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
            window: Window::new(capacity, d, opts),
            factor: None,
            tracked: None,
            cols: Mat::zeros(2 * m, 2),
        })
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

    /// The features of window point `i` into column `c` of the change's columns.
    fn phi_into(&mut self, i: usize, c: usize) {
        let x = &self.window[i].x;
        let p = features(MatRef::from_row_major_slice(x, 1, x.len()), self.w.as_ref());
        for (k, o) in col_mut(self.cols.as_mut(), c).iter_mut().enumerate() {
            *o = p[(0, k)];
        }
    }

    /// `L L^T += sum_c sign_c phi_c phi_c^T` and `b += sum_c sign_c phi_c r_c` for the window
    /// points `changes` (one, or an add then a drop), in one pass over `L` that moves `s` too,
    /// with the tracked set and `beta` by Woodbury. `false` if the result would not be positive definite
    /// (the caller refactors; `L` may then be clobbered).
    fn rank_change(&mut self, changes: &[(usize, f64)]) -> bool {
        let r = changes.len();
        debug_assert!((1..=2).contains(&r));
        let (mut rho, mut sign) = ([0.0; 2], [0.0; 2]);
        for (c, &(i, sg)) in changes.iter().enumerate() {
            self.phi_into(i, c);
            rho[c] = self.window[i].y - self.hyp.mean;
            sign[c] = sg;
        }
        let sqrt_lambda = self.lambda.sqrt();
        let tol = self.window.options().downdate_tol;
        let f = self.factor.as_mut().expect("rank_change needs a factor");
        let mm = f.l.nrows();
        // b moves before the sweep clobbers the columns (a failed change refactors it anyway).
        for c in 0..r {
            let coef = sign[c] * rho[c];
            for (bk, pk) in f.b.iter_mut().zip(col_ref(self.cols.as_ref(), c)) {
                *bk += pk * coef;
            }
        }
        let w = self.cols.as_mut().subcols_mut(0, r);
        let tracked = match (self.tracked.as_mut(), f.beta.as_mut()) {
            (Some(tr), Some(beta)) => Some(TrackedChange {
                weights: beta,
                t: tr.phi.as_ref(),
                q: &mut tr.q,
                mean: &mut tr.m,
            }),
            _ => None,
        };
        if !rank_change(
            f.l.as_mut(),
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
        let floor = sqrt_lambda * (1.0 - 1e-8);
        if (0..mm).any(|k| f.l[(k, k)].is_nan() || f.l[(k, k)] < floor) {
            return false;
        }
        self.window.count_updates(r);
        true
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

impl WindowPosterior for IncrementalSsgpr {
    fn hyperparameters(&self) -> &Hyperparameters {
        &self.hyp
    }

    /// O(capacity d + m^2 + m ns) (a point's features are recomputed when it leaves, not
    /// stored).
    fn memory_bytes(&self) -> usize {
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

    /// O(m^2 ns).
    fn predict(&self, xs: MatRef<'_, f64>) -> Result<Predictive> {
        check_inputs(xs, self.w.ncols(), "test inputs")?;
        let ns = xs.nrows();
        let Some(f) = self.factor.as_ref() else {
            return self.prior(ns);
        };
        // phi*, then L^-1 phi*; the mean is (L^-1 phi*)^T s, s = L^-1 b kept current.
        let mut t = features(xs, self.w.as_ref()).transpose().to_owned();
        solve_lower_triangular_in_place(f.l.as_ref(), t.as_mut(), Par::Seq);
        let s = &f.s;
        let (mut mean, mut var) = (Vec::with_capacity(ns), Vec::with_capacity(ns));
        for j in 0..ns {
            let u = col_ref(t.as_ref(), j);
            mean.push(self.hyp.mean + dot(u, s));
            var.push((self.sn2 * sq(u)).max(0.0));
        }
        Predictive::checked(mean, var, self.sn2, "incremental SSGPR prediction")
    }

    /// Afterwards O(|range|) per prediction after an O(m^2 + m ns) update per change.
    fn track(&mut self, xs: MatRef<'_, f64>) -> Result<()> {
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

    fn tracked_inputs(&self) -> Option<MatRef<'_, f64>> {
        self.tracked.as_ref().map(|t| t.xs.as_ref())
    }

    /// O(|range|).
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
        let var = tr.q[range]
            .iter()
            .map(|q| (self.sn2 * q).max(0.0))
            .collect();
        Predictive::checked(mean, var, self.sn2, "incremental SSGPR prediction")
    }

    fn untrack(&mut self) {
        self.tracked = None;
        if let Some(f) = self.factor.as_mut() {
            f.beta = None;
        }
    }
}

impl WindowFactors for IncrementalSsgpr {
    type Extra = ();

    fn window_state(&self) -> &Window {
        &self.window
    }

    fn window_state_mut(&mut self) -> &mut Window {
        &mut self.window
    }

    /// The spectral points are `hyp.points` (`inducing` is ignored).
    fn at(&self, hyp: &Hyperparameters, _inducing: Option<MatRef<'_, f64>>) -> Result<Self> {
        Self::new(hyp, self.window.capacity(), self.window.options())
    }

    fn factored(&self) -> bool {
        self.factor.is_some()
    }

    /// With SSGPR's own factorisation (the fresh-conditioning code path); refreshes the tracked
    /// set.
    fn condition(&mut self) -> Result<()> {
        let (x, y) = self.window.points();
        let core = Core::new(x.as_ref(), &y, &self.hyp)?;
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
        let mut s = b.clone();
        solve_lower_triangular_in_place(core.l.as_ref(), s.as_mut(), Par::Seq);
        let mut f = Factor {
            l: core.l,
            b: col_ref(b.as_ref(), 0).to_vec(),
            s: col_ref(s.as_ref(), 0).to_vec(),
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

    fn unfactor(&mut self) {
        self.factor = None;
        if let Some(tr) = self.tracked.as_mut() {
            *tr = Tracked::unfilled(tr.xs.clone());
        }
    }

    /// In with the oldest out: one rank-two change.
    fn push_update(&mut self, x: &[f64], y: f64) -> bool {
        self.window.push(x, y);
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
