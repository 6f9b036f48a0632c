//! The incremental sliding-window exact GP (SoD's pixel path) against a fresh conditioning
//! ([`ExactPosterior`]) on the same window: over hundreds of appends and drops, with the
//! tracked test set, through the stability bound and the small-pivot fallback, with new
//! hyperparameters, and never a NaN.

use faer::Mat;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sqdm_gp::exact::{ExactPosterior, IncrementalExact};
use sqdm_gp::incremental::{IncrementalModel, IncrementalOptions, WindowPosterior};
use sqdm_gp::prior::Priors;
use sqdm_gp::types::{Hyperparameters, Posterior};

mod common;

use common::{WIDTH, max_gap, pixel, test_inputs};

fn hyp() -> Hyperparameters {
    Hyperparameters {
        log_ell: vec![3.0f64.ln(), 2.0f64.ln()],
        log_sf: 0.3f64.ln(),
        log_sn: 0.02f64.ln(),
        mean: 0.4,
        points: None,
    }
}

/// Largest absolute difference of mean and variance between `inc` and a fresh exact
/// conditioning on its window, at `xs`.
fn gap(inc: &IncrementalExact, xs: &Mat<f64>) -> (f64, f64) {
    let (x, y) = inc.window();
    let fresh =
        ExactPosterior::new(x.as_ref(), &y, inc.hyperparameters(), &Priors::default()).unwrap();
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
    let mut inc = IncrementalExact::new(&hyp(), 2, cap, opts).unwrap();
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
    // 384 appends and 288 drops (the store's block moved back to its corner 24 times on the
    // way): the first push is the only factorisation.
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
    let mut inc = IncrementalExact::new(&hyp(), 2, cap, opts).unwrap();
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
    // The tracked set against a fresh conditioning too.
    let (x, y) = inc.window();
    let fresh = ExactPosterior::new(x.as_ref(), &y, &hyp(), &Priors::default()).unwrap();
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
    let mut inc = IncrementalExact::new(&hyp(), 2, 2 * WIDTH, opts).unwrap();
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
    assert!(max_gap(&direct.var, &tracked.var) < 1e-9);
}

#[test]
fn a_pivot_judged_unsafe_refactors_instead() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    // A tolerance no pivot passes (d^2 <= sf^2 + sn^2): every append after the first takes
    // the fallback path.
    let opts = IncrementalOptions {
        downdate_tol: 1.0,
        ..Default::default()
    };
    let mut inc = IncrementalExact::new(&hyp(), 2, WIDTH, opts).unwrap();
    for k in 0..(3 * WIDTH) {
        let (x, v) = pixel(k, &mut rng);
        inc.push(&x, v).unwrap();
    }
    assert_eq!(inc.refactors().fallback, 3 * WIDTH as u64 - 1);
    assert_eq!(inc.len(), WIDTH);
    let (dm, dv) = gap(&inc, &test_inputs(2, 4));
    assert!(dm < 1e-9 && dv < 1e-9);
    // A drop is a rank-one update: never unsafe.
    inc.pop_oldest().unwrap();
    assert_eq!(inc.refactors().fallback, 3 * WIDTH as u64 - 1);
    assert_eq!(inc.len(), WIDTH - 1);
    let (dm, dv) = gap(&inc, &test_inputs(2, 4));
    assert!(dm < 1e-9 && dv < 1e-9);
}

#[test]
fn a_duplicate_input_at_tiny_noise_refactors_with_the_fresh_conditionings_jitter() {
    let mut h = hyp();
    h.log_sn = 1e-9f64.ln();
    let mut inc = IncrementalExact::new(&h, 2, 40, Default::default()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for k in 0..30 {
        let (x, v) = pixel(k, &mut rng);
        inc.push(&x, v).unwrap();
    }
    assert_eq!(inc.refactors().fallback, 0);
    // The same position again: its pivot is rounding.
    let (x, v) = pixel(29, &mut rng);
    inc.push(&x, v).unwrap();
    assert_eq!(inc.refactors().fallback, 1);
    let p = inc.predict(test_inputs(1, 0).as_ref()).unwrap();
    assert!(p.mean.iter().chain(&p.var).all(|v| v.is_finite()));
    // The refactor is the fresh conditioning's own factor (jitter included); at sn = 1e-9 the
    // system's condition number is ~1e10, and the two evaluate the mean in a different order
    // (`(L^-1 k)^T (L^-1 r)` against `k^T (L^-T L^-1 r)`), so they agree to ~1e-8 here.
    let (dm, dv) = gap(&inc, &test_inputs(1, 0));
    assert!(dm < 1e-7 && dv < 1e-9, "{dm:e} {dv:e}");
}

#[test]
fn new_hyperparameters_refactor_onto_the_same_window() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut inc = IncrementalExact::new(&hyp(), 2, 2 * WIDTH, Default::default()).unwrap();
    inc.track(test_inputs(4, 0).as_ref()).unwrap();
    for k in 0..(5 * WIDTH) {
        let (x, v) = pixel(k, &mut rng);
        inc.push(&x, v).unwrap();
    }
    let window = inc.window();
    let mut h = hyp();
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
    let direct = inc.predict(test_inputs(4, 0).as_ref()).unwrap();
    let tracked = inc.predict_tracked(0..2 * WIDTH).unwrap();
    assert!(max_gap(&direct.mean, &tracked.mean) < 1e-9);
    assert!(max_gap(&direct.var, &tracked.var) < 1e-9);
    let mut bad = h.clone();
    bad.log_sn = f64::NAN;
    assert!(inc.set_hyperparameters(&bad, None).is_err());
    assert_eq!(inc.hyperparameters(), &h);
}

#[test]
fn never_a_nan_and_bad_points_change_nothing() {
    let mut h = hyp();
    h.log_sn = 1e-6f64.ln();
    let mut inc = IncrementalExact::new(&h, 2, 30, Default::default()).unwrap();
    let xs = test_inputs(1, 0);
    let p = inc.predict(xs.as_ref()).unwrap();
    assert!(p.mean.iter().all(|&m| m == h.mean));
    assert!(p.var.iter().all(|&v| (v - 0.09).abs() < 1e-12));
    for k in 0..400 {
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
    assert!(IncrementalExact::new(&h, 2, 0, Default::default()).is_err());
}
