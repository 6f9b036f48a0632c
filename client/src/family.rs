//! The family benchmark: many seeded surfaces, both dips, a scan-time ladder and any
//! set of feedforward sources, summarised as "how short a scan does each source allow, against the
//! instrument's previous-line feedforward and against the oracle".
//!
//! Per case (surface, seed, dip) and source: the shortest scan time that completes, and the
//! shortest that completes with normalised MSE below a threshold. Per source: how often those are
//! no later than the baseline's (previous line), their geometric-mean speed-up over the baseline
//! and ratio to the oracle, and the MSE ratio to the baseline wherever both complete. The summary
//! is a pure function of the rows ([`summarise`]), so it is tested on hand-made rows and can be
//! re-rendered from a CSV ([`rows_from_csv`]).
//!
//! The simulated ESC can differ from what the client tells the learner (`--esc`, see
//! [`EscMismatch`]): each mismatch is a dimension of its own, its cases compared with the
//! baseline under the same physical ESC. Every scan also checks what was fed forward against the
//! range measured so far ([`ServedStats`]), so that a study says whether anything served left
//! its envelope.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::error::{RunError, create_dir};
use crate::esc::EscMismatch;
use crate::image::{Series, save_log_plot};
use crate::learner::LearnerClient;
use crate::plant::Dip;
use crate::report::Report;
use crate::run::{Job, Settings, run_job};
use crate::scan::ScanConfig;
use crate::source::Source;
use crate::surface::{Surface, SurfaceConfig, SurfaceKind};

/// `sqdm-client family`: the benchmark in one command.
#[derive(clap::Args, Debug, Clone)]
pub struct FamilyArgs {
    /// Seeds of the random surfaces (and of the noise and the learner): `1-20`, `3,5,9-12`.
    #[arg(long, default_value = "1-8", value_parser = parse_seeds)]
    pub seeds: SeedList,
    /// Surfaces: `random` (one per seed), `r1`, `r2` (one case each, with the first seed).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "random")]
    pub surfaces: Vec<SurfaceKind>,
    /// Pixels per line and lines of the random surfaces.
    #[arg(long, default_value_t = 48)]
    pub pixels: usize,
    /// Dips: plus, minus.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "plus,minus")]
    pub dips: Vec<Dip>,
    /// Feedforward sources (any of `sqdm-client scan --ff`).
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "previous,fitc,oracle"
    )]
    pub sources: Vec<Source>,
    /// The scan-time ladder, s.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "60,90,120,180,240,360,480,960"
    )]
    pub times: Vec<f64>,
    /// Normalised-MSE threshold of "good".
    #[arg(long, default_value_t = 1e-5)]
    pub threshold: f64,
    /// The source the others are compared with.
    #[arg(long, value_enum, default_value = "previous")]
    pub baseline: Source,
    /// Scans at once.
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Scans not started after this many minutes are skipped (and counted in the summary).
    #[arg(long, default_value_t = 15.0)]
    pub max_minutes: f64,
    /// Learner gRPC URL; absent = one started in this process.
    #[arg(long, env = "SQDM_SERVER")]
    pub server: Option<String>,
    /// JSON overrides `{"plant":{..},"esc":{..},"scan":{..},"surface":{..},"learner":{..}}`.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Only re-summarise this CSV (from an earlier run) into --out; no scans.
    #[arg(long)]
    pub summarise: Option<PathBuf>,
    /// Output directory: family.csv, family.json, family.md, family-*.png.
    #[arg(long, default_value = "family-out")]
    pub out: PathBuf,
    /// Also write each scan's per-line record (lines.csv) under --out/scans/.
    #[arg(long)]
    pub per_line: bool,
    /// How the simulated ESC differs from what the learner is told, one dimension of the
    /// benchmark: `true` (as stated), `tau:F` (stated time constant = F x the true one),
    /// `slew:S` (integrator rate-limited to S V/s), `pole2:T` (a T s low-pass on the
    /// demodulated signal), `+`-joined for several; e.g. `true,tau:0.25,tau:4,slew:0.5`.
    #[arg(long, value_delimiter = ',', default_value = "true")]
    pub esc: Vec<EscMismatch>,
    /// The envelope a fed-forward value is held against: the range of the lines measured
    /// before it, widened on each side by that range's width and by at least this, V (the
    /// learner's derived envelope; 0.1 V = 5 dip widths, more than the surfaces' largest
    /// line-to-line change, 3 widths, plus the ESC's capture range, 2).
    #[arg(long, default_value_t = 0.1)]
    pub envelope_margin_v: f64,
}

/// A list of seeds.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SeedList(pub Vec<u64>);

/// Parses `1-20`, `3,5,9-12`.
pub fn parse_seeds(s: &str) -> Result<SeedList, String> {
    let mut out = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let bad = || format!("bad seed range `{part}` (e.g. 1-20 or 3,5,9-12)");
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b): (u64, u64) =
                    (a.parse().map_err(|_| bad())?, b.parse().map_err(|_| bad())?);
                if b < a || b - a > 100_000 {
                    return Err(bad());
                }
                out.extend(a..=b);
            }
            None => out.push(part.parse().map_err(|_| bad())?),
        }
    }
    if out.is_empty() {
        return Err("no seeds".into());
    }
    Ok(SeedList(out))
}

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

