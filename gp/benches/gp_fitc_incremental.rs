//! The pixel path at R2 (200-pixel lines, a 5-line window: n = 1000, m = 333): one pixel in
//! (rank-one update, and the downdate of the oldest pixel) + the next pixel predicted, against a
//! fresh FITC conditioning of the same window + the same prediction, side by side in one run.
//! Also the service's case: the tracked rest-of-line + next-line prediction after a pixel.
//!
//! Criterion groups first, then a summary of wall and thread-CPU p50/p99 over many pixels and
//! the ratio. `GP_FITC_INC_BENCH=summary` runs only the summary. The summary also covers the
//! other two pixel models at the same size: SSGPR (`IncrementalSsgpr`, m = 333 spectral points,
//! the session's default ratio 1/3, i.e. 666 features) and the sliding-window exact GP
//! (`IncrementalExact`, n = 1000), each against its own fresh conditioning in the same run.
//!
//! `GP_FITC_INC_BENCH=profile-fitc` (or `-ssgpr`, `-sod`) runs only `GP_INC_PIXELS` (default
//! 200) pixels of one model after its window is full, each through [`pixel`], so a profiler can
//! count that function alone (`valgrind --tool=callgrind --toggle-collect='*pixel*'`).

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::Criterion;
use faer::Mat;
use sqdm_gp::exact::{ExactPosterior, IncrementalExact};
use sqdm_gp::fitc::{FitcEvaluator, IncrementalFitc, evenly_spread_subset};
use sqdm_gp::incremental::{IncrementalModel, IncrementalOptions, WindowPosterior};
use sqdm_gp::prior::Priors;
use sqdm_gp::ssgpr::{IncrementalSsgpr, SsgprPosterior};
use sqdm_gp::types::{Dataset, Hyperparameters, Posterior};

const WIDTH: usize = 200;
const LINES: usize = 5;
const M: usize = 333;

/// The same closed-form surface as `gp_fitc.rs`.
fn surface(x: f64, y: f64) -> f64 {
    let width = WIDTH as f64;
    let bx = x - 0.6 * width;
    let by = y - 3.0;
    let w = 0.15 * width;
    0.5 + 0.05 * (x / 17.0).sin() * (y / 23.0).cos()
        + 0.03 * (-(bx * bx + by * by) / (2.0 * w * w)).exp()
        + 0.002 * (1000.0 * (0.7 * x + 1.3 * y + 0.1)).sin()
}

fn pos(k: usize) -> [f64; 2] {
    [(k % WIDTH) as f64, (k / WIDTH) as f64]
}

fn hyp() -> Hyperparameters {
    Hyperparameters {
        log_ell: vec![8.0f64.ln()],
        log_sf: 0.05f64.ln(),
        log_sn: 0.005f64.ln(),
        mean: 0.5,
        points: None,
    }
}

/// A full window (pixels `0..n`) and its inducing inputs (evenly spread through it).
fn setup(max_updates: usize) -> (IncrementalFitc, usize) {
    let n = WIDTH * LINES;
    let x = Mat::from_fn(n, 2, |i, j| pos(i)[j]);
    let z = evenly_spread_subset(x.as_ref(), M);
    let opts = IncrementalOptions {
        max_updates,
        ..Default::default()
    };
    let mut inc = IncrementalFitc::new(&hyp(), z.as_ref(), n, opts).expect("model");
    for k in 0..n {
        let p = pos(k);
        inc.push(&p, surface(p[0], p[1])).expect("push");
    }
    (inc, n)
}

fn one(k: usize) -> Mat<f64> {
    let p = pos(k);
    Mat::from_fn(1, 2, |_, j| p[j])
}

/// Pixel `k` in (the oldest out), pixel `k + 1` predicted.
fn step(inc: &mut IncrementalFitc, k: usize) -> f64 {
    let p = pos(k);
    inc.push(&p, surface(p[0], p[1])).expect("push");
    inc.predict(one(k + 1).as_ref()).expect("predict").mean[0]
}

/// The same window conditioned afresh, pixel `k + 1` predicted.
fn fresh(ev: &mut FitcEvaluator, inc: &IncrementalFitc, k: usize) -> f64 {
    let (x, y) = inc.window();
    let post = ev
        .posterior(x.as_ref(), &y, inc.inducing(), inc.hyperparameters(), 0.0)
        .expect("fresh");
    post.predict(one(k + 1).as_ref()).expect("predict").mean[0]
}

/// The rest of line `line` from pixel `from` on and the whole next line.
fn rest_and_next(k: usize) -> Mat<f64> {
    let line = k / WIDTH;
    let start = line * WIDTH;
    Mat::from_fn(2 * WIDTH, 2, |i, j| pos(start + i)[j])
}

fn thread_cpu() -> Option<Duration> {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid timespec to write to.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    (rc == 0).then(|| Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32))
}

