//! SSGPR: analytic gradients against finite differences, the NLML and predictions against a
//! dense GP with the sparse-spectrum covariance, seeded initialisation, fitting, bad inputs.

use std::time::Instant;

use faer::prelude::Solve;
use faer::{Mat, Side};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use sqdm_gp::minimize::Objective;
use sqdm_gp::model;
use sqdm_gp::prior::{ParamRef, Prior, Priors};
use sqdm_gp::spec::ModelSpec;
use sqdm_gp::ssgpr::{self, SsgprObjective};
use sqdm_gp::types::{Dataset, FitBudget, Hyperparameters, KernelForm, Method};

fn truth(a: f64, b: f64) -> f64 {
    (0.9 * a).sin() + 0.5 * (1.3 * b).cos() + 0.3
}

/// n seeded points in [0, 5]^2 with noisy smooth targets.
fn data(n: usize, seed: u64, noise: f64) -> Dataset {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let x = Mat::from_fn(n, 2, |_, _| rng.random_range(0.0..5.0));
    let y = (0..n)
        .map(|i| truth(x[(i, 0)], x[(i, 1)]) + noise * rng.sample::<f64, _>(StandardNormal))
        .collect();
    Dataset::new(x, y).unwrap()
}

fn random_hyp(n_ell: usize, m: usize, seed: u64) -> Hyperparameters {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Hyperparameters {
        log_ell: (0..n_ell).map(|_| rng.random_range(0.0..0.7)).collect(),
        log_sf: rng.random_range(-0.3..0.3),
        log_sn: rng.random_range(-2.0..-1.0),
        mean: rng.random_range(-0.5..0.5),
        points: Some(Mat::from_fn(m, 2, |_, _| rng.sample(StandardNormal))),
    }
}

fn spec(kernel: KernelForm, priors: Priors) -> sqdm_gp::spec::CheckedSpec {
    let mut s = ModelSpec::new(Method::Ssgpr);
    s.kernel = kernel;
    s.priors = priors;
    s.seed = 11;
    s.check().unwrap()
}

fn check_gradient(n_ell: usize, priors: &Priors, seed: u64) {
    let d = data(40, seed, 0.1);
    let hyp = random_hyp(n_ell, 7, seed + 100);
    let layout = hyp.layout(2);
    let theta = hyp.to_vec();
    let mut obj = SsgprObjective::new(&d, layout, priors);
    let mut g = vec![0.0; theta.len()];
    obj.eval(&theta, &mut g).unwrap();
    let clamped: Vec<usize> = priors
        .0
        .iter()
        .filter(|(_, p)| matches!(p, Prior::Clamped(_)))
        .map(|(r, _)| match r {
            ParamRef::LogSf => layout.log_sf(),
            ParamRef::LogSn => layout.log_sn(),
            ParamRef::Mean => layout.mean(),
            ParamRef::LogEll(_) => unreachable!("not used here"),
        })
        .collect();
    let gmax = g.iter().fold(0.0f64, |a, v| a.max(v.abs()));
    let mut scratch = vec![0.0; theta.len()];
    for i in 0..theta.len() {
        if clamped.contains(&i) {
            assert_eq!(g[i], 0.0, "clamped parameter {i} has a gradient");
            continue;
        }
        let h = 1e-5;
        let mut tp = theta.clone();
        tp[i] += h;
        let fp = obj.eval(&tp, &mut scratch).unwrap();
        let mut tm = theta.clone();
        tm[i] -= h;
        let fm = obj.eval(&tm, &mut scratch).unwrap();
        let fd = (fp - fm) / (2.0 * h);
        let err = (g[i] - fd).abs() / fd.abs().max(1e-3 * gmax);
        assert!(
            err < 1e-6,
            "n_ell {n_ell}, param {i}: analytic {} vs FD {fd} (rel {err:e})",
            g[i]
        );
    }
}

#[test]
fn gradient_matches_finite_differences_iso_and_ard() {
    check_gradient(1, &Priors::default(), 1);
    check_gradient(2, &Priors::default(), 2);
}

