//! MSE against scan time for several sources, surfaces and dips: every combination scanned once,
//! `jobs` at a time, each scan's images and report in its own directory, then `sweep.csv`,
//! `floors.csv` (per surface, dip and source the floors over the times, by the family's rule),
//! one plot per surface and dip, and a line per scan.
//!
//! Parts: this module (the config and the run), [`table`] (the CSV and the text lines),
//! [`figures`] (the plots).

pub mod figures;
pub mod table;

use std::path::Path;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::error::{RunError, create_dir};
use crate::learner::LearnerClient;
use crate::plant::Dip;
use crate::report::Report;
use crate::run::{Job, Settings, run_job, write_outputs};
use crate::scan::ScanConfig;
use crate::source::Source;
use crate::surface::{Surface, SurfaceKind};

/// What a sweep scans.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SweepConfig {
    /// Feedforward sources.
    pub methods: Vec<Source>,
    /// Surfaces.
    pub surfaces: Vec<SurfaceKind>,
    /// Dips.
    pub dips: Vec<Dip>,
    /// Total scan times, s.
    pub times_s: Vec<f64>,
    /// Scans run at once (at least 1).
    pub jobs: usize,
    /// Plant, ESC, scan, surface and learner settings of every scan.
    pub settings: Settings,
}

impl SweepConfig {
    /// Some source needs a learner.
    pub fn needs_learner(&self) -> bool {
        self.methods.iter().any(|m| m.method().is_some())
    }

    /// Scans in the sweep.
    pub fn len(&self) -> usize {
        self.surfaces.len() * self.dips.len() * self.methods.len() * self.times_s.len()
    }

    /// No scan at all.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// What a sweep produced: its surfaces and every report, sorted by surface, dip, source and
/// scan time. Scans that failed (an error, not an abort) are in `failures`.
pub struct SweepOutcome {
    /// The surfaces scanned.
    pub surfaces: Vec<Arc<Surface>>,
    /// The reports.
    pub reports: Vec<Report>,
    /// Failed scans, with the error.
    pub failures: Vec<String>,
}

/// Runs `cfg` into `out` (a directory per scan, `sweep.csv` and a plot per surface and dip);
/// `learner` serves the learner sources; `on_done` is called after each scan.
pub async fn run(
    cfg: &SweepConfig,
    learner: Option<LearnerClient>,
    out: &Path,
    on_done: impl Fn() + Clone + Send + 'static,
) -> Result<SweepOutcome, RunError> {
    create_dir(out)?;
    let o = &cfg.settings;
    let mut surfaces: Vec<Arc<Surface>> = Vec::new();
    // Sorted by kind and each kind once, as the scans are reported.
    let mut kinds = cfg.surfaces.clone();
    kinds.sort_by_key(|k| format!("{k:?}"));
    kinds.dedup();
    for kind in kinds {
        surfaces.push(Arc::new(o.surface(kind)?));
    }
    let sem = Arc::new(tokio::sync::Semaphore::new(cfg.jobs.max(1)));
    let mut tasks = Vec::new();
    for s in &surfaces {
        for &dip in &cfg.dips {
            for &m in &cfg.methods {
                for &t in &cfg.times_s {
                    let job = Job {
                        dip,
                        source: m,
                        plant: o.plant.clone(),
                        esc: o.esc.clone(),
                        scan: ScanConfig {
                            scan_time_s: t,
                            ..o.scan.clone()
                        },
                        learner: o.learner.clone(),
                    };
                    let dir = out.join(format!("{}-{}-{}-{}", s.name, dip.tag(), m, t));
                    let (s, sem, on_done) = (s.clone(), sem.clone(), on_done.clone());
                    let client = learner.clone().filter(|_| m.method().is_some());
                    tasks.push(tokio::spawn(async move {
                        let _permit = sem
                            .acquire_owned()
                            .await
                            .map_err(|e| RunError::Config(format!("scheduler: {e}")))?;
                        let r = run_job(s.clone(), job, client, |_, _| {}).await;
                        on_done();
                        let (report, outcome) = r?;
                        write_outputs(&dir, &s, &report, &outcome)?;
                        Ok::<_, RunError>(report)
                    }));
                }
            }
        }
    }
    let mut reports = Vec::new();
    let mut failures = Vec::new();
    for t in tasks {
        match t.await? {
            Ok(r) => reports.push(r),
            Err(e) => failures.push(e.to_string()),
        }
    }
    table::sort_reports(&mut reports);
    table::write_csv(&out.join("sweep.csv"), &reports)?;
    let floors = out.join("floors.csv");
    std::fs::write(&floors, table::floors_csv(&reports, 1e-5)).map_err(RunError::io(&floors))?;
    figures::write_plots(out, &surfaces, &cfg.dips, &cfg.methods, &reports)?;
    Ok(SweepOutcome {
        surfaces,
        reports,
        failures,
    })
}
