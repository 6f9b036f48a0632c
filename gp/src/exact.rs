//! The exact GP (GPML `infExact`): NLML, its analytic gradient and the posterior, O(n^3).
//!
//! With `K = K(X, X) + sn^2 I = L L^T` and `al = K^-1 (y - c)`:
//! `NLML = 1/2 (y - c)^T al + sum log diag L + n/2 log 2 pi`, and for a kernel parameter
//! `dNLML/dtheta = 1/2 <K^-1 - al al^T, dK/dtheta>` (Rasmussen & Williams eq. 5.9).

pub mod incremental;
mod lagged;

use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use std::time::Instant;

use faer::{Mat, MatRef, Par};

use super::error::{GpError, Result};
use super::kernel::{SeKernel, se_and_noise};
use super::linalg::{
    LN_2PI, check_data, check_inputs, cholesky_with_jitter, col_mut, col_ref, half_logdet,
    tenfold_jitters,
};
use super::method::GpMethod;
use super::minimize::{Objective, minimize_hyperparameters};
use super::prior::Priors;
use super::spec::CheckedSpec;
use super::types::{
    Dataset, FitBudget, FitReport, Hyperparameters, ParamLayout, Posterior, PosteriorSummary,
    Predictive,
};

pub use incremental::IncrementalExact;
pub use lagged::nlml_and_grad_lagged;

/// The exact GP only adds jitter when `K + sn^2 I` fails to factor (tiny sn, duplicate inputs):
/// first `1e-10 sf^2`, tenfold up to this fraction of `sf^2`. The gradient ignores it.
const MAX_JITTER_REL: f64 = 1e-4;

/// Checks data and hyperparameters; returns the kernel and `sn^2`.
fn setup(x: MatRef<'_, f64>, y: &[f64], hyp: &Hyperparameters) -> Result<(SeKernel, f64)> {
    let d = x.ncols();
    if y.is_empty() {
        return Err(GpError::InvalidInput("no training points".into()));
    }
    check_data(x, y, d)?;
    se_and_noise(hyp, d)
}

/// Factorisation of the exact GP at fixed hyperparameters.
struct Factor {
    kern: SeKernel,
    sn2: f64,
    /// `K(X, X)` without noise.
    k: Mat<f64>,
    /// Lower Cholesky factor of `K + sn^2 I (+ jitter)`.
    l: Mat<f64>,
    /// The jitter on the diagonal of `l`'s matrix (usually 0).
    jitter: f64,
    al: Vec<f64>,
    nlml: f64,
}

fn factor(x: MatRef<'_, f64>, y: &[f64], hyp: &Hyperparameters) -> Result<Factor> {
    let (kern, sn2) = setup(x, y, hyp)?;
    let n = y.len();
    let k = kern.cross(x, x);
    let mut ky = k.clone();
    for i in 0..n {
        ky[(i, i)] += sn2;
    }
    let mut l = Mat::zeros(n, n);
    let jitter = cholesky_with_jitter(
        ky.as_ref(),
        l.as_mut(),
        tenfold_jitters(0.0, MAX_JITTER_REL * kern.sf2),
        "K + sn^2 I",
        Par::Seq,
    )?;
    let r: Vec<f64> = y.iter().map(|v| v - hyp.mean).collect();
    let (al, nlml) = solve_factor(l.as_ref(), &r)?;
    Ok(Factor {
        kern,
        sn2,
        k,
        l,
        jitter,
        al,
        nlml,
    })
}

/// `alpha = (L L^T)^-1 r` and the NLML (no priors) from a Cholesky factor.
fn solve_factor(l: MatRef<'_, f64>, r: &[f64]) -> Result<(Vec<f64>, f64)> {
    let n = r.len();
    let mut al = Mat::from_fn(n, 1, |i, _| r[i]);
    solve_lower_triangular_in_place(l, al.as_mut(), Par::Seq);
    let fit: f64 = col_ref(al.as_ref(), 0).iter().map(|v| v * v).sum();
    solve_upper_triangular_in_place(l.transpose(), al.as_mut(), Par::Seq);
    let nlml = 0.5 * fit + half_logdet(l) + 0.5 * n as f64 * LN_2PI;
    if !nlml.is_finite() {
        return Err(GpError::NonFinite("exact NLML"));
    }
    Ok((col_ref(al.as_ref(), 0).to_vec(), nlml))
}

