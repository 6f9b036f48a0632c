//! What the ESC's lag in FITC's likelihood costs: one NLML + gradient evaluation and one fit at
//! the default budget, plain and lagged (`y = ff + L (f - ff)`, `log tau` learned), at R1
//! (63-pixel lines, 5 lines: n = 315, m = 105) and R2 (200-pixel lines: n = 1000, m = 333).
//! Each pair is measured interleaved in one run (medians of this thread's CPU time, so other
//! jobs on a shared machine do not count), and the summary prints the ratio.
//!
//! `cargo bench -p sqdm-gp --bench gp_fitc_lag`

use std::time::Duration;

use faer::Mat;
use sqdm_gp::fitc::{Fitc, FitcEvaluator, LagInput, evenly_spread_subset};
use sqdm_gp::lag::{LagData, LagLine, LagOperator};
use sqdm_gp::lagfit::TauSpec;
use sqdm_gp::model::{self as gpm};
use sqdm_gp::prior::Prior;
use sqdm_gp::spec::{ModelSpec, inducing_count};
use sqdm_gp::types::{Dataset, FitBudget, Hyperparameters, Method};

/// A smooth surface in volts at (x, y) in pixels, as `gp_fitc`'s.
fn surface(x: f64, y: f64, width: f64) -> f64 {
    let bx = x - 0.6 * width;
    let by = y - 3.0;
    let w = 0.15 * width;
    0.5 + 0.05 * (x / 17.0).sin() * (y / 23.0).cos()
        + 0.03 * (-(bx * bx + by * by) / (2.0 * w * w)).exp()
        + 0.002 * (1000.0 * (0.7 * x + 1.3 * y + 0.1)).sin()
}

/// Five lines of a `width`-pixel scan at 30 s per 63 lines' forward and backward scan
/// (dwell = 30 / (2 * 63 * width) s), each measured through a 40 ms lag with the line before
/// as feedforward.
fn lagged(width: usize) -> (Dataset, LagData) {
    let count = 5;
    let n = width * count;
    let x = Mat::from_fn(n, 2, |i, j| {
        if j == 0 {
            (i % width) as f64
        } else {
            (i / width) as f64
        }
    });
    let dwell = 30.0 / (2.0 * 63.0 * width as f64);
    let lines = vec![
        LagLine {
            len: width,
            pixel_dwell_s: dwell,
        };
        count
    ];
    let f: Vec<f64> = (0..n)
        .map(|i| surface(x[(i, 0)], x[(i, 1)], width as f64))
        .collect();
    let ff: Vec<f64> = (0..n)
        .map(|i| surface(x[(i, 0)], x[(i, 1)] - 1.0, width as f64))
        .collect();
    let op = LagOperator::new(&lines, 0.04f64.ln()).expect("lag");
    let mut e: Vec<f64> = f.iter().zip(&ff).map(|(a, b)| a - b).collect();
    op.apply(&mut e);
    let y = ff.iter().zip(&e).map(|(a, b)| a + b).collect();
    (
        Dataset::new(x, y).expect("finite"),
        LagData {
            lines,
            feedforward: ff,
        },
    )
}

fn thread_cpu() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid timespec to write to.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    assert_eq!(rc, 0, "thread CPU clock");
    Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
}

/// Medians of `a` and `b` over `reps` interleaved runs (after one warm-up of each), in ms.
fn pair(reps: usize, mut a: impl FnMut(), mut b: impl FnMut()) -> (f64, f64) {
    a();
    b();
    let (mut ta, mut tb) = (Vec::new(), Vec::new());
    for _ in 0..reps {
        let t0 = thread_cpu();
        a();
        let t1 = thread_cpu();
        b();
        let t2 = thread_cpu();
        ta.push(t1 - t0);
        tb.push(t2 - t1);
    }
    ta.sort();
    tb.sort();
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    (ms(ta[reps / 2]), ms(tb[reps / 2]))
}

fn main() {
    println!("== gp_fitc_lag: plain vs lagged FITC, medians of thread CPU time, interleaved ==");
    if let Ok(l) = std::fs::read_to_string("/proc/loadavg") {
        println!("load average: {}", l.trim());
    }
    let spec = ModelSpec::new(Method::Fitc).check().expect("spec");
    for (name, width, reps) in [("R1", 63, 41), ("R2", 200, 15)] {
        let (data, lag) = lagged(width);
        let m = inducing_count(data.len(), 1.0 / 3.0);
        let z = evenly_spread_subset(data.x.as_ref(), m);
        let hyp = Hyperparameters {
            log_ell: vec![8.0f64.ln()],
            log_sf: 0.05f64.ln(),
            log_sn: 0.005f64.ln(),
            mean: 0.5,
            points: None,
        };
        let op = LagOperator::new(&lag.lines, 0.04f64.ln()).expect("lag");
        let (mut e1, mut e2) = (FitcEvaluator::default(), FitcEvaluator::default());
        let mut g1 = vec![0.0; 4 + 2 * m];
        let mut g2 = vec![0.0; 5 + 2 * m];
        let (plain, lagged_ms) = pair(
            reps,
            || {
                e1.nlml(data.x.as_ref(), &data.y, z.as_ref(), &hyp, Some(&mut g1))
                    .expect("plain");
            },
            || {
                let input = LagInput {
                    op: &op,
                    feedforward: &lag.feedforward,
                };
                e2.nlml_lagged(
                    data.x.as_ref(),
                    &data.y,
                    z.as_ref(),
                    &hyp,
                    input,
                    Some(&mut g2),
                )
                .expect("lagged");
            },
        );
        println!(
            "{name} (n = {}, m = {m}) one NLML + gradient: plain {plain:.2} ms, lagged {lagged_ms:.2} ms ({:.3}x)",
            data.len(),
            lagged_ms / plain
        );
        let mut init = gpm::initial_hyperparameters(&spec, &data).expect("init");
        init.log_ell = vec![8.0f64.ln()];
        let budget = FitBudget::default();
        let tau = TauSpec {
            log_tau: 0.04f64.ln(),
            prior: Prior::Gaussian {
                mean: 0.04f64.ln(),
                std: 2f64.ln(),
            },
        };
        let (fp, fl) = pair(
            reps.min(9),
            || {
                gpm::fit(&spec, &data, &init, &budget).expect("plain fit");
            },
            || {
                Fitc.fit_lagged(&spec, &data, &init, &lag, &tau, &budget)
                    .expect("lagged fit");
            },
        );
        let backward_ms = 30.0 / 63.0 / 2.0 * 1e3;
        println!(
            "{name} fit at the default budget ({} evaluations): plain {fp:.1} ms, lagged {fl:.1} ms ({:.3}x; the difference is {:.1} % of the {backward_ms:.0} ms backward scan of a 63-line image at 30 s)",
            budget.max_evals,
            fl / fp,
            100.0 * (fl - fp) / backward_ms
        );
    }
}
