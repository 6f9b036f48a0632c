//! Surfaces given as files: replay a measured (or otherwise made) image through the controller.
//!
//! A map is a V+ or V- image (the dip positions, V) or a map of the potential at the quantum dot
//! `Phi_QD` (V), in a Gwyddion Simple Field file (`.gsf`), a NumPy array (`.npy`, 2-D float32 or
//! float64) or CSV (one line of the image a row, comma or whitespace separated, `#` comments).
//! Row 0 is scan line 0. What follows from the maps given, with `alpha0`, `V±_0` of the surface
//! config (the design note's `V± = V±_0 - Phi_QD / alpha0`, no topography term):
//! - a potential map: both dips, `V± = V±_0 - Phi / alpha0`;
//! - one dip's map: the other dip moves with it, `V∓ = V± - (V±_0 - V∓_0)` (the same potential,
//!   no topography);
//! - both dips' maps: taken as they are.
//!
//! The maps are the dip centres of the simulated spectrum; the reference image is then the
//! spectrum's argmin, as for the built surfaces (a fraction of a mV off the centre).

use std::path::{Path, PathBuf};

use sqdm_learner::gsf::GsfField;

use super::maps::{BadMap, MapKind, SurfaceFileError};
use super::model::{Grid, Surface, SurfaceConfig};
use crate::plant::PlantConfig;

/// A map as read, before it becomes dips.
#[derive(Debug)]
struct RawMap {
    width: usize,
    height: usize,
    values: Vec<f64>,
    /// Pixel pitch (x, y) the file states, nm.
    pitch_nm: Option<(f64, f64)>,
}

/// Builds the surface of `cfg.maps` (non-empty) with the spectrum of `plant`.
pub fn load(cfg: &SurfaceConfig, plant: &PlantConfig) -> Result<Surface, SurfaceFileError> {
    let mut plus = None;
    let mut minus = None;
    let mut potential = None;
    let mut first: Option<(PathBuf, RawMap)> = None;
    for m in &cfg.maps {
        let raw = read_map(&m.path)?;
        if let Some((p0, r0)) = &first
            && (raw.width, raw.height) != (r0.width, r0.height)
        {
            return Err(SurfaceFileError::Config(format!(
                "{} is {} x {} but {} is {} x {}",
                m.path.display(),
                raw.width,
                raw.height,
                p0.display(),
                r0.width,
                r0.height
            )));
        }
        let slot = match m.kind {
            MapKind::Plus => &mut plus,
            MapKind::Minus => &mut minus,
            MapKind::Potential => &mut potential,
        };
        if slot.replace(raw.values.clone()).is_some() {
            return Err(SurfaceFileError::Config(format!(
                "two {:?} maps given",
                m.kind
            )));
        }
        if first.is_none() {
            first = Some((m.path.clone(), raw));
        }
    }
    let Some((path0, raw0)) = first else {
        return Err(SurfaceFileError::Config("no map file given".into()));
    };
    let (w, h) = (raw0.width, raw0.height);
    let a0 = cfg.alpha0;
    if !(a0 > 0.0 && a0.is_finite()) {
        return Err(SurfaceFileError::Config("alpha0 must be > 0".into()));
    }
    let (centre_minus, centre_plus) = match (minus, plus, potential) {
        (None, None, Some(phi)) => (
            phi.iter().map(|p| cfg.v_minus0 - p / a0).collect(),
            phi.iter().map(|p| cfg.v_plus0 - p / a0).collect(),
        ),
        (_, _, Some(_)) => {
            return Err(SurfaceFileError::Config(
                "a potential map gives both dips: give it alone, or dip maps without it".into(),
            ));
        }
        (Some(m), Some(p), None) => (m, p),
        (Some(m), None, None) => {
            let shift = cfg.v_plus0 - cfg.v_minus0;
            let p = m.iter().map(|v| v + shift).collect();
            (m, p)
        }
        (None, Some(p), None) => {
            let shift = cfg.v_plus0 - cfg.v_minus0;
            (p.iter().map(|v| v - shift).collect(), p)
        }
        (None, None, None) => unreachable!("at least one map was read"),
    };
    let bad_sign = |v: &[f64], neg: bool| {
        v.iter()
            .position(|&x| if neg { !(x < 0.0) } else { !(x > 0.0) })
    };
    if let Some(k) = bad_sign(&centre_minus, true) {
        return Err(SurfaceFileError::Config(format!(
            "V- must be < 0 V at every pixel; pixel {} of line {} is {} V (is the map in volts?)",
            k % w,
            k / w,
            centre_minus[k]
        )));
    }
    if let Some(k) = bad_sign(&centre_plus, false) {
        return Err(SurfaceFileError::Config(format!(
            "V+ must be > 0 V at every pixel; pixel {} of line {} is {} V (is the map in volts?)",
            k % w,
            k / w,
            centre_plus[k]
        )));
    }
    let (px, py) = match (cfg.pitch_nm, raw0.pitch_nm) {
        (Some(p), _) => (p, p),
        (None, Some(p)) => p,
        (None, None) => {
            return Err(SurfaceFileError::Invalid {
                path: path0,
                problem: "the file gives no pixel pitch: pass --pitch-nm".into(),
            });
        }
    };
    if !(px > 0.0 && py > 0.0 && px.is_finite() && py.is_finite()) {
        return Err(SurfaceFileError::Config(format!(
            "the pixel pitch must be > 0 nm, got {px} x {py}"
        )));
    }
    let name = path0
        .file_stem()
        .map_or_else(|| "file".to_string(), |s| s.to_string_lossy().into_owned());
    Ok(Surface::from_centres(
        name,
        Grid {
            width: w,
            height: h,
            pitch_x_nm: px,
            pitch_y_nm: py,
            origin_x_nm: 0.0,
            origin_y_nm: 0.0,
        },
        cfg.clone(),
        1.0,
        (centre_minus, centre_plus),
        plant,
    ))
}

