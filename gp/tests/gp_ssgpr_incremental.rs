//! The incremental (pixel-by-pixel) SSGPR posterior against a fresh conditioning
//! ([`SsgprPosterior`]) on the same window: over hundreds of rank-one updates and downdates,
//! through the stability and the downdate-fallback refactorisations, with new
//! hyperparameters, and never a NaN.

use faer::Mat;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use sqdm_gp::incremental::{IncrementalModel, IncrementalOptions, WindowPosterior};
use sqdm_gp::prior::Priors;
use sqdm_gp::ssgpr::{IncrementalSsgpr, SsgprPosterior};
use sqdm_gp::types::{Dataset, Hyperparameters, Posterior};

mod common;

use common::{WIDTH, max_gap, pixel, test_inputs};

/// `m` spectral points (scaled by ell, so N(0, I)) drawn from `seed`.
fn hyp_with(m: usize, seed: u64) -> Hyperparameters {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Hyperparameters {
        log_ell: vec![3.0f64.ln()],
        log_sf: 0.3f64.ln(),
        log_sn: 0.02f64.ln(),
        mean: 0.4,
        points: Some(Mat::from_fn(m, 2, |_, _| StandardNormal.sample(&mut rng))),
    }
}

fn hyp() -> Hyperparameters {
    hyp_with(20, 11)
}

/// Largest absolute difference of mean and variance between `inc` and a fresh SSGPR
/// conditioning on its window, at `xs`.
fn gap(inc: &IncrementalSsgpr, xs: &Mat<f64>) -> (f64, f64) {
    let (x, y) = inc.window();
    let fresh =
        SsgprPosterior::new(&Dataset { x, y }, inc.hyperparameters(), &Priors::default()).unwrap();
    let a = fresh.predict(xs.as_ref()).unwrap();
    let b = inc.predict(xs.as_ref()).unwrap();
    assert_eq!(a.noise_var, b.noise_var);
    (max_gap(&a.mean, &b.mean), max_gap(&a.var, &b.var))
}

#[test]
fn hundreds_of_updates_equal_a_fresh_conditioning() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let cap = 4 * WIDTH;
    let opts = IncrementalOptions {
        max_updates: usize::MAX,
        ..Default::default()
    };
    let mut inc = IncrementalSsgpr::new(&hyp(), cap, opts).unwrap();
    let mut worst = (0.0f64, 0.0f64);
    let mut checks = 0;
    for k in 0..(16 * WIDTH) {
        let (x, v) = pixel(k, &mut rng);
        inc.push(&x, v).unwrap();
        assert!(inc.len() <= cap);
        if k % 37 == 0 || k == 16 * WIDTH - 1 {
            let xs = test_inputs(k / WIDTH, k % WIDTH);
            let (dm, dv) = gap(&inc, &xs);
            worst = (worst.0.max(dm), worst.1.max(dv));
            checks += 1;
        }
    }
    assert!(checks > 10);
    // 384 adds and 288 drops, all rank-one: the first push is the only factorisation.
    assert_eq!(inc.generation(), 1);
    assert_eq!(
        inc.updates_since_refactor(),
        16 * WIDTH - 1 + (16 * WIDTH - cap)
    );
    assert!(worst.0 < 1e-9 && worst.1 < 1e-9, "worst gap {worst:?}");
}

