//! The paper's experiments (Sec. "Implementation and Simulation Results"): MSE against total scan
//! time per method, surface and dip, and FITC's compute time per line against the backward-scan
//! time, written as CSV, a Markdown table and PNG figures.
//!
//! Scheduling: scans without a learner are pure simulation and deterministic, so they run in
//! parallel; learner scans run `learner_jobs` at a time (default one) after them, because their
//! outcome depends on wall-clock time (a refined prediction that misses the backward-scan time is
//! replaced by the provisional one) and parallel scans would compete for the same cores. The
//! compute-time figure comes from a FITC scan re-run alone after the sweep, with the machine's load
//! average recorded beside it.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::esc::EscConfig;
use crate::image::{ColourMap, Series, save_log_plot, save_map};
use crate::learner::{LearnerOptions, Source};
use crate::plant::{Dip, PlantConfig};
use crate::report::Report;
use crate::run::{Job, connect, run_job, start_local_learner, write_outputs};
use crate::scan::{ScanConfig, ScanOutcome};
use crate::surface::{Surface, SurfaceConfig, SurfaceKind};

/// What to scan on one surface.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SurfacePlan {
    /// The surface.
    pub surface: SurfaceKind,
    /// Dips.
    pub dips: Vec<Dip>,
    /// Feedforward sources.
    pub methods: Vec<Source>,
    /// Total scan times, s.
    pub times_s: Vec<f64>,
    /// Measure FITC's compute time per line on this surface (V+, shortest completing time).
    pub comptime: bool,
    /// Scan only lines `first .. first + count` of the surface (a band of the same image), to
    /// bound the cost of the learner scans on large surfaces; `None` = the whole surface.
    #[serde(default)]
    pub band: Option<(usize, usize)>,
    /// Also measure FITC's compute time (V+, alone) at these total scan times, s.
    #[serde(default)]
    pub comptime_at: Vec<f64>,
    /// CG evaluations per fit on this surface, overriding the config's learner options (R2's
    /// learner scans would otherwise cost hours of CPU; see docs/experiments.md).
    #[serde(default)]
    pub max_evaluations: Option<u32>,
}

impl SurfacePlan {
    /// The learner options of this plan's scans.
    fn learner(&self, base: &LearnerOptions) -> LearnerOptions {
        let mut o = base.clone();
        if let Some(n) = self.max_evaluations {
            o.max_evaluations = n;
        }
        o
    }

    fn key(&self) -> String {
        match self.band {
            Some((a, n)) => format!("{:?}-band{a}-{n}", self.surface),
            None => format!("{:?}", self.surface),
        }
    }
}

/// Lines `first .. first + count` of `s` as a surface of their own (named `r2-lines20-79`).
pub fn band(s: &Surface, first: usize, count: usize) -> anyhow::Result<Surface> {
    let (w, h) = (s.grid.width, s.grid.height);
    if count < 2 || first + count > h {
        anyhow::bail!("band {first}+{count} does not fit in {h} lines");
    }
    let cut = |v: &[f64]| v[first * w..(first + count) * w].to_vec();
    let mut grid = s.grid;
    grid.height = count;
    grid.origin_y_nm += first as f64 * grid.pitch_y_nm;
    Ok(Surface {
        name: format!("{}-lines{first}-{}", s.name, first + count - 1),
        grid,
        config: s.config.clone(),
        scale: s.scale,
        centre_minus: cut(&s.centre_minus),
        centre_plus: cut(&s.centre_plus),
        reference_minus: cut(&s.reference_minus),
        reference_plus: cut(&s.reference_plus),
    })
}

/// The whole reproduction (a JSON file of it may leave out fields: they keep [`Self::full`]'s).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReproduceConfig {
    /// Surfaces and what to scan on each.
    pub plans: Vec<SurfacePlan>,
    /// Simulation-only scans run at once.
    pub jobs: usize,
    /// Learner scans run at once.
    pub learner_jobs: usize,
    /// The table's quality threshold on the normalised MSE.
    pub nmse_threshold: f64,
    /// Re-run the compute-time scan alone (else its sweep run is used).
    pub comptime_rerun: bool,
    /// Plant.
    pub plant: PlantConfig,
    /// ESC.
    pub esc: EscConfig,
    /// Scan settings besides the scan time.
    pub scan: ScanConfig,
    /// Surface settings besides the kind.
    pub surface: SurfaceConfig,
    /// Learner session options (default: the server's, as in the paper).
    pub learner: LearnerOptions,
}

/// Every method the paper compares, in its figures' order.
pub const PAPER_METHODS: [Source; 9] = [
    Source::None,
    Source::Previous,
    Source::Linear,
    Source::SodSw,
    Source::SodEvolving,
    Source::SodClustered,
    Source::Kronecker,
    Source::Fitc,
    Source::Ssgpr,
];

impl Default for ReproduceConfig {
    fn default() -> Self {
        Self::full()
    }
}

