//! The incremental (pixel-by-pixel) FITC posterior against a fresh conditioning on the same
//! window: over hundreds of rank-one updates and downdates, through the stability and the
//! downdate-fallback refactorisations, with new hyperparameters, and never a NaN.

use faer::Mat;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sqdm_gp::fitc::{FitcEvaluator, IncrementalFitc};
use sqdm_gp::incremental::{IncrementalModel, IncrementalOptions, WindowPosterior};
use sqdm_gp::types::{Hyperparameters, Posterior};

mod common;

use common::{WIDTH, pixel, test_inputs};

fn hyp() -> Hyperparameters {
    Hyperparameters {
        log_ell: vec![3.0f64.ln()],
        log_sf: 0.3f64.ln(),
        log_sn: 0.02f64.ln(),
        mean: 0.4,
        points: None,
    }
}

/// Inducing inputs on a grid covering lines `0..lines`.
fn grid(lines: usize) -> Mat<f64> {
    let per = WIDTH / 3;
    Mat::from_fn(per * lines, 2, |k, j| {
        if j == 0 {
            (3 * (k % per)) as f64 + 1.0
        } else {
            (k / per) as f64
        }
    })
}

/// Largest absolute difference of mean and variance between `inc` and a fresh conditioning on
/// its window, at `xs`.
fn gap(inc: &IncrementalFitc, xs: &Mat<f64>) -> (f64, f64) {
    let (x, y) = inc.window();
    let fresh = FitcEvaluator::default()
        .posterior(x.as_ref(), &y, inc.inducing(), inc.hyperparameters(), 0.0)
        .unwrap();
    let a = fresh.predict(xs.as_ref()).unwrap();
    let b = inc.predict(xs.as_ref()).unwrap();
    let dm = a
        .mean
        .iter()
        .zip(&b.mean)
        .map(|(p, q)| (p - q).abs())
        .fold(0.0, f64::max);
    let dv = a
        .var
        .iter()
        .zip(&b.var)
        .map(|(p, q)| (p - q).abs())
        .fold(0.0, f64::max);
    (dm, dv)
}

#[test]
fn hundreds_of_updates_equal_a_fresh_conditioning() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let z = grid(20);
    let cap = 4 * WIDTH;
    let opts = IncrementalOptions {
        max_updates: usize::MAX,
        ..Default::default()
    };
    let mut inc = IncrementalFitc::new(&hyp(), z.as_ref(), cap, opts).unwrap();
    let mut worst = (0.0f64, 0.0f64);
    for k in 0..(16 * WIDTH) {
        let (x, v) = pixel(k, &mut rng);
        inc.push(&x, v).unwrap();
        assert!(inc.len() <= cap);
        if k % 37 == 0 || k == 16 * WIDTH - 1 {
            let line = k / WIDTH;
            let xs = test_inputs(line, k % WIDTH);
            let (dm, dv) = gap(&inc, &xs);
            worst = (worst.0.max(dm), worst.1.max(dv));
        }
    }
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
    let z = grid(12);
    let cap = 3 * WIDTH;
    let opts = IncrementalOptions {
        max_updates: usize::MAX,
        ..Default::default()
    };
    let mut inc = IncrementalFitc::new(&hyp(), z.as_ref(), cap, opts).unwrap();
    let mut worst = 0.0f64;
    for line in 0..10 {
        let xs = test_inputs(line, 0);
        inc.track(xs.as_ref()).unwrap();
        for px in 0..WIDTH {
            let (x, v) = pixel(line * WIDTH + px, &mut rng);
            inc.push(&x, v).unwrap();
            // The rest of this line and the next, from the tracked set.
            let rest = (px + 1)..xs.nrows();
            let got = inc.predict_tracked(rest.clone()).unwrap();
            let sub = Mat::from_fn(rest.len(), 2, |i, j| xs[(rest.start + i, j)]);
            let want = inc.predict(sub.as_ref()).unwrap();
            for (a, b) in got
                .mean
                .iter()
                .zip(&want.mean)
                .chain(got.var.iter().zip(&want.var))
            {
                worst = worst.max((a - b).abs());
            }
        }
    }
    assert_eq!(inc.generation(), 1, "no refactorisation expected");
    assert!(worst < 1e-9, "tracked vs direct: {worst:e}");
    let (dm, dv) = gap(&inc, &test_inputs(9, 5));
    assert!(dm < 1e-9 && dv < 1e-9);
}

