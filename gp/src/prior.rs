//! Priors on hyperparameters, as GPML's `infPrior`: `-log p(theta)` is added to the NLML and its
//! gradient; a clamped parameter is held at its value (its gradient is zeroed, so CG never moves it).

use super::types::ParamLayout;

/// Which hyperparameter a prior acts on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ParamRef {
    /// Every log length-scale (`None`), or the one of axis `Some(k)` (ARD only).
    LogEll(Option<usize>),
    /// Log signal standard deviation.
    LogSf,
    /// Log noise standard deviation.
    LogSn,
    /// The constant mean.
    Mean,
}

/// A prior distribution on one (log) hyperparameter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Prior {
    /// Normal with this mean and standard deviation (std > 0).
    Gaussian {
        /// Mean.
        mean: f64,
        /// Standard deviation.
        std: f64,
    },
    /// Fixed at this value; not optimised.
    Clamped(f64),
}

impl Prior {
    /// `-log p(theta)` and its derivative (both 0 for a clamped parameter, whose value is
    /// held instead).
    pub fn neg_log(&self, theta: f64) -> (f64, f64) {
        match *self {
            Prior::Gaussian { mean, std } => gaussian(theta, mean, std),
            Prior::Clamped(_) => (0.0, 0.0),
        }
    }
}

/// The priors of a model.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Priors(pub Vec<(ParamRef, Prior)>);

impl Priors {
    /// Indices into the flat parameter vector that `r` names under `layout`.
    fn indices(r: ParamRef, layout: &ParamLayout) -> Vec<usize> {
        match r {
            ParamRef::LogEll(None) => (0..layout.n_ell).collect(),
            ParamRef::LogEll(Some(k)) => {
                if k < layout.n_ell {
                    vec![k]
                } else {
                    Vec::new()
                }
            }
            ParamRef::LogSf => vec![layout.log_sf()],
            ParamRef::LogSn => vec![layout.log_sn()],
            ParamRef::Mean => vec![layout.mean()],
        }
    }

    /// Sets every clamped parameter of `theta` to its value.
    pub fn clamp(&self, layout: &ParamLayout, theta: &mut [f64]) {
        for &(r, p) in &self.0 {
            if let Prior::Clamped(v) = p {
                for i in Self::indices(r, layout) {
                    theta[i] = v;
                }
            }
        }
    }

    /// Adds `-log p(theta)` to `nlml` and its gradient to `grad`; zeroes the gradient of clamped
    /// parameters.
    pub fn apply(&self, layout: &ParamLayout, theta: &[f64], nlml: &mut f64, grad: &mut [f64]) {
        for &(r, p) in &self.0 {
            for i in Self::indices(r, layout) {
                match p {
                    Prior::Gaussian { mean, std } => {
                        let (f, g) = gaussian(theta[i], mean, std);
                        *nlml += f;
                        grad[i] += g;
                    }
                    Prior::Clamped(_) => grad[i] = 0.0,
                }
            }
        }
    }

    /// Adds `-log p(theta)` to `nlml`, the value of [`Self::apply`] without its gradient (for a
    /// posterior's reported NLML). Added term by term in the same order, so the two agree to the
    /// bit.
    pub fn add_nlml(&self, layout: &ParamLayout, theta: &[f64], nlml: &mut f64) {
        for &(r, p) in &self.0 {
            if let Prior::Gaussian { mean, std } = p {
                for i in Self::indices(r, layout) {
                    *nlml += gaussian(theta[i], mean, std).0;
                }
            }
        }
    }
}

/// `-log N(theta; mean, std^2)` and its derivative in `theta`.
fn gaussian(theta: f64, mean: f64, std: f64) -> (f64, f64) {
    let z = (theta - mean) / std;
    (
        0.5 * z * z + std.ln() + 0.5 * (2.0 * std::f64::consts::PI).ln(),
        z / std,
    )
}