#[test]
fn tracked_predictions_follow_the_updates() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let cap = 3 * WIDTH;
    let opts = IncrementalOptions {
        max_updates: usize::MAX,
        ..Default::default()
    };
    let mut inc = IncrementalSsgpr::new(&hyp(), cap, opts).unwrap();
    let mut worst = 0.0f64;
    for line in 0..10 {
        let xs = test_inputs(line, 0);
        inc.track(xs.as_ref()).unwrap();
        for px in 0..WIDTH {
            let (x, v) = pixel(line * WIDTH + px, &mut rng);
            inc.push(&x, v).unwrap();
            let rest = (px + 1)..xs.nrows();
            let got = inc.predict_tracked(rest.clone()).unwrap();
            let sub = Mat::from_fn(rest.len(), 2, |i, j| xs[(rest.start + i, j)]);
            let want = inc.predict(sub.as_ref()).unwrap();
            worst = worst
                .max(max_gap(&got.mean, &want.mean))
                .max(max_gap(&got.var, &want.var));
        }
    }
    assert_eq!(inc.generation(), 1, "no refactorisation expected");
    assert!(worst < 1e-9, "tracked vs direct: {worst:e}");
    let (dm, dv) = gap(&inc, &test_inputs(9, 5));
    assert!(dm < 1e-9 && dv < 1e-9);
    // The tracked set against a fresh conditioning too.
    let (x, y) = inc.window();
    let fresh = SsgprPosterior::new(&Dataset { x, y }, &hyp(), &Priors::default()).unwrap();
    let xs = test_inputs(9, 0);
    let a = fresh.predict(xs.as_ref()).unwrap();
    let b = inc.predict_tracked(0..xs.nrows()).unwrap();
    assert!(max_gap(&a.mean, &b.mean) < 1e-9 && max_gap(&a.var, &b.var) < 1e-9);
}

#[test]
fn the_stability_bound_refactors_and_stays_exact() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let opts = IncrementalOptions {
        max_updates: 50,
        ..Default::default()
    };
    let mut inc = IncrementalSsgpr::new(&hyp(), 2 * WIDTH, opts).unwrap();
    inc.track(test_inputs(7, 0).as_ref()).unwrap();
    for k in 0..(8 * WIDTH) {
        let (x, v) = pixel(k, &mut rng);
        inc.push(&x, v).unwrap();
        assert!(inc.updates_since_refactor() < 50);
    }
    assert!(inc.refactors().stability >= 4, "{:?}", inc.refactors());
    let (dm, dv) = gap(&inc, &test_inputs(7, 3));
    assert!(dm < 1e-9 && dv < 1e-9);
    let direct = inc.predict(test_inputs(7, 0).as_ref()).unwrap();
    let tracked = inc.predict_tracked(0..2 * WIDTH).unwrap();
    assert!(max_gap(&direct.mean, &tracked.mean) < 1e-9);
}

#[test]
fn a_downdate_that_would_lose_definiteness_refactors_instead() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    // A tolerance above any possible 1 - phi^T A^-1 phi (which is < 1): every downdate is
    // judged unsafe, so every drop takes the fallback path.
    let opts = IncrementalOptions {
        downdate_tol: 1.0,
        ..Default::default()
    };
    let mut inc = IncrementalSsgpr::new(&hyp(), WIDTH, opts).unwrap();
    for k in 0..(3 * WIDTH) {
        let (x, v) = pixel(k, &mut rng);
        inc.push(&x, v).unwrap();
    }
    assert_eq!(inc.refactors().fallback, 2 * WIDTH as u64);
    assert_eq!(inc.len(), WIDTH);
    let (dm, dv) = gap(&inc, &test_inputs(2, 4));
    assert!(dm < 1e-9 && dv < 1e-9);
    inc.pop_oldest().unwrap();
    assert_eq!(inc.refactors().fallback, 2 * WIDTH as u64 + 1);
    assert_eq!(inc.len(), WIDTH - 1);
    let (dm, dv) = gap(&inc, &test_inputs(2, 4));
    assert!(dm < 1e-9 && dv < 1e-9);
}