impl ReproduceConfig {
    /// The full reproduction: R1 at 5-40 min, both dips, every method; the whole R2 image, both
    /// dips, at 15-300 min without a learner and at 30-300 min with every GP method.
    pub fn full() -> Self {
        let r2_times: Vec<f64> = [15.0, 30.0, 45.0, 60.0, 90.0, 120.0, 180.0, 300.0]
            .iter()
            .map(|m| m * 60.0)
            .collect();
        Self {
            plans: vec![
                SurfacePlan {
                    surface: SurfaceKind::R1,
                    dips: vec![Dip::Plus, Dip::Minus],
                    methods: PAPER_METHODS.to_vec(),
                    times_s: [5.0, 7.5, 10.0, 15.0, 20.0, 30.0, 40.0]
                        .iter()
                        .map(|m| m * 60.0)
                        .collect(),
                    comptime: true,
                    band: None,
                    // The paper measured R1 at 20 min.
                    comptime_at: vec![1200.0],
                    max_evaluations: None,
                },
                // R2 at full size for the sources without a learner (simulation only, cheap).
                SurfacePlan {
                    surface: SurfaceKind::R2,
                    dips: vec![Dip::Plus, Dip::Minus],
                    methods: vec![Source::None, Source::Previous, Source::Linear],
                    times_s: r2_times.clone(),
                    comptime: false,
                    band: None,
                    comptime_at: vec![],
                    max_evaluations: None,
                },
                // The learner on the whole R2 image, every GP method. At n = 1000, m = 333 a FITC
                // NLML + gradient costs ~20 ms and SSGPR's ~50 ms, so the server's default budget
                // (100 evaluations a line) would make one 200-line scan 7-17 min of CPU; 20
                // evaluations, warm-started from the previous line's solution, keep the whole
                // sweep within an hour on two cores.
                SurfacePlan {
                    surface: SurfaceKind::R2,
                    dips: vec![Dip::Plus, Dip::Minus],
                    methods: PAPER_METHODS[3..].to_vec(),
                    times_s: vec![1800.0, 2700.0, 3600.0, 7200.0, 10800.0, 18000.0],
                    comptime: true,
                    band: None,
                    // The paper measured R2 at 180 min.
                    comptime_at: vec![10800.0],
                    max_evaluations: Some(20),
                },
            ],
            jobs: std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1),
            learner_jobs: 1,
            // RMS error 0.34 mV on R1 (1.7 % of the dip width w = 20 mV).
            nmse_threshold: 1e-5,
            comptime_rerun: true,
            plant: PlantConfig::default(),
            esc: EscConfig::default(),
            scan: ScanConfig::default(),
            surface: SurfaceConfig::default(),
            learner: LearnerOptions::default(),
        }
    }

    /// A reduced reproduction for CI: R1, V+, the three sources without a learner at 5, 20 and
    /// 40 min and FITC at 20 min, with the full run's settings (a coarser ESC step, 20 samples a
    /// dither period, tips ESC alone at 40 min into losing the dip: it sits at its limit there).
    pub fn reduced() -> Self {
        let mut c = Self::full();
        c.plans = vec![
            SurfacePlan {
                surface: SurfaceKind::R1,
                dips: vec![Dip::Plus],
                methods: vec![Source::None, Source::Previous, Source::Linear],
                times_s: vec![300.0, 1200.0, 2400.0],
                comptime: false,
                band: None,
                comptime_at: vec![],
                max_evaluations: None,
            },
            // The learner is the cost (a debug build: ~30 s a scan): one scan, at 20 min.
            SurfacePlan {
                surface: SurfaceKind::R1,
                dips: vec![Dip::Plus],
                methods: vec![Source::Fitc],
                times_s: vec![1200.0],
                comptime: true,
                band: None,
                comptime_at: vec![],
                max_evaluations: None,
            },
        ];
        c.comptime_rerun = false;
        c
    }
}

/// One scan of the sweep, without its per-line record.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ScanRow {
    /// Surface name.
    pub surface: String,
    /// Dip.
    pub dip: Dip,
    /// Feedforward source.
    pub method: String,
    /// Total scan time, s.
    pub scan_time_s: f64,
    /// Every line was scanned.
    pub completed: bool,
    /// Line where the ESC lost the dip.
    pub abort_line: Option<usize>,
    /// MSE, mV^2 (complete scans).
    pub mse_mv2: Option<f64>,
    /// Normalised MSE (complete scans).
    pub nmse: Option<f64>,
    /// Backward-scan time per line, s.
    pub budget_s: f64,
    /// Median learner compute time per line, s (learner sources).
    pub median_compute_s: Option<f64>,
    /// Median process CPU time per line (learner + one line's simulation), s (learner sources).
    pub median_cpu_s: Option<f64>,
    /// Mean learner compute time per line, s.
    pub mean_compute_s: Option<f64>,
    /// Largest learner compute time of a line, s.
    pub max_compute_s: Option<f64>,
    /// Lines scanned with the refined, provisional and no (previous line) learner prediction.
    pub refined_provisional_fallback: Option<[usize; 3]>,
    /// Wall-clock time of the scan, s.
    pub wall_s: f64,
    /// 1-minute load average before and after the scan.
    pub load_1min: [Option<f64>; 2],
}

impl ScanRow {
    /// `alone`: no other scan ran in this process beside it (else its CPU split is not its own).
    fn new(d: &Done, alone: bool) -> Self {
        let (r, wall_s) = (&d.report, d.wall_s);
        let cpu: Vec<f64> = d.cpu_per_line.iter().map(|p| p.1).collect();
        let compute: Vec<f64> = r
            .lines
            .iter()
            .filter_map(|l| l.learner.as_ref().map(|s| s.compute_s))
            .collect();
        let s = r.learner_summary.as_ref();
        Self {
            surface: r.surface.clone(),
            dip: r.dip,
            method: r.method.clone(),
            scan_time_s: d.nominal_s,
            completed: r.completed,
            abort_line: r.aborted.as_ref().map(|a| a.line),
            mse_mv2: r.mse_mv2,
            nmse: r.nmse,
            budget_s: r.timing.backward_s,
            median_compute_s: median(&compute),
            median_cpu_s: r
                .learner_summary
                .as_ref()
                .and(median(&cpu))
                .filter(|_| alone),
            load_1min: [d.load[0].map(|l| l[0]), d.load[1].map(|l| l[0])],
            mean_compute_s: s.map(|s| s.mean_compute_s),
            max_compute_s: s.map(|s| s.max_compute_s),
            refined_provisional_fallback: s.map(|s| [s.refined, s.provisional, s.fallback]),
            wall_s,
        }
    }
}