fn read_map(path: &Path) -> Result<RawMap, SurfaceFileError> {
    let invalid = |problem: String| SurfaceFileError::Invalid {
        path: path.to_owned(),
        problem,
    };
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase());
    let raw = match ext.as_deref() {
        Some("gsf") => {
            let f = GsfField::read(path)?;
            let scale = match f.z_units.as_str() {
                "V" | "" => 1.0,
                "mV" => 1e-3,
                u => return Err(invalid(format!("ZUnits = {u:?}: expected V or mV"))),
            };
            let to_nm = match f.xy_units.as_str() {
                "m" => Some(1e9),
                "nm" => Some(1.0),
                "" => None,
                u => return Err(invalid(format!("XYUnits = {u:?}: expected m or nm"))),
            };
            RawMap {
                width: f.width,
                height: f.height,
                values: f.data.iter().map(|v| v * scale).collect(),
                pitch_nm: to_nm.map(|k| {
                    (
                        k * f.x_real / f.width as f64,
                        k * f.y_real / f.height as f64,
                    )
                }),
            }
        }
        Some("npy") => {
            let bytes = std::fs::read(path).map_err(|source| SurfaceFileError::Io {
                path: path.to_owned(),
                source,
            })?;
            let (width, height, values) = parse_npy(&bytes).map_err(|BadMap(p)| invalid(p))?;
            RawMap {
                width,
                height,
                values,
                pitch_nm: None,
            }
        }
        Some("csv") | Some("txt") => {
            let text = std::fs::read_to_string(path).map_err(|source| SurfaceFileError::Io {
                path: path.to_owned(),
                source,
            })?;
            let (width, height, values) = parse_csv(&text).map_err(|BadMap(p)| invalid(p))?;
            RawMap {
                width,
                height,
                values,
                pitch_nm: None,
            }
        }
        _ => {
            return Err(invalid(
                "unknown format: expected a .gsf, .npy or .csv file".into(),
            ));
        }
    };
    if raw.width < 2 || raw.height < 2 {
        return Err(invalid(format!(
            "{} x {} pixels: need at least 2 x 2",
            raw.width, raw.height
        )));
    }
    if let Some(k) = raw.values.iter().position(|v| !v.is_finite()) {
        return Err(invalid(format!(
            "pixel {} of line {} is not finite",
            k % raw.width,
            k / raw.width
        )));
    }
    Ok(raw)
}