#[test]
fn the_stability_bound_refactors_and_stays_exact() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let z = grid(10);
    let opts = IncrementalOptions {
        max_updates: 50,
        ..Default::default()
    };
    let mut inc = IncrementalFitc::new(&hyp(), z.as_ref(), 2 * WIDTH, opts).unwrap();
    for k in 0..(8 * WIDTH) {
        let (x, v) = pixel(k, &mut rng);
        inc.push(&x, v).unwrap();
        assert!(inc.updates_since_refactor() < 50);
    }
    assert!(inc.refactors().stability >= 4, "{:?}", inc.refactors());
    let (dm, dv) = gap(&inc, &test_inputs(7, 3));
    assert!(dm < 1e-9 && dv < 1e-9);
}

#[test]
fn a_downdate_that_would_lose_definiteness_refactors_instead() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let z = grid(8);
    // A tolerance above any possible 1 - |La^-1 w|^2 (which is < 1): every downdate is judged
    // unsafe, so every drop takes the fallback path.
    let opts = IncrementalOptions {
        downdate_tol: 1.0,
        ..Default::default()
    };
    let mut inc = IncrementalFitc::new(&hyp(), z.as_ref(), WIDTH, opts).unwrap();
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
}

#[test]
fn new_hyperparameters_refactor_onto_the_same_window() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let z = grid(8);
    let mut inc = IncrementalFitc::new(&hyp(), z.as_ref(), 2 * WIDTH, Default::default()).unwrap();
    for k in 0..(5 * WIDTH) {
        let (x, v) = pixel(k, &mut rng);
        inc.push(&x, v).unwrap();
    }
    let mut h = hyp();
    h.log_ell = vec![2.0f64.ln()];
    h.mean = 0.35;
    let z2 = Mat::from_fn(z.nrows(), 2, |i, j| z[(i, j)] + 0.5);
    let before = inc.generation();
    inc.set_hyperparameters(&h, Some(z2.as_ref())).unwrap();
    assert_eq!(inc.generation(), before + 1);
    assert_eq!(inc.refactors().requested, 1);
    assert_eq!(inc.hyperparameters().mean, 0.35);
    let (dm, dv) = gap(&inc, &test_inputs(4, 0));
    assert!(dm < 1e-9 && dv < 1e-9);
    // Bad hyperparameters: refused, the old model stays.
    let mut bad = h.clone();
    bad.log_sn = f64::NAN;
    assert!(inc.set_hyperparameters(&bad, Some(z2.as_ref())).is_err());
    assert_eq!(inc.hyperparameters().mean, 0.35);
}

#[test]
fn never_a_nan_and_bad_points_change_nothing() {
    let z = grid(4);
    let mut h = hyp();
    h.log_sn = 1e-6f64.ln(); // almost noiseless: A badly conditioned by repeats
    let mut inc = IncrementalFitc::new(&h, z.as_ref(), 30, Default::default()).unwrap();
    let xs = test_inputs(1, 0);
    // Empty window: the prior.
    let p = inc.predict(xs.as_ref()).unwrap();
    assert!(p.mean.iter().all(|&m| m == h.mean));
    for k in 0..400 {
        // The same few positions over and over, with jumping values.
        let x = [(k % 3) as f64, 1.0];
        inc.push(&x, if k % 2 == 0 { 1e3 } else { -1e3 }).unwrap();
        let p = inc.predict(xs.as_ref()).unwrap();
        assert!(p.mean.iter().chain(&p.var).all(|v| v.is_finite()));
        assert!(p.var.iter().all(|&v| v >= 0.0));
    }
    let (len, gen_) = (inc.len(), inc.generation());
    assert!(inc.push(&[f64::NAN, 0.0], 1.0).is_err());
    assert!(inc.push(&[0.0, 0.0], f64::INFINITY).is_err());
    assert!(inc.push(&[0.0], 1.0).is_err());
    assert_eq!((inc.len(), inc.generation()), (len, gen_));
    let bad = Mat::from_fn(1, 2, |_, _| f64::NAN);
    assert!(inc.predict(bad.as_ref()).is_err());
    assert!(inc.predict_tracked(0..1).is_err(), "nothing tracked");
}