/// The compute-time measurement of one surface.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CompTime {
    /// Surface name.
    pub surface: String,
    /// Dip.
    pub dip: Dip,
    /// Scan time, s.
    pub scan_time_s: f64,
    /// Backward-scan time per line, s.
    pub budget_s: f64,
    /// Line time (forward and backward), s.
    pub line_s: f64,
    /// Compute time per predicted line (line index of the prediction's target, compute s).
    pub per_line: Vec<(usize, f64)>,
    /// Process CPU time per line (learner and one line's simulation), s.
    pub per_line_cpu: Vec<(usize, f64)>,
    /// Median of `per_line_cpu`, s.
    pub median_cpu_s: f64,
    /// Total of `per_line_cpu`, s.
    pub total_cpu_s: f64,
    /// Median, mean and total compute time, s.
    pub median_s: f64,
    /// Mean.
    pub mean_s: f64,
    /// Total.
    pub total_s: f64,
    /// Mean over the budget.
    pub mean_fraction: f64,
    /// Lines whose refined prediction came in time, of all predicted.
    pub refined: usize,
    /// Lines predicted.
    pub lines: usize,
    /// /proc/loadavg (1, 5, 15 min) before and after the scan.
    pub load_before: Option<[f64; 3]>,
    /// After.
    pub load_after: Option<[f64; 3]>,
    /// The scan ran alone (not beside other scans of the sweep).
    pub alone: bool,
    /// The scan completed (else the record ends where the ESC lost the dip).
    #[serde(default)]
    pub completed: bool,
    /// Where it aborted.
    #[serde(default)]
    pub abort_line: Option<usize>,
}

impl CompTime {
    fn new(d: &Done, surface: &str, alone: bool) -> Self {
        let report = &d.report;
        let per_line: Vec<(usize, f64)> = report
            .lines
            .iter()
            .filter_map(|l| l.learner.as_ref().map(|st| (l.line, st.compute_s)))
            .collect();
        let v: Vec<f64> = per_line.iter().map(|p| p.1).collect();
        let total_s: f64 = v.iter().sum();
        let n = v.len().max(1) as f64;
        let cpu: Vec<f64> = d.cpu_per_line.iter().map(|p| p.1).collect();
        Self {
            surface: surface.to_string(),
            dip: Dip::Plus,
            scan_time_s: d.nominal_s,
            budget_s: report.timing.backward_s,
            line_s: report.timing.line_s,
            median_s: median(&v).unwrap_or(0.0),
            mean_s: total_s / n,
            total_s,
            mean_fraction: total_s / n / report.timing.backward_s,
            refined: report
                .lines
                .iter()
                .filter(|l| l.ff_kind == crate::feedforward::FfKind::Refined)
                .count(),
            lines: v.len(),
            per_line,
            median_cpu_s: if alone {
                median(&cpu).unwrap_or(0.0)
            } else {
                f64::NAN
            },
            total_cpu_s: if alone { cpu.iter().sum() } else { f64::NAN },
            per_line_cpu: if alone {
                d.cpu_per_line.clone()
            } else {
                Vec::new()
            },
            load_before: d.load[0],
            load_after: d.load[1],
            alone,
            completed: report.completed,
            abort_line: report.aborted.as_ref().map(|a| a.line),
        }
    }
}

/// One row of the table: the shortest completing scan time under the threshold.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TableRow {
    /// Surface name.
    pub surface: String,
    /// Dip.
    pub dip: Dip,
    /// Source.
    pub method: String,
    /// The shortest scan time with a complete scan and nMSE under the threshold, s.
    pub shortest_s: Option<f64>,
    /// MSE there, mV^2.
    pub mse_mv2: Option<f64>,
    /// nMSE there.
    pub nmse: Option<f64>,
    /// Median compute time per line there (wall clock, from sending the line), s.
    pub median_compute_s: Option<f64>,
    /// Median process CPU time per line there, s.
    pub median_cpu_s: Option<f64>,
    /// Budget there, s.
    pub budget_s: Option<f64>,
    /// Scan times that completed (any MSE), s.
    pub completed_s: Vec<f64>,
}

/// What a reproduction produced.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Summary {
    /// The config run.
    pub config: ReproduceConfig,
    /// Every scan.
    pub scans: Vec<ScanRow>,
    /// The table.
    pub table: Vec<TableRow>,
    /// Compute-time measurements.
    pub comptime: Vec<CompTime>,
    /// Scans that could not run (an error, not an abort), with the error.
    pub failures: Vec<String>,
    /// Wall-clock run time, s.
    pub elapsed_s: f64,
    /// /proc/loadavg at the start and the end.
    pub load_start: Option<[f64; 3]>,
    /// At the end.
    pub load_end: Option<[f64; 3]>,
    /// Cores available.
    pub cores: usize,
    /// The runs these results come from (one, or several merged).
    #[serde(default)]
    pub parts: Vec<Part>,
}

/// One run of `reproduce`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Part {
    /// Surfaces it scanned.
    pub surfaces: Vec<String>,
    /// Wall-clock run time, s.
    pub elapsed_s: f64,
    /// Load average at the start.
    pub load_start: Option<[f64; 3]>,
    /// At the end.
    pub load_end: Option<[f64; 3]>,
    /// Cores.
    pub cores: usize,
    /// Its config.
    pub config: ReproduceConfig,
}