#[test]
fn gradient_matches_finite_differences_with_priors() {
    let priors = Priors(vec![
        (
            ParamRef::LogEll(None),
            Prior::Gaussian {
                mean: 0.5,
                std: 0.3,
            },
        ),
        (
            ParamRef::LogSn,
            Prior::Gaussian {
                mean: -2.0,
                std: 0.5,
            },
        ),
        (
            ParamRef::Mean,
            Prior::Gaussian {
                mean: 0.0,
                std: 1.0,
            },
        ),
        (ParamRef::LogSf, Prior::Clamped(0.1)),
    ]);
    check_gradient(1, &priors, 3);
    check_gradient(2, &priors, 4);
}

/// The dense GP with covariance sf^2/m sum_r cos(w_r^T (a - b)) + sn^2 I, w_r = s_r ./ ell.
struct Dense {
    w: Vec<[f64; 2]>,
    sf2: f64,
}

impl Dense {
    fn new(h: &Hyperparameters) -> Self {
        let p = h.points.as_ref().unwrap();
        let ell = |k: usize| h.log_ell[k.min(h.log_ell.len() - 1)].exp();
        Self {
            w: (0..p.nrows())
                .map(|r| [p[(r, 0)] / ell(0), p[(r, 1)] / ell(1)])
                .collect(),
            sf2: (2.0 * h.log_sf).exp(),
        }
    }
    fn k(&self, a: (f64, f64), b: (f64, f64)) -> f64 {
        let s: f64 = self
            .w
            .iter()
            .map(|w| (w[0] * (a.0 - b.0) + w[1] * (a.1 - b.1)).cos())
            .sum();
        self.sf2 / self.w.len() as f64 * s
    }
}

#[test]
fn nlml_and_predictions_equal_dense_gp() {
    for n_ell in [1, 2] {
        let d = data(50, 5 + n_ell as u64, 0.1);
        let hyp = random_hyp(n_ell, 8, 77 + n_ell as u64);
        let n = d.len();
        let dense = Dense::new(&hyp);
        let sn2 = (2.0 * hyp.log_sn).exp();
        let pt = |i: usize| (d.x[(i, 0)], d.x[(i, 1)]);
        let k = Mat::from_fn(n, n, |i, j| {
            dense.k(pt(i), pt(j)) + if i == j { sn2 } else { 0.0 }
        });
        let llt = k.llt(Side::Lower).unwrap();
        let r = Mat::from_fn(n, 1, |i, _| d.y[i] - hyp.mean);
        let alpha = llt.solve(&r);
        let quad: f64 = (0..n).map(|i| r[(i, 0)] * alpha[(i, 0)]).sum();
        let logdet: f64 = (0..n).map(|i| llt.L()[(i, i)].ln()).sum::<f64>() * 2.0;
        let want = 0.5 * quad + 0.5 * logdet + 0.5 * n as f64 * (2.0 * std::f64::consts::PI).ln();
        let got = ssgpr::nlml(&d, &hyp, &Priors::default()).unwrap();
        assert!(
            (got - want).abs() < 1e-9 * want.abs(),
            "NLML {got} vs dense {want}"
        );

        let sp = spec(KernelForm::Ard, Priors::default());
        let post = model::condition(&sp, &d, &hyp).unwrap();
        assert!((post.nlml() - want).abs() < 1e-9 * want.abs());
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let xs = Mat::from_fn(20, 2, |_, _| rng.random_range(-1.0..6.0));
        let pred = post.predict(xs.as_ref()).unwrap();
        assert_eq!(pred.noise_var, sn2);
        for t in 0..xs.nrows() {
            let ps = (xs[(t, 0)], xs[(t, 1)]);
            let ks = Mat::from_fn(n, 1, |i, _| dense.k(ps, pt(i)));
            let v = llt.solve(&ks);
            let mean = hyp.mean + (0..n).map(|i| ks[(i, 0)] * alpha[(i, 0)]).sum::<f64>();
            let var = dense.k(ps, ps) - (0..n).map(|i| ks[(i, 0)] * v[(i, 0)]).sum::<f64>();
            assert!(
                (pred.mean[t] - mean).abs() < 1e-9,
                "mean {} vs {mean}",
                pred.mean[t]
            );
            assert!(
                (pred.var[t] - var.max(0.0)).abs() < 1e-9 * dense.sf2,
                "var {} vs {var}",
                pred.var[t]
            );
            assert!(pred.var[t] >= 0.0);
        }
    }
}

