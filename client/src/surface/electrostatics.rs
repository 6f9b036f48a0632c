//! Surfaces built from electrostatics (`plant-model.md`, "Test surfaces").
//!
//! Point charges and vertical dipoles sit above a grounded metal plane (z = 0), each with its image.
//! The quantum dot at height `qd_height` sees their potential `Phi_QD(r)` and the dips move as
//! `V±(r) = (alpha0 V±_0 - s Phi_QD(r)) / alpha(r)`, `alpha(r) = alpha0 (1 + s gamma topo(r))`.
//! `V±_0` is the dip position at the reference gating alpha0, so at `alpha = alpha0` this is the
//! design note's `V±_0 - Phi_QD / alpha`; where `alpha` changes (the topography term) the charging
//! levels `alpha0 V±_0` of opposite sign move the two dips in opposite directions, so the V- and
//! V+ maps differ. The single factor `s` (the tip's effective screening) is solved for so that
//! the largest change between neighbouring pixels of either map is `max_line_step_widths` dip
//! widths: then ESC alone fails at short scan times and succeeds at long ones.

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::model::{Grid, Surface, SurfaceConfig, SurfaceError, SurfaceKind, max_neighbour_step};
use crate::plant::{PlantConfig, SimRng};

/// PTCDA (C24H8O6) atom positions and point charges, shipped in the repository; where they come
/// from is in the file's header.
const PTCDA_XYZ: &str = include_str!("../../data/ptcda.xyz");
const PTCDA_SOURCE: &str = "client/data/ptcda.xyz (bundled)";

/// Coulomb's constant in V Å / e.
const COULOMB_V_A: f64 = 14.399_645;
/// One debye in e Å.
const DEBYE_E_A: f64 = 0.208_194;

/// A point charge (Å, e).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Charge {
    /// Position, Å.
    pub pos: [f64; 3],
    /// Charge, e.
    pub q: f64,
}

/// A vertical point dipole (Å, e Å).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Dipole {
    /// Position, Å.
    pub pos: [f64; 3],
    /// Dipole moment along +z, e Å.
    pub p: f64,
}

/// The sample: charges, dipoles and the atoms that make the apparent height.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Sample {
    /// Point charges.
    pub charges: Vec<Charge>,
    /// Vertical dipoles.
    pub dipoles: Vec<Dipole>,
    /// Atom positions (x, y) in Å that make the topography.
    pub atoms: Vec<[f64; 2]>,
}

impl Sample {
    /// Electrostatic potential at `r` (Å) of the sample and its images in the grounded plane, V.
    pub fn potential(&self, r: [f64; 3]) -> f64 {
        let mut phi = 0.0;
        for c in &self.charges {
            let d = dist(r, c.pos);
            let di = dist(r, [c.pos[0], c.pos[1], -c.pos[2]]);
            phi += c.q * (1.0 / d - 1.0 / di);
        }
        for p in &self.dipoles {
            // The image of a vertical dipole above a grounded plane points the same way.
            let d = dist(r, p.pos);
            let di = dist(r, [p.pos[0], p.pos[1], -p.pos[2]]);
            phi += p.p * ((r[2] - p.pos[2]) / (d * d * d) + (r[2] + p.pos[2]) / (di * di * di));
        }
        COULOMB_V_A * phi
    }

    /// Un-normalised apparent height at (x, y) Å: a Gaussian per atom.
    pub fn topography(&self, x: f64, y: f64, sigma: f64) -> f64 {
        let s2 = 2.0 * sigma * sigma;
        self.atoms
            .iter()
            .map(|a| (-((x - a[0]).powi(2) + (y - a[1]).powi(2)) / s2).exp())
            .sum()
    }
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    // The QD is always above every charge; the floor only guards a degenerate config.
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2))
        .sqrt()
        .max(1e-3)
}

