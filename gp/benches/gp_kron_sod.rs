//! Kronecker and subset-of-data (sliding window) speed at the paper's two sizes with its
//! two-line active sets: R1 (63-pixel lines, N = 126) and R2 (200-pixel lines, N = 400).
//!
//! Criterion groups: one NLML + gradient evaluation (Kronecker on the full 2-line grid, Kronecker
//! with 3 lost pixels, and the exact GP on the same 2 lines, which is what SoD's sliding window
//! evaluates), and one full per-line update (new line in, warm-started fit with the default
//! budget, next line predicted: mean and variance).
//!
//! The summary also times one evolving-GP admission into a full set (the O(N^2) factor update
//! against refactoring).
//!
//! Everything runs single-threaded (faer's global parallelism set to `Par::Seq`, as gp::exact
//! uses). After criterion a summary prints medians measured side by side. `GP_KRON_SOD_BENCH=summary`
//! runs only the summary. The data are the closed-form surface of `benches/gp_fitc.rs`, so the
//! numbers compare with FITC's.

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::Criterion;
use faer::Mat;
use sqdm_gp::exact;
use sqdm_gp::kron::{GridData, KronPosterior, nlml_and_gradient};
use sqdm_gp::model::{self as gpm};
use sqdm_gp::prior::Priors;
use sqdm_gp::spec::ModelSpec;
use sqdm_gp::types::{Dataset, FitBudget, Hyperparameters, Method, Posterior};

/// The surface of `benches/gp_fitc.rs`: tip position (x, y) in nm, pixel pitch 1 nm.
fn surface(x: f64, y: f64, width: f64) -> f64 {
    let bx = x - 0.6 * width;
    let by = y - 3.0;
    let w = 0.15 * width;
    0.5 + 0.05 * (x / 17.0).sin() * (y / 23.0).cos()
        + 0.03 * (-(bx * bx + by * by) / (2.0 * w * w)).exp()
        + 0.002 * (1000.0 * (0.7 * x + 1.3 * y + 0.1)).sin()
}

/// Lines `first..first + count` of a `width`-pixel scan, line-major, without the points
/// `lost` (as (line offset, pixel)).
fn lines(width: usize, first: usize, count: usize, lost: &[(usize, usize)]) -> Dataset {
    let cells: Vec<(usize, usize)> = (0..count)
        .flat_map(|l| (0..width).map(move |p| (l, p)))
        .filter(|c| !lost.contains(c))
        .collect();
    let x = Mat::from_fn(cells.len(), 2, |i, j| {
        if j == 0 {
            cells[i].1 as f64
        } else {
            (first + cells[i].0) as f64
        }
    });
    let y = (0..cells.len())
        .map(|i| surface(x[(i, 0)], x[(i, 1)], width as f64))
        .collect();
    Dataset::new(x, y).expect("finite data")
}

/// Fixed ARD hyperparameters of the single-evaluation benchmark.
fn eval_hyp() -> Hyperparameters {
    Hyperparameters {
        log_ell: vec![8.0f64.ln(), 8.0f64.ln()],
        log_sf: 0.05f64.ln(),
        log_sn: 0.005f64.ln(),
        mean: 0.5,
        points: None,
    }
}

const SIZES: [(&str, usize); 2] = [("R1", 63), ("R2", 200)];
const LOST: [(usize, usize); 3] = [(0, 5), (1, 20), (1, 40)];

/// A per-line update. The model of the previous active set (fitted to convergence) is the warm
/// start; the update gets the new data, fits with the default budget and predicts line 6.
/// Kronecker gets lines 4, 5 (its active set); the sliding window gets lines 1..6 and keeps
/// the last two lines itself.
struct LineUpdate {
    spec: sqdm_gp::spec::CheckedSpec,
    data: Dataset,
    warm: Hyperparameters,
    next: Mat<f64>,
}

impl LineUpdate {
    fn new(method: Method, width: usize) -> Self {
        let spec = ModelSpec::new(method).check().unwrap();
        let (prev, data) = match method {
            Method::Kronecker => (lines(width, 3, 2, &[]), lines(width, 4, 2, &[])),
            _ => (lines(width, 0, 5, &[]), lines(width, 1, 5, &[])),
        };
        let init = gpm::initial_hyperparameters(&spec, &prev).unwrap();
        let budget = FitBudget {
            max_evals: 300,
            deadline: None,
        };
        let (_, rep) = gpm::fit(&spec, &prev, &init, &budget).unwrap();
        Self {
            spec,
            data,
            warm: rep.hyperparameters,
            next: lines(width, 6, 1, &[]).x,
        }
    }

