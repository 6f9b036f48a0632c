//! Log-scale line plots (MSE against scan time), one colour per series, missing points
//! breaking the line.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

use super::{FONT, drawing, save_bitmap};

/// One curve of a plot: (x, y) points; `None` y = missing (an aborted scan), which breaks the line.
pub struct Series {
    /// Legend name.
    pub name: String,
    /// Points.
    pub points: Vec<(f64, Option<f64>)>,
}

/// Tableau's ten colours, black first (the baseline is usually the first series).
const PALETTE: [RGBColor; 10] = [
    RGBColor(0, 0, 0),
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(23, 190, 207),
];

pub(super) const PLOT_SIZE: (u32, u32) = (900, 540);

/// A plot of y (log scale) against x, one curve per series, as the PNG `path` and an SVG beside
/// it (`path` with the extension `svg`).
pub fn save_log_plot(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
) -> std::io::Result<()> {
    save_bitmap(path, PLOT_SIZE, |root| {
        log_plot(root, title, x_label, y_label, series)
    })?;
    let svg = path.with_extension("svg");
    let root = SVGBackend::new(&svg, PLOT_SIZE).into_drawing_area();
    log_plot(root.clone(), title, x_label, y_label, series)?;
    root.present().map_err(drawing)
}

fn log_plot<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
) -> std::io::Result<()>
where
    DB::ErrorType: 'static,
{
    let finite = |y: &Option<f64>| y.filter(|y| *y > 0.0 && y.is_finite());
    let xs: Vec<f64> = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.0))
        .filter(|x| x.is_finite())
        .collect();
    let (x0, x1) = xs
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    let (x0, x1) = if xs.is_empty() || x1 <= x0 {
        (x0.min(0.0).min(x1), x0.max(x1).max(0.0) + 1.0)
    } else {
        let pad = 0.04 * (x1 - x0);
        (x0 - pad, x1 + pad)
    };
    let (y0, y1) = series
        .iter()
        .flat_map(|s| s.points.iter().filter_map(|p| finite(&p.1)))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    // Whole decades, so the log axis is labelled at powers of ten.
    let (y0, y1) = if y0 > y1 {
        (1.0, 10.0)
    } else {
        let (a, b) = (
            y0.log10().floor(),
            y1.log10().ceil().max(y0.log10().floor() + 1.0),
        );
        // A hair wider, so the end decades are inside the range and get their labels.
        (10f64.powf(a) * 0.98, 10f64.powf(b) * 1.02)
    };

    root.fill(&WHITE).map_err(drawing)?;
    let root = root
        .titled(title, (FONT, 20))
        .map_err(drawing)?
        .margin(4, 10, 10, 10);
    let (plot, legend) = root.split_horizontally(PLOT_SIZE.0 - 210);
    let mut chart = ChartBuilder::on(&plot)
        .x_label_area_size(45)
        .y_label_area_size(75)
        .build_cartesian_2d(x0..x1, (y0..y1).log_scale())
        .map_err(drawing)?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 15))
        .max_light_lines(1)
        .light_line_style(RGBColor(240, 240, 240))
        .bold_line_style(RGBColor(215, 215, 215))
        .y_label_formatter(&|v| format!("{v:.0e}"))
        .x_label_formatter(&|v| format!("{}", (v * 100.0).round() / 100.0))
        .draw()
        .map_err(drawing)?;
    for (k, s) in series.iter().enumerate() {
        let colour = PALETTE[k % PALETTE.len()];
        let mut pts = s.points.clone();
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        // Smaller markers where there are many points (per-line plots), so the curve shows.
        let radius = if pts.len() > 25 { 2 } else { 4 };
        // A missing point (an aborted scan) breaks the curve.
        for run in pts.split(|p| finite(&p.1).is_none()) {
            let run: Vec<(f64, f64)> = run.iter().map(|p| (p.0, p.1.unwrap_or(1.0))).collect();
            chart
                .draw_series(LineSeries::new(run.iter().copied(), colour.stroke_width(2)))
                .map_err(drawing)?;
            chart
                .draw_series(run.iter().map(|&p| Circle::new(p, radius, colour.filled())))
                .map_err(drawing)?;
        }
    }
    // The legend beside the plot, so it never hides a curve.
    for (k, s) in series.iter().enumerate() {
        let colour = PALETTE[k % PALETTE.len()];
        let y = 50 + 24 * k as i32;
        legend
            .draw(&PathElement::new(
                vec![(10, y), (40, y)],
                colour.stroke_width(3),
            ))
            .map_err(drawing)?;
        legend
            .draw(&Text::new(s.name.clone(), (48, y - 8), (FONT, 15)))
            .map_err(drawing)?;
    }
    Ok(())
}