#[test]
fn initialisation_is_seeded_and_deterministic() {
    let d = data(60, 21, 0.05);
    let sp = spec(KernelForm::Isotropic, Priors::default());
    let a = model::initial_hyperparameters(&sp, &d).unwrap();
    let b = model::initial_hyperparameters(&sp, &d).unwrap();
    assert_eq!(a, b);
    let p = a.points.as_ref().unwrap();
    assert_eq!((p.nrows(), p.ncols()), (20, 2));
    assert_eq!(a.log_ell.len(), 1);
    assert!((a.log_sn - (a.log_sf.exp() / 10.0).ln()).abs() < 1e-12);
    let ymean = d.y.iter().sum::<f64>() / d.len() as f64;
    assert!((a.mean - ymean).abs() < 1e-12);
    let mut other = ModelSpec::new(Method::Ssgpr);
    other.seed = 12;
    let c = model::initial_hyperparameters(&other.check().unwrap(), &d).unwrap();
    assert_ne!(a.points, c.points);
    // The kept draw is the best NLML of the INIT_DRAWS draws of the seeded ChaCha8 stream.
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let nlmls: Vec<f64> = (0..ssgpr::INIT_DRAWS)
        .map(|_| {
            let mut h = a.clone();
            h.points = Some(Mat::from_fn(20, 2, |_, _| rng.sample(StandardNormal)));
            ssgpr::nlml(&d, &h, &Priors::default()).unwrap()
        })
        .collect();
    let f_best = ssgpr::nlml(&d, &a, &Priors::default()).unwrap();
    let min = nlmls.iter().cloned().fold(f64::INFINITY, f64::min);
    assert_eq!(f_best, min);
    assert!(nlmls.iter().any(|f| *f > min), "all draws equal?");
    let ard =
        model::initial_hyperparameters(&spec(KernelForm::Ard, Priors::default()), &d).unwrap();
    assert_eq!(ard.log_ell.len(), 2);
}

#[test]
fn fit_reduces_nlml_and_predicts_held_out_points() {
    let all = data(180, 31, 0.02);
    let (n_train, n_test) = (150, 30);
    let train = Dataset::new(
        Mat::from_fn(n_train, 2, |i, j| all.x[(i, j)]),
        all.y[..n_train].to_vec(),
    )
    .unwrap();
    let xs = Mat::from_fn(n_test, 2, |i, j| all.x[(n_train + i, j)]);
    let sp = spec(KernelForm::Isotropic, Priors::default());
    let init = model::initial_hyperparameters(&sp, &train).unwrap();
    let nlml0 = model::condition(&sp, &train, &init).unwrap().nlml();
    let budget = FitBudget {
        max_evals: 100,
        deadline: None,
    };
    let (post, report) = model::fit(&sp, &train, &init, &budget).unwrap();
    assert!(report.evals <= 100 && report.evals > 1);
    assert!(!report.deadline_hit);
    assert!(report.nlml < nlml0 - 10.0, "{} -> {}", nlml0, report.nlml);
    assert_eq!(post.nlml(), report.nlml);
    assert_eq!(post.hyperparameters(), &report.hyperparameters);
    let direct = ssgpr::nlml(&train, &report.hyperparameters, &Priors::default()).unwrap();
    assert!((direct - report.nlml).abs() < 1e-9 * direct.abs());
    let pred = post.predict(xs.as_ref()).unwrap();
    let rmse = ((0..n_test)
        .map(|i| (pred.mean[i] - truth(xs[(i, 0)], xs[(i, 1)])).powi(2))
        .sum::<f64>()
        / n_test as f64)
        .sqrt();
    let (ym, yv) = {
        let m = train.y.iter().sum::<f64>() / n_train as f64;
        (
            m,
            train.y.iter().map(|v| (v - m).powi(2)).sum::<f64>() / n_train as f64,
        )
    };
    assert!(ym.is_finite());
    assert!(
        rmse < 0.1 * yv.sqrt(),
        "held-out RMSE {rmse}, target std {}",
        yv.sqrt()
    );
    assert!(pred.var.iter().all(|v| v.is_finite() && *v >= 0.0));
}

