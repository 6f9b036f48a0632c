//! The FITC posterior: a target-independent factor shared by `Arc` (so the next window of a scan
//! can reuse it, see [`super::update`]) plus the targets' weights; predictions with a cache of
//! the last test set.

use std::sync::{Arc, Mutex};

use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
use faer::{Mat, MatRef, Par};

use crate::error::Result;
use crate::kernel::SeKernel;
use crate::linalg::{check_inputs, col_major, col_ref};
use crate::types::{Dataset, Hyperparameters, Posterior, PosteriorSummary, Predictive};

/// The part of a FITC posterior that does not depend on the targets, in the frame of the inputs
/// it was built on. A stationary kernel sees a rigidly moved problem as the same one, so when the
/// active window slides by a line and the inducing inputs slide with it (hyperparameters
/// unchanged), this factor serves the new window as is: only the O(n m) solve for the new targets
/// remains (see [`FitcPosterior::translated`]). Shared by `Arc` between the posteriors it serves.
#[derive(Debug)]
pub(super) struct FitcFactor {
    pub(super) x: Mat<f64>,
    pub(super) z: Mat<f64>,
    pub(super) hyp: Hyperparameters,
    /// `Luu^-1 Kuf` (m x n).
    pub(super) v: Mat<f64>,
    /// The diagonal of `Lambda`.
    pub(super) g: Vec<f64>,
    pub(super) half_logdet_la: f64,
    pub(super) sum_log_g: f64,
    pub(super) luu: Mat<f64>,
    pub(super) la: Mat<f64>,
    pub(super) kern: SeKernel,
    pub(super) sn2: f64,
    /// Built from targets seen through the ESC's lag at this `log tau`: its `V` and `Lambda`
    /// hold the operator and its targets were the filtered residuals, so it serves no other
    /// problem.
    pub(super) lag_log_tau: Option<f64>,
    /// The last test inputs predicted (in this factor's frame) with their `K(Z, xs)` and latent
    /// variance, which do not depend on the targets either: the next line of a scan is the same
    /// test set moved with the window.
    pub(super) test: Mutex<Option<TestCache>>,
}

#[derive(Debug)]
pub(super) struct TestCache {
    xs: Mat<f64>,
    ks: Mat<f64>,
    var: Vec<f64>,
}

/// Whether `a - b` is the vector `shift` in every row, to `tol` per coordinate.
pub(super) fn rigid_shift(a: MatRef<'_, f64>, b: MatRef<'_, f64>, shift: &[f64], tol: f64) -> bool {
    a.nrows() == b.nrows()
        && a.ncols() == b.ncols()
        && (0..a.ncols())
            .all(|j| (0..a.nrows()).all(|i| (a[(i, j)] - b[(i, j)] - shift[j]).abs() <= tol))
}

/// FITC conditioned on data: predicts with O(m^2) per test point.
#[derive(Debug, Clone)]
pub struct FitcPosterior {
    pub(super) factor: Arc<FitcFactor>,
    /// Inducing inputs where this posterior has them: the factor's, moved by `offset`.
    pub(super) z: Mat<f64>,
    /// This posterior's inputs minus the factor's (zero unless [`Self::translated`]).
    pub(super) offset: Vec<f64>,
    pub(super) mean: f64,
    pub(super) alpha: Vec<f64>,
    pub(super) prior_nlml: f64,
    pub(super) jitter: f64,
    pub(super) summary: PosteriorSummary,
}

impl FitcPosterior {
    /// The inducing inputs.
    pub fn inducing(&self) -> MatRef<'_, f64> {
        self.z.as_ref()
    }

    /// The jitter that made `Kuu` factor.
    pub fn jitter(&self) -> f64 {
        self.jitter
    }

    /// Tolerance of the rigid-motion test, per coordinate: `1e-9` of the shortest length scale,
    /// which moves no kernel value by more than about `1e-9` of itself.
    pub(super) fn motion_tol(&self) -> f64 {
        1e-9 * self
            .summary
            .hyperparameters
            .log_ell
            .iter()
            .map(|l| l.exp())
            .fold(f64::INFINITY, f64::min)
    }

    /// `xs` moved into the factor's frame.
    fn to_factor_frame(&self, xs: MatRef<'_, f64>) -> Mat<f64> {
        Mat::from_fn(xs.nrows(), xs.ncols(), |i, j| xs[(i, j)] - self.offset[j])
    }
}