/// A 2-D little-endian float32/float64 `.npy` array (format versions 1-3), row-major or not.
fn parse_npy(b: &[u8]) -> Result<(usize, usize, Vec<f64>), BadMap> {
    if !b.starts_with(b"\x93NUMPY") || b.len() < 10 {
        return Err("not a NumPy .npy file".into());
    }
    let (hlen, start) = match b[6] {
        1 => (u16::from_le_bytes([b[8], b[9]]) as usize, 10),
        2 | 3 if b.len() >= 12 => (u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, 12),
        v => return Err(BadMap(format!(".npy format version {v} is not supported"))),
    };
    let header = b
        .get(start..start + hlen)
        .and_then(|h| std::str::from_utf8(h).ok())
        .ok_or(".npy header is truncated")?;
    let field = |key: &str| -> Result<&str, BadMap> {
        let i = header
            .find(&format!("'{key}'"))
            .ok_or_else(|| BadMap(format!(".npy header has no '{key}'")))?;
        Ok(header[i + key.len() + 2..].trim_start_matches([':', ' ']))
    };
    let descr = field("descr")?;
    let size = if descr.starts_with("'<f8'") {
        8
    } else if descr.starts_with("'<f4'") {
        4
    } else {
        return Err(BadMap(format!(
            "dtype {}: expected little-endian float64 or float32",
            descr.split(',').next().unwrap_or(descr)
        )));
    };
    let fortran = field("fortran_order")?.starts_with("True");
    let shape = field("shape")?;
    let dims: Vec<usize> = shape
        .trim_start_matches('(')
        .split(')')
        .next()
        .unwrap_or("")
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse()
                .map_err(|_| BadMap(format!("shape {shape:?} is not numbers")))
        })
        .collect::<Result<_, _>>()?;
    let [h, w] = dims[..] else {
        return Err(BadMap(format!(
            "a {}-D array: expected 2-D (lines, pixels)",
            dims.len()
        )));
    };
    let data = &b[start + hlen..];
    if data.len() != w * h * size {
        return Err(BadMap(format!(
            "{h} x {w} {}-byte values need {} bytes, the file has {}",
            size,
            w * h * size,
            data.len()
        )));
    }
    let flat: Vec<f64> = if size == 8 {
        data.chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect()
    } else {
        data.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")) as f64)
            .collect()
    };
    let values = if fortran {
        (0..h * w).map(|k| flat[(k % w) * h + k / w]).collect()
    } else {
        flat
    };
    Ok((w, h, values))
}

