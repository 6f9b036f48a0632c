//! Colour maps of a scan: the value range and its colour bar with round ticks, nm axes, and the
//! layout that keeps pixels square.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor;

use super::{ColourMap, FONT, GREY, drawing, save_bitmap};
use crate::surface::Grid;

/// The range of the finite values (V), widened so it is never empty (and symmetric for errors):
/// a constant map gets 1 mV around its value, so its colour bar has round labels.
fn value_range(values: &[Option<f64>], cmap: ColourMap) -> (f64, f64) {
    let (mut lo, mut hi) = values
        .iter()
        .flatten()
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    if lo > hi {
        (lo, hi) = (0.0, 1.0);
    }
    if cmap == ColourMap::Diverging {
        let m = lo.abs().max(hi.abs()).max(5e-4);
        (lo, hi) = (-m, m);
    }
    if hi - lo < 1e-6 {
        (lo, hi) = (lo - 5e-4, hi + 5e-4);
    }
    (lo, hi)
}

/// Round tick values in `[lo, hi]`: about `target` of them at 1, 2 or 5 times a power of ten,
/// with the decimals that step needs (so 1.6 prints as "1.6", not "1.6000000000").
pub fn nice_ticks(lo: f64, hi: f64, target: usize) -> (Vec<f64>, usize) {
    let raw = (hi - lo) / target.max(1) as f64;
    if !(raw.is_finite() && raw > 0.0) {
        return (vec![lo], 0);
    }
    let p = 10f64.powf(raw.log10().floor());
    let f = raw / p;
    let step = p * if f < 1.5 {
        1.0
    } else if f < 3.0 {
        2.0
    } else if f < 7.0 {
        5.0
    } else {
        10.0
    };
    let decimals = (-step.log10() - 1e-9).ceil().max(0.0) as usize;
    let first = (lo / step - 1e-9).ceil() as i64;
    let last = (hi / step + 1e-9).floor() as i64;
    let ticks = (first..=last)
        .map(|k| k as f64 * step)
        // No "-0".
        .map(|v| if v.abs() < step * 1e-6 { 0.0 } else { v })
        .collect();
    (ticks, decimals)
}

/// The colour bar's unit: a V bar whose values are all below 0.1 V reads better in mV.
pub(super) fn bar_unit(unit: &str, unit_scale: f64, lo: f64, hi: f64) -> (String, f64) {
    if unit == "V" && unit_scale == 1.0 && lo.abs().max(hi.abs()) < 0.1 {
        ("mV".to_string(), 1e3)
    } else {
        (unit.to_string(), unit_scale)
    }
}

const BAR_WIDTH: i32 = 22;
/// Above the plot, room for the colour bar's unit.
const MAP_TOP: u32 = 28;
/// Below the plot, the x axis' labels and description.
const MAP_BOTTOM: u32 = 44;

/// The size of a map figure and of its plot area, for `grid`.
pub(super) fn map_layout(grid: &Grid) -> ((u32, u32), (u32, u32)) {
    let (w, h) = (grid.width as f64, grid.height as f64);
    let aspect = ((h * grid.pitch_y_nm) / (w * grid.pitch_x_nm)).clamp(0.2, 5.0);
    // A square-ish plot area of ~460 px, the aspect of the scanned area kept.
    let (pw, ph) = if aspect <= 1.0 {
        (460.0, 460.0 * aspect)
    } else {
        (460.0 / aspect, 460.0)
    };
    let (pw, ph) = (pw as u32, ph as u32);
    // Title 30, y axis 70, bar 20 + 22 + labels and unit 110, margins.
    (
        (pw + 70 + 160 + 20, ph + 30 + MAP_TOP + MAP_BOTTOM + 12),
        (pw, ph),
    )
}

/// Renders a map over `grid` (row-major, line 0 at the top; `None` = not measured, grey) with axes
/// in nm and a colour bar labelled in `unit` after multiplying the values by `unit_scale` (a
/// "V" bar of small values is labelled in mV).
pub fn save_map(
    path: &Path,
    title: &str,
    values: &[Option<f64>],
    grid: &Grid,
    cmap: ColourMap,
    unit: &str,
    unit_scale: f64,
) -> std::io::Result<()> {
    check_map(values, grid)?;
    let (size, _) = map_layout(grid);
    save_bitmap(path, size, |root| {
        draw_map(root, title, values, grid, cmap, unit, unit_scale)
    })
}

