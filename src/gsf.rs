//! Gwyddion Simple Field (`.gsf`) files: the plain 2-D format SPM software reads (Gwyddion 2.20+,
//! the Python `gsffile` package).
//!
//! Layout, from the format's specification: the magic line `Gwyddion Simple Field 1.0\n`, then
//! `Name = value\n` header lines (`XRes`, `YRes` mandatory; `XReal`, `YReal`, `XOffset`, `YOffset`
//! in base SI units, `XYUnits`, `ZUnits`, `Title` optional), then one to four NUL bytes so the
//! data start at a multiple of 4, then `XRes * YRes` little-endian IEEE float32 values, row by row
//! from the first (top) row, each row left to right. Here row `y` is scan line `y`.

use std::path::{Path, PathBuf};

use thiserror::Error;

const MAGIC: &str = "Gwyddion Simple Field 1.0\n";

/// A `.gsf` file could not be read or written; every variant names the file.
#[derive(Debug, Error)]
pub enum GsfError {
    /// The file system refused.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The bytes are not a valid GSF file.
    #[error("{path}: not a valid Gwyddion Simple Field file: {problem}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong, e.g. `XRes is missing`.
        problem: String,
    },
}

/// What is wrong with a file's bytes (the reader names the file around it).
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("{0}")]
pub struct BadGsf(pub String);

impl From<&str> for BadGsf {
    fn from(s: &str) -> Self {
        Self(s.to_string())
    }
}

impl From<String> for BadGsf {
    fn from(s: String) -> Self {
        Self(s)
    }
}

/// One channel: a `width x height` map, row-major, row 0 = scan line 0.
#[derive(Clone, Debug, PartialEq)]
pub struct GsfField {
    /// Pixels per row (`XRes`).
    pub width: usize,
    /// Rows (`YRes`).
    pub height: usize,
    /// Physical width, in `xy_units` (`XReal`).
    pub x_real: f64,
    /// Physical height, in `xy_units` (`YReal`).
    pub y_real: f64,
    /// Position of the first pixel's corner (`XOffset`).
    pub x_offset: f64,
    /// Position of the first row's corner (`YOffset`).
    pub y_offset: f64,
    /// Lateral unit, base SI without prefix (`XYUnits`, e.g. `m`).
    pub xy_units: String,
    /// Value unit, base SI without prefix (`ZUnits`, e.g. `V`).
    pub z_units: String,
    /// Channel title (`Title`).
    pub title: String,
    /// `width * height` values (stored as float32).
    pub data: Vec<f64>,
}

impl GsfField {
    /// A map in volts over a grid of `pitch_nm` pixels, the field's corner at `offset_nm` (x, y;
    /// half a pixel before the first pixel's centre).
    pub fn volts(
        title: &str,
        width: usize,
        data: Vec<f64>,
        pitch_nm: (f64, f64),
        offset_nm: (f64, f64),
    ) -> Self {
        let height = data.len().checked_div(width).unwrap_or(0);
        Self {
            width,
            height,
            x_real: width as f64 * pitch_nm.0 * 1e-9,
            y_real: height as f64 * pitch_nm.1 * 1e-9,
            x_offset: offset_nm.0 * 1e-9,
            y_offset: offset_nm.1 * 1e-9,
            xy_units: "m".into(),
            z_units: "V".into(),
            title: title.into(),
            data,
        }
    }