/// One source on one case.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct SourceCase {
    /// Shortest scan time that completed, s.
    pub shortest_complete_s: Option<f64>,
    /// Shortest scan time that completed with nMSE below the threshold, s.
    pub shortest_good_s: Option<f64>,
    /// Learner compute per line at the shortest completing time: mean over the budget.
    pub compute_share_at_shortest: Option<f64>,
}

/// One case: every source's result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CaseSummary {
    /// `random-7 vplus`.
    pub case: String,
    /// By source.
    pub sources: BTreeMap<String, SourceCase>,
}

/// One source over the family, against the baseline and the oracle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SourceSummary {
    /// Source.
    pub source: String,
    /// Cases the source was run on.
    pub cases: usize,
    /// (case, time) pairs where this source and the baseline both completed.
    pub mse_pairs: usize,
    /// Geometric mean of MSE / baseline's MSE over those pairs.
    pub mse_ratio_geo: Option<f64>,
    /// Pairs where the MSE was above the baseline's.
    pub mse_worse: usize,
    /// Largest MSE / baseline's MSE over the pairs.
    pub mse_ratio_max: Option<f64>,
    /// Cases whose shortest good time is no later than the baseline's (neither reaching counts).
    pub good_no_later: usize,
    /// Geometric-mean speed-up (baseline time / this time) of the shortest good time, over the
    /// cases where both have one.
    pub good_speedup_geo: Option<f64>,
    /// Cases in that mean.
    pub good_speedup_n: usize,
    /// Geometric mean of this source's shortest good time over the oracle's.
    pub good_vs_oracle_geo: Option<f64>,
    /// The same for the shortest completing time.
    pub complete_no_later: usize,
    /// Geometric-mean speed-up of the shortest completing time.
    pub complete_speedup_geo: Option<f64>,
    /// Cases in that mean.
    pub complete_speedup_n: usize,
    /// Geometric mean of the shortest completing time over the oracle's.
    pub complete_vs_oracle_geo: Option<f64>,
    /// Largest mean compute per line over the backward scan at the shortest completing time.
    pub compute_share_max: Option<f64>,
}

/// The whole summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// nMSE threshold of "good".
    pub threshold: f64,
    /// Baseline source.
    pub baseline: String,
    /// Oracle source, if run.
    pub oracle: Option<String>,
    /// Per case.
    pub cases: Vec<CaseSummary>,
    /// Per source.
    pub sources: Vec<SourceSummary>,
    /// Per ESC mismatch and source, in the order the rows first name them.
    #[serde(default)]
    pub by_esc: Vec<EscSourceSummary>,
}

/// One source under one ESC mismatch: against the baseline under the same ESC, and what it fed
/// forward.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EscSourceSummary {
    /// The mismatch ([`EscMismatch`]'s spelling).
    pub esc: String,
    /// Source.
    pub source: String,
    /// Cases.
    pub cases: usize,
    /// Cases whose shortest completing time is no later than the baseline's.
    pub complete_no_later: usize,
    /// The cases where it is later: `random-7 vplus: 120 s vs 90 s` (never = `-`).
    pub complete_later: Vec<String>,
    /// Geometric-mean speed-up of the shortest completing time (cases where both complete).
    pub complete_speedup_geo: Option<f64>,
    /// (case, time) pairs where both completed.
    pub mse_pairs: usize,
    /// Pairs where the MSE was above the baseline's.
    pub mse_worse: usize,
    /// Largest MSE / baseline's MSE over the pairs.
    pub mse_ratio_max: Option<f64>,
    /// Scans with served-value stats.
    pub scans: usize,
    /// Largest |V_FF| fed forward in any scan, V.
    pub served_max_abs_v: Option<f64>,
    /// Largest distance of a fed-forward value beyond the range measured before it, V.
    pub served_excess_v: Option<f64>,
    /// Fed-forward values outside the envelope, over all scans.
    pub served_outside: usize,
}

fn geo(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| (v.iter().map(|x| x.ln()).sum::<f64>() / v.len() as f64).exp())
}

/// `a` is no later than `b` (`None` = never reached; never vs never counts as no later).
fn no_later(a: Option<f64>, b: Option<f64>) -> bool {
    match (a, b) {
        (Some(a), Some(b)) => a <= b,
        (Some(_), None) | (None, None) => true,
        (None, Some(_)) => false,
    }
}

/// Summarises `rows` (pure; see the module doc).
pub fn summarise(rows: &[FamilyRow], baseline: &str, threshold: f64) -> Summary {
    Summary {
        by_esc: by_esc(rows, baseline, threshold),
        ..summarise_plain(rows, baseline, threshold)
    }
}