impl Summary {
    /// The scan of `surface`/`dip`/`method` at `time_s`.
    pub fn scan(&self, surface: &str, dip: Dip, method: &str, time_s: f64) -> Option<&ScanRow> {
        self.scans.iter().find(|r| {
            r.surface == surface && r.dip == dip && r.method == method && r.scan_time_s == time_s
        })
    }
}

/// The machine's load average, where /proc/loadavg exists.
pub fn loadavg() -> Option<[f64; 3]> {
    let s = std::fs::read_to_string("/proc/loadavg").ok()?;
    let mut it = s.split_whitespace().map(|v| v.parse::<f64>().ok());
    Some([it.next()??, it.next()??, it.next()??])
}

fn median(v: &[f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
}

fn dip_label(d: Dip) -> &'static str {
    match d {
        Dip::Minus => "V-",
        Dip::Plus => "V+",
    }
}

fn minutes(s: f64) -> String {
    let m = s / 60.0;
    if (m - m.round()).abs() < 1e-9 {
        format!("{}", m.round())
    } else {
        format!("{m:.1}")
    }
}

struct Done {
    report: Report,
    outcome: ScanOutcome,
    wall_s: f64,
    /// Process CPU time spent from the end of line L-1 to the end of line L: the learner's work
    /// on the prediction of line L plus the simulation of line L (milliseconds, measured beside).
    cpu_per_line: Vec<(usize, f64)>,
    /// The full image's scan time (a band scans its share of it), s.
    nominal_s: f64,
    /// Load average before and after.
    load: [Option<[f64; 3]>; 2],
}

/// CPU time of this whole process (every thread, live or exited), s.
pub fn process_cpu_s() -> Option<f64> {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime only writes the timespec we pass, which lives on this stack.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    (rc == 0).then_some(ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9)
}

/// One scan, with the process CPU time at the end of each line. The CPU split is only the
/// learner's when no other scan runs in this process at the same time.
async fn scan_once(
    s: Arc<Surface>,
    job: Job,
    client: Option<sqdm_learner::proto::learner_client::LearnerClient<tonic::transport::Channel>>,
    nominal_s: f64,
) -> anyhow::Result<Done> {
    let load_before = loadavg();
    let marks = Arc::new(std::sync::Mutex::new(Vec::<(usize, f64)>::new()));
    let m = marks.clone();
    let t = Instant::now();
    let (report, outcome) = run_job(s, job, client, move |done, _| {
        if let (Some(c), Ok(mut g)) = (process_cpu_s(), m.lock()) {
            g.push((done, c));
        }
    })
    .await?;
    let wall_s = t.elapsed().as_secs_f64();
    let marks = marks.lock().map(|g| g.clone()).unwrap_or_default();
    // progress(L + 1) comes after line L; line L >= 1 is predicted then simulated in between.
    let cpu_per_line = marks
        .windows(2)
        .map(|w| (w[1].0 - 1, w[1].1 - w[0].1))
        .collect();
    Ok(Done {
        report,
        outcome,
        wall_s,
        cpu_per_line,
        nominal_s,
        load: [load_before, loadavg()],
    })
}

