//! FITC speed at the paper's two sizes: R1 (63-pixel lines, 5 lines: n = 315, m = 105) and
//! R2 (200-pixel lines: n = 1000, m = 333).
//!
//! Criterion groups: one NLML + gradient evaluation (single-threaded and with faer on 2 rayon
//! threads), one full per-line update (new line in, warm-started fit with the default budget,
//! next line predicted), a GEMM of 2 n m^2 flops (for the physical-limit ratio), and the kernel
//! matrix built by direct loops vs the `|a|^2 + |b|^2 - 2 a.b` GEMM form.
//!
//! After criterion a summary prints medians measured side by side and the ratio of the FITC
//! evaluation to `4 n m^2` flops at the GEMM rate faer reaches here. `GP_FITC_BENCH=summary`
//! runs only the summary (what `scripts/bench_vs_gpy.py` uses).
//!
//! The data are a closed-form smooth surface (no RNG) so the Python script can rebuild them
//! exactly: `scripts/bench_vs_gpy.py` has the same formula.

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::Criterion;
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
use sqdm_gp::fitc::{FitcEvaluator, FitcOptions, evenly_spread_subset};
use sqdm_gp::kernel::{Jitter, SeKernel, scaled_exp_neg_half};
use sqdm_gp::model::{self as gpm};
use sqdm_gp::spec::ModelSpec;
use sqdm_gp::spec::inducing_count;
use sqdm_gp::types::{Dataset, FitBudget, Hyperparameters, Method};

/// The synthetic surface in volts at tip position (x, y) in nm (pixel pitch 1 nm): a smooth
/// background, one molecule-sized bump and a small deterministic high-frequency term standing
/// in for measurement noise.
fn surface(x: f64, y: f64, width: f64) -> f64 {
    let bx = x - 0.6 * width;
    let by = y - 3.0;
    let w = 0.15 * width;
    0.5 + 0.05 * (x / 17.0).sin() * (y / 23.0).cos()
        + 0.03 * (-(bx * bx + by * by) / (2.0 * w * w)).exp()
        + 0.002 * (1000.0 * (0.7 * x + 1.3 * y + 0.1)).sin()
}

/// Lines `first..first + count` of a `width`-pixel scan, line-major.
fn lines(width: usize, first: usize, count: usize) -> Dataset {
    let n = width * count;
    let x = Mat::from_fn(n, 2, |i, j| {
        if j == 0 {
            (i % width) as f64
        } else {
            (first + i / width) as f64
        }
    });
    let y = (0..n)
        .map(|i| surface(x[(i, 0)], x[(i, 1)], width as f64))
        .collect();
    Dataset::new(x, y).expect("finite data")
}

/// The fixed hyperparameters of the single-evaluation benchmark (also in the Python script).
fn eval_hyp() -> Hyperparameters {
    Hyperparameters {
        log_ell: vec![8.0f64.ln()],
        log_sf: 0.05f64.ln(),
        log_sn: 0.005f64.ln(),
        mean: 0.5,
        points: None,
    }
}

struct Size {
    name: &'static str,
    width: usize,
}

const SIZES: [Size; 2] = [
    Size {
        name: "R1",
        width: 63,
    },
    Size {
        name: "R2",
        width: 200,
    },
];

/// A per-line update: the model of lines 0..5 (fitted to convergence) is the warm start for
/// lines 1..6; the update fits with the default budget and predicts line 6.
struct LineUpdate {
    spec: sqdm_gp::spec::CheckedSpec,
    data: Dataset,
    warm: Hyperparameters,
    next: Mat<f64>,
}

impl LineUpdate {
    fn new(width: usize) -> Self {
        let spec = ModelSpec::new(Method::Fitc).check().unwrap();
        let first = lines(width, 0, 5);
        let init = gpm::initial_hyperparameters(&spec, &first).unwrap();
        let budget = FitBudget {
            max_evals: 300,
            deadline: None,
        };
        let (_, rep) = gpm::fit(&spec, &first, &init, &budget).unwrap();
        let data = lines(width, 1, 5);
        let next = lines(width, 6, 1).x;
        Self {
            spec,
            data,
            warm: rep.hyperparameters,
            next,
        }
    }

