//! The Kronecker method against the dense exact GP (`gp::exact`) on the observed points (full grids and grids
//! with lost pixels), and its gradient against central finite differences.

use faer::Mat;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sqdm_gp::GpError;
use sqdm_gp::exact::{self, ExactPosterior};
use sqdm_gp::kron::{GridData, KronPosterior, nlml_and_gradient};
use sqdm_gp::model;
use sqdm_gp::prior::{ParamRef, Prior, Priors};
use sqdm_gp::spec::ModelSpec;
use sqdm_gp::types::{Dataset, Hyperparameters, Method, Posterior};

/// The reference: the exact GP (`gp::exact`, dense Cholesky) on the observed points.
struct Dense {
    nlml: f64,
    grad: Vec<f64>,
    post: ExactPosterior,
}

impl Dense {
    fn new(data: &Dataset, h: &Hyperparameters) -> Self {
        let mut grad = vec![0.0; h.log_ell.len() + 3];
        let nlml = exact::nlml_and_grad(data.x.as_ref(), &data.y, h, Some(&mut grad)).unwrap();
        let post = ExactPosterior::new(data.x.as_ref(), &data.y, h, &Priors::default()).unwrap();
        Self { nlml, grad, post }
    }

    fn predict(&self, xs: &Mat<f64>) -> (Vec<f64>, Vec<f64>) {
        let p = self.post.predict(xs.as_ref()).unwrap();
        (p.mean, p.var)
    }
}

/// A grid with non-uniform pixel spacing and a smooth-plus-noise surface.
fn grid(ny: usize, nx: usize, lost: &[(usize, usize)], seed: u64) -> GridData {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let xs: Vec<f64> = (0..nx)
        .map(|j| j as f64 * 0.5 + 0.1 * (j as f64).sin())
        .collect();
    let ys: Vec<f64> = (0..ny).map(|i| 2.0 + 0.7 * i as f64).collect();
    let values = Mat::from_fn(ny, nx, |i, j| {
        (0.8 * xs[j]).sin() * (0.5 * ys[i]).cos() + 0.3 + 0.05 * rng.random::<f64>()
    });
    let mut valid = vec![true; nx * ny];
    for &(i, j) in lost {
        valid[i * nx + j] = false;
    }
    GridData::new(xs, ys, values, valid).unwrap()
}

fn hyp_ard() -> Hyperparameters {
    Hyperparameters {
        log_ell: vec![0.9f64.ln(), 1.3f64.ln()],
        log_sf: 0.8f64.ln(),
        log_sn: 0.15f64.ln(),
        mean: 0.2,
        points: None,
    }
}

fn test_points(grid: &GridData) -> Mat<f64> {
    // The next line's pixels, then a few scattered points (inside and outside the grid).
    let nx = grid.xs.len();
    let y_next = grid.ys.last().unwrap() + 0.7;
    let extra = [(0.3, 2.1), (1.7, 2.9), (-1.0, 0.5), (2.2, 3.33)];
    Mat::from_fn(nx + extra.len(), 2, |t, c| {
        if t < nx {
            if c == 0 { grid.xs[t] } else { y_next }
        } else {
            let e = extra[t - nx];
            if c == 0 { e.0 } else { e.1 }
        }
    })
}

fn assert_close(what: &str, a: &[f64], b: &[f64], tol: f64) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (k, (x, y)) in a.iter().zip(b).enumerate() {
        let err = (x - y).abs() / (1.0 + y.abs());
        assert!(
            err < tol,
            "{what}[{k}]: kron {x} vs dense {y} (rel err {err:e})"
        );
    }
}

fn compare_with_dense(g: &GridData, h: &Hyperparameters) {
    let data = g.to_dataset().unwrap();
    let dense = Dense::new(&data, h);
    let (post, grad) = nlml_and_gradient(g, h, &Priors::default(), true).unwrap();
    assert_close("nlml", &[post.nlml()], &[dense.nlml], 1e-9);
    assert_close("gradient", &grad.unwrap(), &dense.grad, 1e-8);
    let xs = test_points(g);
    let pred = post.predict(xs.as_ref()).unwrap();
    let (m, v) = dense.predict(&xs);
    assert_close("mean", &pred.mean, &m, 1e-9);
    assert_close("var", &pred.var, &v, 1e-9);
    assert_eq!(post.points_used(), g.n_observed());
}