/// Mean and latent variance at `xs` (in the factor's frame) from `ks = K(Z, xs)`; the variance
/// is `k** - |Luu^-1 k*|^2 + |La^-1 Luu^-1 k*|^2`.
fn predict_in_frame(p: &FitcPosterior, xs: MatRef<'_, f64>) -> Predictive {
    let f = &*p.factor;
    let mut cache = f.test.lock().unwrap_or_else(|e| e.into_inner());
    let tol = p.motion_tol();
    let zero = vec![0.0; xs.ncols()];
    let hit = cache
        .as_ref()
        .is_some_and(|c| rigid_shift(xs, c.xs.as_ref(), &zero, tol));
    if !hit {
        let mut ks = Mat::zeros(f.z.nrows(), xs.nrows());
        f.kern.cross_into(f.z.as_ref(), xs, ks.as_mut());
        let mut t = ks.clone();
        solve_lower_triangular_in_place(f.luu.as_ref(), t.as_mut(), Par::Seq);
        let mut var: Vec<f64> = (0..xs.nrows())
            .map(|j| f.kern.sf2 - col_ref(t.as_ref(), j).iter().map(|t| t * t).sum::<f64>())
            .collect();
        solve_lower_triangular_in_place(f.la.as_ref(), t.as_mut(), Par::Seq);
        for (j, vj) in var.iter_mut().enumerate() {
            *vj = (*vj + col_ref(t.as_ref(), j).iter().map(|t| t * t).sum::<f64>()).max(0.0);
        }
        let fresh = TestCache {
            xs: xs.to_owned(),
            ks,
            var,
        };
        if xs.nrows() > TEST_CACHE_MAX_POINTS {
            // A large one-off request: answer it without evicting the scan line's entry.
            return prediction(p, &fresh, xs.nrows());
        }
        *cache = Some(fresh);
    }
    prediction(p, cache.as_ref().expect("filled above"), xs.nrows())
}

/// Test sets larger than this are not kept (an m x n* matrix each).
const TEST_CACHE_MAX_POINTS: usize = 4096;

fn prediction(p: &FitcPosterior, c: &TestCache, ns: usize) -> Predictive {
    let mean = (0..ns)
        .map(|j| {
            p.mean
                + col_ref(c.ks.as_ref(), j)
                    .iter()
                    .zip(&p.alpha)
                    .map(|(a, b)| a * b)
                    .sum::<f64>()
        })
        .collect();
    Predictive {
        mean,
        var: c.var.clone(),
        noise_var: p.factor.sn2,
    }
}

impl Posterior for FitcPosterior {
    fn predict(&self, xs: MatRef<'_, f64>) -> Result<Predictive> {
        check_inputs(xs, self.z.ncols(), "test inputs")?;
        let (mut cm, mut frame) = (None, None);
        let xs = col_major(xs, &mut cm);
        let xs = if self.offset.iter().all(|&o| o == 0.0) {
            xs
        } else {
            frame.insert(self.to_factor_frame(xs)).as_ref()
        };
        let out = predict_in_frame(self, xs);
        Predictive::checked(out.mean, out.var, out.noise_var, "FITC prediction")
    }

    fn summary(&self) -> &PosteriorSummary {
        &self.summary
    }

    fn lag_log_tau(&self) -> Option<f64> {
        self.factor.lag_log_tau
    }

    fn reconditioned(&self, data: &Dataset, hyp: &Hyperparameters) -> Option<Box<dyn Posterior>> {
        Some(Box::new(self.translated(data.x.as_ref(), &data.y, hyp)?))
    }
}