/// NLML of the exact GP (no priors) and, if `grad` is given, its gradient in the layout
/// `[log_ell.., log_sf, log_sn, mean]` (`hyp.points` is ignored).
pub fn nlml_and_grad(
    x: MatRef<'_, f64>,
    y: &[f64],
    hyp: &Hyperparameters,
    grad: Option<&mut [f64]>,
) -> Result<f64> {
    let f = factor(x, y, hyp)?;
    let Some(grad) = grad else {
        return Ok(f.nlml);
    };
    let n = y.len();
    let d = x.ncols();
    let n_ell = hyp.log_ell.len();
    if grad.len() != n_ell + 3 {
        return Err(GpError::InvalidInput(format!(
            "gradient buffer has {} entries, need {}",
            grad.len(),
            n_ell + 3
        )));
    }
    // G = K^-1 - al al^T; dNLML/dtheta = 1/2 <G, dK/dtheta>.
    let mut kinv = Mat::<f64>::identity(n, n);
    solve_lower_triangular_in_place(f.l.as_ref(), kinv.as_mut(), Par::Seq);
    solve_upper_triangular_in_place(f.l.transpose(), kinv.as_mut(), Par::Seq);
    let mut g_sf = 0.0;
    let mut g_tr = 0.0;
    let mut g_ell = vec![0.0; d];
    for j in 0..n {
        let kc = col_ref(f.k.as_ref(), j);
        let gc = col_ref(kinv.as_ref(), j);
        g_tr += gc[j] - f.al[j] * f.al[j];
        for i in 0..n {
            let e = (gc[i] - f.al[i] * f.al[j]) * kc[i];
            g_sf += e;
            for (a, w) in f.kern.inv_ell2.iter().enumerate() {
                let t = x[(i, a)] - x[(j, a)];
                g_ell[a] += e * t * t * w;
            }
        }
    }
    grad.fill(0.0);
    if n_ell == 1 {
        grad[0] = 0.5 * g_ell.iter().sum::<f64>();
    } else {
        for a in 0..d {
            grad[a] = 0.5 * g_ell[a];
        }
    }
    grad[n_ell] = g_sf;
    grad[n_ell + 1] = f.sn2 * g_tr;
    grad[n_ell + 2] = -f.al.iter().sum::<f64>();
    if grad.iter().any(|v| !v.is_finite()) {
        return Err(GpError::NonFinite("exact NLML gradient"));
    }
    Ok(f.nlml)
}

/// The exact GP conditioned on data at fixed hyperparameters.
#[derive(Debug, Clone)]
pub struct ExactPosterior {
    x: Mat<f64>,
    kern: SeKernel,
    l: Mat<f64>,
    jitter: f64,
    al: Vec<f64>,
    sn2: f64,
    /// Trained on targets seen through the ESC's lag: `l` factors `L K L^T + sn^2 I` and
    /// `K(X, x*)` enters as `L K(X, x*)`.
    lag: Option<crate::lag::LagOperator>,
    summary: PosteriorSummary,
}

impl ExactPosterior {
    /// Factors the GP on `(x, y)` at `hyp`; the reported NLML includes `-log p(hyp)` of `priors`.
    pub fn new(
        x: MatRef<'_, f64>,
        y: &[f64],
        hyp: &Hyperparameters,
        priors: &Priors,
    ) -> Result<Self> {
        let f = factor(x, y, hyp)?;
        let nlml = f.nlml + prior_nlml(hyp, x.ncols(), priors);
        Ok(Self {
            x: x.to_owned(),
            kern: f.kern,
            l: f.l,
            jitter: f.jitter,
            al: f.al,
            sn2: f.sn2,
            lag: None,
            summary: PosteriorSummary {
                hyperparameters: Hyperparameters {
                    points: None,
                    ..hyp.clone()
                },
                nlml,
                points_used: x.nrows(),
            },
        })
    }