/// Runs the reproduction into `out` (`figures/` and `results/` below it); per-scan images and
/// reports go to `raw` when given. With `merge`, the scans of surfaces this run does not scan are
/// kept from `out/results/summary.json` (a reproduction run in parts). Progress goes to stderr.
pub async fn run(
    cfg: &ReproduceConfig,
    out: &Path,
    raw: Option<&Path>,
    merge: bool,
) -> anyhow::Result<Summary> {
    let t0 = Instant::now();
    let load_start = loadavg();
    let figures = out.join("figures");
    let results = out.join("results");
    std::fs::create_dir_all(&figures)?;
    std::fs::create_dir_all(&results)?;
    let mut surfaces = BTreeMap::new();
    for p in &cfg.plans {
        let sc = SurfaceConfig {
            kind: p.surface,
            ..cfg.surface.clone()
        };
        let full = Surface::build(&sc, &cfg.plant)?;
        let full_h = full.grid.height;
        let s = match p.band {
            Some((a, n)) => band(&full, a, n)?,
            None => full,
        };
        // A band keeps the full image's line time: its scan time is the full one's share.
        let factor = s.grid.height as f64 / full_h as f64;
        surfaces.insert(p.key(), (Arc::new(s), factor));
    }
    let needs_learner = cfg
        .plans
        .iter()
        .any(|p| p.methods.iter().any(|m| m.method().is_some()) || !p.comptime_at.is_empty());
    let guard = if needs_learner {
        Some(start_local_learner().await?)
    } else {
        None
    };
    let client = match &guard {
        Some(s) => Some(connect(&format!("http://{}", s.grpc_addr)).await?),
        None => None,
    };

    // (surface, job) in plan order, simulation-only scans first.
    let mut jobs: Vec<(Arc<Surface>, Job, f64)> = Vec::new();
    for learner_pass in [false, true] {
        for p in &cfg.plans {
            let (s, factor) = &surfaces[&p.key()];
            for &dip in &p.dips {
                for &m in &p.methods {
                    if m.method().is_some() != learner_pass {
                        continue;
                    }
                    for &t in &p.times_s {
                        jobs.push((
                            s.clone(),
                            Job {
                                dip,
                                source: m,
                                plant: cfg.plant.clone(),
                                esc: cfg.esc.clone(),
                                learner: p.learner(&cfg.learner),
                                scan: ScanConfig {
                                    scan_time_s: t * factor,
                                    ..cfg.scan.clone()
                                },
                            },
                            t,
                        ));
                    }
                }
            }
        }
    }
    let total = jobs.len();
    let sim_sem = Arc::new(tokio::sync::Semaphore::new(cfg.jobs.max(1)));
    let learner_sem = Arc::new(tokio::sync::Semaphore::new(cfg.learner_jobs.max(1)));
    let done_count = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let mut tasks = Vec::new();
    // Learner scans wait until every simulation-only scan is done.
    let sims_done = Arc::new(tokio::sync::RwLock::new(()));
    let sims_guard = sims_done.clone().write_owned().await;
    let mut sim_tasks = Vec::new();
    for (s, job, nominal_s) in jobs {
        let learner = job.source.method().is_some();
        let sem = if learner {
            learner_sem.clone()
        } else {
            sim_sem.clone()
        };
        let client = client.clone().filter(|_| learner);
        let (sims_done, done_count) = (sims_done.clone(), done_count.clone());
        let raw = raw.map(Path::to_path_buf);
        let h = tokio::spawn(async move {
            let _after_sims = if learner {
                Some(sims_done.read_owned().await)
            } else {
                None
            };
            let _permit = sem.acquire_owned().await?;
            let name = format!("{}-{}-{}-{}", s.name, job.dip.tag(), job.source, nominal_s);
            let d = scan_once(s.clone(), job, client, nominal_s)
                .await
                .map_err(|e| anyhow::anyhow!("{name}: {e:#}"))?;
            let (report, wall_s) = (&d.report, d.wall_s);
            if let Some(raw) = raw {
                write_outputs(&raw.join(&name), &s, report, &d.outcome)?;
            }
            let k = done_count.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            eprintln!(
                "[{k}/{total}] {name}: {} ({wall_s:.1} s)",
                match (&report.aborted, report.nmse) {
                    (Some(a), _) => format!("aborted at line {}", a.line),
                    (None, Some(n)) =>
                        format!("MSE {:.4} mV^2 nMSE {n:.2e}", report.mse_mv2.unwrap_or(0.0)),
                    _ => "incomplete".into(),
                }
            );
            anyhow::Ok(d)
        });
        if learner {
            tasks.push(h);
        } else {
            sim_tasks.push(h);
        }
    }
    let mut done = Vec::new();
    let mut failures = Vec::new();
    let mut collect = |r: anyhow::Result<Done>| match r {
        Ok(d) => done.push(d),
        Err(e) => {
            eprintln!("scan failed: {e:#}");
            failures.push(format!("{e:#}"));
        }
    };
    for h in sim_tasks {
        collect(h.await?);
    }
    drop(sims_guard);
    for h in tasks {
        collect(h.await?);
    }

    let mut scans: Vec<ScanRow> = done
        .iter()
        .map(|d| ScanRow::new(d, cfg.learner_jobs <= 1))
        .collect();
    scans.sort_by(|x, y| {
        (&x.surface, x.dip.tag(), &x.method)
            .cmp(&(&y.surface, y.dip.tag(), &y.method))
            .then(x.scan_time_s.total_cmp(&y.scan_time_s))
    });

    // Compute time: FITC, V+, the shortest scan time that completed.
    let mut comptime = Vec::new();
    for p in cfg
        .plans
        .iter()
        .filter(|p| p.comptime || !p.comptime_at.is_empty())
    {
        let (s, factor) = surfaces[&p.key()].clone();
        let fitc_plus = |d: &&Done| {
            d.report.surface == s.name
                && d.report.dip == Dip::Plus
                && d.report.method == Source::Fitc.name()
        };
        let mut targets: Vec<f64> = Vec::new();
        if p.comptime {
            match done
                .iter()
                .filter(fitc_plus)
                .filter(|d| d.report.completed)
                .min_by(|a, b| a.nominal_s.total_cmp(&b.nominal_s))
            {
                Some(d) => targets.push(d.nominal_s),
                None => eprintln!("{}: no completed FITC V+ scan in the sweep", s.name),
            }
        }
        for &t in &p.comptime_at {
            if !targets.contains(&t) {
                targets.push(t);
            }
        }
        for (k, &t) in targets.iter().enumerate() {
            let from_sweep = done.iter().filter(fitc_plus).find(|d| d.nominal_s == t);
            let rerun;
            let (d, alone) = match from_sweep {
                Some(d) if !cfg.comptime_rerun => (d, cfg.learner_jobs <= 1),
                _ => {
                    eprintln!(
                        "{}: running FITC V+ at {} min alone for its compute time",
                        s.name,
                        minutes(t)
                    );
                    let job = Job {
                        dip: Dip::Plus,
                        source: Source::Fitc,
                        plant: cfg.plant.clone(),
                        esc: cfg.esc.clone(),
                        learner: p.learner(&cfg.learner),
                        scan: ScanConfig {
                            scan_time_s: t * factor,
                            ..cfg.scan.clone()
                        },
                    };
                    rerun = scan_once(s.clone(), job, client.clone(), t).await?;
                    (&rerun, true)
                }
            };
            comptime.push(CompTime::new(d, &s.name, alone));
            // What the scan looks like: the reference, FITC's measured map and its error.
            if k == 0 {
                save_example_maps(&figures, &s, &d.report, &d.outcome, t)?;
            }
        }
    }

    if let Some(g) = guard {
        g.shutdown().await;
    }
    let part = Part {
        surfaces: surfaces.values().map(|(s, _)| s.name.clone()).collect(),
        elapsed_s: t0.elapsed().as_secs_f64(),
        load_start,
        load_end: loadavg(),
        cores: std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1),
        config: cfg.clone(),
    };
    let mut summary = Summary {
        config: cfg.clone(),
        table: Vec::new(),
        scans,
        comptime,
        failures,
        elapsed_s: part.elapsed_s,
        load_start: part.load_start,
        load_end: part.load_end,
        cores: part.cores,
        parts: vec![],
    };
    let old = results.join("summary.json");
    if merge && old.exists() {
        let old: Summary = serde_json::from_slice(&std::fs::read(&old)?)
            .map_err(|e| anyhow::anyhow!("{}: {e}", old.display()))?;
        let key = |r: &ScanRow| {
            (
                r.surface.clone(),
                r.dip,
                r.method.clone(),
                r.scan_time_s.to_bits(),
            )
        };
        let new_keys: Vec<_> = summary.scans.iter().map(key).collect();
        let new_ct: Vec<_> = summary
            .comptime
            .iter()
            .map(|c| (c.surface.clone(), c.scan_time_s.to_bits()))
            .collect();
        summary.scans.extend(
            old.scans
                .into_iter()
                .filter(|r| !new_keys.contains(&key(r))),
        );
        summary.comptime.extend(
            old.comptime
                .into_iter()
                .filter(|c| !new_ct.contains(&(c.surface.clone(), c.scan_time_s.to_bits()))),
        );
        summary.failures.extend(old.failures);
        // Every run that contributed stays on record (a later one may have replaced some scans).
        summary.parts = old.parts;
        summary.scans.sort_by(|x, y| {
            (&x.surface, x.dip.tag(), &x.method)
                .cmp(&(&y.surface, y.dip.tag(), &y.method))
                .then(x.scan_time_s.total_cmp(&y.scan_time_s))
        });
        summary.comptime.sort_by(|a, b| {
            a.surface
                .cmp(&b.surface)
                .then(a.scan_time_s.total_cmp(&b.scan_time_s))
        });
    }
    summary.parts.push(part);
    summary.table = build_table(cfg.nmse_threshold, &summary.scans);
    write_all(&summary, &figures, &results)?;
    Ok(summary)
}