/// Rows of numbers: one image line a row, comma or whitespace separated, `#` comments.
fn parse_csv(text: &str) -> Result<(usize, usize, Vec<f64>), BadMap> {
    let mut values = Vec::new();
    let mut width = None;
    let mut height = 0;
    for (n, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let row: Vec<f64> = line
            .split(|c: char| c == ',' || c == ';' || c.is_whitespace())
            .filter(|s| !s.is_empty())
            .map(|s| {
                s.parse()
                    .map_err(|_| BadMap(format!("line {}: {s:?} is not a number", n + 1)))
            })
            .collect::<Result<_, _>>()?;
        match width {
            None => width = Some(row.len()),
            Some(w) if w != row.len() => {
                return Err(BadMap(format!(
                    "line {} has {} values, the first row has {w}",
                    n + 1,
                    row.len()
                )));
            }
            _ => {}
        }
        values.extend(row);
        height += 1;
    }
    let w = width.ok_or("no numbers in the file")?;
    Ok((w, height, values))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::surface::MapFile;

    fn npy(shape: (usize, usize), fortran: bool, data: &[f64]) -> Vec<u8> {
        let mut h = format!(
            "{{'descr': '<f8', 'fortran_order': {}, 'shape': ({}, {}), }}",
            if fortran { "True" } else { "False" },
            shape.0,
            shape.1
        );
        while (10 + h.len() + 1) % 64 != 0 {
            h.push(' ');
        }
        h.push('\n');
        let mut b = b"\x93NUMPY\x01\x00".to_vec();
        b.extend_from_slice(&(h.len() as u16).to_le_bytes());
        b.extend_from_slice(h.as_bytes());
        for v in data {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b
    }

    #[test]
    fn npy_arrays_read_row_major_whatever_their_order() {
        // 2 lines x 3 pixels: [[1, 2, 3], [4, 5, 6]].
        let c = parse_npy(&npy((2, 3), false, &[1., 2., 3., 4., 5., 6.])).unwrap();
        assert_eq!(c, (3, 2, vec![1., 2., 3., 4., 5., 6.]));
        let f = parse_npy(&npy((2, 3), true, &[1., 4., 2., 5., 3., 6.])).unwrap();
        assert_eq!(f, c);
        let e = parse_npy(&npy((2, 3), false, &[1., 2.])).unwrap_err().0;
        assert!(e.contains("need 48 bytes, the file has 16"), "{e}");
    }

    #[test]
    fn csv_rows_must_be_alike() {
        let (w, h, v) = parse_csv("# V+ map\n1.5, 1.6,1.7\n1.5 1.6 1.8\n").unwrap();
        assert_eq!((w, h, v[5]), (3, 2, 1.8));
        let e = parse_csv("1,2,3\n1,2\n").unwrap_err().0;
        assert_eq!(e, "line 2 has 2 values, the first row has 3");
        let e = parse_csv("1,x\n").unwrap_err().0;
        assert_eq!(e, "line 1: \"x\" is not a number");
    }

    #[test]
    fn map_file_arguments_name_their_kind() {
        let m: MapFile = "minus=a.gsf".parse().unwrap();
        assert_eq!((m.kind, m.path), (MapKind::Minus, PathBuf::from("a.gsf")));
        let m: MapFile = "data/scan.npy".parse().unwrap();
        assert_eq!(m.kind, MapKind::Plus);
        assert!(
            "vplus=a.gsf"
                .parse::<MapFile>()
                .unwrap_err()
                .0
                .contains("plus=PATH")
        );
    }

    #[test]
    fn a_gsf_dip_map_becomes_a_surface_with_its_pitch_and_both_dips() {
        let dir = std::env::temp_dir().join(format!("sqdm-surface-file-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("vplus.gsf");
        let map: Vec<f64> = (0..12).map(|k| 1.5 + 0.001 * k as f64).collect();
        GsfField::volts("V+", 4, map.clone(), (0.05, 0.1), (0.0, 0.0))
            .write(&path)
            .unwrap();
        let cfg = SurfaceConfig {
            maps: vec![MapFile {
                kind: MapKind::Plus,
                path: path.clone(),
            }],
            ..Default::default()
        };
        let s = load(&cfg, &PlantConfig::default()).unwrap();
        assert_eq!((s.grid.width, s.grid.height), (4, 3));
        assert!(
            (s.grid.pitch_x_nm - 0.05).abs() < 1e-12 && (s.grid.pitch_y_nm - 0.1).abs() < 1e-12
        );
        for (k, &v) in map.iter().enumerate() {
            assert!((s.centre_plus[k] - v).abs() < 1e-6, "float32 storage");
            assert!((s.centre_plus[k] - s.centre_minus[k] - 2.5).abs() < 1e-6);
            assert!((s.reference_plus[k] - s.centre_plus[k]).abs() < 1e-3);
        }
        assert_eq!(s.name, "vplus");
        // A map in mV without saying so is caught by the sign check (V- would be positive).
        GsfField::volts(
            "V+ in mV",
            4,
            map.iter().map(|v| v * 1e3).collect(),
            (0.05, 0.1),
            (0.0, 0.0),
        )
        .write(&path)
        .unwrap();
        let e = load(&cfg, &PlantConfig::default()).unwrap_err().to_string();
        assert!(
            e.contains("V- must be < 0 V") && e.contains("in volts"),
            "{e}"
        );
        let missing = SurfaceConfig {
            maps: vec!["potential=/nonexistent/phi.csv".parse().unwrap()],
            ..Default::default()
        };
        let e = load(&missing, &PlantConfig::default())
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("surface file /nonexistent/phi.csv:"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
