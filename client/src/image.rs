//! Figures, drawn with plotters: colour maps of a scan with a labelled colour bar and nm axes, and
//! log-scale line plots (MSE against scan time) in the style of the paper's figures, as PNG with
//! an SVG beside it. Text is DejaVu Sans, shipped in `client/data/fonts` and compiled in, so a
//! machine without fonts (a container, a fresh CI runner) draws the same figures.

use std::path::Path;
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor;

use crate::surface::Grid;

/// The family plotters resolves every text style to (we register only this one).
const FONT: &str = "sans-serif";
static DEJAVU_SANS: &[u8] = include_bytes!("../data/fonts/DejaVuSans.ttf");

/// Registers the shipped font once; a figure drawn before it would have no text.
fn font() -> std::io::Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        [FontStyle::Normal, FontStyle::Bold, FontStyle::Italic]
            .into_iter()
            .all(|style| plotters::style::register_font(FONT, style, DEJAVU_SANS).is_ok())
    });
    if ok {
        Ok(())
    } else {
        Err(std::io::Error::other(
            "the shipped font data/fonts/DejaVuSans.ttf did not load",
        ))
    }
}

/// plotters' errors carry the backend's error type; callers want an `io::Error` with its text.
fn drawing<E: std::error::Error + Send + Sync>(e: DrawingAreaErrorKind<E>) -> std::io::Error {
    std::io::Error::other(format!("drawing failed: {e}"))
}

const GREY: RGBColor = RGBColor(200, 200, 200);

/// Colour maps.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ColourMap {
    /// Viridis, for potentials: the server's session view uses the same map
    /// ([`sqdm_learner::image::colour`]).
    Viridis,
    /// Blue-white-red (ColorBrewer RdBu, reversed), symmetric about zero, for errors.
    Diverging,
}

impl ColourMap {
    /// The colour at `t` in [0, 1] (clamped; NaN is the low end).
    pub fn at(self, t: f64) -> [u8; 3] {
        let t = if t.is_finite() {
            t.clamp(0.0, 1.0)
        } else {
            0.0
        };
        match self {
            ColourMap::Viridis => sqdm_learner::image::colour(t),
            ColourMap::Diverging => {
                let c = colorous::RED_BLUE.eval_continuous(1.0 - t);
                [c.r, c.g, c.b]
            }
        }
    }

    fn rgb(self, t: f64) -> RGBColor {
        let [r, g, b] = self.at(t);
        RGBColor(r, g, b)
    }
}