#[test]
fn full_grid_equals_dense_exact_gp_ard() {
    compare_with_dense(&grid(5, 7, &[], 1), &hyp_ard());
    // The paper's active set shape: two lines.
    compare_with_dense(&grid(2, 20, &[], 2), &hyp_ard());
    // A single line (K_y is 1x1).
    compare_with_dense(&grid(1, 9, &[], 3), &hyp_ard());
}

#[test]
fn full_grid_equals_dense_exact_gp_isotropic() {
    let mut h = hyp_ard();
    h.log_ell = vec![1.1f64.ln()];
    compare_with_dense(&grid(4, 6, &[], 4), &h);
}

#[test]
fn lost_pixels_equal_dense_gp_on_observed_points() {
    let lost = [(0, 0), (1, 3), (1, 4), (3, 8), (2, 5)];
    compare_with_dense(&grid(4, 9, &lost, 5), &hyp_ard());
    // A whole line's worth lost out of two lines (half the cells).
    let half: Vec<(usize, usize)> = (0..10).map(|j| (1, j)).collect();
    compare_with_dense(&grid(2, 10, &half, 6), &hyp_ard());
}

#[test]
fn gradient_matches_central_differences_with_priors_and_lost_pixels() {
    let g = grid(3, 8, &[(0, 2), (2, 7)], 7);
    let priors = Priors(vec![
        (
            ParamRef::LogEll(None),
            Prior::Gaussian {
                mean: 0.0,
                std: 1.0,
            },
        ),
        (
            ParamRef::LogSf,
            Prior::Gaussian {
                mean: -0.5,
                std: 0.5,
            },
        ),
    ]);
    let h = hyp_ard();
    let (_, grad) = nlml_and_gradient(&g, &h, &priors, true).unwrap();
    let grad = grad.unwrap();
    let layout = h.layout(2);
    let theta = h.to_vec();
    let eps = 1e-5;
    for k in 0..theta.len() {
        let f = |delta: f64| {
            let mut t = theta.clone();
            t[k] += delta;
            let hk = Hyperparameters::from_vec(&layout, &t).unwrap();
            KronPosterior::new(&g, &hk, &priors).unwrap().nlml()
        };
        let fd = (f(eps) - f(-eps)) / (2.0 * eps);
        let err = (fd - grad[k]).abs() / (1.0 + fd.abs());
        assert!(err < 1e-6, "param {k}: analytic {} vs fd {fd}", grad[k]);
    }
}

#[test]
fn clamped_parameters_get_zero_gradient() {
    let g = grid(2, 6, &[], 8);
    let priors = Priors(vec![(ParamRef::LogSn, Prior::Clamped(0.15f64.ln()))]);
    let (_, grad) = nlml_and_gradient(&g, &hyp_ard(), &priors, true).unwrap();
    let grad = grad.unwrap();
    assert_eq!(grad[3], 0.0);
    assert!(grad[0] != 0.0);
}

#[test]
fn grid_is_reconstructed_from_line_major_points_with_lost_pixels() {
    let g = grid(3, 5, &[(1, 2), (2, 0)], 9);
    let data = g.to_dataset().unwrap();
    assert_eq!(data.len(), 13);
    let back = GridData::from_dataset(&data).unwrap();
    assert_eq!(back, {
        let mut v = g.clone();
        v.values[(1, 2)] = 0.0;
        v.values[(2, 0)] = 0.0;
        v
    });
    // Shuffled rows give the same grid.
    let perm: Vec<usize> = (0..data.len()).rev().collect();
    let x = Mat::from_fn(data.len(), 2, |i, c| data.x[(perm[i], c)]);
    let y = perm.iter().map(|&i| data.y[i]).collect();
    let shuffled = GridData::from_dataset(&Dataset::new(x, y).unwrap()).unwrap();
    assert_eq!(shuffled, back);
}

#[test]
fn non_grid_inputs_are_rejected() {
    // Scattered points: far fewer points than grid cells.
    let mut rng = ChaCha8Rng::seed_from_u64(10);
    let x = Mat::from_fn(20, 2, |_, _| rng.random::<f64>());
    let data = Dataset::new(x, vec![0.0; 20]).unwrap();
    assert!(matches!(
        GridData::from_dataset(&data),
        Err(GpError::Unsupported(_))
    ));
    // A duplicated cell.
    let x = Mat::from_fn(4, 2, |i, c| if c == 0 { (i % 2) as f64 } else { 0.0 });
    let data = Dataset::new(x, vec![0.0; 4]).unwrap();
    assert!(matches!(
        GridData::from_dataset(&data),
        Err(GpError::InvalidInput(_))
    ));
    // 3-D inputs.
    let x = Mat::from_fn(4, 3, |i, _| i as f64);
    let data = Dataset::new(x, vec![0.0; 4]).unwrap();
    assert!(GridData::from_dataset(&data).is_err());
}

