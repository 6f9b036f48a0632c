//! SSGPR conditioned on data: the predictive distribution from the evidence's factorisation.

use faer::linalg::matmul::matmul;
use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
use faer::{Accum, Mat, MatRef, Par};

use super::evidence::{Core, with_priors};
use super::features::features;
use crate::error::{GpError, Result};
use crate::prior::Priors;
use crate::types::{Dataset, Hyperparameters, Posterior, PosteriorSummary, Predictive};

/// SSGPR conditioned on data: predicts in O(m^2) per test point.
#[derive(Debug, Clone)]
pub struct SsgprPosterior {
    w: Mat<f64>,
    l: Mat<f64>,
    beta: Vec<f64>,
    sn2: f64,
    pub(super) summary: PosteriorSummary,
}

impl SsgprPosterior {
    /// Conditions on `data` at `hyp`; `nlml` includes the priors.
    pub fn new(data: &Dataset, hyp: &Hyperparameters, priors: &Priors) -> Result<Self> {
        let core = Core::new(data.x.as_ref(), &data.y, hyp)?;
        let nlml = with_priors(core.nlml, data, hyp, priors)?;
        Ok(Self {
            w: core.w,
            l: core.l,
            beta: core.beta,
            sn2: core.sn2,
            summary: PosteriorSummary {
                hyperparameters: hyp.clone(),
                nlml,
                points_used: data.len(),
            },
        })
    }
}

impl Posterior for SsgprPosterior {
    fn predict(&self, xs: MatRef<'_, f64>) -> Result<Predictive> {
        let d = self.w.ncols();
        if xs.ncols() != d {
            return Err(GpError::InvalidInput(format!(
                "test inputs have {} columns, the model {d}",
                xs.ncols()
            )));
        }
        for j in 0..xs.ncols() {
            for i in 0..xs.nrows() {
                if !xs[(i, j)].is_finite() {
                    return Err(GpError::InvalidInput("non-finite test input".into()));
                }
            }
        }
        let ns = xs.nrows();
        let mm = 2 * self.w.nrows();
        let phis = features(xs, self.w.as_ref());
        let bm = Mat::from_fn(mm, 1, |i, _| self.beta[i]);
        let mut mu = Mat::<f64>::zeros(ns, 1);
        matmul(
            mu.as_mut(),
            Accum::Replace,
            phis.as_ref(),
            bm.as_ref(),
            1.0,
            Par::Seq,
        );
        // Latent variance sn^2 ||L^-1 phi*||^2 (the noisy one adds sn^2).
        let mut v = phis.transpose().to_owned();
        solve_lower_triangular_in_place(self.l.as_ref(), v.as_mut(), Par::Seq);
        let c = self.summary.hyperparameters.mean;
        let mean: Vec<f64> = (0..ns).map(|i| c + mu[(i, 0)]).collect();
        let var: Vec<f64> = (0..ns)
            .map(|j| (self.sn2 * (0..mm).map(|i| v[(i, j)].powi(2)).sum::<f64>()).max(0.0))
            .collect();
        Predictive::checked(mean, var, self.sn2, "SSGPR prediction")
    }

    fn summary(&self) -> &PosteriorSummary {
        &self.summary
    }
}
