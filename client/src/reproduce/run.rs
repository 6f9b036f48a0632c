//! Running the reproduction: building the surfaces, scheduling the scans (simulation-only ones in
//! parallel, learner ones after them, `learner_jobs` at a time), measuring each (wall clock,
//! process CPU per line, load average) and FITC's compute time, then writing everything.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use tokio::sync::{RwLock, Semaphore};

use super::config::{ReproduceConfig, SurfacePlan};
use super::figures::{save_example_maps, write_plots};
use super::markdown::markdown;
use super::table::{
    CompTime, Done, Part, ScanRow, Summary, build_table, minutes, sort_rows, write_results,
};
use crate::error::{RunError, create_dir, read_json};
use crate::learner::LearnerClient;
use crate::plant::Dip;
use crate::run::{Job, cores, local_learner, run_job, write_outputs};
use crate::scan::ScanConfig;
use crate::source::Source;
use crate::surface::{Surface, SurfaceConfig};

/// The machine's load average, where /proc/loadavg exists.
pub fn loadavg() -> Option<[f64; 3]> {
    let s = std::fs::read_to_string("/proc/loadavg").ok()?;
    let mut it = s.split_whitespace().map(|v| v.parse::<f64>().ok());
    Some([it.next()??, it.next()??, it.next()??])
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
    client: Option<LearnerClient>,
    nominal_s: f64,
) -> Result<Done, RunError> {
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

/// The surfaces of the plans by [`SurfacePlan::key`], each with the share of the full image's
/// scan time it takes (a band keeps the full image's line time).
type Surfaces = BTreeMap<String, (Arc<Surface>, f64)>;

fn build_surfaces(cfg: &ReproduceConfig) -> Result<Surfaces, RunError> {
    let mut surfaces = BTreeMap::new();
    for p in &cfg.plans {
        let sc = SurfaceConfig {
            kind: p.surface,
            ..cfg.surface.clone()
        };
        let full = Surface::build(&sc, &cfg.plant)?;
        let full_h = full.grid.height;
        let s = match p.band {
            Some((a, n)) => full.band(a, n)?,
            None => full,
        };
        let factor = s.grid.height as f64 / full_h as f64;
        surfaces.insert(p.key(), (Arc::new(s), factor));
    }
    Ok(surfaces)
}

/// A scan to run: the surface, the job and the full image's scan time.
struct Planned {
    surface: Arc<Surface>,
    job: Job,
    nominal_s: f64,
}

/// The job of `source` at full-image scan time `t` under `plan`.
fn job(
    cfg: &ReproduceConfig,
    plan: &SurfacePlan,
    dip: Dip,
    source: Source,
    t: f64,
    factor: f64,
) -> Job {
    Job {
        dip,
        source,
        plant: cfg.plant.clone(),
        esc: cfg.esc.clone(),
        learner: plan.learner(&cfg.learner),
        scan: ScanConfig {
            scan_time_s: t * factor,
            ..cfg.scan.clone()
        },
    }
}

/// Every scan of the plans in plan order, simulation-only scans first.
fn plan(cfg: &ReproduceConfig, surfaces: &Surfaces) -> Vec<Planned> {
    let mut planned = Vec::new();
    for learner_pass in [false, true] {
        for p in &cfg.plans {
            let (s, factor) = &surfaces[&p.key()];
            for &dip in &p.dips {
                for &m in p
                    .methods
                    .iter()
                    .filter(|m| m.method().is_some() == learner_pass)
                {
                    for &t in &p.times_s {
                        planned.push(Planned {
                            surface: s.clone(),
                            job: job(cfg, p, dip, m, t, *factor),
                            nominal_s: t,
                        });
                    }
                }
            }
        }
    }
    planned
}

/// Runs the planned scans: simulation-only ones `cfg.jobs` at a time, then (once every one of
/// them is done) learner ones `cfg.learner_jobs` at a time. Finished scans, and the failures
/// (an error, not an abort) as messages.
async fn run_scans(
    planned: Vec<Planned>,
    cfg: &ReproduceConfig,
    client: Option<LearnerClient>,
    raw: Option<&Path>,
) -> Result<(Vec<Done>, Vec<String>), RunError> {
    let total = planned.len();
    let sim_sem = Arc::new(Semaphore::new(cfg.jobs.max(1)));
    let learner_sem = Arc::new(Semaphore::new(cfg.learner_jobs.max(1)));
    let done_count = Arc::new(AtomicUsize::new(0));
    // Learner scans wait until every simulation-only scan is done.
    let sims_done = Arc::new(RwLock::new(()));
    let sims_guard = sims_done.clone().write_owned().await;
    let (mut sim_tasks, mut learner_tasks) = (Vec::new(), Vec::new());
    for Planned {
        surface: s,
        job,
        nominal_s,
    } in planned
    {
        let learner = job.source.method().is_some();
        let sem = if learner { &learner_sem } else { &sim_sem }.clone();
        let client = client.clone().filter(|_| learner);
        let (sims_done, done_count) = (sims_done.clone(), done_count.clone());
        let raw = raw.map(Path::to_path_buf);
        let h = tokio::spawn(async move {
            let _after_sims = if learner {
                Some(sims_done.read_owned().await)
            } else {
                None
            };
            let _permit = sem
                .acquire_owned()
                .await
                .map_err(|e| RunError::Config(format!("scheduler: {e}")))?;
            let name = format!("{}-{}-{}-{}", s.name, job.dip.tag(), job.source, nominal_s);
            let d = scan_once(s.clone(), job, client, nominal_s)
                .await
                .map_err(|e| e.in_scan(&name))?;
            let (report, wall_s) = (&d.report, d.wall_s);
            if let Some(raw) = raw {
                write_outputs(&raw.join(&name), &s, report, &d.outcome)?;
            }
            let k = done_count.fetch_add(1, Ordering::Relaxed) + 1;
            eprintln!(
                "[{k}/{total}] {name}: {} ({wall_s:.1} s)",
                match (&report.aborted, report.nmse) {
                    (Some(a), _) => format!("aborted at line {}", a.line),
                    (None, Some(n)) =>
                        format!("MSE {:.4} mV^2 nMSE {n:.2e}", report.mse_mv2.unwrap_or(0.0)),
                    _ => "incomplete".into(),
                }
            );
            Ok::<_, RunError>(d)
        });
        if learner {
            learner_tasks.push(h);
        } else {
            sim_tasks.push(h);
        }
    }
    let mut done = Vec::new();
    let mut failures = Vec::new();
    let mut collect = |r: Result<Done, RunError>| match r {
        Ok(d) => done.push(d),
        Err(e) => {
            eprintln!("scan failed: {e}");
            failures.push(e.to_string());
        }
    };
    for h in sim_tasks {
        collect(h.await?);
    }
    drop(sims_guard);
    for h in learner_tasks {
        collect(h.await?);
    }
    Ok((done, failures))
}

/// FITC's compute time per line, V+, on each plan that asks for it: at the shortest scan time
/// FITC completed in the sweep (`comptime`) and at `comptime_at`, re-run alone unless the config
/// says its sweep run will do. Saves the first measurement's maps into `figures`.
async fn measure_comptime(
    cfg: &ReproduceConfig,
    surfaces: &Surfaces,
    done: &[Done],
    client: Option<&LearnerClient>,
    figures: &Path,
) -> Result<Vec<CompTime>, RunError> {
    let mut comptime = Vec::new();
    for p in cfg
        .plans
        .iter()
        .filter(|p| p.comptime || !p.comptime_at.is_empty())
    {
        let (s, factor) = surfaces[&p.key()].clone();
        let fitc = Source::FITC.to_string();
        let fitc_plus = |d: &&Done| {
            d.report.surface == s.name && d.report.dip == Dip::Plus && d.report.method == fitc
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
                    let job = job(cfg, p, Dip::Plus, Source::FITC, t, factor);
                    rerun = scan_once(s.clone(), job, client.cloned(), t).await?;
                    (&rerun, true)
                }
            };
            comptime.push(CompTime::new(d, &s.name, alone));
            if k == 0 {
                save_example_maps(figures, &s, &d.report, &d.outcome, t)?;
            }
        }
    }
    Ok(comptime)
}

