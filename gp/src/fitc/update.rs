//! Reusing a FITC factorisation for the next window of a scan: when the active window slides by
//! a line at unchanged hyperparameters and the inducing inputs slide with it, the problem is the
//! old one moved rigidly, and a stationary kernel cannot tell the two apart. Only the O(n m)
//! solve for the new targets remains.

use std::sync::Arc;

use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::{Mat, MatRef, Par};

use super::posterior::{FitcPosterior, rigid_shift};
use crate::linalg::{LN_2PI, col_mut, col_ref};
use crate::types::{Hyperparameters, PosteriorSummary};

impl FitcPosterior {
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
        if f.lag_log_tau.is_some()
            || x.nrows() != n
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
            prior_nlml: self.prior_nlml,
            jitter: self.jitter,
            summary: PosteriorSummary {
                hyperparameters: hyp.clone(),
                nlml: nlml + self.prior_nlml,
                points_used: n,
            },
        })
    }
}