/// A molecule read from an `.xyz`-like file: atoms relative to their centroid (Å), charges in e.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Molecule {
    /// (x, y, z, q) per atom, centred on the centroid.
    pub atoms: Vec<[f64; 4]>,
}

impl Molecule {
    /// Reads a `Z x y z q` file (`#` starts a comment).
    pub fn read(path: &Path) -> Result<Self, SurfaceError> {
        let text = std::fs::read_to_string(path).map_err(|source| SurfaceError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// The PTCDA molecule shipped with the client (`client/data/ptcda.xyz`, compiled in), so a
    /// scan needs no file beside the binary or the repository.
    pub fn ptcda() -> Self {
        Self::parse(PTCDA_XYZ, Path::new(PTCDA_SOURCE))
            .expect("the bundled client/data/ptcda.xyz parses (tested)")
    }

    /// Parses `Z x y z q` lines; `path` only names the source in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, SurfaceError> {
        let mut atoms = Vec::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let f: Vec<f64> = line
                .split_whitespace()
                .map(str::parse)
                .collect::<Result<_, _>>()
                .map_err(|_| SurfaceError::Parse {
                    path: path.to_owned(),
                    line: n + 1,
                })?;
            if f.len() < 5 || f.iter().any(|v| !v.is_finite()) {
                return Err(SurfaceError::Parse {
                    path: path.to_owned(),
                    line: n + 1,
                });
            }
            atoms.push([f[1], f[2], f[3], f[4]]);
        }
        if atoms.is_empty() {
            return Err(SurfaceError::Parse {
                path: path.to_owned(),
                line: 1,
            });
        }
        let n = atoms.len() as f64;
        let mut c = [0.0; 3];
        for a in &atoms {
            for k in 0..3 {
                c[k] += a[k] / n;
            }
        }
        for a in &mut atoms {
            for k in 0..3 {
                a[k] -= c[k];
            }
        }
        Ok(Self { atoms })
    }

    /// Places a copy rotated by `angle` (rad) about z with its centroid at (x, y, z) Å.
    pub fn place(&self, sample: &mut Sample, x: f64, y: f64, z: f64, angle: f64) {
        let (s, c) = angle.sin_cos();
        for a in &self.atoms {
            let px = x + c * a[0] - s * a[1];
            let py = y + s * a[0] + c * a[1];
            // The molecule lies flat: its small out-of-plane spread is kept.
            let pz = z + a[2];
            if a[3] != 0.0 {
                sample.charges.push(Charge {
                    pos: [px, py, pz],
                    q: a[3],
                });
            }
            sample.atoms.push([px, py]);
        }
    }
}

