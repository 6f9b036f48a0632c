//! What a model is before it has data: the user's choices ([`ModelSpec`]), checked once into a
//! [`CheckedSpec`] that every method takes (params -> checked params, as linfa does).

use faer::Mat;

use super::error::{GpError, Result};
use super::prior::{Prior, Priors};
use super::types::{KernelForm, Method};

/// What a model is, before it has data: the user's choices, unchecked.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelSpec {
    /// The approximation.
    pub method: Method,
    /// Isotropic or ARD length-scales.
    pub kernel: KernelForm,
    /// Inducing inputs (FITC) or spectral points (SSGPR) per training point, in (0, 1].
    pub inducing_ratio: f64,
    /// At most this many learned inducing inputs or spectral points, whatever `n`: the
    /// conditioning is O(n m^2) and its memory O(n m).
    pub max_inducing: usize,
    /// Fixed FITC inducing inputs (m x d); `None` = a subset of the training inputs, learned.
    pub fixed_inducing: Option<Mat<f64>>,
    /// Priors on the hyperparameters.
    pub priors: Priors,
    /// Seeds every random choice.
    pub seed: u64,
    /// Subset-of-data options.
    pub sod: SodSpec,
}

/// Options of the subset-of-data policies.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SodSpec {
    /// Evolving GP: a point enters if its absolute prediction error exceeds this.
    pub error_threshold: f64,
    /// Evolving GP: ... or its predictive standard deviation exceeds this.
    pub std_threshold: f64,
    /// Clustering: number of clusters.
    pub clusters: usize,
    /// Sliding window and evolving GP: active-set size n_I. 0 = the paper's two lines' worth,
    /// taken from the data as twice the largest number of points sharing one y (column 1).
    pub active_size: usize,
}

impl Default for SodSpec {
    fn default() -> Self {
        Self {
            error_threshold: 1e-3,
            std_threshold: 1e-3,
            clusters: 4,
            active_size: 0,
        }
    }
}

impl ModelSpec {
    /// The paper's defaults for `method`: isotropic SE for FITC and SSGPR, ARD for the others,
    /// m = n/3 inducing inputs or spectral points.
    pub fn new(method: Method) -> Self {
        let kernel = match method {
            Method::Fitc | Method::Ssgpr => KernelForm::Isotropic,
            _ => KernelForm::Ard,
        };
        Self {
            method,
            kernel,
            inducing_ratio: 1.0 / 3.0,
            max_inducing: usize::MAX,
            fixed_inducing: None,
            priors: Priors::default(),
            seed: 0,
            sod: SodSpec::default(),
        }
    }

    /// Validates the spec (params -> checked params, as linfa does).
    pub fn check(self) -> Result<CheckedSpec> {
        if !(self.inducing_ratio > 0.0 && self.inducing_ratio <= 1.0) {
            return Err(GpError::InvalidInput(format!(
                "inducing_ratio {} is not in (0, 1]",
                self.inducing_ratio
            )));
        }
        for (_, p) in &self.priors.0 {
            match *p {
                Prior::Gaussian { mean, std }
                    if !(mean.is_finite() && std.is_finite() && std > 0.0) =>
                {
                    return Err(GpError::InvalidInput(format!(
                        "Gaussian prior needs finite mean and std > 0, got ({mean}, {std})"
                    )));
                }
                Prior::Clamped(v) if !v.is_finite() => {
                    return Err(GpError::InvalidInput(
                        "clamped prior value is not finite".into(),
                    ));
                }
                _ => {}
            }
        }
        if let Some(z) = &self.fixed_inducing
            && z.nrows() == 0
        {
            return Err(GpError::InvalidInput(
                "fixed inducing inputs are empty".into(),
            ));
        }
        if self.max_inducing == 0 {
            return Err(GpError::InvalidInput("max_inducing must be >= 1".into()));
        }
        if self.sod.clusters == 0 {
            return Err(GpError::InvalidInput("sod.clusters must be >= 1".into()));
        }
        Ok(CheckedSpec(self))
    }
}

/// A [`ModelSpec`] that passed [`ModelSpec::check`].
#[derive(Debug, Clone, PartialEq)]
pub struct CheckedSpec(ModelSpec);

impl CheckedSpec {
    /// Learned inducing inputs or spectral points for `n` training points:
    /// [`inducing_count`] capped at [`ModelSpec::max_inducing`].
    pub fn inducing_count(&self, n: usize) -> usize {
        inducing_count(n, self.inducing_ratio).min(self.max_inducing)
    }
}

impl std::ops::Deref for CheckedSpec {
    type Target = ModelSpec;
    fn deref(&self) -> &ModelSpec {
        &self.0
    }
}

/// The number of inducing inputs (FITC) or spectral points (SSGPR) for `n` training points and
/// [`ModelSpec::inducing_ratio`] `ratio`: `round(n * ratio)`, at least 1.
pub fn inducing_count(n: usize, ratio: f64) -> usize {
    ((n as f64 * ratio).round() as usize).clamp(1, n.max(1))
}
