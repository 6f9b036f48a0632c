//! The sweep's `sweep.csv` and its one line per scan.

use std::path::Path;

use crate::error::RunError;
use crate::report::Report;

/// Sorts reports by surface, dip, source and scan time.
pub fn sort_reports(reports: &mut [Report]) {
    reports.sort_by(|x, y| {
        (&x.surface, x.dip.tag(), &x.method)
            .cmp(&(&y.surface, y.dip.tag(), &y.method))
            .then(x.scan.scan_time_s.total_cmp(&y.scan.scan_time_s))
    });
}

/// Writes one CSV row per report to `path`.
pub fn write_csv(path: &Path, reports: &[Report]) -> Result<(), RunError> {
    let mut csv = String::from(
        "surface,dip,method,scan_time_s,completed,abort_line,abort_pixel,mse_mv2,nmse,mean_compute_s,budget_s\n",
    );
    let o = |v: Option<f64>| v.map(|v| format!("{v:.6e}")).unwrap_or_default();
    for r in reports {
        csv.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{}\n",
            r.surface,
            r.dip.tag(),
            r.method,
            r.scan.scan_time_s,
            r.completed,
            r.aborted
                .as_ref()
                .map(|a| a.line.to_string())
                .unwrap_or_default(),
            r.aborted
                .as_ref()
                .map(|a| a.pixel.to_string())
                .unwrap_or_default(),
            o(r.mse_mv2),
            o(r.nmse),
            o(r.learner_summary.as_ref().map(|s| s.mean_compute_s)),
            r.timing.backward_s,
        ));
    }
    std::fs::write(path, csv).map_err(RunError::io(path))
}

/// One line per report: surface, dip, source, scan time and the MSE or where it aborted.
pub fn lines(reports: &[Report]) -> String {
    let mut s = String::new();
    for r in reports {
        s.push_str(&format!(
            "{:<10} {:<7} {:<13} T={:>7.0} s  {}\n",
            r.surface,
            r.dip.tag(),
            r.method,
            r.scan.scan_time_s,
            match (&r.aborted, r.mse_mv2) {
                (Some(a), _) => format!("aborted at line {} pixel {}", a.line, a.pixel),
                (None, Some(m)) => format!("MSE {m:.4} mV^2  nMSE {:.2e}", r.nmse.unwrap_or(0.0)),
                _ => "incomplete".into(),
            }
        ));
    }
    s
}

/// Per surface, dip and source the floors over the sweep's times
/// ([`crate::family::bisect::floor_of`]: the shortest time above which no scanned time fails),
/// completing and with nMSE below `threshold`, as CSV (`-` = none). The sweep's times are its
/// ladder; `sqdm-client family` bisects.
pub fn floors_csv(reports: &[Report], threshold: f64) -> String {
    use crate::family::bisect::floor_of;
    let mut keys: Vec<(String, &str, String)> = reports
        .iter()
        .map(|r| (r.surface.clone(), r.dip.tag(), r.method.clone()))
        .collect();
    keys.dedup();
    let mut out = String::from("surface,dip,method,complete_floor_s,good_floor_s\n");
    let t = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| format!("{v}"));
    for (surface, dip, method) in keys {
        let mine: Vec<&Report> = reports
            .iter()
            .filter(|r| r.surface == surface && r.dip.tag() == dip && r.method == method)
            .collect();
        let table = |ok: &dyn Fn(&Report) -> bool| -> Vec<(f64, bool)> {
            mine.iter().map(|r| (r.scan.scan_time_s, ok(r))).collect()
        };
        let complete = floor_of(&table(&|r| r.completed));
        let good = floor_of(&table(&|r| {
            r.completed && r.nmse.is_some_and(|n| n < threshold)
        }));
        out.push_str(&format!(
            "{surface},{dip},{method},{},{}\n",
            t(complete),
            t(good)
        ));
    }
    out
}