    /// The GP with the point `(x, y)` appended and, if `drop_first`, the first training point
    /// removed, in O(n^2) instead of refactoring in O(n^3): the Cholesky factor grows by one row
    /// (`l = L^-1 k`, `d = sqrt(k** + sn^2 + jitter - |l|^2)`), and dropping the first point
    /// leaves `L22 L22^T + l21 l21^T` to factor, a rank-one update of `L22`. `y` holds the
    /// targets of the new training set, in its order. `None` if the new pivot is not safely
    /// positive (near-duplicate input at a tiny noise): the caller refactors, with jitter.
    pub fn updated(&self, x: &[f64], y: &[f64], drop_first: bool, priors: &Priors) -> Option<Self> {
        let (n, d) = (self.x.nrows(), self.x.ncols());
        if self.lag.is_some()
            || x.len() != d
            || y.len() != n + 1 - usize::from(drop_first)
            || (drop_first && n < 2)
        {
            return None;
        }
        let xs = Mat::from_fn(1, d, |_, j| x[j]);
        let mut l = self.kern.cross(self.x.as_ref(), xs.as_ref());
        solve_lower_triangular_in_place(self.l.as_ref(), l.as_mut(), Par::Seq);
        let q: f64 = col_ref(l.as_ref(), 0).iter().map(|v| v * v).sum();
        let d2 = self.kern.sf2 + self.sn2 + self.jitter - q;
        // Below this (or NaN) the new pivot is mostly rounding: refactor instead.
        if d2.is_nan() || d2 <= 1e-10 * (self.kern.sf2 + self.sn2) {
            return None;
        }
        let start = usize::from(drop_first);
        let m = n + 1 - start;
        let mut lf = Mat::<f64>::zeros(m, m);
        for j in start..n {
            for i in j..n {
                lf[(i - start, j - start)] = self.l[(i, j)];
            }
        }
        for j in start..n {
            lf[(m - 1, j - start)] = l[(j, 0)];
        }
        lf[(m - 1, m - 1)] = d2.sqrt();
        if drop_first {
            // The dropped point's column below its pivot: [L[1.., 0]; l[0]].
            let mut v: Vec<f64> = (1..n).map(|i| self.l[(i, 0)]).collect();
            v.push(l[(0, 0)]);
            rank_one_update(&mut lf, &mut v);
        }
        let xn = Mat::from_fn(m, d, |i, j| {
            if i + 1 == m {
                x[j]
            } else {
                self.x[(i + start, j)]
            }
        });
        let hyp = &self.summary.hyperparameters;
        let r: Vec<f64> = y.iter().map(|v| v - hyp.mean).collect();
        let (al, nlml) = solve_factor(lf.as_ref(), &r).ok()?;
        let nlml = nlml + prior_nlml(hyp, d, priors);
        Some(Self {
            x: xn,
            kern: self.kern.clone(),
            l: lf,
            jitter: self.jitter,
            al,
            sn2: self.sn2,
            lag: None,
            summary: PosteriorSummary {
                hyperparameters: hyp.clone(),
                nlml,
                points_used: m,
            },
        })
    }
}

/// `-log p(hyp)` of `priors` (kernel parameters only: the exact GP has no points).
fn prior_nlml(hyp: &Hyperparameters, d: usize, priors: &Priors) -> f64 {
    let theta = [hyp.log_ell.as_slice(), &[hyp.log_sf, hyp.log_sn, hyp.mean]].concat();
    let layout = ParamLayout {
        n_ell: hyp.log_ell.len(),
        d,
        m: 0,
    };
    let mut f = 0.0;
    priors.add_nlml(&layout, &theta, &mut f);
    f
}

