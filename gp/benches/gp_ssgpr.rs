//! SSGPR cost at the paper's two settings: R1 (63-pixel lines, n = 315 = 5 lines, m = 105) and
//! R2 (200-pixel lines, n = 1000, m = 333). Measures one NLML + gradient evaluation and a full
//! per-line update: a warm-started fit with the default budget (100 evaluations) on the newest
//! five lines, then the prediction of the next line.
//!
//! `cargo bench -p sqdm-gp --bench gp_ssgpr` (add `-- cpu/` or `-- wall/` for one clock). Each group runs
//! under two clocks: `wall/` (criterion's default) and `cpu/` (this thread's CPU time).

use std::hint::black_box;
use std::sync::OnceLock;
use std::time::Duration;

use criterion::measurement::{Measurement, ValueFormatter, WallTime};
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use faer::Mat;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use sqdm_gp::model;
use sqdm_gp::prior::Priors;
use sqdm_gp::spec::{CheckedSpec, ModelSpec};
use sqdm_gp::ssgpr;
use sqdm_gp::types::{Dataset, FitBudget, Hyperparameters, Method};

const LINES: usize = 5;

/// A smooth dip-and-ridge surface in pixel units, with measurement noise.
fn surface(px: f64, line: f64, width: f64) -> f64 {
    let (u, v) = (px / width, line / width);
    (-((u - 0.5).powi(2) + (v - 0.02).powi(2)) / 0.02).exp() + 0.3 * (6.0 * u + 2.0 * v).sin()
}

/// Lines `first..first + count` of a `width`-pixel scan.
fn lines(width: usize, first: usize, count: usize, rng: &mut ChaCha8Rng) -> Dataset {
    let n = width * count;
    let x = Mat::from_fn(n, 2, |i, j| {
        if j == 0 {
            (i % width) as f64
        } else {
            (first + i / width) as f64
        }
    });
    let y = (0..n)
        .map(|i| {
            let e: f64 = StandardNormal.sample(rng);
            surface(x[(i, 0)], x[(i, 1)], width as f64) + 0.01 * e
        })
        .collect();
    Dataset::new(x, y).unwrap()
}

struct Setting {
    name: &'static str,
    spec: CheckedSpec,
    /// The newest five lines.
    data: Dataset,
    /// The next line's inputs.
    next: Mat<f64>,
    /// Hyperparameters fitted on the previous window: the warm start.
    warm: Hyperparameters,
}

fn setting(name: &'static str, width: usize) -> Setting {
    let mut rng = ChaCha8Rng::seed_from_u64(width as u64);
    let spec = ModelSpec::new(Method::Ssgpr).check().unwrap();
    let prev = lines(width, 0, LINES, &mut rng);
    let init = model::initial_hyperparameters(&spec, &prev).unwrap();
    let (_, rep) = model::fit(&spec, &prev, &init, &FitBudget::default()).unwrap();
    let data = lines(width, 1, LINES, &mut rng);
    let next = Mat::from_fn(
        width,
        2,
        |i, j| if j == 0 { i as f64 } else { (1 + LINES) as f64 },
    );
    Setting {
        name,
        spec,
        data,
        next,
        warm: rep.hyperparameters,
    }
}

fn settings() -> &'static [Setting; 2] {
    static S: OnceLock<[Setting; 2]> = OnceLock::new();
    S.get_or_init(|| [setting("R1", 63), setting("R2", 200)])
}

/// Thread CPU time (ns) from `/proc/thread-self/schedstat`: on a machine shared with other
/// jobs it is far less noisy than wall time, which it reports alongside.
struct CpuTime;

fn thread_cpu_ns() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| {
            s.split_whitespace()
                .next()
                .and_then(|v| v.parse::<f64>().ok())
        })
        .unwrap_or(f64::NAN)
}

impl Measurement for CpuTime {
    type Intermediate = f64;
    type Value = f64;
    fn start(&self) -> f64 {
        thread_cpu_ns()
    }
    fn end(&self, i: f64) -> f64 {
        thread_cpu_ns() - i
    }
    fn add(&self, a: &f64, b: &f64) -> f64 {
        a + b
    }
    fn zero(&self) -> f64 {
        0.0
    }
    fn to_f64(&self, v: &f64) -> f64 {
        *v
    }
    fn formatter(&self) -> &dyn ValueFormatter {
        static WALL: WallTime = WallTime;
        WALL.formatter()
    }
}

fn bench<M: Measurement>(c: &mut Criterion<M>, clock: &str) {
    let settings = settings();
    let mut g = c.benchmark_group(format!("{clock}/ssgpr_nlml_grad"));
    g.sample_size(20)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(5));
    for s in settings {
        g.bench_with_input(BenchmarkId::from_parameter(s.name), s, |b, s| {
            b.iter(|| {
                ssgpr::nlml_and_gradient(black_box(&s.data), &s.warm, &Priors::default()).unwrap()
            })
        });
    }
    g.finish();
    let mut g = c.benchmark_group(format!("{clock}/ssgpr_nlml_only"));
    g.sample_size(20)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(5));
    for s in settings {
        g.bench_with_input(BenchmarkId::from_parameter(s.name), s, |b, s| {
            b.iter(|| ssgpr::nlml(black_box(&s.data), &s.warm, &Priors::default()).unwrap())
        });
    }
    g.finish();
    let mut g = c.benchmark_group(format!("{clock}/ssgpr_line_update"));
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(10));
    for s in settings {
        g.bench_with_input(BenchmarkId::from_parameter(s.name), s, |b, s| {
            b.iter(|| {
                let (post, rep) =
                    model::fit(&s.spec, black_box(&s.data), &s.warm, &FitBudget::default())
                        .unwrap();
                let pred = post.predict(s.next.as_ref()).unwrap();
                (rep.evals, pred)
            })
        });
    }
    g.finish();
}

fn wall(c: &mut Criterion) {
    bench(c, "wall");
}

fn cpu(c: &mut Criterion<CpuTime>) {
    bench(c, "cpu");
}

criterion_group!(wall_benches, wall);
criterion_group! {
    name = cpu_benches;
    config = Criterion::default().with_measurement(CpuTime);
    targets = cpu
}
criterion_main!(wall_benches, cpu_benches);