    fn run(&self) -> (f64, usize) {
        let (post, rep) =
            gpm::fit(&self.spec, &self.data, &self.warm, &FitBudget::default()).expect("fit");
        let p = post.predict(self.next.as_ref()).expect("predict");
        (p.mean[0], rep.evals)
    }
}

fn eval_setup(width: usize) -> (Dataset, Mat<f64>, Vec<f64>) {
    let data = lines(width, 0, 5);
    let m = inducing_count(data.len(), 1.0 / 3.0);
    let z = evenly_spread_subset(data.x.as_ref(), m);
    let g = vec![0.0; 4 + 2 * m];
    (data, z, g)
}

fn bench_eval(c: &mut Criterion) {
    let mut group = c.benchmark_group("fitc_nlml_grad");
    group
        .sample_size(20)
        .measurement_time(Duration::from_secs(4));
    for s in &SIZES {
        let (data, z, mut g) = eval_setup(s.width);
        let h = eval_hyp();
        for (pname, par) in [("seq", Par::Seq), ("rayon2", Par::rayon(2))] {
            let mut ev = FitcEvaluator::new(FitcOptions {
                par,
                ..FitcOptions::default()
            });
            group.bench_function(format!("{}/{pname}", s.name), |b| {
                b.iter(|| {
                    ev.nlml(data.x.as_ref(), &data.y, z.as_ref(), &h, Some(&mut g))
                        .unwrap()
                })
            });
        }
    }
    group.finish();
}

fn bench_update(c: &mut Criterion) {
    let mut group = c.benchmark_group("fitc_line_update");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(8));
    for s in &SIZES {
        let up = LineUpdate::new(s.width);
        group.bench_function(s.name, |b| b.iter(|| black_box(up.run())));
    }
    group.finish();
}

fn gemm_operands(n: usize, m: usize) -> (Mat<f64>, Mat<f64>, Mat<f64>) {
    let a = Mat::from_fn(m, n, |i, j| ((i * 7 + j * 3) % 11) as f64 * 0.1);
    let b = Mat::from_fn(n, m, |i, j| ((i * 5 + j * 2) % 13) as f64 * 0.1);
    (a, b, Mat::zeros(m, m))
}

fn bench_gemm(c: &mut Criterion) {
    let mut group = c.benchmark_group("gemm_2nm2");
    group
        .sample_size(20)
        .measurement_time(Duration::from_secs(3));
    for s in &SIZES {
        let n = 5 * s.width;
        let (a, b, mut d) = gemm_operands(n, inducing_count(n, 1.0 / 3.0));
        group.bench_function(s.name, |bch| {
            bch.iter(|| matmul(d.as_mut(), Accum::Replace, &a, &b, 1.0, Par::Seq))
        });
    }
    group.finish();
}

/// `K(A, B)` in the GEMM form `|a|^2 + |b|^2 - 2 a.b` (same vectorised exp as the direct form),
/// for comparison with [`SeKernel::cross_into`].
fn cross_gemm(kern: &SeKernel, a: &Mat<f64>, b: &Mat<f64>, out: &mut Mat<f64>) {
    let s: Vec<f64> = kern.inv_ell2.iter().map(|w| w.sqrt()).collect();
    let sa = Mat::from_fn(a.nrows(), a.ncols(), |i, j| a[(i, j)] * s[j]);
    let sb = Mat::from_fn(b.nrows(), b.ncols(), |i, j| b[(i, j)] * s[j]);
    let norms = |m: &Mat<f64>| -> Vec<f64> {
        (0..m.nrows())
            .map(|i| (0..m.ncols()).map(|j| m[(i, j)].powi(2)).sum())
            .collect()
    };
    let (na, nb) = (norms(&sa), norms(&sb));
    matmul(
        out.as_mut(),
        Accum::Replace,
        &sa,
        sb.transpose(),
        -2.0,
        Par::Seq,
    );
    for (j, nbj) in nb.iter().enumerate() {
        let col = out
            .col_mut(j)
            .try_as_col_major_mut()
            .unwrap()
            .as_slice_mut();
        for (v, ni) in col.iter_mut().zip(&na) {
            *v = (*v + ni + nbj).max(0.0);
        }
        scaled_exp_neg_half(col, kern.sf2);
    }
}

