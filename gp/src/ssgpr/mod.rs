//! Sparse spectrum GP regression (Lazaro-Gredilla, Quinonero-Candela, Rasmussen, Figueiras-Vidal,
//! JMLR 2010), with a constant mean.
//!
//! Parametrisation (as the authors' `ssgpr.m`): the learned points `s_r` (the layout's `points`,
//! m x d) are the spectral points *scaled by the length-scales*; the angular frequencies are
//! `w_r = s_r ./ ell`. For the SE kernel the spectral density in these units is N(0, I), so the
//! initial draws do not depend on ell, and changing ell rescales every frequency at once.
//!
//! Model: `f(x) = sum_r a_r cos(w_r^T x) + b_r sin(w_r^T x)`, `a_r, b_r ~ N(0, sf^2/m)`, i.e. the
//! covariance `k(a, b) = sf^2/m sum_r cos(w_r^T (a - b))`. With `Phi = [cos(X W^T) sin(X W^T)]`
//! (n x 2m), `lambda = m sn^2 / sf^2` and `A = Phi^T Phi + lambda I` (2m x 2m), everything is
//! O(n m^2):
//! ```text
//! beta = A^-1 Phi^T r,  e = r - Phi beta,  alpha = K^-1 r = e / sn^2      (r = y - c)
//! NLML = (e^T e + lambda beta^T beta) / (2 sn^2) + 1/2 log|A| - m log lambda + n/2 log(2 pi sn^2)
//! ```
//! (`e^T e + lambda beta^T beta = r^T r - r^T Phi beta`, written as a sum of squares so it cannot
//! go negative by cancellation). Gradients, with `t = tr(A^-1)`:
//! ```text
//! d/dlog sn = n - 2m + lambda t - sn^2 alpha^T alpha
//! d/dlog sf = 2m - lambda t - r^T alpha + sn^2 alpha^T alpha
//! d/dc      = -sum(alpha)
//! d/dPhi    = G = Phi A^-1 - (sf^2/m) alpha (Phi^T alpha)^T      (from K^-1 Phi = Phi A^-1 / sigma)
//! d/dW      = H^T X,  H = -G_cos .* sin(X W^T) + G_sin .* cos(X W^T)
//! d/ds_rk   = (d/dW)_rk / ell_k,    d/dlog ell_k = -sum_r (d/dW)_rk W_rk
//! ```

mod evidence;
mod features;
pub mod incremental;
mod posterior;

use std::time::Instant;

use faer::Mat;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use self::features::unpack;
use super::error::{GpError, Result};
use super::kernel::initial_se;
use super::method::GpMethod;
use super::minimize::{MinimizeOptions, minimize};
use super::spec::CheckedSpec;
use super::types::{Dataset, FitBudget, FitReport, Hyperparameters, Posterior};

pub use evidence::{SsgprObjective, nlml, nlml_and_gradient};
pub use incremental::IncrementalSsgpr;
pub use posterior::SsgprPosterior;

/// Random draws of the spectral points tried by [`initial_hyperparameters`] (the reference
/// implementation's initialisation keeps the best NLML of several draws).
pub const INIT_DRAWS: usize = 10;

/// Sparse spectrum GP regression, spectral points learned.
#[derive(Debug, Clone, Copy, Default)]
pub struct Ssgpr;

impl GpMethod for Ssgpr {
    /// The shared data-driven start ([`initial_se`]: ell from the input extent and
    /// spacing, sf = std(y), sn = sf/10, mean = mean(y), as FITC) plus `m = round(n *
    /// inducing_ratio)` (at most `max_inducing`) spectral points drawn from the SE spectral density (N(0, I) in the scaled
    /// parametrisation): the best NLML of [`INIT_DRAWS`] draws from a ChaCha8 stream seeded by
    /// `spec.seed`. Clamped priors are applied before the draws are compared.
    fn initial_hyperparameters(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
    ) -> Result<Hyperparameters> {
        let d = data.dim();
        let base = initial_se(spec.kernel, data);
        let m = spec.inducing_count(data.len());
        let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
        let mut best: Option<(f64, Hyperparameters)> = None;
        let mut last_err = None;
        for _ in 0..INIT_DRAWS {
            let mut hyp = base.clone();
            hyp.points = Some(Mat::from_fn(m, d, |_, _| StandardNormal.sample(&mut rng)));
            let layout = hyp.layout(d);
            let mut v = hyp.to_vec();
            spec.priors.clamp(&layout, &mut v);
            let hyp = Hyperparameters::from_vec(&layout, &v)?;
            match nlml(data, &hyp, &spec.priors) {
                Ok(f) if best.as_ref().is_none_or(|(b, _)| f < *b) => best = Some((f, hyp)),
                Ok(_) => {}
                Err(e) => last_err = Some(e),
            }
        }
        best.map(|(_, h)| h).ok_or_else(|| {
            last_err.unwrap_or_else(|| GpError::FitFailed("no SSGPR initialisation".into()))
        })
    }

    fn condition(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        hyp: &Hyperparameters,
    ) -> Result<Box<dyn Posterior>> {
        Ok(Box::new(SsgprPosterior::new(data, hyp, &spec.priors)?))
    }

    /// Warm-started CG on the NLML (+ priors) from `init`, within `budget`, then conditions at the
    /// best point seen. A budget of 0 evaluations only conditions.
    fn fit(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        init: &Hyperparameters,
        budget: &FitBudget,
    ) -> Result<(Box<dyn Posterior>, FitReport)> {
        let start = Instant::now();
        let d = data.dim();
        // Validate the shape before flattening.
        unpack(init, d)?;
        let layout = init.layout(d);
        let mut x0 = init.to_vec();
        spec.priors.clamp(&layout, &mut x0);
        if budget.max_evals == 0 {
            let hyp = Hyperparameters::from_vec(&layout, &x0)?;
            let post = SsgprPosterior::new(data, &hyp, &spec.priors)?;
            let report = FitReport {
                hyperparameters: hyp,
                nlml: post.summary.nlml,
                evals: 0,
                elapsed: start.elapsed(),
                conditioning: start.elapsed(),
                factors_reused: false,
                deadline_hit: false,
                converged: false,
                nlml_trace: Vec::new(),
            };
            return Ok((Box::new(post), report));
        }
        let mut obj = SsgprObjective::new(data, layout, &spec.priors);
        let out = minimize(
            &mut obj,
            &x0,
            &MinimizeOptions {
                max_evals: budget.max_evals,
                deadline: budget.deadline,
            },
        )
        .map_err(|e| GpError::FitFailed(format!("SSGPR objective fails at the start: {e}")))?;
        let hyp = Hyperparameters::from_vec(&layout, &out.x)?;
        let finished = Instant::now();
        let post = SsgprPosterior::new(data, &hyp, &spec.priors)?;
        let report = FitReport {
            hyperparameters: hyp,
            nlml: post.summary.nlml,
            evals: out.evals,
            elapsed: start.elapsed(),
            conditioning: finished.elapsed(),
            factors_reused: false,
            deadline_hit: out.deadline_hit,
            converged: out.converged,
            nlml_trace: out.trace,
        };
        Ok((Box::new(post), report))
    }
}