/// [`summarise`] without the per-mismatch part.
fn summarise_plain(rows: &[FamilyRow], baseline: &str, threshold: f64) -> Summary {
    let oracle = rows
        .iter()
        .any(|r| r.source == "oracle")
        .then(|| "oracle".to_string());
    let mut by_case: BTreeMap<String, BTreeMap<String, Vec<&FamilyRow>>> = BTreeMap::new();
    for r in rows {
        by_case
            .entry(r.case())
            .or_default()
            .entry(r.source.clone())
            .or_default()
            .push(r);
    }
    let mut sources: Vec<String> = rows.iter().map(|r| r.source.clone()).collect();
    sources.sort();
    sources.dedup();
    let cases: Vec<CaseSummary> = by_case
        .iter()
        .map(|(case, by_src)| CaseSummary {
            case: case.clone(),
            sources: by_src
                .iter()
                .map(|(s, rs)| {
                    let min_t = |ok: &dyn Fn(&FamilyRow) -> bool| {
                        rs.iter()
                            .filter(|r| ok(r))
                            .map(|r| r.scan_time_s)
                            .min_by(f64::total_cmp)
                    };
                    let sc = min_t(&|r| r.completed);
                    let share = sc.and_then(|t| {
                        rs.iter()
                            .find(|r| r.scan_time_s == t && r.completed)
                            .and_then(|r| {
                                r.mean_compute_s
                                    .filter(|_| r.budget_s > 0.0)
                                    .map(|c| c / r.budget_s)
                            })
                    });
                    (
                        s.clone(),
                        SourceCase {
                            shortest_complete_s: sc,
                            shortest_good_s: min_t(&|r| {
                                r.completed && r.nmse.is_some_and(|n| n < threshold)
                            }),
                            compute_share_at_shortest: share,
                        },
                    )
                })
                .collect(),
        })
        .collect();
    let summaries = sources
        .iter()
        .map(|s| {
            let mut ratios = Vec::new();
            for by_src in by_case.values() {
                let (Some(mine), Some(base)) = (by_src.get(s), by_src.get(baseline)) else {
                    continue;
                };
                for r in mine {
                    if let Some(b) = base.iter().find(|b| b.scan_time_s == r.scan_time_s)
                        && let (Some(m), Some(bm)) = (r.mse_mv2, b.mse_mv2)
                        && r.completed
                        && b.completed
                        && bm > 0.0
                        && m > 0.0
                    {
                        ratios.push(m / bm);
                    }
                }
            }
            let ran: Vec<&CaseSummary> =
                cases.iter().filter(|c| c.sources.contains_key(s)).collect();
            let pick = |c: &CaseSummary, src: &str, good: bool| {
                c.sources.get(src).and_then(|x| {
                    if good {
                        x.shortest_good_s
                    } else {
                        x.shortest_complete_s
                    }
                })
            };
            let stats = |good: bool| {
                let mut n_no_later = 0;
                let (mut speed, mut vs_oracle) = (Vec::new(), Vec::new());
                for c in &ran {
                    let (a, b) = (pick(c, s, good), pick(c, baseline, good));
                    if c.sources.contains_key(baseline) && no_later(a, b) {
                        n_no_later += 1;
                    }
                    if let (Some(a), Some(b)) = (a, b) {
                        speed.push(b / a);
                    }
                    if let Some(o) = &oracle
                        && let (Some(a), Some(o)) = (a, pick(c, o, good))
                    {
                        vs_oracle.push(a / o);
                    }
                }
                (n_no_later, geo(&speed), speed.len(), geo(&vs_oracle))
            };
            let (g_nl, g_sp, g_n, g_o) = stats(true);
            let (c_nl, c_sp, c_n, c_o) = stats(false);
            SourceSummary {
                source: s.clone(),
                cases: ran.len(),
                mse_pairs: ratios.len(),
                mse_ratio_geo: geo(&ratios),
                mse_worse: ratios.iter().filter(|&&r| r > 1.0).count(),
                mse_ratio_max: ratios.iter().copied().max_by(f64::total_cmp),
                good_no_later: g_nl,
                good_speedup_geo: g_sp,
                good_speedup_n: g_n,
                good_vs_oracle_geo: g_o,
                complete_no_later: c_nl,
                complete_speedup_geo: c_sp,
                complete_speedup_n: c_n,
                complete_vs_oracle_geo: c_o,
                compute_share_max: ran
                    .iter()
                    .filter_map(|c| c.sources.get(s).and_then(|x| x.compute_share_at_shortest))
                    .max_by(f64::total_cmp),
            }
        })
        .collect();
    Summary {
        threshold,
        baseline: baseline.into(),
        oracle,
        cases,
        sources: summaries,
        by_esc: Vec::new(),
    }
}

/// The rows' ESC mismatches in the order they first appear.
fn esc_order(rows: &[FamilyRow]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for r in rows {
        if !out.contains(&r.esc) {
            out.push(r.esc.clone());
        }
    }
    out
}