    fn run(&self) -> (f64, usize) {
        let (post, rep) =
            gpm::fit(&self.spec, &self.data, &self.warm, &FitBudget::default()).expect("fit");
        let p = post.predict(self.next.as_ref()).expect("predict");
        (p.mean[0] + p.var[0], rep.evals)
    }
}

struct Evals {
    full: GridData,
    lost: GridData,
    data: Dataset,
    hyp: Hyperparameters,
    grad: Vec<f64>,
}

impl Evals {
    fn new(width: usize) -> Self {
        let data = lines(width, 4, 2, &[]);
        Self {
            full: GridData::from_dataset(&data).unwrap(),
            lost: GridData::from_dataset(&lines(width, 4, 2, &LOST)).unwrap(),
            data,
            hyp: eval_hyp(),
            grad: vec![0.0; 5],
        }
    }
    fn kron(&self, grid: &GridData) -> f64 {
        let (p, g) = nlml_and_gradient(grid, &self.hyp, &Priors::default(), true).unwrap();
        p.nlml() + g.unwrap()[0]
    }
    fn sod(&mut self) -> f64 {
        exact::nlml_and_grad(
            self.data.x.as_ref(),
            &self.data.y,
            &self.hyp,
            Some(&mut self.grad),
        )
        .unwrap()
    }
}

fn bench_eval(c: &mut Criterion) {
    let mut group = c.benchmark_group("kron_sod_nlml_grad");
    group
        .sample_size(20)
        .measurement_time(Duration::from_secs(3));
    for (name, width) in SIZES {
        let mut ev = Evals::new(width);
        group.bench_function(format!("{name}/kron"), |b| b.iter(|| ev.kron(&ev.full)));
        group.bench_function(format!("{name}/kron_lost3"), |b| {
            b.iter(|| ev.kron(&ev.lost))
        });
        group.bench_function(format!("{name}/sod_sw_exact"), |b| b.iter(|| ev.sod()));
    }
    group.finish();
}

fn bench_update(c: &mut Criterion) {
    let mut group = c.benchmark_group("kron_sod_line_update");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(6));
    for (name, width) in SIZES {
        for (mname, method) in [
            ("kron", Method::Kronecker),
            ("sod_sw", Method::SodSlidingWindow),
        ] {
            let up = LineUpdate::new(method, width);
            group.bench_function(format!("{name}/{mname}"), |b| {
                b.iter(|| black_box(up.run()))
            });
        }
    }
    group.finish();
}

/// Median wall time of `f` over `reps` runs (after one warm-up).
fn median<F: FnMut()>(reps: usize, mut f: F) -> Duration {
    f();
    let mut t: Vec<Duration> = (0..reps)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed()
        })
        .collect();
    t.sort();
    t[reps / 2]
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// CPU time of the calling thread in seconds (utime + stime from `/proc/thread-self/stat`,
/// in 1/100 s ticks). Everything here is single-threaded, so on a loaded machine this measures
/// the work itself, where wall time also counts the waits for a core.
fn thread_cpu_secs() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/thread-self/stat").ok()?;
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    // After the command: state is field 3, utime 14, stime 15 (1-based over the whole line).
    let utime: f64 = f.get(11)?.parse().ok()?;
    let stime: f64 = f.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0)
}

/// CPU time per call of `f`: repeats it until at least `min_cpu` seconds of thread CPU time
/// have accumulated (at least `min_reps` calls). `None` where /proc is unavailable.
fn cpu_per_op<F: FnMut()>(min_cpu: f64, min_reps: usize, mut f: F) -> Option<Duration> {
    f();
    let start = thread_cpu_secs()?;
    let mut reps = 0usize;
    loop {
        f();
        reps += 1;
        let used = thread_cpu_secs()? - start;
        if used >= min_cpu && reps >= min_reps {
            return Some(Duration::from_secs_f64(used / reps as f64));
        }
    }
}

/// `"wall W ms, cpu C ms"` for one operation.
fn both<F: FnMut()>(reps: usize, min_reps_cpu: usize, mut f: F) -> (Duration, Option<Duration>) {
    let wall = median(reps, &mut f);
    let cpu = cpu_per_op(0.5, min_reps_cpu, &mut f);
    (wall, cpu)
}

