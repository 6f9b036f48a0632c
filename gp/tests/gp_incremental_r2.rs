//! The three incremental pixel models at the size of a production (R2) scan, with the default
//! `IncrementalOptions`: a window of n = 1000 points (five 200-pixel lines), m = 333 inducing
//! inputs (FITC) or spectral points (SSGPR), 3000 pixels streamed (3000 adds and 2000 drops, so
//! the default bound of 2000 rank-one changes conditions the window afresh at least twice), the
//! tracked test set (rest of the line and the next line) re-made at each line as the session
//! does. At checkpoints spread over the run, and just before each stability refactorisation
//! (where rounding has accumulated most), the incremental posterior, direct and tracked, is
//! compared with a fresh conditioning on the same window.
//!
//! Stated tolerance: mean within 1e-9 V and latent variance within 1e-9 V^2 of the fresh
//! conditioning (the largest gap over the test points), on a surface of 0.1 V features with
//! 1 mV noise.

use faer::Mat;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, StandardNormal};
use sqdm_gp::exact::{ExactPosterior, IncrementalExact};
use sqdm_gp::fitc::{FitcEvaluator, IncrementalFitc};
use sqdm_gp::incremental::{IncrementalModel, IncrementalOptions, WindowPosterior};
use sqdm_gp::prior::Priors;
use sqdm_gp::ssgpr::{IncrementalSsgpr, SsgprPosterior};
use sqdm_gp::types::{Dataset, Hyperparameters, Posterior, Predictive};

/// Pixels per line (R2).
const W: usize = 200;
/// The window: five lines, FITC's and SSGPR's active set at R2.
const CAP: usize = 5 * W;
/// Inducing inputs or spectral points, n / 3.
const M: usize = 333;
/// Lines streamed.
const LINES: usize = 15;
/// Largest gap to a fresh conditioning, V (mean) and V^2 (variance).
const TOL: f64 = 1e-9;

/// Pixel `k` of the raster: position (pixels) and a smooth 0.1 V surface plus 1 mV noise.
fn pixel(k: usize, rng: &mut ChaCha8Rng) -> ([f64; 2], f64) {
    let (x, y) = ((k % W) as f64, (k / W) as f64);
    let noise: f64 = Normal::new(0.0, 1e-3).unwrap().sample(rng);
    let v = -0.6 + 0.1 * (x / 17.0).sin() * (y / 3.0).cos() + 0.02 * (x / 53.0).cos() + noise;
    ([x, y], v)
}

/// The rest of line `line` from pixel `from` and the whole next line.
fn test_inputs(line: usize, from: usize) -> Mat<f64> {
    let n = (W - from) + W;
    Mat::from_fn(n, 2, |i, j| {
        let k = line * W + from + i;
        if j == 0 {
            (k % W) as f64
        } else {
            (k / W) as f64
        }
    })
}

fn hyp(ard: bool, points: Option<Mat<f64>>) -> Hyperparameters {
    Hyperparameters {
        log_ell: if ard {
            vec![8.0f64.ln(), 2.0f64.ln()]
        } else {
            vec![6.0f64.ln()]
        },
        log_sf: 0.1f64.ln(),
        log_sn: 1e-3f64.ln(),
        mean: -0.6,
        points,
    }
}

/// M inducing inputs on a 37 x 9 grid over the streamed lines (the window slides across them).
fn inducing() -> Mat<f64> {
    Mat::from_fn(M, 2, |k, j| {
        if j == 0 {
            (k % 37) as f64 * (W as f64 / 37.0) + 2.0
        } else {
            (k / 37) as f64 * (LINES as f64 / 9.0)
        }
    })
}

fn max_gap(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(p, q)| (p - q).abs())
        .fold(0.0, f64::max)
}

/// What one run saw.
#[derive(Debug, Default)]
struct Run {
    checks: usize,
    before_refactor: usize,
    worst_mean: f64,
    worst_var: f64,
}

impl Run {
    fn take(&mut self, fresh: &Predictive, got: &Predictive) {
        assert!(got.mean.iter().chain(&got.var).all(|v| v.is_finite()));
        self.worst_mean = self.worst_mean.max(max_gap(&fresh.mean, &got.mean));
        self.worst_var = self.worst_var.max(max_gap(&fresh.var, &got.var));
    }
}