#[test]
fn a_real_loss_of_definiteness_is_caught() {
    // Almost no noise (lambda ~ 3e-12) and fewer points (10) than features (60): each point's
    // leverage phi^T A^-1 phi is 1 - O(lambda), so dropping it leaves A - phi phi^T singular to
    // rounding (36 of the 290 drops here). Those must refactor, and nothing is ever a NaN. (At
    // a condition number ~1e12 no two evaluation orders agree to 1e-9, a fresh conditioning's
    // included: the equality is pinned by the well-conditioned tests.)
    let mut h = hyp_with(30, 12);
    h.log_sn = 1e-7f64.ln();
    let mut inc = IncrementalSsgpr::new(&h, 10, Default::default()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let xs = test_inputs(0, 0);
    for k in 0..300 {
        let (x, v) = pixel(k, &mut rng);
        inc.push(&x, v).unwrap();
        let p = inc.predict(xs.as_ref()).unwrap();
        assert!(p.mean.iter().chain(&p.var).all(|v| v.is_finite()));
        assert!(p.var.iter().all(|&v| v >= 0.0));
    }
    assert!(
        inc.refactors().fallback > 0,
        "no fallback: {:?}",
        inc.refactors()
    );
}

#[test]
fn new_hyperparameters_refactor_onto_the_same_window() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut inc = IncrementalSsgpr::new(&hyp(), 2 * WIDTH, Default::default()).unwrap();
    inc.track(test_inputs(4, 0).as_ref()).unwrap();
    for k in 0..(5 * WIDTH) {
        let (x, v) = pixel(k, &mut rng);
        inc.push(&x, v).unwrap();
    }
    let window = inc.window();
    let mut h = hyp_with(25, 13);
    h.log_ell = vec![2.0f64.ln()];
    h.mean = 0.35;
    let before = inc.generation();
    inc.set_hyperparameters(&h, None).unwrap();
    assert_eq!(inc.generation(), before + 1);
    assert_eq!(inc.refactors().requested, 1);
    assert_eq!(inc.hyperparameters(), &h);
    assert_eq!(inc.window(), window);
    let (dm, dv) = gap(&inc, &test_inputs(4, 0));
    assert!(dm < 1e-9 && dv < 1e-9);
    // The tracked set moved with it.
    let direct = inc.predict(test_inputs(4, 0).as_ref()).unwrap();
    let tracked = inc.predict_tracked(0..2 * WIDTH).unwrap();
    assert!(max_gap(&direct.mean, &tracked.mean) < 1e-9);
    assert!(max_gap(&direct.var, &tracked.var) < 1e-9);
    // Bad hyperparameters: refused, the old model stays.
    let mut bad = h.clone();
    bad.log_sn = f64::NAN;
    assert!(inc.set_hyperparameters(&bad, None).is_err());
    let mut no_points = h.clone();
    no_points.points = None;
    assert!(inc.set_hyperparameters(&no_points, None).is_err());
    assert_eq!(inc.hyperparameters(), &h);
}

#[test]
fn never_a_nan_and_bad_points_change_nothing() {
    let mut h = hyp();
    h.log_sn = 1e-6f64.ln();
    let mut inc = IncrementalSsgpr::new(&h, 30, Default::default()).unwrap();
    let xs = test_inputs(1, 0);
    // Empty window: the prior (mean c, latent variance sf^2).
    let p = inc.predict(xs.as_ref()).unwrap();
    assert!(p.mean.iter().all(|&m| m == h.mean));
    assert!(p.var.iter().all(|&v| (v - 0.09).abs() < 1e-12));
    for k in 0..400 {
        // The same few positions over and over, with jumping values.
        let x = [(k % 3) as f64, 1.0];
        inc.push(&x, if k % 2 == 0 { 1e3 } else { -1e3 }).unwrap();
        let p = inc.predict(xs.as_ref()).unwrap();
        assert!(p.mean.iter().chain(&p.var).all(|v| v.is_finite()));
        assert!(p.var.iter().all(|&v| v >= 0.0));
    }
    let (len, gen_, win) = (inc.len(), inc.generation(), inc.window());
    let before = inc.predict(xs.as_ref()).unwrap();
    assert!(inc.push(&[f64::NAN, 0.0], 1.0).is_err());
    assert!(inc.push(&[0.0, 0.0], f64::INFINITY).is_err());
    assert!(inc.push(&[0.0], 1.0).is_err());
    assert_eq!(
        (inc.len(), inc.generation(), inc.window()),
        (len, gen_, win)
    );
    assert_eq!(inc.predict(xs.as_ref()).unwrap(), before);
    let bad = Mat::from_fn(1, 2, |_, _| f64::NAN);
    assert!(inc.predict(bad.as_ref()).is_err());
    assert!(inc.predict_tracked(0..1).is_err(), "nothing tracked");
    assert!(IncrementalSsgpr::new(&h, 0, Default::default()).is_err());
}