    /// The file's bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        assert_eq!(
            self.data.len(),
            self.width * self.height,
            "GsfField data size"
        );
        let mut out = self.header_bytes(4 * self.data.len());
        for &v in &self.data {
            out.extend_from_slice(&(v as f32).to_le_bytes());
        }
        out
    }

    /// The header and its NUL padding (`data` is not read: `width` and `height` say the
    /// size), with room reserved for `data_bytes` more: a writer that makes its rows itself
    /// appends `width * height` little-endian float32 values.
    pub fn header_bytes(&self, data_bytes: usize) -> Vec<u8> {
        let mut head = String::from(MAGIC);
        for (k, v) in [
            ("XRes", self.width.to_string()),
            ("YRes", self.height.to_string()),
            ("XReal", fmt_real(self.x_real)),
            ("YReal", fmt_real(self.y_real)),
            ("XOffset", fmt_real(self.x_offset)),
            ("YOffset", fmt_real(self.y_offset)),
            ("XYUnits", self.xy_units.clone()),
            ("ZUnits", self.z_units.clone()),
            ("Title", one_line(&self.title)),
        ] {
            head.push_str(&format!("{k} = {v}\n"));
        }
        let mut out = head.into_bytes();
        let pad = 4 - out.len() % 4; // one to four NULs
        out.resize(out.len() + pad, 0);
        out.reserve_exact(data_bytes);
        out
    }

    /// Writes the file.
    pub fn write(&self, path: &Path) -> std::io::Result<()> {
        std::fs::write(path, self.to_bytes())
    }

    /// Reads a file (any GSF writer's: header keys in any order, unknown keys ignored).
    pub fn read(path: &Path) -> Result<Self, GsfError> {
        let bytes = std::fs::read(path).map_err(|source| GsfError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::from_bytes(&bytes).map_err(|BadGsf(problem)| GsfError::Format {
            path: path.to_owned(),
            problem,
        })
    }

    /// Parses a file's bytes; the error says what is wrong.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, BadGsf> {
        if !bytes.starts_with(MAGIC.as_bytes()) {
            return Err("it does not start with the line `Gwyddion Simple Field 1.0`".into());
        }
        let nul = bytes
            .iter()
            .position(|&b| b == 0)
            .ok_or("no NUL byte ends the header")?;
        let head =
            std::str::from_utf8(&bytes[MAGIC.len()..nul]).map_err(|_| "the header is not UTF-8")?;
        let data_start = nul.div_ceil(4) * 4 + if nul % 4 == 0 { 4 } else { 0 };
        if bytes
            .get(nul..data_start.min(bytes.len()))
            .is_none_or(|p| p.iter().any(|&b| b != 0))
        {
            return Err("the header's NUL padding is broken".into());
        }
        let mut f = Self {
            width: 0,
            height: 0,
            x_real: 1.0,
            y_real: 1.0,
            x_offset: 0.0,
            y_offset: 0.0,
            xy_units: String::new(),
            z_units: String::new(),
            title: String::new(),
            data: Vec::new(),
        };
        let (mut xres, mut yres) = (None, None);
        for (n, line) in head.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let (k, v) = line
                .split_once('=')
                .ok_or_else(|| BadGsf(format!("header line {} has no `=`: {line:?}", n + 2)))?;
            let (k, v) = (k.trim(), v.trim());
            let real = |v: &str| {
                v.parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| BadGsf(format!("{k} = {v:?} is not a finite number")))
            };
            match k {
                "XRes" | "YRes" => {
                    let r =
                        v.parse::<usize>().ok().filter(|&r| r > 0).ok_or_else(|| {
                            BadGsf(format!("{k} = {v:?} is not a positive integer"))
                        })?;
                    if k == "XRes" {
                        xres = Some(r)
                    } else {
                        yres = Some(r)
                    }
                }
                "XReal" => f.x_real = real(v)?,
                "YReal" => f.y_real = real(v)?,
                "XOffset" => f.x_offset = real(v)?,
                "YOffset" => f.y_offset = real(v)?,
                "XYUnits" => f.xy_units = v.into(),
                "ZUnits" => f.z_units = v.into(),
                "Title" => f.title = v.into(),
                _ => {}
            }
        }
        f.width = xres.ok_or("XRes is missing")?;
        f.height = yres.ok_or("YRes is missing")?;
        let n = f
            .width
            .checked_mul(f.height)
            .ok_or("XRes x YRes overflows")?;
        let body = &bytes[data_start.min(bytes.len())..];
        if body.len() != 4 * n {
            return Err(BadGsf(format!(
                "XRes x YRes = {} x {} needs {} data bytes, the file has {}",
                f.width,
                f.height,
                4 * n,
                body.len()
            )));
        }
        f.data = body
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64)
            .collect();
        Ok(f)
    }
}

/// Shortest text that reads back as the same f64.
fn fmt_real(v: f64) -> String {
    format!("{v:e}")
}

/// A header value may not contain a line break.
fn one_line(s: &str) -> String {
    s.replace(['\n', '\r', '\0'], " ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_header_is_padded_to_a_multiple_of_four_with_one_to_four_nuls() {
        for title in ["", "a", "ab", "abc", "abcd"] {
            let f = GsfField::volts(title, 2, vec![1.0, 2.0, 3.0, 4.0], (0.1, 0.2), (0.0, 0.0));
            let b = f.to_bytes();
            let nul = b.iter().position(|&x| x == 0).unwrap();
            let start = b.len() - 16;
            assert_eq!(start % 4, 0, "{title:?}");
            assert!(
                (1..=4).contains(&(start - nul)),
                "{title:?}: {} NULs",
                start - nul
            );
            assert_eq!(GsfField::from_bytes(&b).unwrap(), f, "{title:?}");
        }
    }

    #[test]
    fn data_are_little_endian_float32_row_by_row() {
        let f = GsfField::volts(
            "t",
            3,
            vec![0.5, -1.25, 2.0, 8.0, 0.0, -0.0625],
            (1.0, 1.0),
            (0.0, 0.0),
        );
        let b = f.to_bytes();
        let body = &b[b.len() - 24..];
        assert_eq!(&body[..4], &0.5f32.to_le_bytes());
        assert_eq!(
            &body[12..16],
            &8.0f32.to_le_bytes(),
            "row 1 starts with the 4th value"
        );
        let text = String::from_utf8_lossy(&b[..b.len() - 24]);
        assert!(text.contains("XRes = 3\nYRes = 2\n"), "{text}");
        assert!(text.contains("XYUnits = m\nZUnits = V\n"), "{text}");
    }

    #[test]
    fn bad_files_say_what_is_wrong() {
        let good = GsfField::volts("t", 2, vec![1.0; 4], (1.0, 1.0), (0.0, 0.0)).to_bytes();
        let e = GsfField::from_bytes(b"P6\n").unwrap_err().0;
        assert!(e.contains("Gwyddion Simple Field 1.0"), "{e}");
        let e = GsfField::from_bytes(&good[..good.len() - 4]).unwrap_err().0;
        assert!(e.contains("needs 16 data bytes, the file has 12"), "{e}");
        let e = GsfField::from_bytes(b"Gwyddion Simple Field 1.0\nYRes = 1\n\0\0\0\0\0\0\0\0")
            .unwrap_err()
            .0;
        assert_eq!(e, "XRes is missing");
        let e = GsfField::from_bytes(b"Gwyddion Simple Field 1.0\nXRes = 2\n")
            .unwrap_err()
            .0;
        assert!(e.contains("no NUL"), "{e}");
        let e = GsfField::from_bytes(b"Gwyddion Simple Field 1.0\nXRes = -2\nYRes = 1\n\0\0\0\0")
            .unwrap_err()
            .0;
        assert!(e.contains("XRes = \"-2\" is not a positive integer"), "{e}");
    }
}