/// Writes RGB pixels as a PNG (plotters' own encoder would pull in the `image` crate).
fn write_png(path: &Path, rgb: &[u8], (w, h): (u32, u32)) -> std::io::Result<()> {
    let file = std::io::BufWriter::new(std::fs::File::create(path)?);
    let mut enc = png::Encoder::new(file, w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut wr = enc.write_header().map_err(std::io::Error::other)?;
    wr.write_image_data(rgb).map_err(std::io::Error::other)?;
    wr.finish().map_err(std::io::Error::other)
}

/// Draws with `draw` into a bitmap of `size` and saves it as the PNG `path`.
fn save_bitmap(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(DrawingArea<BitMapBackend<'_>, Shift>) -> std::io::Result<()>,
) -> std::io::Result<()> {
    font()?;
    let mut rgb = vec![255u8; (size.0 * size.1 * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
        draw(root.clone())?;
        root.present().map_err(drawing)?;
    }
    write_png(path, &rgb, size)
}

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
fn bar_unit(unit: &str, unit_scale: f64, lo: f64, hi: f64) -> (String, f64) {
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
fn map_layout(grid: &Grid) -> ((u32, u32), (u32, u32)) {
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

fn draw_map<DB: DrawingBackend>(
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

const PLOT_SIZE: (u32, u32) = (900, 540);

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

#[cfg(test)]
mod tests {
    use super::*;

    fn decode(path: &Path) -> (u32, u32, Vec<u8>) {
        let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!(info.color_type, png::ColorType::Rgb);
        (info.width, info.height, buf)
    }

    fn grid(width: usize, height: usize) -> Grid {
        Grid {
            width,
            height,
            pitch_x_nm: 0.1,
            pitch_y_nm: 0.1,
            origin_x_nm: 0.0,
            origin_y_nm: 0.0,
        }
    }

    #[test]
    fn the_maps_share_the_servers_viridis_and_errors_are_blue_white_red() {
        for t in [0.0, 0.3, 1.0] {
            assert_eq!(ColourMap::Viridis.at(t), sqdm_learner::image::colour(t));
        }
        let [r, _, b] = ColourMap::Diverging.at(0.0);
        assert!(b > r, "negative errors are blue");
        let [r, _, b] = ColourMap::Diverging.at(1.0);
        assert!(r > b, "positive errors are red");
        let mid = ColourMap::Diverging.at(0.5);
        assert!(mid.iter().all(|&c| c > 230), "zero is near white: {mid:?}");
        assert_eq!(
            ColourMap::Diverging.at(f64::NAN),
            ColourMap::Diverging.at(0.0)
        );
    }

    #[test]
    fn a_map_draws_every_value_with_its_colour_and_text_from_the_shipped_font() {
        let dir = std::env::temp_dir().join(format!("sqdm-map-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("map.png");
        // Left half at the low end, right half at the high end, one row not measured.
        let (w, h) = (8, 8);
        let values: Vec<Option<f64>> = (0..w * h)
            .map(|i| (i / w != 3).then_some(if i % w < w / 2 { 1.0 } else { 2.0 }))
            .collect();
        save_map(
            &path,
            "test map",
            &values,
            &grid(w, h),
            ColourMap::Viridis,
            "V",
            1.0,
        )
        .unwrap();
        let (pw, ph, rgb) = decode(&path);
        let count = |c: [u8; 3]| rgb.chunks(3).filter(|p| *p == c).count();
        let (low, high) = (ColourMap::Viridis.at(0.0), ColourMap::Viridis.at(1.0));
        // Each half of the map is a solid block of tens of image pixels per cell.
        assert!(count(low) > 1000, "low-end pixels: {}", count(low));
        assert!(count(high) > 1000, "high-end pixels: {}", count(high));
        assert!(count([200, 200, 200]) > 500, "the unmeasured row is grey");
        // Text (title, ticks) is drawn: dark pixels that are not the map's.
        let dark = rgb.chunks(3).filter(|p| p.iter().all(|&c| c < 60)).count();
        assert!(
            dark > 300,
            "dark (text, axis) pixels: {dark} of {}",
            pw * ph
        );
        if std::env::var_os("SQDM_KEEP_FIGURES").is_none() {
            std::fs::remove_dir_all(&dir).ok();
        }
    }

    /// The figure as SVG (the PNG's twin), and its texts with where they are anchored.
    fn map_svg(
        values: &[Option<f64>],
        g: &Grid,
        cmap: ColourMap,
        unit: &str,
        scale: f64,
    ) -> String {
        font().unwrap();
        let (size, _) = map_layout(g);
        let mut svg = String::new();
        {
            let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
            draw_map(root.clone(), "t", values, g, cmap, unit, scale).unwrap();
            root.present().unwrap();
        }
        svg
    }

    /// (text, x, y, anchor, font size) of each `<text>` of an SVG written by plotters.
    fn texts(svg: &str) -> Vec<(String, f64, f64, String, f64)> {
        let attr = |tag: &str, name: &str| -> Option<String> {
            let k = tag.find(&format!(" {name}=\""))? + name.len() + 3;
            Some(tag[k..].split('"').next()?.to_string())
        };
        svg.split("<text")
            .skip(1)
            .map(|t| {
                let (tag, rest) = t.split_once('>').unwrap();
                let text = rest.split("</text>").next().unwrap().trim().to_string();
                let num = |n: &str| attr(tag, n).and_then(|v| v.parse().ok()).unwrap_or(0.0);
                let size = attr(tag, "font-size")
                    .and_then(|v| v.trim_end_matches("px").parse().ok())
                    .unwrap_or(13.0);
                (
                    text,
                    num("x"),
                    num("y"),
                    attr(tag, "text-anchor").unwrap_or_else(|| "start".into()),
                    size,
                )
            })
            .collect()
    }

    #[test]
    fn colour_bar_ticks_are_round_values_and_small_volts_read_in_mv() {
        let shown = |lo, hi, n| {
            let (t, d) = nice_ticks(lo, hi, n);
            t.iter()
                .map(|v| format!("{v:.d$}"))
                .collect::<Vec<_>>()
                .join(" ")
        };
        assert_eq!(shown(1.5, 1.7, 5), "1.50 1.55 1.60 1.65 1.70");
        assert_eq!(shown(-0.8, 0.8, 5), "-0.5 0.0 0.5");
        assert_eq!(
            shown(-1e-3, 1e-3, 4),
            "-0.0010 -0.0005 0.0000 0.0005 0.0010"
        );
        assert_eq!(shown(-2.1, 2.1, 5), "-2 -1 0 1 2");
        assert_eq!(bar_unit("V", 1.0, -0.02, 0.03), ("mV".to_string(), 1e3));
        assert_eq!(bar_unit("V", 1.0, 1.5, 1.7), ("V".to_string(), 1.0));
    }

    /// Every label of the maps a scan writes (measured in V, the error in mV, an error map that
    /// is all zero) is a round value, no label is clipped, and the PNG's edges are blank.
    #[test]
    fn map_labels_are_round_and_inside_the_canvas() {
        let (w, h) = (24, 16);
        let g = grid(w, h);
        let measured: Vec<Option<f64>> = (0..w * h)
            .map(|i| (i / w < 12).then(|| 1.6 + 0.05 * ((i % w) as f64 / w as f64)))
            .collect();
        let error: Vec<Option<f64>> = (0..w * h)
            .map(|i| Some(2e-3 * ((i % 7) as f64 - 3.0) / 3.0))
            .collect();
        let zero = vec![Some(0.0); w * h];
        let (size, _) = map_layout(&g);
        for (values, cmap, unit, scale, want) in [
            (
                &measured,
                ColourMap::Viridis,
                "V",
                1.0,
                &["1.60", "1.61", "1.64", "V"][..],
            ),
            (
                &error,
                ColourMap::Diverging,
                "mV",
                1e3,
                &["-2", "0", "2", "mV"][..],
            ),
            (
                &zero,
                ColourMap::Diverging,
                "mV",
                1e3,
                &["-0.4", "0.0", "0.4", "mV"][..],
            ),
        ] {
            let svg = map_svg(values, &g, cmap, unit, scale);
            let ts = texts(&svg);
            let labels: Vec<&str> = ts.iter().map(|t| t.0.as_str()).collect();
            for w in want {
                assert!(labels.contains(w), "no label {w:?} in {labels:?}");
            }
            for (text, x, y, anchor, fs) in &ts {
                // No float noise: at most 3 decimals, no "-0".
                if let Some((_, frac)) = text.split_once('.') {
                    assert!(
                        frac.len() <= 3 && text.parse::<f64>().is_ok(),
                        "label {text:?}"
                    );
                }
                assert!(
                    !text.starts_with("-0") || text.parse::<f64>().unwrap() != 0.0,
                    "{text:?}"
                );
                // DejaVu Sans is at most ~0.65 em per character.
                let width = 0.65 * fs * text.chars().count() as f64;
                let (l, r) = match anchor.as_str() {
                    "middle" => (x - width / 2.0, x + width / 2.0),
                    "end" => (x - width, *x),
                    _ => (*x, x + width),
                };
                let rotated = text.contains("nm");
                if !rotated {
                    assert!(
                        l >= 0.0 && r <= f64::from(size.0),
                        "{text:?} spans x {l}..{r} of {}",
                        size.0
                    );
                }
                assert!(
                    *y >= 0.0 && *y <= f64::from(size.1),
                    "{text:?} at y {y} of {}",
                    size.1
                );
            }
        }
        // The PNG itself: the figure's size, and nothing drawn on its outermost pixels.
        let dir = std::env::temp_dir().join(format!("sqdm-map-labels-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("error.png");
        save_map(&path, "error", &error, &g, ColourMap::Diverging, "mV", 1e3).unwrap();
        let (pw, ph, rgb) = decode(&path);
        assert_eq!((pw, ph), size);
        let px = |x: u32, y: u32| &rgb[((y * pw + x) * 3) as usize..][..3];
        for y in 0..ph {
            for x in [0, 1, pw - 2, pw - 1] {
                assert_eq!(
                    px(x, y),
                    [255, 255, 255],
                    "pixel ({x}, {y}) at the edge is drawn"
                );
            }
        }
        for x in 0..pw {
            assert_eq!(
                px(x, ph - 1),
                [255, 255, 255],
                "bottom edge at x {x} is drawn"
            );
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_map_of_the_wrong_size_is_an_error_not_a_panic() {
        let e = save_map(
            Path::new("/nonexistent/x.png"),
            "t",
            &[Some(1.0); 5],
            &grid(2, 2),
            ColourMap::Viridis,
            "V",
            1.0,
        )
        .unwrap_err();
        assert!(e.to_string().contains("5 values for a 2 x 2 grid"), "{e}");
    }

    #[test]
    fn a_log_plot_writes_a_png_and_an_svg_with_its_labels() {
        let dir = std::env::temp_dir().join(format!("sqdm-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("mse.png");
        let series = vec![
            Series {
                name: "previous".into(),
                points: vec![(1.0, Some(1e-3)), (2.0, None), (3.0, Some(1e-5))],
            },
            Series {
                name: "fitc".into(),
                points: vec![(1.0, Some(2e-4)), (2.0, Some(3e-5)), (3.0, Some(1e-6))],
            },
        ];
        save_log_plot(&path, "MSE", "scan time (min)", "MSE (mV^2)", &series).unwrap();
        let (w, h, rgb) = decode(&path);
        assert_eq!((w, h), PLOT_SIZE);
        // The second series' colour is drawn (its line and markers).
        let blue = rgb.chunks(3).filter(|p| *p == [31, 119, 180]).count();
        assert!(blue > 100, "series pixels: {blue}");
        let svg = std::fs::read_to_string(dir.join("mse.svg")).unwrap();
        for text in [
            "scan time (min)",
            "MSE (mV^2)",
            "previous",
            "fitc",
            "1e-3",
            "1e-6",
        ] {
            assert!(svg.contains(text), "svg lacks {text:?}");
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