/// Rebuilds the table and every plot (not the maps) from `out/results/summary.json`, with a new
/// nMSE threshold when given: no scan is run.
pub fn render(out: &Path, nmse_threshold: Option<f64>) -> anyhow::Result<Summary> {
    let results = out.join("results");
    let path = results.join("summary.json");
    let mut sum: Summary = serde_json::from_slice(&std::fs::read(&path)?)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    if let Some(t) = nmse_threshold {
        sum.config.nmse_threshold = t;
    }
    sum.table = build_table(sum.config.nmse_threshold, &sum.scans);
    let figures = out.join("figures");
    std::fs::create_dir_all(&figures)?;
    write_all(&sum, &figures, &results)?;
    Ok(sum)
}

fn build_table(nmse_threshold: f64, scans: &[ScanRow]) -> Vec<TableRow> {
    let mut rows = Vec::new();
    let mut keys: Vec<(String, Dip, String)> = Vec::new();
    for r in scans {
        let k = (r.surface.clone(), r.dip, r.method.clone());
        if !keys.contains(&k) {
            keys.push(k);
        }
    }
    // Plan order of methods inside each surface/dip.
    let order = |m: &str| {
        PAPER_METHODS
            .iter()
            .chain(Source::ALL.iter())
            .position(|s| s.name() == m)
            .unwrap_or(usize::MAX)
    };
    keys.sort_by(|a, b| (&a.0, a.1.tag(), order(&a.2)).cmp(&(&b.0, b.1.tag(), order(&b.2))));
    for (surface, dip, method) in keys {
        let mine: Vec<&ScanRow> = scans
            .iter()
            .filter(|r| r.surface == surface && r.dip == dip && r.method == method)
            .collect();
        let best = mine
            .iter()
            .filter(|r| r.completed && r.nmse.is_some_and(|n| n < nmse_threshold))
            .min_by(|a, b| a.scan_time_s.total_cmp(&b.scan_time_s));
        rows.push(TableRow {
            surface,
            dip,
            method,
            shortest_s: best.map(|r| r.scan_time_s),
            mse_mv2: best.and_then(|r| r.mse_mv2),
            nmse: best.and_then(|r| r.nmse),
            median_compute_s: best.and_then(|r| r.median_compute_s),
            median_cpu_s: best.and_then(|r| r.median_cpu_s),
            budget_s: best.map(|r| r.budget_s),
            completed_s: mine
                .iter()
                .filter(|r| r.completed)
                .map(|r| r.scan_time_s)
                .collect(),
        });
    }
    rows
}

fn save_example_maps(
    figures: &Path,
    s: &Surface,
    r: &Report,
    outcome: &ScanOutcome,
    nominal_s: f64,
) -> anyhow::Result<()> {
    let (w, h) = (s.grid.width, s.grid.height);
    let reference: Vec<Option<f64>> = s.reference(r.dip).iter().map(|&v| Some(v)).collect();
    let mut measured = vec![None; w * h];
    for (y, line) in outcome.measured.iter().enumerate() {
        for (x, v) in line.iter().enumerate() {
            measured[y * w + x] = Some(*v);
        }
    }
    let err: Vec<Option<f64>> = measured
        .iter()
        .zip(&reference)
        .map(|(m, r)| m.zip(*r).map(|(m, r)| m - r))
        .collect();
    let d = dip_label(r.dip);
    let t = minutes(nominal_s);
    save_map(
        &figures.join(format!("map-{}-{}-reference.png", s.name, r.dip.tag())),
        &format!("{} {d} reference", s.name),
        &reference,
        w,
        h,
        ColourMap::Viridis,
        "V",
        1.0,
    )?;
    save_map(
        &figures.join(format!("map-{}-{}-fitc-measured.png", s.name, r.dip.tag())),
        &format!("{d} measured, fitc, {t} min"),
        &measured,
        w,
        h,
        ColourMap::Viridis,
        "V",
        1.0,
    )?;
    save_map(
        &figures.join(format!("map-{}-{}-fitc-error.png", s.name, r.dip.tag())),
        &format!("{d} error, fitc, {t} min"),
        &err,
        w,
        h,
        ColourMap::Diverging,
        "mV",
        1e3,
    )?;
    Ok(())
}

