//! One scan of the family as a row, what it fed forward against the measured range, and the
//! rows' CSV both ways.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::esc::EscMismatch;
use crate::report::Report;

/// One scan of the family.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FamilyRow {
    /// Surface name (`random-7`, `r1`).
    pub surface: String,
    /// Seed (surface, noise and learner).
    pub seed: u64,
    /// `vplus` / `vminus`.
    pub dip: String,
    /// Source name.
    pub source: String,
    /// Total scan time, s.
    pub scan_time_s: f64,
    /// The scan finished.
    pub completed: bool,
    /// Line the ESC lost the dip on.
    pub abort_line: Option<usize>,
    /// MSE, mV^2 (complete scans).
    pub mse_mv2: Option<f64>,
    /// Normalised MSE (complete scans).
    pub nmse: Option<f64>,
    /// Learner compute per line, mean, s.
    pub mean_compute_s: Option<f64>,
    /// Learner compute per line, max, s.
    pub max_compute_s: Option<f64>,
    /// Backward-scan time, s.
    #[serde(default)]
    pub budget_s: f64,
    /// Lines per predictor the server said it used (`gp:30 previous:12`), learner sources.
    #[serde(default)]
    pub predictors: String,
    /// The ESC mismatch ([`EscMismatch`]'s spelling; `true` = as stated).
    #[serde(default = "as_stated")]
    pub esc: String,
    /// Largest |V_FF| fed forward on lines 1.. (line 0 is the same constant for every source), V.
    #[serde(default)]
    pub served_max_abs_v: Option<f64>,
    /// Largest distance of a fed-forward value beyond the range of the lines measured before it
    /// (0 = always within), V.
    #[serde(default)]
    pub served_excess_v: Option<f64>,
    /// Fed-forward values outside the envelope ([`ServedStats`]).
    #[serde(default)]
    pub served_outside: Option<usize>,
    /// Lines scanned again at a longer dwell.
    #[serde(default)]
    pub rescans: Option<usize>,
    /// Simulated time the scan took, s (longer than `scan_time_s` with rescans; an adaptive
    /// scan's own total).
    #[serde(default)]
    pub elapsed_s: Option<f64>,
}

fn as_stated() -> String {
    EscMismatch::default().to_string()
}

/// What a scan fed forward, held against the range measured so far: for each line y >= 1 the
/// envelope is [min, max] of lines 0..y widened on both sides by max(max - min, `margin_v`),
/// the rule of the learner's derived envelope.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ServedStats {
    /// Largest |V_FF|, V.
    pub max_abs_v: f64,
    /// Largest distance beyond [min, max], V.
    pub excess_v: f64,
    /// Values beyond the envelope.
    pub outside: usize,
}

impl ServedStats {
    /// The stats of `feedforward[y]` against `measured[..y]`, y >= 1 (lines with no measured
    /// line before them, or no feedforward, are skipped).
    pub fn of(feedforward: &[Vec<f64>], measured: &[Vec<f64>], margin_v: f64) -> Self {
        let mut s = Self::default();
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for (y, ff) in feedforward.iter().enumerate() {
            if y > 0 {
                for &v in ff {
                    // A non-finite value is as far outside as it gets.
                    let excess = if v.is_finite() {
                        (lo - v).max(v - hi).max(0.0)
                    } else {
                        f64::INFINITY
                    };
                    s.max_abs_v = s.max_abs_v.max(v.abs());
                    s.excess_v = s.excess_v.max(excess);
                    if !(excess <= (hi - lo).max(margin_v)) {
                        s.outside += 1;
                    }
                }
            }
            let Some(m) = measured.get(y) else { break };
            for &v in m {
                lo = lo.min(v);
                hi = hi.max(v);
            }
        }
        s
    }
}

impl FamilyRow {
    /// The case this row belongs to (the ESC mismatch is part of it: `random-7 vplus tau:2`;
    /// an ESC as stated adds nothing).
    pub fn case(&self) -> String {
        if self.esc.is_empty() || self.esc == as_stated() {
            format!("{} {}", self.surface, self.dip)
        } else {
            format!("{} {} {}", self.surface, self.dip, self.esc)
        }
    }

    /// The row of a scan with report `r` and outcome `o`.
    pub fn from_scan(
        r: &Report,
        o: &crate::scan::ScanOutcome,
        seed: u64,
        esc: &EscMismatch,
        margin_v: f64,
    ) -> Self {
        let served = ServedStats::of(&o.feedforward, &o.measured, margin_v);
        Self {
            esc: esc.to_string(),
            served_max_abs_v: Some(served.max_abs_v),
            served_excess_v: Some(served.excess_v),
            served_outside: Some(served.outside),
            ..Self::from_report(r, seed)
        }
    }

    fn from_report(r: &Report, seed: u64) -> Self {
        let mut pred: BTreeMap<String, usize> = BTreeMap::new();
        for l in &r.lines {
            if let Some(p) = l.learner.as_ref().and_then(|s| s.predictor.clone()) {
                *pred.entry(p).or_default() += 1;
            }
        }
        Self {
            surface: r.surface.clone(),
            seed,
            dip: r.dip.tag().into(),
            source: r.method.clone(),
            scan_time_s: r.scan.scan_time_s,
            completed: r.completed,
            abort_line: r.aborted.as_ref().map(|a| a.line),
            mse_mv2: r.mse_mv2,
            nmse: r.nmse,
            mean_compute_s: r.learner_summary.as_ref().map(|s| s.mean_compute_s),
            max_compute_s: r.learner_summary.as_ref().map(|s| s.max_compute_s),
            budget_s: r.timing.backward_s,
            predictors: pred
                .iter()
                .map(|(k, v)| format!("{k}:{v}"))
                .collect::<Vec<_>>()
                .join(" "),
            esc: as_stated(),
            served_max_abs_v: None,
            served_excess_v: None,
            served_outside: None,
            rescans: Some(r.rescans),
            elapsed_s: Some(r.elapsed_s),
        }
    }
}

/// The rows as CSV (with header): one column per [`FamilyRow`] field.
pub fn rows_to_csv(rows: &[FamilyRow]) -> std::io::Result<Vec<u8>> {
    crate::report::csv_bytes(rows)
}

/// A CSV could not be read.
#[derive(Debug, thiserror::Error)]
#[error("family CSV line {line}: {what}")]
pub struct CsvError {
    /// 1-based line number.
    pub line: usize,
    /// What was wrong.
    pub what: String,
}

/// Reads the rows of [`rows_to_csv`]: columns found by header name, fields trimmed; the
/// `surface` .. `completed` columns are needed, the others may be missing or empty.
pub fn rows_from_csv(text: &str) -> Result<Vec<FamilyRow>, CsvError> {
    let mut r = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_reader(text.as_bytes());
    let mut out = Vec::new();
    for row in r.deserialize() {
        out.push(row.map_err(|e: csv::Error| CsvError {
            line: e.position().map_or(1, |p| p.line() as usize),
            what: match e.kind() {
                csv::ErrorKind::Deserialize { err, .. } => err.to_string(),
                _ => e.to_string(),
            },
        })?);
    }
    Ok(out)
}