/// Builds the electrostatic surface `cfg.kind` with the spectrum of `plant`.
pub(super) fn build(cfg: &SurfaceConfig, plant: &PlantConfig) -> Result<Surface, SurfaceError> {
    let (def_px, def_pitch) = match cfg.kind {
        SurfaceKind::R1 => (63, 0.05),
        SurfaceKind::R2 => (200, 0.05),
        SurfaceKind::Random => (24, 0.1),
    };
    let w = cfg.pixels_x.unwrap_or(def_px);
    let h = cfg.pixels_y.unwrap_or(w);
    let pitch = cfg.pitch_nm.unwrap_or(def_pitch);
    if w < 2 || h < 2 {
        return Err(SurfaceError::Config("need at least 2 x 2 pixels".into()));
    }
    if !(pitch > 0.0 && pitch.is_finite()) {
        return Err(SurfaceError::Config("pitch_nm must be > 0".into()));
    }
    if !(cfg.alpha0 > 0.0 && cfg.max_line_step_widths > 0.0) {
        return Err(SurfaceError::Config(
            "alpha0 and max_line_step_widths must be > 0".into(),
        ));
    }
    if cfg.qd_height_a <= cfg.molecule_height_a + 1.0 {
        return Err(SurfaceError::Config(
            "the quantum dot must be at least 1 Å above the molecules".into(),
        ));
    }
    let grid = Grid {
        width: w,
        height: h,
        pitch_x_nm: pitch,
        pitch_y_nm: pitch,
        origin_x_nm: 0.0,
        origin_y_nm: 0.0,
    };
    let (wx, wy) = ((w - 1) as f64 * pitch * 10.0, (h - 1) as f64 * pitch * 10.0);
    let mut rng = SimRng::seed_from_u64(cfg.seed);
    let mut sample = Sample::default();
    let zm = cfg.molecule_height_a;
    let name = match cfg.kind {
        SurfaceKind::R1 => {
            let m = load_ptcda(cfg)?;
            // Long axis along the image diagonal-ish, as in the paper's Fig. 1.
            m.place(&mut sample, wx / 2.0, wy / 2.0, zm, 0.35);
            "r1".to_string()
        }
        SurfaceKind::R2 => {
            let m = load_ptcda(cfg)?;
            // Herringbone island (PTCDA/Ag(111)-like rectangular cell, two molecules at +-45°).
            let (a, b) = (12.6, 19.2);
            let (x0, y0) = (0.18 * wx, 0.2 * wy);
            for i in 0..3 {
                for j in 0..2 {
                    let (x, y) = (x0 + i as f64 * a, y0 + j as f64 * b);
                    m.place(&mut sample, x, y, zm, 0.785);
                    m.place(&mut sample, x + a / 2.0, y + b / 2.0, zm, -0.785);
                }
            }
            m.place(&mut sample, 0.78 * wx, 0.28 * wy, zm, 0.5);
            m.place(&mut sample, 0.72 * wx, 0.78 * wy, zm, -1.1);
            for &(fx, fy) in &[(0.12, 0.8), (0.45, 0.88), (0.9, 0.55), (0.55, 0.12)] {
                let (lo, hi) = cfg.adatom_dipole_debye;
                let p = rng.random_range(lo.min(hi)..=hi.max(lo)) * DEBYE_E_A;
                sample.dipoles.push(Dipole {
                    pos: [fx * wx, fy * wy, 1.5],
                    p,
                });
                sample.atoms.push([fx * wx, fy * wy]);
            }
            "r2".to_string()
        }
        SurfaceKind::Random => {
            for _ in 0..cfg.random_charges {
                let q = rng.random_range(0.1..0.3) * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                let pos = [
                    rng.random_range(0.0..wx),
                    rng.random_range(0.0..wy),
                    rng.random_range(zm - 0.5..zm + 0.5),
                ];
                sample.charges.push(Charge { pos, q });
                sample.atoms.push([pos[0], pos[1]]);
            }
            let (lo, hi) = cfg.adatom_dipole_debye;
            for _ in 0..2 {
                let p = rng.random_range(lo.min(hi)..=hi.max(lo)) * DEBYE_E_A;
                let pos = [rng.random_range(0.0..wx), rng.random_range(0.0..wy), 1.5];
                sample.dipoles.push(Dipole { pos, p });
                sample.atoms.push([pos[0], pos[1]]);
            }
            format!("random-{}", cfg.seed)
        }
    };
    let n = w * h;
    let mut phi = vec![0.0; n];
    let mut topo = vec![0.0; n];
    for line in 0..h {
        for i in 0..w {
            let (x, y) = grid.position(i, line);
            let r = [x * 10.0, y * 10.0, cfg.qd_height_a];
            phi[line * w + i] = sample.potential(r);
            topo[line * w + i] = sample.topography(r[0], r[1], cfg.topo_sigma_a);
        }
    }
    let tmax = topo.iter().cloned().fold(0.0, f64::max);
    if tmax > 0.0 {
        topo.iter_mut().for_each(|t| *t /= tmax);
    }
    // Remove the mean potential so the map sits around V±_0.
    let pm = phi.iter().sum::<f64>() / n as f64;
    phi.iter_mut().for_each(|p| *p -= pm);

    let maps = |s: f64| -> (Vec<f64>, Vec<f64>) {
        let mut cm = vec![0.0; n];
        let mut cp = vec![0.0; n];
        for k in 0..n {
            let alpha = cfg.alpha0 * (1.0 + s * cfg.topo_gamma * topo[k]);
            cm[k] = (cfg.alpha0 * cfg.v_minus0 - s * phi[k]) / alpha;
            cp[k] = (cfg.alpha0 * cfg.v_plus0 - s * phi[k]) / alpha;
        }
        (cm, cp)
    };
    let target = cfg.max_line_step_widths * plant.dip_width_v;
    let step_of = |s: f64| {
        let (cm, cp) = maps(s);
        max_neighbour_step(&cm, w, h).max(max_neighbour_step(&cp, w, h))
    };
    // Bisection in log s: the largest step grows monotonically with s at these amplitudes.
    let (mut lo, mut hi) = (1e-8_f64, 1e3_f64);
    if step_of(hi) < target {
        return Err(SurfaceError::Config(
            "the surface is too flat to reach max_line_step_widths".into(),
        ));
    }
    for _ in 0..100 {
        let mid = (lo * hi).sqrt();
        if step_of(mid) < target {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi / lo < 1.0 + 1e-12 {
            break;
        }
    }
    let scale = (lo * hi).sqrt();
    let (centre_minus, centre_plus) = maps(scale);
    if centre_minus.iter().any(|&v| !(v < 0.0)) || centre_plus.iter().any(|&v| !(v > 0.0)) {
        return Err(SurfaceError::Config(
            "a dip crossed zero bias: reduce max_line_step_widths or topo_gamma".into(),
        ));
    }
    Ok(Surface::from_centres(
        name,
        grid,
        cfg.clone(),
        scale,
        (centre_minus, centre_plus),
        plant,
    ))
}

/// The molecule of R1/R2: `ptcda_path`, else `SQDM_PTCDA`, else the bundled geometry.
fn load_ptcda(cfg: &SurfaceConfig) -> Result<Molecule, SurfaceError> {
    match cfg
        .ptcda_path
        .clone()
        .or_else(|| std::env::var_os("SQDM_PTCDA").map(PathBuf::from))
    {
        Some(path) => Molecule::read(&path),
        None => Ok(Molecule::ptcda()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bundled_ptcda_is_the_neutral_38_atom_molecule() {
        let m = Molecule::ptcda();
        assert_eq!(m.atoms.len(), 38, "C24H8O6");
        let q: f64 = m.atoms.iter().map(|a| a[3]).sum();
        assert!(q.abs() < 1e-9, "net charge {q}");
        // Centred on its centroid, and flat (a planar molecule).
        for k in 0..3 {
            let c: f64 = m.atoms.iter().map(|a| a[k]).sum::<f64>() / 38.0;
            assert!(c.abs() < 1e-9, "centroid axis {k}: {c}");
        }
        assert!(m.atoms.iter().all(|a| a[2].abs() < 0.25), "not flat");
    }

    #[test]
    fn a_bad_geometry_file_names_its_line() {
        let e = Molecule::parse("1 0 0 0 0.1\n6 0 0 x 0\n", Path::new("m.xyz")).unwrap_err();
        assert_eq!(e.to_string(), "m.xyz:2: expected `Z x y z q`");
    }

    #[test]
    fn image_charge_grounds_the_plane() {
        let s = Sample {
            charges: vec![Charge {
                pos: [0.0, 0.0, 3.0],
                q: 1.0,
            }],
            dipoles: vec![Dipole {
                pos: [2.0, 0.0, 1.5],
                p: 0.2,
            }],
            atoms: vec![],
        };
        assert!(s.potential([1.0, 2.0, 0.0]).abs() < 1e-12);
        assert!(s.potential([0.0, 0.0, 10.0]) > 0.0);
    }
}