/// Runs the reproduction into `out` (`figures/` and `results/` below it); per-scan images and
/// reports go to `raw` when given. With `merge`, the scans of surfaces this run does not scan are
/// kept from `out/results/summary.json` (a reproduction run in parts). Progress goes to stderr.
pub async fn run(
    cfg: &ReproduceConfig,
    out: &Path,
    raw: Option<&Path>,
    merge: bool,
) -> Result<Summary, RunError> {
    let t0 = Instant::now();
    let load_start = loadavg();
    let figures = out.join("figures");
    let results = out.join("results");
    create_dir(&figures)?;
    create_dir(&results)?;
    let surfaces = build_surfaces(cfg)?;
    let needs_learner = cfg
        .plans
        .iter()
        .any(|p| p.methods.iter().any(|m| m.method().is_some()) || !p.comptime_at.is_empty());
    let (guard, client) = match needs_learner {
        true => {
            let (server, client) = local_learner().await?;
            (Some(server), Some(client))
        }
        false => (None, None),
    };

    let (done, failures) = run_scans(plan(cfg, &surfaces), cfg, client.clone(), raw).await?;
    let mut scans: Vec<ScanRow> = done
        .iter()
        .map(|d| ScanRow::new(d, cfg.learner_jobs <= 1))
        .collect();
    sort_rows(&mut scans);
    let comptime = measure_comptime(cfg, &surfaces, &done, client.as_ref(), &figures).await?;
    if let Some(g) = guard {
        g.shutdown().await;
    }

    let part = Part {
        surfaces: surfaces.values().map(|(s, _)| s.name.clone()).collect(),
        elapsed_s: t0.elapsed().as_secs_f64(),
        load_start,
        load_end: loadavg(),
        cores: cores(),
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
        summary.merge_older(read_json(&old)?);
    }
    summary.parts.push(part);
    summary.table = build_table(cfg.nmse_threshold, &summary.scans);
    write_all(&summary, out)?;
    Ok(summary)
}

/// Rebuilds the table and every plot (not the maps) from `out/results/summary.json`, with a new
/// nMSE threshold when given: no scan is run.
pub fn render(out: &Path, nmse_threshold: Option<f64>) -> Result<Summary, RunError> {
    let mut sum: Summary = read_json(&out.join("results").join("summary.json"))?;
    if let Some(t) = nmse_threshold {
        sum.config.nmse_threshold = t;
    }
    sum.table = build_table(sum.config.nmse_threshold, &sum.scans);
    write_all(&sum, out)?;
    Ok(sum)
}

/// `results/` (summary, CSV, table.md) and the plots in `figures/`.
fn write_all(sum: &Summary, out: &Path) -> Result<(), RunError> {
    let (figures, results) = (out.join("figures"), out.join("results"));
    create_dir(&figures)?;
    write_results(sum, &results)?;
    write_plots(sum, &figures)?;
    let table = results.join("table.md");
    std::fs::write(&table, markdown(sum)).map_err(RunError::io(&table))
}