fn check_map(values: &[Option<f64>], grid: &Grid) -> std::io::Result<()> {
    let (w, h) = (grid.width, grid.height);
    if values.len() != w * h {
        return Err(std::io::Error::other(format!(
            "map has {} values for a {w} x {h} grid",
            values.len()
        )));
    }
    Ok(())
}

pub(super) fn draw_map<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    values: &[Option<f64>],
    grid: &Grid,
    cmap: ColourMap,
    unit: &str,
    unit_scale: f64,
) -> std::io::Result<()>
where
    DB::ErrorType: 'static,
{
    let (w, h) = (grid.width, grid.height);
    let (lo, hi) = value_range(values, cmap);
    let (x0, y0) = (grid.origin_x_nm, grid.origin_y_nm);
    let (x1, y1) = (
        x0 + w as f64 * grid.pitch_x_nm,
        y0 + h as f64 * grid.pitch_y_nm,
    );
    let (_, (pw, ph)) = map_layout(grid);
    root.fill(&WHITE).map_err(drawing)?;
    let root = root
        .titled(title, (FONT, 20))
        .map_err(drawing)?
        .margin(0, 6, 6, 6);
    let (map_area, bar_area) = root.split_horizontally(pw + 70);
    let mut chart = ChartBuilder::on(&map_area)
        .margin_top(MAP_TOP)
        .x_label_area_size(MAP_BOTTOM)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, y1..y0)
        .map_err(drawing)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("x (nm)")
        .y_desc("y (nm), line 0 at the top")
        .label_style((FONT, 13))
        .axis_desc_style((FONT, 14))
        .x_labels(6)
        .y_labels(6)
        .x_label_formatter(&|v| format!("{}", (v * 1e3).round() / 1e3))
        .y_label_formatter(&|v| format!("{}", (v * 1e3).round() / 1e3))
        .draw()
        .map_err(drawing)?;
    chart
        .draw_series((0..h).flat_map(|y| {
            (0..w).map(move |x| {
                let colour = match values[y * w + x] {
                    Some(v) if v.is_finite() => cmap.rgb((v - lo) / (hi - lo)),
                    _ => GREY,
                };
                let px = x0 + x as f64 * grid.pitch_x_nm;
                let py = y0 + y as f64 * grid.pitch_y_nm;
                Rectangle::new(
                    [(px, py), (px + grid.pitch_x_nm, py + grid.pitch_y_nm)],
                    colour.filled(),
                )
            })
        }))
        .map_err(drawing)?;
    // The colour bar, beside the plot and as tall as it, with round ticks drawn here (plotters'
    // own labels of a float axis print every digit).
    let (top, bottom) = (MAP_TOP as i32, MAP_TOP as i32 + ph as i32);
    let left = 20;
    let steps = (bottom - top).max(1);
    for j in 0..steps {
        let t = 1.0 - (f64::from(j) + 0.5) / f64::from(steps);
        bar_area
            .draw(&Rectangle::new(
                [(left, top + j), (left + BAR_WIDTH, top + j + 1)],
                cmap.rgb(t).filled(),
            ))
            .map_err(drawing)?;
    }
    bar_area
        .draw(&Rectangle::new(
            [(left, top), (left + BAR_WIDTH, bottom)],
            BLACK.stroke_width(1),
        ))
        .map_err(drawing)?;
    let (unit, scale) = bar_unit(unit, unit_scale, lo, hi);
    let (s0, s1) = (lo * scale, hi * scale);
    let (ticks, decimals) = nice_ticks(s0, s1, 5);
    let label = TextStyle::from((FONT, 13).into_font()).pos(text_anchor::Pos::new(
        text_anchor::HPos::Left,
        text_anchor::VPos::Center,
    ));
    for v in ticks {
        let y = bottom - ((v - s0) / (s1 - s0) * f64::from(bottom - top)).round() as i32;
        bar_area
            .draw(&PathElement::new(
                vec![(left + BAR_WIDTH, y), (left + BAR_WIDTH + 5, y)],
                BLACK,
            ))
            .map_err(drawing)?;
        bar_area
            .draw(&Text::new(
                format!("{v:.decimals$}"),
                (left + BAR_WIDTH + 8, y),
                label.clone(),
            ))
            .map_err(drawing)?;
    }
    let unit_style = TextStyle::from((FONT, 14).into_font()).pos(text_anchor::Pos::new(
        text_anchor::HPos::Center,
        text_anchor::VPos::Bottom,
    ));
    bar_area
        .draw(&Text::new(
            unit,
            (left + BAR_WIDTH / 2, top - 8),
            unit_style,
        ))
        .map_err(drawing)?;
    Ok(())
}