fn bench_kernel(c: &mut Criterion) {
    let mut group = c.benchmark_group("kernel_kuf");
    group
        .sample_size(20)
        .measurement_time(Duration::from_secs(2));
    let (data, z, _) = eval_setup(200);
    let kern = SeKernel::from_log(&[8.0f64.ln()], 0.05f64.ln(), 2).unwrap();
    let mut out = Mat::zeros(z.nrows(), data.len());
    group.bench_function("R2/direct", |b| {
        b.iter(|| kern.cross_into(z.as_ref(), data.x.as_ref(), out.as_mut()))
    });
    group.bench_function("R2/gemm_form", |b| {
        b.iter(|| cross_gemm(&kern, &z, &data.x, &mut out))
    });
    group.finish();
}

/// This thread's CPU time (`CLOCK_THREAD_CPUTIME_ID`, which includes the running slice). On a
/// machine shared with other jobs the wall clock includes the time the scheduler gave to
/// others; this does not (sharing of caches and memory bandwidth still shows).
fn thread_cpu() -> Option<Duration> {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid timespec to write to.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    (rc == 0).then(|| Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32))
}

/// Median wall and thread-CPU times of `f` over `reps` runs (after one warm-up).
fn median<F: FnMut()>(reps: usize, mut f: F) -> (Duration, Duration) {
    f();
    let mut wall = Vec::with_capacity(reps);
    let mut cpu = Vec::with_capacity(reps);
    for _ in 0..reps {
        let (w0, c0) = (Instant::now(), thread_cpu());
        f();
        wall.push(w0.elapsed());
        cpu.push(match (c0, thread_cpu()) {
            (Some(a), Some(b)) => b - a,
            _ => Duration::ZERO,
        });
    }
    wall.sort();
    cpu.sort();
    (wall[reps / 2], cpu[reps / 2])
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn summary() {
    println!("\n== gp_fitc summary: medians, measured side by side (wall / this thread's CPU) ==");
    println!(
        "default budget: FitBudget::default().max_evals = {}",
        FitBudget::default().max_evals
    );
    if let Ok(l) = std::fs::read_to_string("/proc/loadavg") {
        println!("load average: {}", l.trim());
    }
    {
        let (data, z, _) = eval_setup(200);
        let kern = SeKernel::from_log(&[8.0f64.ln()], 0.05f64.ln(), 2).unwrap();
        let mut out = Mat::zeros(z.nrows(), data.len());
        let direct = median(25, || {
            kern.cross_into(z.as_ref(), data.x.as_ref(), out.as_mut())
        });
        let gemm_form = median(5, || cross_gemm(&kern, &z, &data.x, &mut out));
        let k2 = median(5, || {
            matmul(
                out.as_mut(),
                Accum::Replace,
                &z,
                data.x.transpose(),
                1.0,
                Par::Seq,
            )
        });
        println!(
            "R2 Kuf (333 x 1000): direct loops {:.3} / {:.3} ms, GEMM form {:.3} / {:.3} ms \
             (its inner-dimension-2 GEMM alone {:.3} / {:.3} ms)",
            ms(direct.0),
            ms(direct.1),
            ms(gemm_form.0),
            ms(gemm_form.1),
            ms(k2.0),
            ms(k2.1)
        );
    }
    for s in &SIZES {
        let (data, z, mut g) = eval_setup(s.width);
        let (n, m) = (data.len(), z.nrows());
        let h = eval_hyp();
        // Par::Seq and Par::rayon(2) alternate, sample by sample, so both see the same load.
        let mut evs = [Par::Seq, Par::rayon(2)].map(|par| {
            FitcEvaluator::new(FitcOptions {
                par,
                ..FitcOptions::default()
            })
        });
        let mut samples = [Vec::new(), Vec::new()];
        for rep in 0..26 {
            for (k, ev) in evs.iter_mut().enumerate() {
                let (w0, c0) = (Instant::now(), thread_cpu());
                black_box(
                    ev.nlml(data.x.as_ref(), &data.y, z.as_ref(), &h, Some(&mut g))
                        .unwrap(),
                );
                let cpu = match (c0, thread_cpu()) {
                    (Some(a), Some(b)) => b - a,
                    _ => Duration::ZERO,
                };
                if rep > 0 {
                    samples[k].push((w0.elapsed(), cpu));
                }
            }
        }
        let mut ratios: Vec<f64> = samples[0]
            .iter()
            .zip(&samples[1])
            .map(|(a, b)| a.0.as_secs_f64() / b.0.as_secs_f64())
            .collect();
        ratios.sort_by(f64::total_cmp);
        let times: Vec<(Duration, Duration)> = samples
            .iter()
            .map(|v| {
                let (mut w, mut c): (Vec<_>, Vec<_>) = v.iter().copied().unzip();
                w.sort();
                c.sort();
                (w[w.len() / 2], c[c.len() / 2])
            })
            .collect();
        println!(
            "{} FITC NLML+grad Par::Seq / Par::rayon(2) wall, median of {} alternating pairs: {:.2}x",
            s.name,
            ratios.len(),
            ratios[ratios.len() / 2]
        );
        println!(
            "MEDIAN {}_fitc_nlml_grad_rayon2_ms={:.4}",
            s.name,
            ms(times[1].0)
        );
        let (a, b, mut d) = gemm_operands(n, m);
        let t_gemm = median(25, || {
            matmul(d.as_mut(), Accum::Replace, &a, &b, 1.0, Par::Seq)
        });
        let flops = 2.0 * n as f64 * (m * m) as f64;
        // The NLML with GPy's jitter convention, to check that the Python script rebuilt the data.
        let mut gpy_ev = FitcEvaluator::new(FitcOptions {
            jitter: Jitter::Absolute(1e-6),
            ..FitcOptions::default()
        });
        let nlml_gpy = gpy_ev
            .nlml(data.x.as_ref(), &data.y, z.as_ref(), &h, None)
            .unwrap();
        println!(
            "{} n={n} m={m}: FITC NLML+grad Par::Seq {:.3} / {:.3} ms, Par::rayon(2) {:.3} ms wall",
            s.name,
            ms(times[0].0),
            ms(times[0].1),
            ms(times[1].0),
        );
        println!(
            "{} GEMM 2nm^2: {:.3} / {:.3} ms ({:.1} / {:.1} GFLOP/s); 4nm^2 limit {:.3} / {:.3} ms; \
             ratio FITC/limit {:.2} wall, {:.2} CPU",
            s.name,
            ms(t_gemm.0),
            ms(t_gemm.1),
            flops / t_gemm.0.as_secs_f64() / 1e9,
            flops / t_gemm.1.as_secs_f64().max(1e-12) / 1e9,
            2.0 * ms(t_gemm.0),
            2.0 * ms(t_gemm.1),
            times[0].0.as_secs_f64() / (2.0 * t_gemm.0.as_secs_f64()),
            times[0].1.as_secs_f64() / (2.0 * t_gemm.1.as_secs_f64()).max(1e-12),
        );
        println!("{} NLML (absolute jitter 1e-6) = {nlml_gpy:.12e}", s.name);
        println!(
            "MEDIAN {}_fitc_nlml_grad_seq_ms={:.4}",
            s.name,
            ms(times[0].0)
        );
        println!(
            "MEDIAN {}_fitc_nlml_grad_seq_cpu_ms={:.4}",
            s.name,
            ms(times[0].1)
        );
        let up = LineUpdate::new(s.width);
        let mut evals = 0;
        let t_up = median(9, || {
            evals = black_box(up.run()).1;
        });
        println!(
            "{} per-line update (fit with the default budget, {evals} evals, + predict {} px): \
             {:.1} / {:.1} ms",
            s.name,
            s.width,
            ms(t_up.0),
            ms(t_up.1)
        );
        println!("MEDIAN {}_line_update_ms={:.3}", s.name, ms(t_up.0));
        println!("MEDIAN {}_line_update_cpu_ms={:.3}", s.name, ms(t_up.1));
    }
}

fn main() {
    if std::env::var("GP_FITC_BENCH").as_deref() != Ok("summary") {
        let mut c = Criterion::default().configure_from_args();
        bench_eval(&mut c);
        bench_update(&mut c);
        bench_gemm(&mut c);
        bench_kernel(&mut c);
        c.final_summary();
    }
    summary();
}
