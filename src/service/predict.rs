//! `Predict` at a client's points: checked against the limits, predicted outside the session's
//! lock in chunks, and guarded.

use super::{Service, ServiceError, closed};
use crate::session::budget::PREDICT_CHUNK;
use crate::session::config::MAX_ABS_NM;

/// Predictions at a client's points.
#[derive(Debug, Clone, PartialEq)]
pub struct PointPrediction {
    /// Mean per point, volts.
    pub mean: Vec<f64>,
    /// Latent variance per point, V^2.
    pub variance: Vec<f64>,
    /// sigma_n^2.
    pub noise_variance: f64,
    /// The model that made them.
    pub model_version: u64,
    /// Per point: why the session's guard replaced its mean, if it did.
    pub guard: Vec<Option<crate::session::GuardReason>>,
}

impl Service {
    /// Predicts at `points` (x, y in nm) from the session's current model. Blocking.
    pub fn predict(
        &self,
        id: &str,
        token: &str,
        points: &[(f64, f64)],
    ) -> Result<PointPrediction, ServiceError> {
        let slot = self.authorize(id, token)?;
        let max = self.inner.cfg.limits.max_points;
        if points.len() > max {
            return Err(self.count(ServiceError::ResourceExhausted(format!(
                "points has {} entries, above the server's limit of {max} points per Predict \
                 (--max-points): split the request",
                points.len()
            ))));
        }
        if let Some(i) = points.iter().position(|p| !(within(p.0) && within(p.1))) {
            return Err(self.count(ServiceError::InvalidArgument(format!(
                "points[{i}] must be finite and within {MAX_ABS_NM:e} nm of the origin, got \
                 ({}, {})",
                points[i].0, points[i].1
            ))));
        }
        let (post, version, (bounds, references)) = {
            let st = slot.lock();
            if st.closed {
                return Err(self.count(closed(id)));
            }
            let no_model = || self.count(crate::session::SessionError::NoModel.into());
            let post = st.session.posterior().ok_or_else(no_model)?;
            let refs = st.session.point_references(points).ok_or_else(no_model)?;
            (post, st.session.model_version(), refs)
        };
        // Predict outside the session lock: the posterior is immutable and shared. In chunks,
        // so the cross-covariances (points x m, or x n) stay a chunk's, whatever the request.
        let mut out = PointPrediction {
            mean: Vec::with_capacity(points.len()),
            variance: Vec::with_capacity(points.len()),
            noise_variance: (2.0 * post.hyperparameters().log_sn).exp(),
            model_version: version,
            guard: Vec::with_capacity(points.len()),
        };
        for chunk in points.chunks(PREDICT_CHUNK) {
            let p = crate::session::predict_with(post.as_ref(), chunk)
                .map_err(|e| self.count(e.into()))?;
            out.mean.extend(p.mean);
            out.variance.extend(p.var);
            out.noise_variance = p.noise_var;
        }
        // The session's guard, with the bounds and references taken under the lock, checks
        // every point before it leaves.
        out.guard = crate::session::guard::guard_points(
            bounds,
            &mut out.mean,
            &mut out.variance,
            &references,
        );
        if out.guard.iter().any(Option::is_some) {
            slot.lock().session.count_point_replacements(&out.guard);
            for why in out.guard.iter().flatten() {
                self.metrics()
                    .guard(crate::session::ServedPath::Points, *why);
            }
        }
        Ok(out)
    }
}

fn within(v: f64) -> bool {
    v.is_finite() && v.abs() <= MAX_ABS_NM
}