/// `L <- chol(L L^T + v v^T)` in place for lower `L` (Golub & Van Loan's rank-one update), O(n^2).
fn rank_one_update(l: &mut Mat<f64>, v: &mut [f64]) {
    let n = l.nrows();
    for k in 0..n {
        let lkk = l[(k, k)];
        let r = lkk.hypot(v[k]);
        let (c, s) = (r / lkk, v[k] / lkk);
        l[(k, k)] = r;
        for i in k + 1..n {
            let lik = (l[(i, k)] + s * v[i]) / c;
            v[i] = c * v[i] - s * lik;
            l[(i, k)] = lik;
        }
    }
}

impl Posterior for ExactPosterior {
    fn predict(&self, xs: MatRef<'_, f64>) -> Result<Predictive> {
        check_inputs(xs, self.x.ncols(), "test inputs")?;
        let mut ks = self.kern.cross(self.x.as_ref(), xs);
        if let Some(op) = &self.lag {
            for j in 0..ks.ncols() {
                op.apply(col_mut(ks.as_mut(), j));
            }
        }
        let mut mean = vec![self.summary.hyperparameters.mean; xs.nrows()];
        for (j, m) in mean.iter_mut().enumerate() {
            *m += col_ref(ks.as_ref(), j)
                .iter()
                .zip(&self.al)
                .map(|(a, b)| a * b)
                .sum::<f64>();
        }
        let mut v = ks;
        solve_lower_triangular_in_place(self.l.as_ref(), v.as_mut(), Par::Seq);
        let var: Vec<f64> = (0..xs.nrows())
            .map(|j| {
                let q: f64 = col_ref(v.as_ref(), j).iter().map(|t| t * t).sum();
                (self.kern.sf2 - q).max(0.0)
            })
            .collect();
        Predictive::checked(mean, var, self.sn2, "exact prediction")
    }

    fn summary(&self) -> &PosteriorSummary {
        &self.summary
    }

    fn lag_log_tau(&self) -> Option<f64> {
        self.lag.as_ref().map(|op| op.log_tau())
    }
}

/// The exact GP's NLML + gradient + priors as a function of the flat parameter vector.
struct ExactObjective<'a> {
    x: MatRef<'a, f64>,
    y: &'a [f64],
    layout: ParamLayout,
    priors: &'a Priors,
}

impl Objective for ExactObjective<'_> {
    fn eval(&mut self, v: &[f64], grad: &mut [f64]) -> Result<f64> {
        let h = Hyperparameters::from_vec(&self.layout, v)?;
        let mut f = nlml_and_grad(self.x, self.y, &h, Some(grad))?;
        self.priors.apply(&self.layout, v, &mut f, grad);
        Ok(f)
    }
}

/// The exact GP on all given points.
#[derive(Debug, Clone, Copy, Default)]
pub struct Exact;

impl GpMethod for Exact {
    fn condition(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        hyp: &Hyperparameters,
    ) -> Result<Box<dyn Posterior>> {
        Ok(Box::new(ExactPosterior::new(
            data.x.as_ref(),
            &data.y,
            hyp,
            &spec.priors,
        )?))
    }

    /// Fits the exact GP's hyperparameters from `init` within `budget`, then conditions.
    fn fit(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        init: &Hyperparameters,
        budget: &FitBudget,
    ) -> Result<(Box<dyn Posterior>, FitReport)> {
        let start = Instant::now();
        let init = Hyperparameters {
            points: None,
            ..init.clone()
        };
        let layout = init.layout(data.dim());
        let mut obj = ExactObjective {
            x: data.x.as_ref(),
            y: &data.y,
            layout,
            priors: &spec.priors,
        };
        let opt = minimize_hyperparameters(&mut obj, &layout, &spec.priors, &init, budget)?;
        let post = ExactPosterior::new(data.x.as_ref(), &data.y, &opt.hyp, &spec.priors)?;
        let report = opt.report(post.nlml(), start);
        Ok((Box::new(post), report))
    }
}