fn by_esc(rows: &[FamilyRow], baseline: &str, threshold: f64) -> Vec<EscSourceSummary> {
    let t = |v: Option<f64>| v.map(|v| format!("{v:.0} s")).unwrap_or_else(|| "-".into());
    let mut out = Vec::new();
    for esc in esc_order(rows) {
        let mine: Vec<FamilyRow> = rows.iter().filter(|r| r.esc == esc).cloned().collect();
        let sub = summarise_plain(&mine, baseline, threshold);
        for ss in sub.sources {
            let src = &ss.source;
            let scans: Vec<&FamilyRow> = mine
                .iter()
                .filter(|r| &r.source == src && r.served_max_abs_v.is_some())
                .collect();
            let max = |f: &dyn Fn(&FamilyRow) -> Option<f64>| {
                scans.iter().filter_map(|r| f(r)).max_by(f64::total_cmp)
            };
            let later = sub
                .cases
                .iter()
                .filter_map(|c| {
                    let a = c.sources.get(src)?.shortest_complete_s;
                    let b = c.sources.get(baseline)?.shortest_complete_s;
                    (!no_later(a, b)).then(|| format!("{}: {} vs {}", c.case, t(a), t(b)))
                })
                .collect();
            out.push(EscSourceSummary {
                esc: esc.clone(),
                source: src.clone(),
                cases: ss.cases,
                complete_no_later: ss.complete_no_later,
                complete_later: later,
                complete_speedup_geo: ss.complete_speedup_geo,
                mse_pairs: ss.mse_pairs,
                mse_worse: ss.mse_worse,
                mse_ratio_max: ss.mse_ratio_max,
                scans: scans.len(),
                served_max_abs_v: max(&|r| r.served_max_abs_v),
                served_excess_v: max(&|r| r.served_excess_v),
                served_outside: scans.iter().filter_map(|r| r.served_outside).sum(),
            });
        }
    }
    out
}

/// The summary as a Markdown table (one row per measure, one column per source).
pub fn markdown(s: &Summary) -> String {
    let f = |v: Option<f64>| v.map(|v| format!("{v:.2}x")).unwrap_or_else(|| "-".into());
    let mut out = format!(
        "| measure ({} cases; baseline {}) |",
        s.cases.len(),
        s.baseline
    );
    for x in &s.sources {
        out.push_str(&format!(" {} |", x.source));
    }
    out.push('\n');
    out.push_str("|---|");
    for _ in &s.sources {
        out.push_str("---|");
    }
    out.push('\n');
    let mut row = |name: &str, cell: &dyn Fn(&SourceSummary) -> String| {
        out.push_str(&format!("| {name} |"));
        for x in &s.sources {
            out.push_str(&format!(" {} |", cell(x)));
        }
        out.push('\n');
    };
    row(
        "MSE / baseline where both complete: geo-mean (worse in, of pairs; max)",
        &|x| {
            format!(
                "{} ({} of {}; {})",
                f(x.mse_ratio_geo),
                x.mse_worse,
                x.mse_pairs,
                f(x.mse_ratio_max)
            )
        },
    );
    let th = format!("{:.0e}", s.threshold);
    row(
        &format!("shortest time with nMSE < {th}: no later than baseline"),
        &|x| format!("{} of {}", x.good_no_later, x.cases),
    );
    row(
        "  the same: geo-mean speed-up over baseline (cases)",
        &|x| format!("{} ({})", f(x.good_speedup_geo), x.good_speedup_n),
    );
    row("  the same: geo-mean time / oracle's", &|x| {
        f(x.good_vs_oracle_geo)
    });
    row("shortest completing time: no later than baseline", &|x| {
        format!("{} of {}", x.complete_no_later, x.cases)
    });
    row(
        "  the same: geo-mean speed-up over baseline (cases)",
        &|x| format!("{} ({})", f(x.complete_speedup_geo), x.complete_speedup_n),
    );
    row("  the same: geo-mean time / oracle's", &|x| {
        f(x.complete_vs_oracle_geo)
    });
    row(
        "max compute / backward scan at shortest completing time",
        &|x| {
            x.compute_share_max
                .map(|v| format!("{:.1} %", 100.0 * v))
                .unwrap_or_else(|| "-".into())
        },
    );
    out
}

/// Per ESC mismatch and source: the shortest completing time and the MSE against the baseline
/// under the same ESC, and what was fed forward against the range measured so far; then the
/// cases where a source completes later than the baseline.
pub fn esc_table(s: &Summary) -> String {
    let f = |v: Option<f64>| v.map(|v| format!("{v:.2}x")).unwrap_or_else(|| "-".into());
    let mut out = format!(
        "| ESC | source | shortest completing time no later than {} | geo-mean speed-up | MSE worse than {} (of pairs; max ratio) | largest abs V_FF (V) | largest beyond the measured range (mV) | outside the envelope (scans) |\n|---|---|---|---|---|---|---|---|\n",
        s.baseline, s.baseline
    );
    for x in &s.by_esc {
        out.push_str(&format!(
            "| {} | {} | {} of {} | {} | {} ({}; {}) | {} | {} | {} ({}) |\n",
            x.esc,
            x.source,
            x.complete_no_later,
            x.cases,
            f(x.complete_speedup_geo),
            x.mse_worse,
            x.mse_pairs,
            f(x.mse_ratio_max),
            x.served_max_abs_v
                .map_or_else(|| "-".into(), |v| format!("{v:.3}")),
            x.served_excess_v
                .map_or_else(|| "-".into(), |v| format!("{:.1}", v * 1e3)),
            x.served_outside,
            x.scans,
        ));
    }
    let later: Vec<&EscSourceSummary> = s
        .by_esc
        .iter()
        .filter(|x| !x.complete_later.is_empty())
        .collect();
    if !later.is_empty() {
        out.push_str("\nShortest completing time later than the baseline's:\n\n");
        for x in later {
            out.push_str(&format!(
                "- {} under ESC {}: {}\n",
                x.source,
                x.esc,
                x.complete_later.join("; ")
            ));
        }
    }
    out
}