#[test]
fn model_condition_dispatches_to_kronecker() {
    let g = grid(2, 12, &[(1, 5)], 11);
    let data = g.to_dataset().unwrap();
    let spec = ModelSpec::new(Method::Kronecker).check().unwrap();
    let h0 = model::initial_hyperparameters(&spec, &data).unwrap();
    assert_eq!(h0.log_ell.len(), 2);
    assert!(h0.to_vec().iter().all(|v| v.is_finite()));
    let post = model::condition(&spec, &data, &hyp_ard()).unwrap();
    let direct = KronPosterior::new(&g, &hyp_ard(), &Priors::default()).unwrap();
    assert_eq!(post.nlml(), direct.nlml());
    assert_eq!(post.points_used(), 23);
    let xs = test_points(&g);
    assert_eq!(
        post.predict(xs.as_ref()).unwrap(),
        direct.predict(xs.as_ref()).unwrap()
    );
}

#[test]
fn bad_hyperparameters_and_test_points_are_errors_not_nans() {
    let g = grid(2, 5, &[], 12);
    let mut h = hyp_ard();
    h.log_sn = f64::NEG_INFINITY;
    assert!(KronPosterior::new(&g, &h, &Priors::default()).is_err());
    h = hyp_ard();
    h.log_ell = vec![0.0; 3];
    assert!(KronPosterior::new(&g, &h, &Priors::default()).is_err());
    let post = KronPosterior::new(&g, &hyp_ard(), &Priors::default()).unwrap();
    let bad = Mat::from_fn(1, 2, |_, _| f64::NAN);
    assert!(post.predict(bad.as_ref()).is_err());
    let wrong = Mat::zeros(1, 3);
    assert!(post.predict(wrong.as_ref()).is_err());
}

#[test]
fn fit_lowers_the_nlml_and_keeps_clamped_parameters() {
    use sqdm_gp::types::FitBudget;
    let g = grid(2, 25, &[(0, 3), (1, 17)], 13);
    let data = g.to_dataset().unwrap();
    let mut spec = ModelSpec::new(Method::Kronecker);
    spec.priors = Priors(vec![(ParamRef::LogSn, Prior::Clamped(0.05f64.ln()))]);
    let spec = spec.check().unwrap();
    let mut h0 = model::initial_hyperparameters(&spec, &data).unwrap();
    // Compare against the start the optimiser sees: the clamped parameter at its value.
    h0.log_sn = 0.05f64.ln();
    let start = model::condition(&spec, &data, &h0).unwrap().nlml();
    let budget = FitBudget {
        max_evals: 40,
        deadline: None,
    };
    let (post, report) = model::fit(&spec, &data, &h0, &budget).unwrap();
    assert!(
        report.nlml < start - 1.0,
        "fit {} vs start {start}",
        report.nlml
    );
    assert_eq!(report.nlml, post.nlml());
    assert!(report.evals <= 40 && report.evals > 0);
    assert_eq!(report.hyperparameters.log_sn, 0.05f64.ln());
    let again = KronPosterior::new(&g, &report.hyperparameters, &spec.priors).unwrap();
    assert_eq!(again.nlml(), report.nlml);
}

#[test]
fn evenly_spaced_grid_equals_dense_exact_gp() {
    // Pixel pitch 1 at an offset, like a scan: the correlation factors come from a lag table.
    let mut rng = ChaCha8Rng::seed_from_u64(14);
    let xs: Vec<f64> = (0..30).map(|j| 100.0 + j as f64).collect();
    let ys: Vec<f64> = vec![7.0, 8.0];
    let values = Mat::from_fn(2, 30, |i, j| {
        (0.2 * xs[j]).sin() + 0.1 * i as f64 + 0.02 * rng.random::<f64>()
    });
    let mut valid = vec![true; 60];
    valid[33] = false;
    let g = GridData::new(xs, ys, values, valid).unwrap();
    let mut h = hyp_ard();
    h.log_ell = vec![3.0f64.ln(), 2.0f64.ln()];
    compare_with_dense(&g, &h);
}
