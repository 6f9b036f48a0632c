//! Image quality and the scan report (`plant-model.md`, "Image quality").

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::esc::EscConfig;
use crate::feedforward::FfKind;
use crate::plant::{Dip, PlantConfig};
use crate::scan::{Abort, LineRecord, ScanConfig, ScanOutcome, Timing};
use crate::surface::{Grid, Surface};

/// MSE in mV^2 and normalised MSE (MSE over the reference's variance) of a complete image.
pub fn mse(measured: &[f64], reference: &[f64]) -> (f64, f64) {
    let n = reference.len().max(1) as f64;
    let mse = measured
        .iter()
        .zip(reference)
        .map(|(m, r)| (m - r).powi(2))
        .sum::<f64>()
        / n;
    let mean = reference.iter().sum::<f64>() / n;
    let var = reference.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n;
    let nmse = if var > 0.0 { mse / var } else { f64::INFINITY };
    (mse * 1e6, if nmse.is_finite() { nmse } else { f64::MAX })
}

/// Summary of the learner's wall-clock compute time against the backward-scan time.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LearnerSummary {
    /// Lines predicted by the learner.
    pub lines: usize,
    /// Lines scanned with the refined prediction.
    pub refined: usize,
    /// Lines scanned with the provisional one (the refined missed the backward-scan time).
    pub provisional: usize,
    /// Lines the learner gave nothing for in time (previous line used).
    pub fallback: usize,
    /// Of those, lines when the learner was unreachable (a restart or outage ridden out).
    #[serde(default)]
    pub unavailable: usize,
    /// Mean compute time per line, s.
    pub mean_compute_s: f64,
    /// Largest compute time of a line, s.
    pub max_compute_s: f64,
    /// Backward-scan time available per line, s.
    pub budget_s: f64,
    /// Mean compute time over the budget.
    pub mean_fraction_of_budget: f64,
    /// Total compute time, s.
    pub total_compute_s: f64,
}

/// Everything about one scan. Wall-clock figures are only in `learner` fields and
/// `learner_summary`; the rest is a deterministic function of the configs and the seed.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Report {
    /// Surface name.
    pub surface: String,
    /// Dip scanned.
    pub dip: Dip,
    /// Feedforward source.
    pub method: String,
    /// The raster.
    pub grid: Grid,
    /// Timing derived from the scan time.
    pub timing: Timing,
    /// The scan finished every line.
    pub completed: bool,
    /// Where it aborted.
    pub aborted: Option<Abort>,
    /// MSE in mV^2 (complete scans only).
    pub mse_mv2: Option<f64>,
    /// MSE over the reference's variance (complete scans only).
    pub nmse: Option<f64>,
    /// Per line.
    pub lines: Vec<LineRecord>,
    /// Learner timing, when a learner was the source.
    pub learner_summary: Option<LearnerSummary>,
    /// Configs used.
    pub plant: PlantConfig,
    /// Configs used.
    pub esc: EscConfig,
    /// Configs used.
    pub scan: ScanConfig,
    /// Lines abandoned and scanned again at a longer dwell (the dip was being lost).
    #[serde(default)]
    pub rescans: usize,
    /// Simulated time the scan took, s (the scan time unless lines were rescanned or scanned
    /// at their own dwell).
    #[serde(default)]
    pub elapsed_s: f64,
}

