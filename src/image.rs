//! A PNG view of a scan so far: one cell per grid pixel, line 0 at the top, colour-mapped with a
//! viridis map over the range of the data shown. Unscanned rows are light grey, invalid
//! pixels dark grey; the predicted next line is drawn in its row and marked by a black tick in
//! the white gap left of the colour bar; the bar on the right runs from the minimum (bottom) to the
//! maximum (top).

use thiserror::Error;

use crate::session::Session;

/// Why a scan could not be drawn.
#[derive(Debug, Error)]
pub enum ImageError {
    /// The grid is empty or larger than [`MAX_SIDE`] on a side.
    #[error("grid {pixels_per_line} x {lines} is outside 1..={MAX_SIDE} for an image")]
    Size {
        /// Pixels per line.
        pixels_per_line: u32,
        /// Lines.
        lines: u32,
    },
    /// The PNG encoder failed.
    #[error("{0}")]
    Encode(#[from] png::EncodingError),
}

/// Colour-bar width and the gap before it, image pixels.
const BAR: u32 = 12;
const GAP: u32 = 4;
/// Largest side of the grid drawn; larger grids are refused (HTTP 413). With `--max-grid-pixels`
/// it bounds the image: 3 bytes per grid pixel at the largest grids (one image pixel per cell).
pub const MAX_SIDE: u32 = 4096;
const UNSCANNED: [u8; 3] = [200, 200, 200];
const INVALID: [u8; 3] = [70, 70, 70];
const BACKGROUND: [u8; 3] = [255, 255, 255];

/// Viridis (matplotlib's, through `colorous`) at `t` in [0, 1], clamped; NaN is the low end.
/// The one colour map of the project: the client's figures use it too.
pub fn colour(t: f64) -> [u8; 3] {
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let c = colorous::VIRIDIS.eval_continuous(t);
    [c.r, c.g, c.b]
}

/// What one grid row shows (borrowed from the session: a view copies no line).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Row<'a> {
    /// Not scanned yet.
    Unscanned,
    /// Received: values and validity.
    Scanned(&'a [f64], &'a [bool]),
    /// The predicted next line.
    Predicted(&'a [f64]),
}

/// The rendered image's size for a grid: `(width, height, cell)` in image pixels.
pub fn layout(pixels_per_line: u32, lines: u32) -> (u32, u32, u32) {
    // Cells of a few image pixels for small grids, so a 32 x 24 scan is still visible.
    let cell = (256 / pixels_per_line.max(lines).max(1)).clamp(1, 8);
    (pixels_per_line * cell + GAP + BAR, lines * cell, cell)
}

/// Renders `rows` (one per grid line) as PNG bytes.
pub fn render_rows(pixels_per_line: u32, rows: &[Row<'_>]) -> Result<Vec<u8>, ImageError> {
    let lines = rows.len() as u32;
    if pixels_per_line == 0 || lines == 0 || pixels_per_line > MAX_SIDE || lines > MAX_SIDE {
        return Err(ImageError::Size {
            pixels_per_line,
            lines,
        });
    }
    let (w, h, cell) = layout(pixels_per_line, lines);
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for r in rows {
        let vals: Box<dyn Iterator<Item = f64>> = match r {
            Row::Unscanned => Box::new(std::iter::empty()),
            Row::Scanned(v, ok) => Box::new(v.iter().zip(ok.iter()).filter(|p| *p.1).map(|p| *p.0)),
            Row::Predicted(v) => Box::new(v.iter().copied()),
        };
        for v in vals.filter(|v| v.is_finite()) {
            lo = lo.min(v);
            hi = hi.max(v);
        }
    }
    // Nothing finite to show: any range will do.
    if lo > hi {
        (lo, hi) = (0.0, 1.0);
    }
    let span = if hi > lo { hi - lo } else { 1.0 };
    let norm = |v: f64| (v - lo) / span;

    let mut px = vec![0u8; (w * h * 3) as usize];
    let mut put = |x: u32, y: u32, c: [u8; 3]| {
        let o = ((y * w + x) * 3) as usize;
        px[o..o + 3].copy_from_slice(&c);
    };
    let grid_w = pixels_per_line * cell;
    for (k, r) in rows.iter().enumerate() {
        for i in 0..pixels_per_line {
            let c = match r {
                Row::Unscanned => UNSCANNED,
                Row::Scanned(v, ok) if ok[i as usize] => colour(norm(v[i as usize])),
                Row::Scanned(..) => INVALID,
                Row::Predicted(v) => colour(norm(v[i as usize])),
            };
            for dy in 0..cell {
                for dx in 0..cell {
                    put(i * cell + dx, k as u32 * cell + dy, c);
                }
            }
        }
        for dy in 0..cell {
            for dx in 0..GAP {
                put(grid_w + dx, k as u32 * cell + dy, BACKGROUND);
            }
        }
    }
    for y in 0..h {
        let t = if h > 1 {
            1.0 - f64::from(y) / f64::from(h - 1)
        } else {
            0.5
        };
        for dx in 0..BAR {
            put(grid_w + GAP + dx, y, colour(t));
        }
    }
    // The tick: black on the white gap, on the predicted row.
    for (k, r) in rows.iter().enumerate() {
        if matches!(r, Row::Predicted(_)) {
            for dy in 0..cell {
                for dx in 1..GAP {
                    put(grid_w + dx, k as u32 * cell + dy, [0, 0, 0]);
                }
            }
        }
    }

    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut wr = enc.write_header()?;
        wr.write_image_data(&px)?;
    }
    Ok(out)
}

/// The session's image: received lines, the latest prediction of the next line in its row.
pub fn render(session: &Session) -> Result<Vec<u8>, ImageError> {
    let g = session.spec().grid;
    if g.pixels_per_line > MAX_SIDE || g.lines > MAX_SIDE {
        // Before the rows are laid out: a refused grid costs nothing.
        return Err(ImageError::Size {
            pixels_per_line: g.pixels_per_line,
            lines: g.lines,
        });
    }
    let mut rows = vec![Row::Unscanned; g.lines as usize];
    for (&k, l) in session.lines() {
        rows[k as usize] = Row::Scanned(&l.values, &l.valid);
    }
    if let Some(p) = session.last_prediction() {
        let t = p.target_line as usize;
        if t < rows.len() && rows[t] == Row::Unscanned && p.mean.len() == g.pixels_per_line as usize
        {
            rows[t] = Row::Predicted(&p.mean);
        }
    }
    render_rows(g.pixels_per_line, &rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode(bytes: &[u8]) -> (png::OutputInfo, Vec<u8>) {
        let dec = png::Decoder::new(std::io::Cursor::new(bytes));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        (info, buf)
    }

    #[test]
    fn colour_map_ends() {
        assert_eq!(colour(0.0), [68, 1, 84]);
        assert_eq!(colour(1.0), [253, 231, 37]);
        assert_eq!(colour(f64::NAN), [68, 1, 84]);
        assert_eq!(colour(2.0), colour(1.0));
    }

    #[test]
    fn rows_are_drawn_where_they_belong() {
        let rows = vec![
            Row::Scanned(&[0.0, 1.0, 2.0], &[true, false, true]),
            Row::Predicted(&[1.0, 1.0, 1.0]),
            Row::Unscanned,
        ];
        let bytes = render_rows(3, &rows).unwrap();
        let (w, h, cell) = layout(3, 3);
        assert_eq!(cell, 8);
        let (info, buf) = decode(&bytes);
        assert_eq!((info.width, info.height), (w, h));
        let at = |x: u32, y: u32| {
            let o = ((y * w + x) * 3) as usize;
            [buf[o], buf[o + 1], buf[o + 2]]
        };
        assert_eq!(at(0, 0), colour(0.0));
        assert_eq!(at(cell, 0), INVALID);
        assert_eq!(at(2 * cell + cell - 1, cell - 1), colour(1.0));
        assert_eq!(at(0, cell), colour(0.5));
        assert_eq!(at(0, 2 * cell), UNSCANNED);
        // The tick marks the predicted row only.
        assert_eq!(at(3 * cell + 2, cell), [0, 0, 0]);
        assert_eq!(at(3 * cell + 2, 0), BACKGROUND);
        // The bar runs from max (top) to min (bottom).
        assert_eq!(at(w - 1, 0), colour(1.0));
        assert_eq!(at(w - 1, h - 1), colour(0.0));
    }

    #[test]
    fn too_large_grids_are_refused() {
        let e = render_rows(MAX_SIDE + 1, &[Row::Unscanned]).unwrap_err();
        assert_eq!(
            e.to_string(),
            format!(
                "grid {} x 1 is outside 1..={MAX_SIDE} for an image",
                MAX_SIDE + 1
            )
        );
    }
}