fn write_all(sum: &Summary, figures: &Path, results: &Path) -> anyhow::Result<()> {
    std::fs::write(
        results.join("summary.json"),
        serde_json::to_vec_pretty(sum)?,
    )?;
    let o = |v: Option<f64>| v.map(|v| format!("{v:.6e}")).unwrap_or_default();
    let mut f = std::io::BufWriter::new(std::fs::File::create(results.join("sweep.csv"))?);
    writeln!(
        f,
        "surface,dip,method,scan_time_s,completed,abort_line,mse_mv2,nmse,budget_s,median_compute_s,median_cpu_s,mean_compute_s,max_compute_s,refined,provisional,fallback,wall_s"
    )?;
    for r in &sum.scans {
        let [a, b, c] = r
            .refined_provisional_fallback
            .map(|x| x.map(|v| v.to_string()))
            .unwrap_or_default();
        writeln!(
            f,
            "{},{},{},{},{},{},{},{},{:.4},{},{},{},{},{a},{b},{c},{:.2}",
            r.surface,
            r.dip.tag(),
            r.method,
            r.scan_time_s,
            r.completed,
            r.abort_line.map(|v| v.to_string()).unwrap_or_default(),
            o(r.mse_mv2),
            o(r.nmse),
            r.budget_s,
            o(r.median_compute_s),
            o(r.median_cpu_s),
            o(r.mean_compute_s),
            o(r.max_compute_s),
            r.wall_s
        )?;
    }
    f.flush()?;

    // MSE against scan time, one figure per surface and dip.
    let mut keys: Vec<(String, Dip)> = Vec::new();
    for r in &sum.scans {
        if !keys.contains(&(r.surface.clone(), r.dip)) {
            keys.push((r.surface.clone(), r.dip));
        }
    }
    for (surface, dip) in &keys {
        let mut methods: Vec<String> = Vec::new();
        for r in sum
            .scans
            .iter()
            .filter(|r| &r.surface == surface && r.dip == *dip)
        {
            if !methods.contains(&r.method) {
                methods.push(r.method.clone());
            }
        }
        methods.sort_by_key(|m| {
            PAPER_METHODS
                .iter()
                .position(|s| s.name() == m)
                .unwrap_or(usize::MAX)
        });
        let series: Vec<Series> = methods
            .iter()
            .map(|m| Series {
                name: m.clone(),
                points: sum
                    .scans
                    .iter()
                    .filter(|r| &r.surface == surface && r.dip == *dip && &r.method == m)
                    .map(|r| (r.scan_time_s / 60.0, r.mse_mv2))
                    .collect(),
            })
            .collect();
        save_log_plot(
            &figures.join(format!("mse-{surface}-{}.png", dip.tag())),
            &format!("{surface} {}: MSE against scan time", dip_label(*dip)),
            "total scan time (min)",
            "MSE (mV^2), log; missing point = aborted",
            &series,
        )?;
    }

    // Compute time per line against the backward-scan time.
    for c in &sum.comptime {
        let mut f = std::io::BufWriter::new(std::fs::File::create(results.join(format!(
            "comptime-{}-{}min.csv",
            c.surface,
            minutes(c.scan_time_s)
        )))?);
        writeln!(f, "line,compute_s,cpu_s,budget_s,line_s")?;
        for &(l, s) in &c.per_line {
            let cpu = c
                .per_line_cpu
                .iter()
                .find(|p| p.0 == l)
                .map(|p| format!("{:.6}", p.1))
                .unwrap_or_default();
            writeln!(f, "{l},{s:.6},{cpu},{:.4},{:.4}", c.budget_s, c.line_s)?;
        }
        f.flush()?;
        let xs: Vec<f64> = c.per_line.iter().map(|p| p.0 as f64).collect();
        let flat = |v: f64| Series {
            name: String::new(),
            points: xs.iter().map(|&x| (x, Some(v))).collect(),
        };
        let load = c
            .load_before
            .map(|l| format!(", load {:.1}", l[0]))
            .unwrap_or_default();
        save_log_plot(
            &figures.join(format!(
                "comptime-{}-{}min.png",
                c.surface,
                minutes(c.scan_time_s)
            )),
            &format!(
                "{} V+ fitc, {} min: compute per line{load}",
                c.surface,
                minutes(c.scan_time_s)
            ),
            "line",
            "s, log scale",
            &[
                Series {
                    name: "compute".into(),
                    points: c
                        .per_line
                        .iter()
                        .map(|&(l, s)| (l as f64, Some(s)))
                        .collect(),
                },
                Series {
                    name: "process CPU".into(),
                    points: c
                        .per_line_cpu
                        .iter()
                        .map(|&(l, s)| (l as f64, Some(s)))
                        .collect(),
                },
                Series {
                    name: format!("median {:.2} s", c.median_s),
                    ..flat(c.median_s)
                },
                Series {
                    name: format!("backward {:.1} s", c.budget_s),
                    ..flat(c.budget_s)
                },
                Series {
                    name: format!("line {:.1} s", c.line_s),
                    ..flat(c.line_s)
                },
            ],
        )?;
    }

    std::fs::write(results.join("table.md"), markdown(sum))?;
    Ok(())
}