/// Streams the raster into `$inc`, tracking each line's test set, and compares the direct and
/// tracked predictions with `$fresh(x, y, &inc)` (a fresh posterior on the window) at the
/// checkpoints. The three models share no trait, hence a macro.
macro_rules! stream_and_check {
    ($name:literal, $inc:expr, $fresh:expr) => {{
        let mut inc = $inc;
        let mut rng = ChaCha8Rng::seed_from_u64(22);
        let max_updates = IncrementalOptions::default().max_updates;
        let mut run = Run::default();
        let mut xs = test_inputs(0, 0);
        for k in 0..LINES * W {
            let (line, px) = (k / W, k % W);
            if px == 0 {
                xs = test_inputs(line, 0);
                inc.track(xs.as_ref()).unwrap();
            }
            let (x, v) = pixel(k, &mut rng);
            inc.push(&x, v).unwrap();
            assert!(inc.len() <= CAP);
            // A pixel in with the oldest out is two changes: the next push may refactor.
            let due = inc.updates_since_refactor() + 2 >= max_updates;
            if due || k % 211 == 0 || k + 1 == LINES * W {
                let (wx, wy) = inc.window();
                let fresh = $fresh(wx, wy, &inc);
                let rest = Mat::from_fn(xs.nrows() - px - 1, 2, |i, j| xs[(px + 1 + i, j)]);
                let want: Predictive = fresh.predict(rest.as_ref()).unwrap();
                run.take(&want, &inc.predict(rest.as_ref()).unwrap());
                run.take(&want, &inc.predict_tracked(px + 1..xs.nrows()).unwrap());
                run.checks += 1;
                run.before_refactor += usize::from(due);
            }
        }
        let counts = inc.refactors();
        eprintln!(
            "{}: {run:?}, refactors {counts:?}, generation {}",
            $name,
            inc.generation()
        );
        // The default bound was reached (the run went through it at production size) and each
        // time the window was compared just before it.
        assert!(counts.stability >= 2, "{counts:?}");
        assert!(run.before_refactor >= 2, "{run:?}");
        assert!(run.checks >= 15, "{run:?}");
        assert!(
            run.worst_mean < TOL && run.worst_var < TOL,
            "gap to a fresh conditioning {run:?}"
        );
    }};
}

#[test]
fn fitc_at_r2_equals_a_fresh_conditioning() {
    let z = inducing();
    let h = hyp(false, None);
    stream_and_check!(
        "FITC",
        IncrementalFitc::new(&h, z.as_ref(), CAP, IncrementalOptions::default()).unwrap(),
        |x: Mat<f64>, y: Vec<f64>, inc: &IncrementalFitc| FitcEvaluator::default()
            .posterior(x.as_ref(), &y, inc.inducing(), inc.hyperparameters(), 0.0)
            .unwrap()
    );
}

#[test]
fn ssgpr_at_r2_equals_a_fresh_conditioning() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let points = Mat::from_fn(M, 2, |_, _| StandardNormal.sample(&mut rng));
    let h = hyp(false, Some(points));
    stream_and_check!(
        "SSGPR",
        IncrementalSsgpr::new(&h, CAP, IncrementalOptions::default()).unwrap(),
        |x: Mat<f64>, y: Vec<f64>, inc: &IncrementalSsgpr| SsgprPosterior::new(
            &Dataset { x, y },
            inc.hyperparameters(),
            &Priors::default()
        )
        .unwrap()
    );
}

#[test]
fn sod_at_r2_equals_a_fresh_conditioning() {
    let h = hyp(true, None);
    stream_and_check!(
        "SoD",
        IncrementalExact::new(&h, 2, CAP, IncrementalOptions::default()).unwrap(),
        |x: Mat<f64>, y: Vec<f64>, inc: &IncrementalExact| ExactPosterior::new(
            x.as_ref(),
            &y,
            inc.hyperparameters(),
            &Priors::default()
        )
        .unwrap()
    );
}
