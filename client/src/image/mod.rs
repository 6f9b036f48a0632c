//! Figures, drawn with plotters: colour maps of a scan with a labelled colour bar and nm axes, and
//! log-scale line plots (MSE against scan time) in the style of the paper's figures, as PNG with
//! an SVG beside it. Text is DejaVu Sans, shipped in `client/data/fonts` and compiled in, so a
//! machine without fonts (a container, a fresh CI runner) draws the same figures.
//!
//! Parts: [`map`] (colour maps), [`plot`] (line plots); here the font, the colour maps' colours
//! and the PNG writing both share.

use std::path::Path;
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;

pub mod map;
pub mod plot;

pub use map::{nice_ticks, save_map};
pub use plot::{Series, save_log_plot};

/// The family plotters resolves every text style to (we register only this one).
const FONT: &str = "sans-serif";
static DEJAVU_SANS: &[u8] = include_bytes!("../../data/fonts/DejaVuSans.ttf");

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

#[cfg(test)]
mod tests {
    use super::map::{bar_unit, draw_map, map_layout};
    use super::plot::PLOT_SIZE;
    use super::*;
    use crate::surface::Grid;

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