/// Per-case table: shortest completing / good time of each source.
pub fn case_table(s: &Summary) -> String {
    let t = |v: Option<f64>| v.map(|v| format!("{v:.0}")).unwrap_or_else(|| "-".into());
    let names: Vec<&str> = s.sources.iter().map(|x| x.source.as_str()).collect();
    let mut out = String::from("| case |");
    for n in &names {
        out.push_str(&format!(" {n}: complete / good (s) |"));
    }
    out.push_str("\n|---|");
    for _ in &names {
        out.push_str("---|");
    }
    out.push('\n');
    for c in &s.cases {
        out.push_str(&format!("| {} |", c.case));
        for n in &names {
            let x = c.sources.get(*n).cloned().unwrap_or_default();
            out.push_str(&format!(
                " {} / {} |",
                t(x.shortest_complete_s),
                t(x.shortest_good_s)
            ));
        }
        out.push('\n');
    }
    out
}

/// Per line of one scan, the evidence of docs/results/robustness/README.md: what fed it forward
/// (kind, the server's predictor), the RMS error against the reference of the feedforward used
/// and of the candidates the scan's own measured lines offered (previous line, linear
/// extrapolation), the measured line's own error (the ESC's lag bias), and the model's
/// hyperparameters. mV and nm.
pub fn candidates_csv(
    r: &Report,
    o: &crate::scan::ScanOutcome,
    reference: &[f64],
) -> std::io::Result<Vec<u8>> {
    let w = r.grid.width;
    let rms = |a: &[f64], b: &[f64]| {
        (a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / a.len().max(1) as f64).sqrt()
            * 1e3
    };
    let rows = r.lines.iter().map(|l| {
        let y = l.line;
        let truth = &reference[y * w..(y + 1) * w];
        let m = |k: usize| o.measured.get(k).map(Vec::as_slice);
        let lin = y
            .checked_sub(2)
            .and_then(|k| Some((m(k)?, m(y - 1)?)))
            .map(|(a, b)| {
                let e: Vec<f64> = b.iter().zip(a).map(|(b, a)| 2.0 * b - a).collect();
                rms(&e, truth)
            });
        CandidateRow {
            line: y,
            ff_kind: crate::report::kind_name(l.ff_kind),
            predictor: l
                .learner
                .as_ref()
                .and_then(|s| s.predictor.clone())
                .unwrap_or_default(),
            ff_used_mv: l.ff_rms_error_v * 1e3,
            previous_mv: y.checked_sub(1).and_then(m).map(|p| rms(p, truth)),
            linear_mv: lin,
            measured_lag_mv: m(y).map(|v| rms(v, truth)),
            hyperparameters: l
                .learner
                .as_ref()
                .map(|s| {
                    s.hyperparameters
                        .iter()
                        .map(|(k, v)| format!("{k}={v:.4e}"))
                        .collect::<Vec<_>>()
                        .join(" ")
                })
                .unwrap_or_default(),
        }
    });
    crate::report::csv_bytes(rows)
}

/// One row of `candidates.csv` (mV; empty where a candidate had no lines to work from).
#[derive(Serialize)]
struct CandidateRow {
    line: usize,
    ff_kind: String,
    predictor: String,
    ff_used_mv: f64,
    previous_mv: Option<f64>,
    linear_mv: Option<f64>,
    measured_lag_mv: Option<f64>,
    hyperparameters: String,
}

fn write_all(
    out: &Path,
    rows: &[FamilyRow],
    s: &Summary,
    meta: serde_json::Value,
) -> Result<(), RunError> {
    create_dir(out)?;
    let write = |name: &str, bytes: &[u8]| {
        let path = out.join(name);
        std::fs::write(&path, bytes).map_err(RunError::io(&path))
    };
    let path = out.join("family.csv");
    write(
        "family.csv",
        &rows_to_csv(rows).map_err(RunError::io(&path))?,
    )?;
    write(
        "family.json",
        &serde_json::to_vec_pretty(&serde_json::json!({
            "run": meta, "summary": s, "rows": rows,
        }))?,
    )?;
    write(
        "family.md",
        format!("{}\n{}\n{}", markdown(s), esc_table(s), case_table(s)).as_bytes(),
    )?;
    for (good, file, what) in [
        (
            true,
            "family-good.png",
            format!("shortest time with nMSE < {:.0e}", s.threshold),
        ),
        (
            false,
            "family-complete.png",
            "shortest completing time".to_string(),
        ),
    ] {
        let series: Vec<Series> = s
            .sources
            .iter()
            .map(|x| Series {
                name: x.source.clone(),
                points: s
                    .cases
                    .iter()
                    .enumerate()
                    .map(|(i, c)| {
                        let v = c.sources.get(&x.source).and_then(|y| {
                            if good {
                                y.shortest_good_s
                            } else {
                                y.shortest_complete_s
                            }
                        });
                        (i as f64 + 1.0, v)
                    })
                    .collect(),
            })
            .collect();
        let path = out.join(file);
        save_log_plot(
            &path,
            &format!("family: {what}"),
            "case (family.md lists them in order)",
            "scan time (s), log; missing = none on the ladder",
            &series,
        )
        .map_err(RunError::io(&path))?;
    }
    Ok(())
}