impl Report {
    /// Builds the report of `outcome`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        surface: &Surface,
        dip: Dip,
        method: &str,
        outcome: &ScanOutcome,
        plant: &PlantConfig,
        esc: &EscConfig,
        scan: &ScanConfig,
    ) -> Self {
        let completed = outcome.aborted.is_none() && outcome.measured.len() == surface.grid.height;
        let (mse_mv2, nmse) = if completed {
            let flat: Vec<f64> = outcome.measured.concat();
            let (m, n) = mse(&flat, surface.reference(dip));
            (Some(m), Some(n))
        } else {
            (None, None)
        };
        let stats: Vec<_> = outcome
            .lines
            .iter()
            .filter_map(|l| l.learner.as_ref().map(|s| (l.ff_kind, s)))
            .collect();
        let learner_summary = (!stats.is_empty()).then(|| {
            let n = stats.len();
            let total: f64 = stats.iter().map(|(_, s)| s.compute_s).sum();
            let max = stats.iter().map(|(_, s)| s.compute_s).fold(0.0, f64::max);
            let count = |k| stats.iter().filter(|(kk, _)| *kk == k).count();
            LearnerSummary {
                lines: n,
                refined: count(FfKind::Refined),
                provisional: count(FfKind::Provisional),
                fallback: count(FfKind::Fallback),
                unavailable: stats.iter().filter(|(_, s)| s.learner_unavailable).count(),
                mean_compute_s: total / n as f64,
                max_compute_s: max,
                budget_s: outcome.timing.backward_s,
                mean_fraction_of_budget: total / n as f64 / outcome.timing.backward_s,
                total_compute_s: total,
            }
        });
        Self {
            surface: surface.name.clone(),
            dip,
            method: method.to_string(),
            grid: surface.grid,
            timing: outcome.timing,
            completed,
            aborted: outcome.aborted.clone(),
            mse_mv2,
            nmse,
            lines: outcome.lines.clone(),
            learner_summary,
            plant: plant.clone(),
            esc: esc.clone(),
            scan: scan.clone(),
            rescans: outcome.rescans.len(),
            elapsed_s: outcome.elapsed_s,
        }
    }

    /// A copy without wall-clock figures: equal for equal configs and seeds.
    pub fn deterministic_part(&self) -> Self {
        let mut r = self.clone();
        r.learner_summary = None;
        for l in &mut r.lines {
            l.learner = None;
        }
        r
    }

    /// Writes `report.json` and `lines.csv` into `dir`.
    pub fn write(&self, dir: &Path) -> std::io::Result<()> {
        std::fs::create_dir_all(dir)?;
        let f = std::io::BufWriter::new(std::fs::File::create(dir.join("report.json"))?);
        serde_json::to_writer_pretty(f, self).map_err(std::io::Error::other)?;
        let rows = self.lines.iter().map(|l| {
            let s = l.learner.as_ref();
            LineRow {
                line: l.line,
                ff_kind: kind_name(l.ff_kind),
                ff_rms_error_mv: l.ff_rms_error_v * 1e3,
                rms_error_mv: l.rms_error_v * 1e3,
                max_tracking_error_mv: l.max_tracking_error_v * 1e3,
                budget_s: self.timing.backward_s,
                compute_s: s.map(|s| s.compute_s),
                provisional_s: s.and_then(|s| s.provisional_s),
                refined_s: s.and_then(|s| s.refined_s),
                fit_seconds: s.and_then(|s| s.fit_seconds),
                deadline_hit: s.map(|s| s.deadline_hit),
                learner_unavailable: s.map(|s| s.learner_unavailable),
                pixel_dwell_ms: l.pixel_dwell_s * 1e3,
                rescans: l.rescans,
                dwell_reason: l.dwell_advice.as_ref().map(|a| a.reason.clone()),
            }
        });
        std::fs::write(dir.join("lines.csv"), csv_bytes(rows)?)
    }
}

/// One row of `lines.csv`: mV, seconds; empty where the source has no learner.
#[derive(Serialize)]
struct LineRow {
    line: usize,
    ff_kind: String,
    ff_rms_error_mv: f64,
    rms_error_mv: f64,
    max_tracking_error_mv: f64,
    budget_s: f64,
    compute_s: Option<f64>,
    provisional_s: Option<f64>,
    refined_s: Option<f64>,
    fit_seconds: Option<f64>,
    deadline_hit: Option<bool>,
    /// The learner could not be reached for this line (the previous line fed it forward).
    learner_unavailable: Option<bool>,
    /// Pixel dwell the line was measured at, ms.
    pixel_dwell_ms: f64,
    /// Times the line was scanned again.
    rescans: u32,
    /// Why the source recommended the dwell, if it did.
    dwell_reason: Option<String>,
}

/// The name a feedforward kind has in report.json (`gp`, `previous`, ...), for CSV columns.
pub fn kind_name(k: FfKind) -> String {
    serde_json::to_value(k)
        .ok()
        .and_then(|v| v.as_str().map(str::to_owned))
        .unwrap_or_default()
}

/// `rows` as CSV with a header from the row type's field names (`None` is an empty field).
pub fn csv_bytes<T: Serialize>(rows: impl IntoIterator<Item = T>) -> std::io::Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    for r in rows {
        w.serialize(r)?;
    }
    w.into_inner().map_err(|e| e.into_error())
}
