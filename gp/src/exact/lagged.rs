//! The exact GP on targets seen through the ESC's lag (see [`crate::lag`]): covariance
//! `Kz = L K L^T + sn^2 I`, residual `r = y - ff - L (mean - ff)`. With `W = Kz^-1 - al al^T`
//! the kernel parameters enter as `1/2 <L^T W L, dK>`, `log tau` as `<W, dL K L^T>` plus
//! `al . dL (ff - mean)`. O(n^3) like the plain exact GP; every product with `L` is the O(n^2)
//! recursion.

use std::time::Instant;

use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::{Mat, MatRef, Par};

use super::{Exact, ExactPosterior, MAX_JITTER_REL, prior_nlml, setup, solve_factor};
use crate::error::{GpError, Result};
use crate::kernel::SeKernel;
use crate::lag::{LagData, LagOperator};
use crate::lagfit::{LaggedFit, LaggedNlml, TauSpec, minimize_with_tau};
use crate::linalg::{cholesky_with_jitter, col_mut, col_ref, tenfold_jitters};
use crate::spec::CheckedSpec;
use crate::types::{Dataset, FitBudget, Hyperparameters, Posterior, PosteriorSummary};

struct LaggedFactor {
    kern: SeKernel,
    sn2: f64,
    k: Mat<f64>,
    l: Mat<f64>,
    jitter: f64,
    al: Vec<f64>,
    nlml: f64,
}

fn check(op: &LagOperator, ff: &[f64], n: usize) -> Result<()> {
    if op.len() != n || ff.len() != n {
        return Err(GpError::InvalidInput(format!(
            "the lag covers {} rows and the feedforward {}, the data has {n}",
            op.len(),
            ff.len()
        )));
    }
    if ff.iter().any(|v| !v.is_finite()) {
        return Err(GpError::InvalidInput("non-finite feedforward".into()));
    }
    Ok(())
}

/// `M <- L M L^T` for a square `M`.
fn sandwich(op: &LagOperator, m: &mut Mat<f64>) {
    op.filter_columns(m.as_mut());
    for j in 0..m.ncols() {
        op.apply(col_mut(m.as_mut(), j));
    }
}

fn factor(
    x: MatRef<'_, f64>,
    y: &[f64],
    hyp: &Hyperparameters,
    op: &LagOperator,
    ff: &[f64],
) -> Result<LaggedFactor> {
    let (kern, sn2) = setup(x, y, hyp)?;
    let n = y.len();
    check(op, ff, n)?;
    let k = kern.cross(x, x);
    let mut kz = k.clone();
    sandwich(op, &mut kz);
    for i in 0..n {
        kz[(i, i)] += sn2;
    }
    let mut l = Mat::zeros(n, n);
    let jitter = cholesky_with_jitter(
        kz.as_ref(),
        l.as_mut(),
        tenfold_jitters(0.0, MAX_JITTER_REL * kern.sf2),
        "L K L^T + sn^2 I",
        Par::Seq,
    )?;
    let mut t: Vec<f64> = ff.iter().map(|f| f - hyp.mean).collect();
    op.apply(&mut t);
    let r: Vec<f64> = (0..n).map(|i| y[i] - ff[i] + t[i]).collect();
    let (al, nlml) = solve_factor(l.as_ref(), &r)?;
    Ok(LaggedFactor {
        kern,
        sn2,
        k,
        l,
        jitter,
        al,
        nlml,
    })
}

/// NLML of the exact GP of targets seen through `op` with feedforward `ff` (no priors) and, if
/// `grad` is given, its gradient in the layout `[log_ell.., log_sf, log_sn, mean, log_tau]`.
pub fn nlml_and_grad_lagged(
    x: MatRef<'_, f64>,
    y: &[f64],
    hyp: &Hyperparameters,
    op: &LagOperator,
    ff: &[f64],
    grad: Option<&mut [f64]>,
) -> Result<f64> {
    let f = factor(x, y, hyp, op, ff)?;
    let Some(grad) = grad else {
        return Ok(f.nlml);
    };
    let (n, d) = (y.len(), x.ncols());
    let n_ell = hyp.log_ell.len();
    if grad.len() != n_ell + 4 {
        return Err(GpError::InvalidInput(format!(
            "gradient buffer has {} entries, need {}",
            grad.len(),
            n_ell + 4
        )));
    }
    // W = Kz^-1 - al al^T.
    let mut w = Mat::<f64>::identity(n, n);
    solve_lower_triangular_in_place(f.l.as_ref(), w.as_mut(), Par::Seq);
    solve_upper_triangular_in_place(f.l.transpose(), w.as_mut(), Par::Seq);
    let mut g_tr = 0.0;
    for j in 0..n {
        g_tr += w[(j, j)] - f.al[j] * f.al[j];
        for i in 0..n {
            w[(i, j)] -= f.al[i] * f.al[j];
        }
    }
    // log tau: <W, dL (K L^T)> and the residual's al . dL (ff - mean).
    let mut klt = f.k.clone();
    op.filter_columns(klt.as_mut());
    let mut g_tau = 0.0;
    for j in 0..n {
        let col: Vec<f64> = col_ref(klt.as_ref(), j).to_vec();
        let dcol = op.tangent(&col);
        g_tau += col_ref(w.as_ref(), j)
            .iter()
            .zip(&dcol)
            .map(|(a, b)| a * b)
            .sum::<f64>();
    }
    let dm: Vec<f64> = ff.iter().map(|v| v - hyp.mean).collect();
    g_tau +=
        f.al.iter()
            .zip(op.tangent(&dm))
            .map(|(a, b)| a * b)
            .sum::<f64>();
    // B = L^T W L, then the kernel parameters as for the plain exact GP.
    op.filter_columns_transpose(w.as_mut());
    for j in 0..n {
        op.apply_transpose(col_mut(w.as_mut(), j));
    }
    let mut g_sf = 0.0;
    let mut g_ell = vec![0.0; d];
    for j in 0..n {
        let kc = col_ref(f.k.as_ref(), j);
        let bc = col_ref(w.as_ref(), j);
        for i in 0..n {
            let e = bc[i] * kc[i];
            g_sf += e;
            for (a, iw) in f.kern.inv_ell2.iter().enumerate() {
                let t = x[(i, a)] - x[(j, a)];
                g_ell[a] += e * t * t * iw;
            }
        }
    }
    let mut lone = vec![1.0; n];
    op.apply(&mut lone);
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
    grad[n_ell + 2] = -f.al.iter().zip(&lone).map(|(a, l)| a * l).sum::<f64>();
    grad[n_ell + 3] = g_tau;
    if grad.iter().any(|v| !v.is_finite()) {
        return Err(GpError::NonFinite("exact lagged NLML gradient"));
    }
    Ok(f.nlml)
}

