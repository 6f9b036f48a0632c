//! The Markdown tables of `results/table.md`: the shortest good scan time per method, the MSE
//! grid per surface and dip, FITC's compute times, and the runs the results come from.

use super::table::{Summary, minutes};
use crate::plant::Dip;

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
    let dash = |v: Option<String>| v.unwrap_or_else(|| "-".into());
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
            r.dip.label(),
            r.method,
            dash(r.shortest_s.map(minutes)),
            dash(r.mse_mv2.map(|v| format!("{v:.3}"))),
            dash(r.nmse.map(|v| format!("{v:.2e}"))),
            dash(r.median_compute_s.map(|v| format!("{v:.3}"))),
            dash(r.median_cpu_s.map(|v| format!("{v:.3}"))),
            dash(r.budget_s.map(|v| format!("{v:.2}"))),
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
            dip.label()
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
