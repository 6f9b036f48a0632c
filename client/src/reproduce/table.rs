//! The reproduction's records: one row per scan, the compute-time measurements, the table of
//! shortest good scan times, the summary that holds them (and merges runs made in parts), and
//! its CSV.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::config::{PAPER_METHODS, ReproduceConfig};
use crate::error::{RunError, write_json};
use crate::feedforward::FfKind;
use crate::plant::Dip;
use crate::report::Report;
use crate::scan::ScanOutcome;
use crate::source::Source;

/// One finished scan with what was measured around it.
pub struct Done {
    /// Its report.
    pub report: Report,
    /// What it measured.
    pub outcome: ScanOutcome,
    /// Wall-clock time of the scan, s.
    pub wall_s: f64,
    /// Process CPU time spent from the end of line L-1 to the end of line L: the learner's work
    /// on the prediction of line L plus the simulation of line L (measured beside).
    pub cpu_per_line: Vec<(usize, f64)>,
    /// The full image's scan time (a band scans its share of it), s.
    pub nominal_s: f64,
    /// Load average before and after.
    pub load: [Option<[f64; 3]>; 2],
}

/// A scan time in minutes as the tables print it (`20`, `7.5`).
pub fn minutes(s: f64) -> String {
    let m = s / 60.0;
    if (m - m.round()).abs() < 1e-9 {
        format!("{}", m.round())
    } else {
        format!("{m:.1}")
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
    pub(super) fn new(d: &Done, alone: bool) -> Self {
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
    pub(super) fn new(d: &Done, surface: &str, alone: bool) -> Self {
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
                .filter(|l| l.ff_kind == FfKind::Refined)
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

/// Sorts rows by surface, dip, method and scan time.
pub fn sort_rows(rows: &mut [ScanRow]) {
    rows.sort_by(|x, y| {
        (&x.surface, x.dip.tag(), &x.method)
            .cmp(&(&y.surface, y.dip.tag(), &y.method))
            .then(x.scan_time_s.total_cmp(&y.scan_time_s))
    });
}

impl Summary {
    /// Keeps the scans and compute-time measurements of `old` that this run did not redo, and
    /// every run `old` came from (a reproduction run in parts).
    pub fn merge_older(&mut self, old: Summary) {
        let key = |r: &ScanRow| {
            (
                r.surface.clone(),
                r.dip,
                r.method.clone(),
                r.scan_time_s.to_bits(),
            )
        };
        let new_keys: Vec<_> = self.scans.iter().map(key).collect();
        let ct_key = |c: &CompTime| (c.surface.clone(), c.scan_time_s.to_bits());
        let new_ct: Vec<_> = self.comptime.iter().map(ct_key).collect();
        self.scans.extend(
            old.scans
                .into_iter()
                .filter(|r| !new_keys.contains(&key(r))),
        );
        self.comptime.extend(
            old.comptime
                .into_iter()
                .filter(|c| !new_ct.contains(&ct_key(c))),
        );
        self.failures.extend(old.failures);
        // Every run that contributed stays on record (a later one may have replaced some scans).
        self.parts = old.parts;
        sort_rows(&mut self.scans);
        self.comptime.sort_by(|a, b| {
            a.surface
                .cmp(&b.surface)
                .then(a.scan_time_s.total_cmp(&b.scan_time_s))
        });
    }

    /// The scan of `surface`/`dip`/`method` at `time_s`.
    pub fn scan(&self, surface: &str, dip: Dip, method: &str, time_s: f64) -> Option<&ScanRow> {
        self.scans.iter().find(|r| {
            r.surface == surface && r.dip == dip && r.method == method && r.scan_time_s == time_s
        })
    }
}

/// The median; `None` for no values.
pub fn median(v: &[f64]) -> Option<f64> {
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

/// The table: per surface, dip and method, the shortest scan time that completed with nMSE under
/// `nmse_threshold`.
pub fn build_table(nmse_threshold: f64, scans: &[ScanRow]) -> Vec<TableRow> {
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
            .chain(Source::all())
            .position(|s| s.to_string() == m)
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

/// Writes `summary.json` and `sweep.csv` (one row per scan) to `results`.
pub fn write_results(sum: &Summary, results: &Path) -> Result<(), RunError> {
    write_json(&results.join("summary.json"), sum)?;
    let rows = sum.scans.iter().map(|r| {
        let counts = |k: usize| r.refined_provisional_fallback.map(|c| c[k]);
        SweepRow {
            surface: &r.surface,
            dip: r.dip.tag(),
            method: &r.method,
            scan_time_s: r.scan_time_s,
            completed: r.completed,
            abort_line: r.abort_line,
            mse_mv2: r.mse_mv2,
            nmse: r.nmse,
            budget_s: r.budget_s,
            median_compute_s: r.median_compute_s,
            median_cpu_s: r.median_cpu_s,
            mean_compute_s: r.mean_compute_s,
            max_compute_s: r.max_compute_s,
            refined: counts(0),
            provisional: counts(1),
            fallback: counts(2),
            wall_s: r.wall_s,
        }
    });
    write_csv(&results.join("sweep.csv"), rows)?;
    // Compute time per line, one file per measurement.
    for c in &sum.comptime {
        let rows = c.per_line.iter().map(|&(line, compute_s)| CompTimeRow {
            line,
            compute_s,
            cpu_s: c.per_line_cpu.iter().find(|p| p.0 == line).map(|p| p.1),
            budget_s: c.budget_s,
            line_s: c.line_s,
        });
        let path = results.join(format!(
            "comptime-{}-{}min.csv",
            c.surface,
            minutes(c.scan_time_s)
        ));
        write_csv(&path, rows)?;
    }
    Ok(())
}

fn write_csv<T: Serialize>(path: &Path, rows: impl IntoIterator<Item = T>) -> Result<(), RunError> {
    crate::report::csv_bytes(rows)
        .and_then(|csv| std::fs::write(path, csv))
        .map_err(RunError::io(path))
}

/// One row of `sweep.csv`: one scan.
#[derive(Serialize)]
struct SweepRow<'a> {
    surface: &'a str,
    dip: &'a str,
    method: &'a str,
    scan_time_s: f64,
    completed: bool,
    abort_line: Option<usize>,
    mse_mv2: Option<f64>,
    nmse: Option<f64>,
    budget_s: f64,
    median_compute_s: Option<f64>,
    median_cpu_s: Option<f64>,
    mean_compute_s: Option<f64>,
    max_compute_s: Option<f64>,
    refined: Option<usize>,
    provisional: Option<usize>,
    fallback: Option<usize>,
    wall_s: f64,
}

/// One row of `comptime-*.csv`: one line of the measured scan.
#[derive(Serialize)]
struct CompTimeRow {
    line: usize,
    compute_s: f64,
    cpu_s: Option<f64>,
    budget_s: f64,
    line_s: f64,
}