/// What [`run`] produced (and wrote to `--out`).
#[derive(Debug)]
pub struct FamilyOutcome {
    /// Every scan that ran, sorted by surface, dip, source and scan time.
    pub rows: Vec<FamilyRow>,
    /// Their summary.
    pub summary: Summary,
    /// Scans not started at the time bound.
    pub skipped: usize,
    /// Scans that failed (an error, not an abort), with the error.
    pub failures: Vec<String>,
    /// Wall-clock seconds.
    pub elapsed_s: f64,
}

/// Re-summarises the CSV of an earlier run into `a.out`.
pub fn resummarise(a: &FamilyArgs, csv: &Path) -> Result<Summary, RunError> {
    let text = std::fs::read_to_string(csv).map_err(|source| RunError::Read {
        path: csv.to_path_buf(),
        source,
    })?;
    let rows =
        rows_from_csv(&text).map_err(|e| RunError::Config(format!("{}: {e}", csv.display())))?;
    let s = summarise(&rows, &a.baseline.to_string(), a.threshold);
    write_all(
        &a.out,
        &rows,
        &s,
        serde_json::json!({"summarised_from": csv}),
    )?;
    Ok(s)
}

/// The surfaces of `a`: one random surface per seed, one R1/R2 with the first seed.
fn surfaces(a: &FamilyArgs, o: &Settings) -> Result<Vec<(u64, Arc<Surface>)>, RunError> {
    let mut out = Vec::new();
    for &kind in &a.surfaces {
        match kind {
            SurfaceKind::Random => {
                for &seed in &a.seeds.0 {
                    let cfg = SurfaceConfig {
                        kind,
                        pixels_x: Some(a.pixels),
                        pixels_y: Some(a.pixels),
                        seed,
                        ..o.surface.clone()
                    };
                    out.push((seed, Arc::new(Surface::build(&cfg, &o.plant)?)));
                }
            }
            SurfaceKind::R1 | SurfaceKind::R2 => {
                out.push((a.seeds.0[0], Arc::new(o.surface(kind)?)));
            }
        }
    }
    Ok(out)
}