/// The Markdown tables: the shortest good scan time per method, the MSE grid, the compute times.
pub fn markdown(sum: &Summary) -> String {
    let mut s = String::new();
    let th = sum.config.nmse_threshold;
    s.push_str(&format!(
        "Shortest total scan time that completes with normalised MSE < {th:e} (MSE over the \
         reference's variance), and the learner's median compute time per line there against the \
         backward-scan time, as measured in that scan (wall clock from sending the line to the \
         prediction used; CPU only where the scan ran alone in its process). `-` = no scan time met \
         it.\n\n"
    ));
    s.push_str("| surface | dip | method | shortest time (min) | MSE (mV²) | nMSE | median compute / line, wall (s) | median CPU / line (s) | backward scan (s) | share (wall) | completed at (min) |\n");
    s.push_str("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---|\n");
    for r in &sum.table {
        let share = r
            .median_compute_s
            .zip(r.budget_s)
            .map(|(c, b)| format!("{:.1} %", 100.0 * c / b))
            .unwrap_or_else(|| "-".into());
        let done: Vec<String> = r.completed_s.iter().map(|&t| minutes(t)).collect();
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.surface,
            dip_label(r.dip),
            r.method,
            r.shortest_s.map(minutes).unwrap_or_else(|| "-".into()),
            r.mse_mv2
                .map(|v| format!("{v:.3}"))
                .unwrap_or_else(|| "-".into()),
            r.nmse
                .map(|v| format!("{v:.2e}"))
                .unwrap_or_else(|| "-".into()),
            r.median_compute_s
                .map(|v| format!("{v:.3}"))
                .unwrap_or_else(|| "-".into()),
            r.median_cpu_s
                .map(|v| format!("{v:.3}"))
                .unwrap_or_else(|| "-".into()),
            r.budget_s
                .map(|v| format!("{v:.2}"))
                .unwrap_or_else(|| "-".into()),
            share,
            if done.is_empty() {
                "none".into()
            } else {
                done.join(", ")
            },
        ));
    }
    // The MSE grid.
    let mut keys: Vec<(String, Dip)> = Vec::new();
    for r in &sum.scans {
        if !keys.contains(&(r.surface.clone(), r.dip)) {
            keys.push((r.surface.clone(), r.dip));
        }
    }
    for (surface, dip) in keys {
        let mut times: Vec<f64> = sum
            .scans
            .iter()
            .filter(|r| r.surface == surface && r.dip == dip)
            .map(|r| r.scan_time_s)
            .collect();
        times.sort_by(f64::total_cmp);
        times.dedup();
        s.push_str(&format!(
            "\nMSE (mV²) of {surface} {}, by total scan time (min); `abort@L` = the ESC lost the dip on line L.\n\n| method |",
            dip_label(dip)
        ));
        for &t in &times {
            s.push_str(&format!(" {} |", minutes(t)));
        }
        s.push_str("\n|---|");
        for _ in &times {
            s.push_str("---:|");
        }
        s.push('\n');
        for r in sum
            .table
            .iter()
            .filter(|r| r.surface == surface && r.dip == dip)
        {
            s.push_str(&format!("| {} |", r.method));
            for &t in &times {
                let cell = match sum.scan(&surface, dip, &r.method, t) {
                    Some(x) => match (x.mse_mv2, x.abort_line) {
                        (Some(m), _) => format!("{m:.3}"),
                        (None, Some(l)) => format!("abort@{l}"),
                        _ => "?".into(),
                    },
                    None => "".into(),
                };
                s.push_str(&format!(" {cell} |"));
            }
            s.push('\n');
        }
    }
    if !sum.comptime.is_empty() {
        s.push_str("\nFITC compute time per line, V+: the shortest scan time FITC completed in the sweep and the \
             times asked for (`comptime_at`), each scan run alone unless the column says otherwise.\n\n");
        s.push_str("| surface | scan time (min) | line (s) | backward scan (s) | median wall (s) | mean wall (s) | total wall (s) | mean / backward | median CPU (s) | total CPU (s) | refined in time | completed | ran alone | load avg (1 min) before / after |\n");
        s.push_str("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---|---|\n");
        for c in &sum.comptime {
            let l = |v: Option<[f64; 3]>| {
                v.map(|v| format!("{:.1}", v[0]))
                    .unwrap_or_else(|| "?".into())
            };
            s.push_str(&format!(
                "| {} | {} | {:.2} | {:.2} | {:.3} | {:.3} | {:.1} | {:.1} % | {:.3} | {:.1} | {}/{} | {} | {} | {} / {} |\n",
                c.surface,
                minutes(c.scan_time_s),
                c.line_s,
                c.budget_s,
                c.median_s,
                c.mean_s,
                c.total_s,
                100.0 * c.mean_fraction,
                c.median_cpu_s,
                c.total_cpu_s,
                c.refined,
                c.lines,
                match c.abort_line {
                    Some(l) => format!("aborted at line {l}"),
                    None => "yes".into(),
                },
                if c.alone { "yes" } else { "no" },
                l(c.load_before),
                l(c.load_after),
            ));
        }
    }
    for f in &sum.failures {
        s.push_str(&format!("\nFailed (not run): {f}\n"));
    }
    s.push('\n');
    for p in &sum.parts {
        s.push_str(&format!(
            "Run of {}: {:.0} s on {} cores; load average (1 min) {} at the start, {} at the end.\n",
            p.surfaces.join(", "),
            p.elapsed_s,
            p.cores,
            p.load_start
                .map(|v| format!("{:.1}", v[0]))
                .unwrap_or_else(|| "?".into()),
            p.load_end
                .map(|v| format!("{:.1}", v[0]))
                .unwrap_or_else(|| "?".into()),
        ));
    }
    s
}

/// Where `reproduce` writes by default: `docs/` of the repository.
pub fn default_out() -> PathBuf {
    PathBuf::from("docs")
}