/// Wall and thread-CPU samples of `f(i)` for `i in 0..reps`.
fn samples<F: FnMut(usize)>(reps: usize, mut f: F) -> (Vec<Duration>, Vec<Duration>) {
    let (mut wall, mut cpu) = (Vec::with_capacity(reps), Vec::with_capacity(reps));
    for i in 0..reps {
        let (w0, c0) = (Instant::now(), thread_cpu());
        f(i);
        wall.push(w0.elapsed());
        cpu.push(match (c0, thread_cpu()) {
            (Some(a), Some(b)) => b - a,
            _ => Duration::ZERO,
        });
    }
    wall.sort();
    cpu.sort();
    (wall, cpu)
}

fn pct(v: &[Duration], p: f64) -> f64 {
    let i = ((v.len() as f64 - 1.0) * p).round() as usize;
    v[i].as_secs_f64() * 1e6
}

fn summary() {
    // Incremental: 3000 pixels (15 lines) at the default stability bound, refactorisations
    // included in the distribution where they fall.
    let (mut inc, n) = setup(IncrementalOptions::default().max_updates);
    let (w_inc, c_inc) = samples(3000, |i| {
        black_box(step(&mut inc, n + i));
    });
    let refactors = inc.refactors();
    // Tracked: the service's answer (rest of line + next line, mean and variance) per pixel.
    let (mut inc2, n2) = setup(IncrementalOptions::default().max_updates);
    let mut tracked_line = usize::MAX;
    let (w_tr, c_tr) = samples(1000, |i| {
        let k = n2 + i;
        if k / WIDTH != tracked_line {
            tracked_line = k / WIDTH;
            inc2.track(rest_and_next(k).as_ref()).expect("track");
        }
        let p = pos(k);
        inc2.push(&p, surface(p[0], p[1])).expect("push");
        let from = k % WIDTH + 1;
        black_box(inc2.predict_tracked(from..2 * WIDTH).expect("tracked"));
    });
    // Fresh conditioning of the same window, 40 pixels.
    let (inc3, n3) = setup(usize::MAX);
    // A new evaluator per sample: one kept across samples would see the same window again and
    // reuse its factors (`FitcEvaluator::posterior`'s cache), measuring no conditioning at all.
    let (w_fr, c_fr) = samples(40, |i| {
        black_box(fresh(&mut FitcEvaluator::default(), &inc3, n3 + i));
    });
    print_row("incremental_update_predict_next", &w_inc, &c_inc);
    print_row(
        "incremental_update_predict_tracked_rest_and_next",
        &w_tr,
        &c_tr,
    );
    print_row("fresh_condition_predict_next", &w_fr, &c_fr);
    println!(
        "R2 ratio fresh/incremental (p50 wall) = {:.0}x, (p50 cpu) = {:.0}x; refactors during the 3000 pixels: {refactors:?}",
        pct(&w_fr, 0.5) / pct(&w_inc, 0.5),
        pct(&c_fr, 0.5) / pct(&c_inc, 0.5)
    );
    println!(
        "R2 memory of the incremental model with a 400-point tracked set: {} KiB",
        inc2.memory_bytes() / 1024
    );
}

/// A full window of pixels `0..n`: its inputs and values.
fn window_data() -> (Mat<f64>, Vec<f64>, usize) {
    let n = WIDTH * LINES;
    let x = Mat::from_fn(n, 2, |i, j| pos(i)[j]);
    let y = (0..n).map(|i| surface(pos(i)[0], pos(i)[1])).collect();
    (x, y, n)
}

/// SSGPR's hyperparameters with `M` spectral points drawn from a fixed seed (N(0, I), as the
/// method's initialisation draws them).
fn ssgpr_hyp() -> Hyperparameters {
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    Hyperparameters {
        points: Some(Mat::from_fn(M, 2, |_, _| StandardNormal.sample(&mut rng))),
        ..hyp()
    }
}

fn print_row(name: &str, w: &[Duration], c: &[Duration]) {
    println!(
        "R2 {name}: wall p50 {:.1} us p99 {:.1} us | thread cpu p50 {:.1} us p99 {:.1} us ({} samples)",
        pct(w, 0.5),
        pct(w, 0.99),
        pct(c, 0.5),
        pct(c, 0.99),
        w.len()
    );
}