fn show(name: &str, (wall, cpu): (Duration, Option<Duration>)) -> f64 {
    let c = cpu.map_or(f64::NAN, ms);
    println!(
        "  {name:<44} wall median {:>9.3} ms   cpu/op {c:>9.3} ms",
        ms(wall)
    );
    c
}

fn summary() {
    println!("\n== gp_kron_sod summary (measured side by side, single-threaded) ==");
    println!(
        "default budget: FitBudget::default().max_evals = {}",
        FitBudget::default().max_evals
    );
    for (name, width) in SIZES {
        let mut ev = Evals::new(width);
        let n = ev.data.len();
        println!("{name}: 2 lines x {width} px, N = {n}");
        show(
            "Kronecker NLML only (condition)",
            both(25, 20, || {
                black_box(KronPosterior::new(&ev.full, &ev.hyp, &Priors::default()).unwrap());
            }),
        );
        let k = show(
            "Kronecker NLML+grad",
            both(25, 20, || {
                black_box(ev.kron(&ev.full));
            }),
        );
        let kl = show(
            "Kronecker NLML+grad, 3 lost px",
            both(25, 20, || {
                black_box(ev.kron(&ev.lost));
            }),
        );
        let s = show(
            "exact GP (SoD window) NLML+grad",
            both(25, 20, || {
                black_box(ev.sod());
            }),
        );
        println!(
            "  cpu ratio exact / Kronecker = {:.2}, lost3 / full = {:.2}",
            s / k,
            kl / k
        );
        println!("MEDIAN {name}_kron_nlml_grad_cpu_ms={k:.4}");
        println!("MEDIAN {name}_kron_lost3_nlml_grad_cpu_ms={kl:.4}");
        println!("MEDIAN {name}_sod_sw_nlml_grad_cpu_ms={s:.4}");
        for (mname, method) in [
            ("kron", Method::Kronecker),
            ("sod_sw", Method::SodSlidingWindow),
        ] {
            let up = LineUpdate::new(method, width);
            let evals = up.run().1;
            let c = show(
                &format!("{mname} per-line update ({evals} evals + predict)"),
                both(7, 3, || {
                    black_box(up.run());
                }),
            );
            println!("MEDIAN {name}_{mname}_line_update_cpu_ms={c:.3}");
        }
        // One evolving-GP admission into a full set (N points: the oldest leaves): the O(N^2)
        // factor update the set uses, against refactoring the new set, which it did before.
        let post =
            exact::ExactPosterior::new(ev.data.x.as_ref(), &ev.data.y, &ev.hyp, &Priors::default())
                .unwrap();
        let next = lines(width, 6, 1, &[]);
        let xnew = [next.x[(0, 0)], next.x[(0, 1)]];
        let mut ys = ev.data.y[1..].to_vec();
        ys.push(next.y[0]);
        let xs = Mat::from_fn(n, 2, |i, j| {
            if i + 1 == n {
                xnew[j]
            } else {
                ev.data.x[(i + 1, j)]
            }
        });
        let u = show(
            "evolving admission: factor update",
            both(25, 20, || {
                black_box(post.updated(&xnew, &ys, true, &Priors::default()).unwrap());
            }),
        );
        let r = show(
            "evolving admission: refactor",
            both(25, 20, || {
                black_box(
                    exact::ExactPosterior::new(xs.as_ref(), &ys, &ev.hyp, &Priors::default())
                        .unwrap(),
                );
            }),
        );
        println!("  cpu ratio refactor / update = {:.1}", r / u);
        println!("MEDIAN {name}_evolving_admission_update_cpu_ms={u:.4}");
        println!("MEDIAN {name}_evolving_admission_refactor_cpu_ms={r:.4}");
    }
}

fn main() {
    // gp::exact runs single-threaded (Par::Seq); faer's global default (rayon on every core)
    // would give the Kronecker eigendecompositions and products extra threads on this shared
    // 2-core machine. Single-threaded for both, so the ratios compare like with like.
    faer::set_global_parallelism(faer::Par::Seq);
    if std::env::var("GP_KRON_SOD_BENCH").as_deref() != Ok("summary") {
        let mut c = Criterion::default().configure_from_args();
        bench_eval(&mut c);
        bench_update(&mut c);
        c.final_summary();
    }
    summary();
}
