//! The line path's model: the hyperparameters an active set is conditioned at (a warm start whose
//! learned point set follows the active window), the model conditioned at them, and predictions
//! from it. Borrowed state in, results out: the session keeps what comes back.

use faer::Mat;

use super::config::Grid;
use super::error::SessionError;
use super::spec::SessionSpec;
use crate::gp::GpError;
use crate::gp::model;
use crate::gp::spec::CheckedSpec;
use crate::gp::types::{Dataset, Hyperparameters, Method, Posterior};

/// A model conditioned on the active set, with what it was built from.
pub(super) struct Conditioned {
    pub(super) posterior: Box<dyn Posterior>,
    /// It reused the previous model's factorisation.
    pub(super) reused: bool,
    pub(super) hyperparameters: Hyperparameters,
    /// The active-set line its point set was placed for.
    pub(super) anchor: u32,
    /// The training points its point count was chosen for.
    pub(super) points_n: usize,
}

/// What the hyperparameters of the next conditioning start from: the session's, borrowed.
pub(super) struct WarmStart<'a> {
    pub(super) spec: &'a SessionSpec,
    pub(super) checked: &'a CheckedSpec,
    /// The session's current hyperparameters (`None` before its first model).
    pub(super) current: Option<&'a Hyperparameters>,
    /// Lowest line of the active set the learned point set (FITC inducing inputs) was placed for.
    pub(super) points_anchor: Option<u32>,
    /// Training points the current point set's size was chosen for.
    pub(super) points_n: usize,
}

impl WarmStart<'_> {
    /// The hyperparameters to condition `data` (an active set whose lowest line is `anchor`) at:
    /// the current ones (warm start), or a data-driven guess overridden by the user's `initial`.
    /// The learned point set follows the active set: when the method would now place a different
    /// number of points it is re-initialised; FITC inducing inputs (positions) slide in y with
    /// the active window, so the learned layout carries over from line to line.
    pub(super) fn hyperparameters(
        &self,
        data: &Dataset,
        anchor: u32,
    ) -> Result<Hyperparameters, GpError> {
        let fresh = || model::initial_hyperparameters(self.checked, data);
        let Some(cur) = self.current else {
            let mut h = fresh()?;
            if let Some(init) = &self.spec.initial {
                h.log_ell = init.length_scales.iter().map(|l| l.ln()).collect();
                h.log_sf = init.signal_std.ln();
                h.log_sn = init.noise_std.ln();
                h.mean = init.mean;
            }
            return Ok(h);
        };
        let mut h = cur.clone();
        if cur.points.is_some() {
            // The method's point count depends on n only: ask it (SSGPR's initialisation is a
            // best-of-several search, too dear for every line) only when n changed.
            let m_cur = cur.points.as_ref().map_or(0, |p| p.nrows());
            let replace = if self.points_n == data.len() {
                None
            } else {
                let init = fresh()?;
                let m_new = init.points.as_ref().map_or(0, |p| p.nrows());
                (m_new != m_cur).then_some(init.points)
            };
            if let Some(points) = replace {
                h.points = points;
            } else if self.spec.method == Method::Fitc {
                let shift = (f64::from(anchor) - f64::from(self.points_anchor.unwrap_or(anchor)))
                    * self.spec.grid.pitch_y;
                if shift != 0.0
                    && let Some(p) = &mut h.points
                {
                    for i in 0..p.nrows() {
                        p[(i, 1)] += shift;
                    }
                }
            }
        }
        Ok(h)
    }
}

/// `post`'s prediction of line `target` of `grid`. Non-finite values are the guard's to replace;
/// a wrong shape is a model that cannot be served at all.
pub(super) fn predict_line(
    grid: &Grid,
    post: &dyn Posterior,
    target: u32,
) -> Result<crate::gp::types::Predictive, SessionError> {
    let xs = grid.line_inputs(target);
    let p = post.predict(xs.as_ref())?;
    if p.mean.len() != grid.pixels_per_line as usize || p.var.len() != p.mean.len() {
        return Err(SessionError::NonFinite);
    }
    Ok(p)
}

fn finite_prediction(p: &crate::gp::types::Predictive) -> bool {
    p.noise_var.is_finite()
        && p.mean.iter().all(|v| v.is_finite())
        && p.var.iter().all(|v| v.is_finite())
}

/// Predicts at `points` with `post`, refusing non-finite output.
pub fn predict_with(
    post: &dyn Posterior,
    points: &[(f64, f64)],
) -> Result<crate::gp::types::Predictive, SessionError> {
    if points.is_empty() {
        return Ok(crate::gp::types::Predictive {
            mean: Vec::new(),
            var: Vec::new(),
            noise_var: (2.0 * post.hyperparameters().log_sn).exp(),
        });
    }
    let xs = Mat::from_fn(points.len(), 2, |i, j| {
        if j == 0 { points[i].0 } else { points[i].1 }
    });
    let p = post
        .predict(xs.as_ref())
        .map_err(SessionError::Prediction)?;
    if !finite_prediction(&p) {
        return Err(SessionError::NonFinite);
    }
    Ok(p)
}