/// Runs the benchmark and writes `a.out`; `learner` serves the learner sources (the caller
/// connects it when [`needs_learner`] says so); `on_done` is called after each scan.
pub async fn run(
    a: &FamilyArgs,
    learner: Option<LearnerClient>,
    on_done: impl Fn() + Clone + Send + 'static,
) -> Result<FamilyOutcome, RunError> {
    if a.times.iter().any(|t| !(*t > 0.0)) {
        return Err(RunError::Config("--times must be > 0".into()));
    }
    if !(a.threshold > 0.0) {
        return Err(RunError::Config("--threshold must be > 0".into()));
    }
    if !(a.envelope_margin_v >= 0.0 && a.envelope_margin_v.is_finite()) {
        return Err(RunError::Config("--envelope-margin-v must be >= 0".into()));
    }
    if a.esc.is_empty() {
        return Err(RunError::Config("--esc names no ESC".into()));
    }
    for (k, m) in a.esc.iter().enumerate() {
        if a.esc[..k].contains(m) {
            return Err(RunError::Config(format!("--esc lists {m} twice")));
        }
    }
    let o = match &a.config {
        Some(p) => Settings::read(p)?,
        None => Settings::default(),
    };
    let surfaces = surfaces(a, &o)?;
    let sources = sources(a);
    let started = Instant::now();
    let deadline = started + Duration::from_secs_f64(a.max_minutes.max(0.0) * 60.0);
    let sem = Arc::new(tokio::sync::Semaphore::new(a.jobs.max(1)));
    let mut tasks = Vec::new();
    // Scans a source that tells the learner nothing would repeat under another stated time
    // constant: (surface, dip, source, the mismatch scanned, the one it stands for).
    let mut copies = Vec::new();
    for (seed, s) in &surfaces {
        for &dip in &a.dips {
            for (k, mismatch) in a.esc.iter().enumerate() {
                for &src in &sources {
                    if let Some(j) = stands_in(&a.esc, k, src) {
                        copies.push((s.name.clone(), dip, src, a.esc[j], *mismatch));
                        continue;
                    }
                    for &t in &a.times {
                        let mismatch = *mismatch;
                        let margin = a.envelope_margin_v;
                        let job = Job {
                            dip,
                            source: src,
                            plant: o.plant.clone(),
                            esc: mismatch.apply(&o.esc),
                            scan: ScanConfig {
                                scan_time_s: t,
                                seed: *seed,
                                ..o.scan.clone()
                            },
                            learner: o.learner.clone(),
                        };
                        let (s, sem, client, done, seed) = (
                            s.clone(),
                            sem.clone(),
                            learner.clone(),
                            on_done.clone(),
                            *seed,
                        );
                        let per_line = a.per_line.then(|| {
                            let esc = if mismatch == EscMismatch::default() {
                                String::new()
                            } else {
                                format!("-{mismatch}")
                            };
                            a.out.join("scans").join(format!(
                                "{}-{}{esc}-{}-{}",
                                s.name,
                                dip.tag(),
                                src,
                                t
                            ))
                        });
                        // Permits are taken here, in order, so the time bound skips the last cases
                        // whole rather than random scans of every case. The semaphore is never
                        // closed.
                        let permit = sem
                            .acquire_owned()
                            .await
                            .map_err(|e| RunError::Config(format!("scan queue: {e}")))?;
                        tasks.push(tokio::spawn(async move {
                            let _permit = permit;
                            if Instant::now() > deadline {
                                done();
                                return Ok(None);
                            }
                            let r = run_job(
                                s.clone(),
                                job,
                                client.filter(|_| src.method().is_some()),
                                |_, _| {},
                            )
                            .await;
                            done();
                            let (report, outcome) = r?;
                            if let Some(dir) = per_line {
                                report.write(&dir).map_err(RunError::io(&dir))?;
                                let path = dir.join("candidates.csv");
                                candidates_csv(&report, &outcome, s.reference(dip))
                                    .and_then(|csv| std::fs::write(&path, csv))
                                    .map_err(RunError::io(&path))?;
                            }
                            Ok::<_, RunError>(Some(FamilyRow::from_scan(
                                &report, &outcome, seed, &mismatch, margin,
                            )))
                        }));
                    }
                }
            }
        }
    }
    let (mut rows, mut skipped, mut failures) = (Vec::new(), 0usize, Vec::new());
    for t in tasks {
        match t.await? {
            Ok(Some(r)) => rows.push(r),
            Ok(None) => skipped += 1,
            Err(e) => failures.push(e.to_string()),
        }
    }
    for (surface, dip, src, from, to) in copies {
        let (from, to, src) = (from.to_string(), to.to_string(), src.to_string());
        let same: Vec<FamilyRow> = rows
            .iter()
            .filter(|r| {
                r.surface == surface && r.dip == dip.tag() && r.source == src && r.esc == from
            })
            .map(|r| FamilyRow {
                esc: to.clone(),
                ..r.clone()
            })
            .collect();
        rows.extend(same);
    }
    let esc_rank = |r: &FamilyRow| {
        a.esc
            .iter()
            .position(|m| m.to_string() == r.esc)
            .unwrap_or(usize::MAX)
    };
    rows.sort_by(|x, y| {
        (&x.surface, &x.dip, esc_rank(x), &x.source)
            .cmp(&(&y.surface, &y.dip, esc_rank(y), &y.source))
            .then(x.scan_time_s.total_cmp(&y.scan_time_s))
    });
    let summary = summarise(&rows, &a.baseline.to_string(), a.threshold);
    let seeds: BTreeSet<u64> = surfaces.iter().map(|(k, _)| *k).collect();
    let elapsed_s = started.elapsed().as_secs_f64();
    let meta = serde_json::json!({
        "seeds": seeds, "pixels": a.pixels, "surfaces": a.surfaces, "dips": a.dips,
        "sources": sources.iter().map(Source::to_string).collect::<Vec<_>>(),
        "times_s": a.times, "jobs": a.jobs, "elapsed_s": elapsed_s,
        "esc": a.esc.iter().map(EscMismatch::to_string).collect::<Vec<_>>(),
        "envelope_margin_v": a.envelope_margin_v,
        "skipped_scans": skipped, "failed_scans": failures.len(),
        "learner": o.learner,
    });
    write_all(&a.out, &rows, &summary, meta)?;
    Ok(FamilyOutcome {
        rows,
        summary,
        skipped,
        failures,
        elapsed_s,
    })
}

/// The sources scanned: `a.sources`, with the baseline first if it is not among them.
pub fn sources(a: &FamilyArgs) -> Vec<Source> {
    let mut sources = a.sources.clone();
    if !sources.contains(&a.baseline) {
        sources.insert(0, a.baseline);
    }
    sources
}

/// For the `k`th mismatch of `esc` and `src`: the earlier mismatch whose scans stand in for its
/// own, when `src` tells the learner nothing (so only the physical ESC matters) and an earlier
/// one has the same physical ESC.
pub fn stands_in(esc: &[EscMismatch], k: usize, src: Source) -> Option<usize> {
    if src.method().is_some() {
        return None;
    }
    let p = esc[k].physical();
    esc[..k].iter().position(|m| m.physical() == p)
}

/// Some source of `a` needs a learner.
pub fn needs_learner(a: &FamilyArgs) -> bool {
    sources(a).iter().any(|s| s.method().is_some())
}

/// Scans in the benchmark.
pub fn len(a: &FamilyArgs) -> usize {
    let cases: usize = a
        .surfaces
        .iter()
        .map(|k| match k {
            SurfaceKind::Random => a.seeds.0.len(),
            _ => 1,
        })
        .sum();
    let per_case: usize = sources(a)
        .iter()
        .map(|&src| {
            (0..a.esc.len())
                .filter(|&k| stands_in(&a.esc, k, src).is_none())
                .count()
        })
        .sum();
    cases * a.dips.len() * per_case * a.times.len()
}