#[test]
fn fit_honours_clamps_budget_and_deadline() {
    let d = data(60, 41, 0.05);
    let priors = Priors(vec![(ParamRef::LogSn, Prior::Clamped(-2.5))]);
    let sp = spec(KernelForm::Ard, priors);
    let init = model::initial_hyperparameters(&sp, &d).unwrap();
    assert_eq!(init.log_sn, -2.5);
    let (_, rep) = model::fit(
        &sp,
        &d,
        &init,
        &FitBudget {
            max_evals: 15,
            deadline: None,
        },
    )
    .unwrap();
    assert_eq!(rep.hyperparameters.log_sn, -2.5);
    assert!(rep.evals <= 15);
    let (_, rep) = model::fit(
        &sp,
        &d,
        &init,
        &FitBudget {
            max_evals: 100,
            deadline: Some(Instant::now()),
        },
    )
    .unwrap();
    assert!(rep.deadline_hit && rep.evals == 1);
    assert_eq!(rep.hyperparameters, init);
    let (_, rep) = model::fit(
        &sp,
        &d,
        &init,
        &FitBudget {
            max_evals: 0,
            deadline: None,
        },
    )
    .unwrap();
    assert_eq!(rep.evals, 0);
    assert_eq!(rep.hyperparameters, init);
}

#[test]
fn bad_inputs_error_without_panicking() {
    let d = data(30, 51, 0.05);
    let sp = spec(KernelForm::Isotropic, Priors::default());
    let good = random_hyp(1, 5, 3);
    let mut no_points = good.clone();
    no_points.points = None;
    let mut wrong_dim = good.clone();
    wrong_dim.points = Some(Mat::zeros(5, 3));
    let mut wrong_ell = good.clone();
    wrong_ell.log_ell = vec![0.0; 3];
    let mut nan = good.clone();
    nan.log_sf = f64::NAN;
    let mut huge = good.clone();
    huge.log_sn = 800.0;
    let mut tiny = good.clone();
    tiny.log_sn = -800.0;
    let mut empty = good.clone();
    empty.points = Some(Mat::zeros(0, 2));
    for h in [
        &no_points, &wrong_dim, &wrong_ell, &nan, &huge, &tiny, &empty,
    ] {
        assert!(model::condition(&sp, &d, h).is_err(), "{h:?}");
        assert!(
            model::fit(&sp, &d, h, &FitBudget::default()).is_err(),
            "{h:?}"
        );
    }
    let post = model::condition(&sp, &d, &good).unwrap();
    assert!(post.predict(Mat::<f64>::zeros(4, 3).as_ref()).is_err());
    let mut xs = Mat::<f64>::zeros(2, 2);
    xs[(1, 0)] = f64::INFINITY;
    assert!(post.predict(xs.as_ref()).is_err());
    // Extreme but finite parameters give a value or an error, never NaN.
    let mut wild = good.clone();
    wild.log_ell = vec![-30.0];
    wild.log_sf = 30.0;
    if let Ok(p) = model::condition(&sp, &d, &wild) {
        assert!(p.nlml().is_finite());
        let pr = p.predict(d.x.as_ref()).unwrap();
        assert!(pr.mean.iter().chain(&pr.var).all(|v| v.is_finite()));
    }
}
