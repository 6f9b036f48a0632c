//! What the benchmark writes: the summary's Markdown tables, the per-line candidates CSV, and
//! all of `--out` (rows, summary, tables and the figure).

use std::path::Path;

use serde::Serialize;

use super::rows::{FamilyRow, rows_to_csv};
use super::summary::{EscSourceSummary, SourceSummary, Summary};
use crate::error::{RunError, create_dir};
use crate::image::{Series, save_log_plot};
use crate::report::Report;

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
        &format!("floor with nMSE < {th}: no later than baseline"),
        &|x| format!("{} of {}", x.good_no_later, x.cases),
    );
    row(
        "  the same: geo-mean speed-up over baseline (cases)",
        &|x| format!("{} ({})", f(x.good_speedup_geo), x.good_speedup_n),
    );
    row("  the same: geo-mean time / oracle's", &|x| {
        f(x.good_vs_oracle_geo)
    });
    row("completing floor: no later than baseline", &|x| {
        format!("{} of {}", x.complete_no_later, x.cases)
    });
    row(
        "  the same: geo-mean speed-up over baseline (cases)",
        &|x| format!("{} ({})", f(x.complete_speedup_geo), x.complete_speedup_n),
    );
    row("  the same: geo-mean time / oracle's", &|x| {
        f(x.complete_vs_oracle_geo)
    });
    row("cases not monotone in the scan time", &|x| {
        format!("{} of {}", x.non_monotonic, x.cases)
    });
    row(
        "max compute / backward scan at the completing floor",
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

pub(super) fn write_all(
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