#[cfg(test)]
mod tests {
    use super::*;

    const CSV: &str = "\
surface,seed,dip,source,scan_time_s,completed,abort_line,mse_mv2,nmse,mean_compute_s,max_compute_s,budget_s
random-1,1,vplus,previous,60,true,,4.0,4e-5,,,0.5
random-1,1,vplus,previous,120,true,,1.0,1e-6,,,1
random-1,1,vplus,gp,60,false,7,,,,,0.5
random-1,1,vplus,gp,120,true,,0.25,2e-7,0.05,0.1,1
random-1,1,vplus,oracle,60,true,,0.5,5e-6,,,0.5
random-1,1,vplus,oracle,120,true,,0.25,2e-7,,,1
random-2,2,vplus,previous,60,false,3,,,,,0.5
random-2,2,vplus,previous,120,true,,9.0,9e-5,,,1
random-2,2,vplus,gp,60,true,,1.0,8e-6,0.1,0.2,0.5
random-2,2,vplus,gp,120,true,,1.0,1e-6,0.1,0.2,1
random-2,2,vplus,oracle,60,true,,1.0,1e-6,,,0.5
random-2,2,vplus,oracle,120,true,,1.0,1e-6,,,1
";

    #[test]
    fn seed_lists_parse_ranges_and_refuse_nonsense() {
        assert_eq!(parse_seeds("1-3,7").unwrap().0, vec![1, 2, 3, 7]);
        assert!(parse_seeds("3-1").is_err());
        assert!(parse_seeds("x").is_err());
        assert!(parse_seeds("").is_err());
    }

    #[test]
    fn the_summary_arithmetic_on_a_hand_made_csv() {
        let rows = rows_from_csv(CSV).unwrap();
        assert_eq!(rows.len(), 12);
        let s = summarise(&rows, "previous", 1e-5);
        assert_eq!(s.oracle.as_deref(), Some("oracle"));
        assert_eq!(s.cases.len(), 2);
        let c1 = &s.cases[0].sources;
        assert_eq!(c1["gp"].shortest_complete_s, Some(120.0));
        assert_eq!(c1["previous"].shortest_complete_s, Some(60.0));
        assert_eq!(c1["previous"].shortest_good_s, Some(120.0));
        assert_eq!(c1["oracle"].shortest_good_s, Some(60.0));
        assert_eq!(c1["gp"].compute_share_at_shortest, Some(0.05));
        let gp = s.sources.iter().find(|x| x.source == "gp").unwrap();
        // Pairs where both complete: case 1 at 120 (0.25 / 1), case 2 at 120 (1 / 9).
        assert_eq!(gp.mse_pairs, 2);
        assert!((gp.mse_ratio_geo.unwrap() - (0.25f64 / 9.0).sqrt()).abs() < 1e-12);
        assert_eq!(gp.mse_worse, 0);
        assert!((gp.mse_ratio_max.unwrap() - 0.25).abs() < 1e-12);
        // Good: case 1 gp 120 vs previous 120 (1x, no later); case 2 gp 60 vs previous never
        // (no later, no speed-up defined).
        assert_eq!(gp.good_no_later, 2);
        assert_eq!(gp.good_speedup_n, 1);
        assert!((gp.good_speedup_geo.unwrap() - 1.0).abs() < 1e-12);
        // Against the oracle: case 1 120/60, case 2 60/60.
        assert!((gp.good_vs_oracle_geo.unwrap() - 2f64.sqrt()).abs() < 1e-12);
        // Completing: case 1 gp 120 vs previous 60 (later), case 2 gp 60 vs 120 (2x).
        assert_eq!(gp.complete_no_later, 1);
        assert_eq!(gp.complete_speedup_n, 2);
        assert!((gp.complete_speedup_geo.unwrap() - (0.5f64 * 2.0).sqrt()).abs() < 1e-12);
        assert!((gp.compute_share_max.unwrap() - 0.2).abs() < 1e-12);
        let prev = s.sources.iter().find(|x| x.source == "previous").unwrap();
        assert_eq!(prev.mse_pairs, 3);
        assert_eq!(prev.good_no_later, 2);
        assert!((prev.mse_ratio_geo.unwrap() - 1.0).abs() < 1e-12);
        // The CSV round-trips.
        let csv = String::from_utf8(rows_to_csv(&rows).unwrap()).unwrap();
        assert_eq!(rows_from_csv(&csv).unwrap(), rows);
        let md = markdown(&s);
        assert!(md.contains("| 2 of 2 |") && md.contains("oracle"), "{md}");
    }

    #[test]
    fn a_bad_csv_names_the_line_and_the_column() {
        let e = rows_from_csv("surface,seed\nx,1\n").unwrap_err();
        assert!(e.to_string().contains("dip"), "{e}");
        let bad = CSV.replace(
            "random-1,1,vplus,gp,120,true",
            "random-1,1,vplus,gp,120,maybe",
        );
        let e = rows_from_csv(&bad).unwrap_err();
        assert_eq!(e.line, 5);
    }
}
