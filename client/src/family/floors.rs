//! One scan of the family as a task, and the bisection of one case and source: the floor of
//! completing, then the floor of nMSE below the threshold, each by [`next_probe`] on the scans
//! made so far (a scan serves both searches).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use super::bisect::{Probe, next_probe};
use super::output::candidates_csv;
use super::rows::FamilyRow;
use crate::error::RunError;
use crate::esc::EscMismatch;
use crate::learner::LearnerClient;
use crate::plant::Dip;
use crate::run::{Job, Settings, run_job};
use crate::scan::ScanConfig;
use crate::source::Source;
use crate::surface::Surface;

/// Most scans one bisection of a case and source makes (both searches; from 30 to 960 s to
/// 5 % they take about 15).
pub const MAX_SCANS_PER_SEARCH: usize = 30;

/// One scan's row, and with [`OneScan::keep_map`] its measured map (a later prior).
pub type Scanned = (FamilyRow, Option<sqdm_learner_client::proto::PriorMap>);

/// Everything one scan of a case and source needs but its scan time.
#[derive(Clone)]
pub struct OneScan {
    /// The surface.
    pub surface: Arc<Surface>,
    /// Its seed (noise and learner too).
    pub seed: u64,
    /// Dip.
    pub dip: Dip,
    /// Source.
    pub source: Source,
    /// ESC mismatch.
    pub mismatch: EscMismatch,
    /// Settings.
    pub settings: Settings,
    /// The learner, for learner sources.
    pub learner: Option<LearnerClient>,
    /// Write each scan's per-line record below this directory.
    pub per_line: Option<PathBuf>,
    /// Envelope margin of [`crate::family::ServedStats`], V.
    pub margin_v: f64,
    /// Scans not started by then are skipped.
    pub deadline: Instant,
    /// Keep the scan's measured map (a first dip that primes a second).
    pub keep_map: bool,
    /// The row's dip instead of the dip's tag (a primed scan).
    pub tag: Option<String>,
}

impl OneScan {
    /// Scans at total time `t`; `None` = skipped at the deadline.
    pub async fn run(&self, t: f64) -> Result<Option<Scanned>, RunError> {
        if Instant::now() > self.deadline {
            return Ok(None);
        }
        let o = &self.settings;
        let job = Job {
            dip: self.dip,
            source: self.source,
            plant: o.plant.clone(),
            esc: self.mismatch.apply(&o.esc),
            scan: ScanConfig {
                scan_time_s: t,
                seed: self.seed,
                ..o.scan.clone()
            },
            learner: o.learner.clone(),
        };
        let (report, outcome) =
            run_job(self.surface.clone(), job, self.learner.clone(), |_, _| {}).await?;
        if let Some(root) = &self.per_line {
            let esc = if self.mismatch == EscMismatch::default() {
                String::new()
            } else {
                format!("-{}", self.mismatch)
            };
            let dir = root.join(format!(
                "{}-{}{esc}-{}-{}",
                self.surface.name,
                self.dip.tag(),
                self.source,
                t
            ));
            report.write(&dir).map_err(RunError::io(&dir))?;
            let path = dir.join("candidates.csv");
            candidates_csv(&report, &outcome, self.surface.reference(self.dip))
                .and_then(|csv| std::fs::write(&path, csv))
                .map_err(RunError::io(&path))?;
        }
        let mut row =
            FamilyRow::from_scan(&report, &outcome, self.seed, &self.mismatch, self.margin_v);
        if o.scan.adaptive && self.source.method().is_some() {
            // Its own row in the summary, beside the same source at a fixed speed.
            row.source.push_str("+adaptive");
        }
        if let Some(tag) = &self.tag {
            row.dip = tag.clone();
        }
        let map = self.keep_map.then(|| {
            crate::primed::prior_map(&outcome, self.surface.grid.width, self.surface.grid.height)
        });
        Ok(Some((row, map)))
    }
}

/// The bisection of one case and source.
#[derive(Clone, Copy, Debug)]
pub struct Search {
    /// Lower and upper bound of the total scan time, s.
    pub bounds: (f64, f64),
    /// Relative tolerance of the floors.
    pub tolerance: f64,
    /// nMSE threshold of "good".
    pub threshold: f64,
}

impl Search {
    /// The next scan time, or `None` when both floors are found: first the completing floor,
    /// then the good one, each on every row so far.
    pub fn next(&self, rows: &[FamilyRow]) -> Option<f64> {
        let (lo, hi) = self.bounds;
        let complete: Vec<(f64, bool)> =
            rows.iter().map(|r| (r.scan_time_s, r.completed)).collect();
        if let Probe::Scan(t) = next_probe(&complete, lo, hi, self.tolerance) {
            return Some(t);
        }
        let good: Vec<(f64, bool)> = rows
            .iter()
            .map(|r| {
                (
                    r.scan_time_s,
                    r.completed && r.nmse.is_some_and(|n| n < self.threshold),
                )
            })
            .collect();
        match next_probe(&good, lo, hi, self.tolerance) {
            Probe::Scan(t) => Some(t),
            Probe::Floor(_) => None,
        }
    }

    /// Runs the search for `one`, a scan at a time, each under a permit of `sem`; `done` after
    /// each scan. The rows, `None` for a scan skipped at the deadline (the search stops there).
    pub async fn run(
        &self,
        one: &OneScan,
        sem: &tokio::sync::Semaphore,
        done: impl Fn() + Send,
    ) -> Result<Vec<Option<Scanned>>, RunError> {
        let mut rows: Vec<FamilyRow> = Vec::new();
        let mut maps = Vec::new();
        let mut out = Vec::new();
        while rows.len() < MAX_SCANS_PER_SEARCH {
            let Some(t) = self.next(&rows) else { break };
            let r = {
                let _permit = sem
                    .acquire()
                    .await
                    .map_err(|e| RunError::Config(format!("scan queue: {e}")))?;
                one.run(t).await
            };
            done();
            match r? {
                Some((row, map)) => {
                    rows.push(row);
                    maps.push(map);
                }
                None => {
                    out.push(None);
                    break;
                }
            }
        }
        out.extend(rows.into_iter().zip(maps).map(Some));
        Ok(out)
    }
}