impl ExactPosterior {
    /// Factors the GP of targets `y` seen through `op` with feedforward `ff` at `hyp`; it
    /// predicts `f` itself. The reported NLML adds `prior_nlml` (the caller's `-log p`).
    pub fn new_lagged(
        x: MatRef<'_, f64>,
        y: &[f64],
        hyp: &Hyperparameters,
        op: &LagOperator,
        ff: &[f64],
        prior_nlml: f64,
    ) -> Result<Self> {
        let f = factor(x, y, hyp, op, ff)?;
        // `predict` filters k(X, x*): the mean at x* is mean + (L k(X, x*))^T al.
        let al = f.al;
        Ok(Self {
            x: x.to_owned(),
            kern: f.kern,
            l: f.l,
            jitter: f.jitter,
            al,
            sn2: f.sn2,
            lag: Some(op.clone()),
            summary: PosteriorSummary {
                hyperparameters: Hyperparameters {
                    points: None,
                    ..hyp.clone()
                },
                nlml: f.nlml + prior_nlml,
                points_used: x.nrows(),
            },
        })
    }
}

struct LaggedExact<'a> {
    x: MatRef<'a, f64>,
    y: &'a [f64],
    ff: &'a [f64],
}

impl LaggedNlml for LaggedExact<'_> {
    fn nlml(
        &mut self,
        h: &Hyperparameters,
        op: &LagOperator,
        grad: Option<&mut [f64]>,
    ) -> Result<f64> {
        nlml_and_grad_lagged(self.x, self.y, h, op, self.ff, grad)
    }
}

impl Exact {
    /// The exact GP of `data` seen through `lag` at fixed hyperparameters and time constant.
    pub fn condition_lagged(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        hyp: &Hyperparameters,
        lag: &LagData,
        tau: &TauSpec,
    ) -> Result<ExactPosterior> {
        lag.check(data.len())?;
        let log_tau = tau.start()?;
        let op = LagOperator::new(&lag.lines, log_tau)?;
        let pn = prior_nlml(hyp, data.dim(), &spec.priors) + tau.prior_nlml(log_tau);
        ExactPosterior::new_lagged(data.x.as_ref(), &data.y, hyp, &op, &lag.feedforward, pn)
    }

    /// Fits the hyperparameters and `log tau` from `init` and `tau.log_tau` within `budget`,
    /// then conditions.
    pub fn fit_lagged(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        init: &Hyperparameters,
        lag: &LagData,
        tau: &TauSpec,
        budget: &FitBudget,
    ) -> Result<LaggedFit<ExactPosterior>> {
        let start = Instant::now();
        lag.check(data.len())?;
        let init = Hyperparameters {
            points: None,
            ..init.clone()
        };
        let layout = init.layout(data.dim());
        let mut obj = LaggedExact {
            x: data.x.as_ref(),
            y: &data.y,
            ff: &lag.feedforward,
        };
        let (opt, log_tau) = minimize_with_tau(
            &mut obj,
            layout,
            &spec.priors,
            &lag.lines,
            &init,
            tau,
            budget,
        )?;
        let op = LagOperator::new(&lag.lines, log_tau)?;
        let pn = prior_nlml(&opt.hyp, data.dim(), &spec.priors) + tau.prior_nlml(log_tau);
        let posterior = ExactPosterior::new_lagged(
            data.x.as_ref(),
            &data.y,
            &opt.hyp,
            &op,
            &lag.feedforward,
            pn,
        )?;
        let report = opt.report(posterior.nlml(), start);
        Ok(LaggedFit {
            posterior,
            report,
            log_tau,
        })
    }
}
