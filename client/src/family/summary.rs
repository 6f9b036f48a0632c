//! The summary arithmetic: per case and source the shortest scan times, per source the
//! comparisons with the baseline and the oracle, and the same per ESC mismatch. Pure functions
//! of the rows.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::bisect::{floor_of, passes_below_floor};
use super::rows::FamilyRow;

/// One source on one case.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct SourceCase {
    /// Shortest scan time that completed, s.
    pub shortest_complete_s: Option<f64>,
    /// Shortest scan time that completed with nMSE below the threshold, s.
    pub shortest_good_s: Option<f64>,
    /// Learner compute per line at the shortest completing time: mean over the budget.
    pub compute_share_at_shortest: Option<f64>,
    /// Scans that completed (or were good) below their floor: the outcome was not monotone in
    /// the scan time ([`super::bisect`]).
    #[serde(default)]
    pub passes_below_floor: usize,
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
    /// Cases with a scan passing below its floor (not monotone in the scan time).
    #[serde(default)]
    pub non_monotonic: usize,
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
                    let table = |ok: &dyn Fn(&FamilyRow) -> bool| -> Vec<(f64, bool)> {
                        rs.iter().map(|r| (r.scan_time_s, ok(r))).collect()
                    };
                    let good = |r: &FamilyRow| r.completed && r.nmse.is_some_and(|n| n < threshold);
                    let (complete, good) = (table(&|r| r.completed), table(&good));
                    // A floor is found on the scan time asked for; the time the scan took
                    // (rescans, an adaptive scan's own dwells) is what is reported.
                    let took = |t: Option<f64>| {
                        t.map(|t| {
                            rs.iter()
                                .find(|r| r.scan_time_s == t)
                                .and_then(|r| r.elapsed_s.filter(|e| *e > 0.0))
                                .unwrap_or(t)
                        })
                    };
                    let floor_t = floor_of(&complete);
                    let sc = took(floor_t);
                    let share = floor_t.and_then(|t| {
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
                            shortest_good_s: took(floor_of(&good)),
                            compute_share_at_shortest: share,
                            passes_below_floor: passes_below_floor(&complete)
                                + passes_below_floor(&good),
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
                non_monotonic: ran
                    .iter()
                    .filter(|c| c.sources.get(s).is_some_and(|x| x.passes_below_floor > 0))
                    .count(),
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
