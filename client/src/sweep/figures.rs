//! The sweep's plots: MSE against scan time, one per surface and dip, a series per source.

use std::path::Path;
use std::sync::Arc;

use crate::error::RunError;
use crate::image::{Series, save_log_plot};
use crate::plant::Dip;
use crate::report::Report;
use crate::source::Source;
use crate::surface::Surface;

/// Writes `mse-<surface>-<dip>.png` to `out` for every surface and dip.
pub fn write_plots(
    out: &Path,
    surfaces: &[Arc<Surface>],
    dips: &[Dip],
    methods: &[Source],
    reports: &[Report],
) -> Result<(), RunError> {
    for s in surfaces {
        for &dip in dips {
            let series: Vec<Series> = methods
                .iter()
                .map(|m| {
                    let name = m.to_string();
                    Series {
                        points: reports
                            .iter()
                            .filter(|r| r.surface == s.name && r.dip == dip && r.method == name)
                            .map(|r| (r.scan.scan_time_s / 60.0, r.mse_mv2))
                            .collect(),
                        name,
                    }
                })
                .collect();
            let path = out.join(format!("mse-{}-{}.png", s.name, dip.tag()));
            save_log_plot(
                &path,
                &format!("{} {}: MSE against scan time", s.name, dip.label()),
                "scan time (min)",
                "MSE (mV^2), log scale; missing = aborted",
                &series,
            )
            .map_err(RunError::io(&path))?;
        }
    }
    Ok(())
}
