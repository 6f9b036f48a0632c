//! The reproduction's figures: MSE against scan time per surface and dip, FITC's compute time
//! per line against the backward-scan time, and an example scan's maps.

use std::path::Path;

use super::config::PAPER_METHODS;
use super::table::{Summary, minutes};
use crate::error::RunError;
use crate::image::{Series, save_log_plot};
use crate::plant::Dip;
use crate::report::Report;
use crate::run::{MapFiles, save_maps};
use crate::scan::ScanOutcome;
use crate::surface::Surface;

/// Every plot of `sum` (not the maps: they need the scans themselves) into `figures`.
pub fn write_plots(sum: &Summary, figures: &Path) -> Result<(), RunError> {
    mse_plots(sum, figures)?;
    comptime_plots(sum, figures)
}

/// MSE against scan time, one figure per surface and dip.
fn mse_plots(sum: &Summary, figures: &Path) -> Result<(), RunError> {
    let mut keys: Vec<(String, Dip)> = Vec::new();
    for r in &sum.scans {
        if !keys.contains(&(r.surface.clone(), r.dip)) {
            keys.push((r.surface.clone(), r.dip));
        }
    }
    for (surface, dip) in &keys {
        let mut methods: Vec<String> = Vec::new();
        for r in sum
            .scans
            .iter()
            .filter(|r| &r.surface == surface && r.dip == *dip)
        {
            if !methods.contains(&r.method) {
                methods.push(r.method.clone());
            }
        }
        methods.sort_by_key(|m| {
            PAPER_METHODS
                .iter()
                .position(|s| s.to_string() == *m)
                .unwrap_or(usize::MAX)
        });
        let series: Vec<Series> = methods
            .iter()
            .map(|m| Series {
                name: m.clone(),
                points: sum
                    .scans
                    .iter()
                    .filter(|r| &r.surface == surface && r.dip == *dip && &r.method == m)
                    .map(|r| (r.scan_time_s / 60.0, r.mse_mv2))
                    .collect(),
            })
            .collect();
        let path = figures.join(format!("mse-{surface}-{}.png", dip.tag()));
        save_log_plot(
            &path,
            &format!("{surface} {}: MSE against scan time", dip.label()),
            "total scan time (min)",
            "MSE (mV^2), log; missing point = aborted",
            &series,
        )
        .map_err(RunError::io(&path))?;
    }
    Ok(())
}

/// Compute time per line against the backward-scan time, one figure per measurement.
fn comptime_plots(sum: &Summary, figures: &Path) -> Result<(), RunError> {
    for c in &sum.comptime {
        let xs: Vec<f64> = c.per_line.iter().map(|p| p.0 as f64).collect();
        let flat = |v: f64| Series {
            name: String::new(),
            points: xs.iter().map(|&x| (x, Some(v))).collect(),
        };
        let load = c
            .load_before
            .map(|l| format!(", load {:.1}", l[0]))
            .unwrap_or_default();
        let path = figures.join(format!(
            "comptime-{}-{}min.png",
            c.surface,
            minutes(c.scan_time_s)
        ));
        save_log_plot(
            &path,
            &format!(
                "{} V+ fitc, {} min: compute per line{load}",
                c.surface,
                minutes(c.scan_time_s)
            ),
            "line",
            "s, log scale",
            &[
                Series {
                    name: "compute".into(),
                    points: c
                        .per_line
                        .iter()
                        .map(|&(l, s)| (l as f64, Some(s)))
                        .collect(),
                },
                Series {
                    name: "process CPU".into(),
                    points: c
                        .per_line_cpu
                        .iter()
                        .map(|&(l, s)| (l as f64, Some(s)))
                        .collect(),
                },
                Series {
                    name: format!("median {:.2} s", c.median_s),
                    ..flat(c.median_s)
                },
                Series {
                    name: format!("backward {:.1} s", c.budget_s),
                    ..flat(c.budget_s)
                },
                Series {
                    name: format!("line {:.1} s", c.line_s),
                    ..flat(c.line_s)
                },
            ],
        )
        .map_err(RunError::io(&path))?;
    }
    Ok(())
}

/// What FITC's scan looks like: the reference, its measured map and its error.
pub fn save_example_maps(
    figures: &Path,
    s: &Surface,
    r: &Report,
    outcome: &ScanOutcome,
    nominal_s: f64,
) -> Result<(), RunError> {
    let name = |what: &str| figures.join(format!("map-{}-{}-{what}.png", s.name, r.dip.tag()));
    let files = MapFiles {
        reference: &name("reference"),
        measured: &name("fitc-measured"),
        error: &name("fitc-error"),
    };
    save_maps(
        &files,
        s,
        r.dip,
        outcome,
        &format!("fitc, {} min", minutes(nominal_s)),
    )
}