/// The summary rows of one pixel model, `new` an empty model with a window of `n`, on the full
/// window `(x, y)`: pixel in (oldest out) + next pixel predicted, the tracked rest-of-line +
/// next-line answer, and `fresh` (pixel index -> a fresh conditioning + predict).
fn model_summary<M: IncrementalModel, P>(
    label: &str,
    prefix: &str,
    new: impl Fn() -> M,
    fresh: impl Fn(usize) -> P,
    x: &Mat<f64>,
    y: &[f64],
    n: usize,
) {
    let mut inc = new();
    inc.reset_window(x.as_ref(), y).expect("window");
    let (w_inc, c_inc) = samples(1000, |i| {
        let p = pos(n + i);
        inc.push(&p, surface(p[0], p[1])).expect("push");
        black_box(inc.predict(one(n + i + 1).as_ref()).expect("predict"));
    });
    let refactors = inc.refactors();
    let mut inc2 = new();
    inc2.reset_window(x.as_ref(), y).expect("window");
    let mut line = usize::MAX;
    let (w_tr, c_tr) = samples(600, |i| {
        let k = n + i;
        if k / WIDTH != line {
            line = k / WIDTH;
            inc2.track(rest_and_next(k).as_ref()).expect("track");
        }
        let p = pos(k);
        inc2.push(&p, surface(p[0], p[1])).expect("push");
        black_box(
            inc2.predict_tracked(k % WIDTH + 1..2 * WIDTH)
                .expect("tracked"),
        );
    });
    let (w_fr, c_fr) = samples(20, |i| {
        black_box(fresh(n + i));
    });
    print_row(
        &format!("{prefix}_incremental_update_predict_next"),
        &w_inc,
        &c_inc,
    );
    print_row(
        &format!("{prefix}_incremental_update_predict_tracked_rest_and_next"),
        &w_tr,
        &c_tr,
    );
    print_row(
        &format!("{prefix}_fresh_condition_predict_next"),
        &w_fr,
        &c_fr,
    );
    println!(
        "R2 {label} ratio fresh/incremental (p50 cpu) = {:.0}x; refactors during the 1000 pixels: \
         {:?}; memory with the tracked set {} KiB",
        pct(&c_fr, 0.5) / pct(&c_inc, 0.5),
        refactors,
        inc2.memory_bytes() / 1024
    );
}

/// The SSGPR and sliding-window exact pixel models, each against its own fresh conditioning.
fn summary_ssgpr_sod() {
    let (x, y, n) = window_data();
    let opts = IncrementalOptions::default();
    let h = ssgpr_hyp();
    model_summary(
        "SSGPR",
        "ssgpr",
        || IncrementalSsgpr::new(&h, n, opts).expect("model"),
        |k| {
            SsgprPosterior::new(
                &Dataset {
                    x: x.clone(),
                    y: y.clone(),
                },
                &h,
                &Priors::default(),
            )
            .expect("fresh")
            .predict(one(k).as_ref())
            .expect("predict")
        },
        &x,
        &y,
        n,
    );
    model_summary(
        "SoD",
        "sod",
        || IncrementalExact::new(&hyp(), 2, n, opts).expect("model"),
        |k| {
            ExactPosterior::new(x.as_ref(), &y, &hyp(), &Priors::default())
                .expect("fresh")
                .predict(one(k).as_ref())
                .expect("predict")
        },
        &x,
        &y,
        n,
    );
}

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("R2_pixel");
    group.sample_size(20);
    let (mut inc, n) = setup(IncrementalOptions::default().max_updates);
    let mut k = n;
    group.bench_function("incremental_update_predict_next", |b| {
        b.iter(|| {
            k += 1;
            black_box(step(&mut inc, k))
        })
    });
    let (inc3, n3) = setup(usize::MAX);
    group.bench_function("fresh_condition_predict_next", |b| {
        b.iter(|| black_box(fresh(&mut FitcEvaluator::default(), &inc3, n3)))
    });
    group.finish();
}

/// One pixel in (the oldest out) and the next predicted: the unit a profiler counts.
#[inline(never)]
fn pixel<M: IncrementalModel>(inc: &mut M, k: usize) -> f64 {
    let p = pos(k);
    inc.push(&p, surface(p[0], p[1])).expect("push");
    inc.predict(one(k + 1).as_ref()).expect("predict").mean[0]
}

/// `GP_INC_PIXELS` pixels of `inc` (a full window of `n`) through [`pixel`].
fn profile<M: IncrementalModel>(mut inc: M, n: usize) {
    let pixels = std::env::var("GP_INC_PIXELS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(200);
    let mut acc = 0.0;
    for i in 0..pixels {
        acc += pixel(&mut inc, n + i);
    }
    println!(
        "{pixels} pixels, mean of the predictions {:.6}",
        acc / pixels as f64
    );
}

fn main() {
    let mode = std::env::var("GP_FITC_INC_BENCH").unwrap_or_default();
    if let Some(model) = mode.strip_prefix("profile-") {
        let (x, y, n) = window_data();
        let opts = IncrementalOptions::default();
        match model {
            "fitc" => profile(setup(opts.max_updates).0, n),
            "ssgpr" => {
                let mut inc = IncrementalSsgpr::new(&ssgpr_hyp(), n, opts).expect("model");
                inc.reset_window(x.as_ref(), &y).expect("window");
                profile(inc, n)
            }
            "sod" => {
                let mut inc = IncrementalExact::new(&hyp(), 2, n, opts).expect("model");
                inc.reset_window(x.as_ref(), &y).expect("window");
                profile(inc, n)
            }
            other => panic!("GP_FITC_INC_BENCH=profile-{other}: fitc, ssgpr or sod"),
        }
        return;
    }
    if mode != "summary" {
        let mut c = Criterion::default().configure_from_args();
        bench(&mut c);
        c.final_summary();
    }
    summary();
    summary_ssgpr_sod();
}
