//! Test surfaces built from electrostatics (`plant-model.md`, "Test surfaces").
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
use thiserror::Error;

use crate::plant::{Dip, PlantConfig, SimRng};

/// PTCDA (C24H8O6) atom positions and point charges, shipped in the repository; where they come
/// from is in the file's header.
const PTCDA_XYZ: &str = include_str!("../data/ptcda.xyz");
const PTCDA_SOURCE: &str = "client/data/ptcda.xyz (bundled)";

/// Coulomb's constant in V Å / e.
const COULOMB_V_A: f64 = 14.399_645;
/// One debye in e Å.
const DEBYE_E_A: f64 = 0.208_194;

/// Errors building a surface.
#[derive(Debug, Error)]
pub enum SurfaceError {
    /// The molecule geometry file could not be read.
    #[error(
        "cannot read the PTCDA geometry {path}: {source} (pass --ptcda PATH or set SQDM_PTCDA)"
    )]
    Io {
        /// The path tried.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A line of the geometry file is malformed.
    #[error("{path}:{line}: expected `Z x y z q`")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
    },
    /// A config value is out of range.
    #[error("invalid surface config: {0}")]
    Config(String),
    /// A surface given as files could not be built.
    #[error(transparent)]
    File(#[from] crate::surface_file::SurfaceFileError),
}

/// Which surface.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
#[value(rename_all = "kebab-case")]
pub enum SurfaceKind {
    /// One PTCDA molecule, 63 x 63 (the paper's R1).
    #[default]
    R1,
    /// Several molecules (a herringbone island and loose ones) and adatoms, 200 x 200 (R2).
    R2,
    /// A seeded random set of point charges and dipoles, for tests.
    Random,
}

/// Surface parameters; every number of the design note is here with its default.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SurfaceConfig {
    /// Which surface.
    pub kind: SurfaceKind,
    /// Pixels per line; absent = 63 (R1), 200 (R2), 24 (random).
    pub pixels_x: Option<usize>,
    /// Lines; absent = as `pixels_x`.
    pub pixels_y: Option<usize>,
    /// Pixel pitch (both axes), nm; absent = 0.05 (R1, R2) or 0.1 (random).
    pub pitch_nm: Option<f64>,
    /// Height of the quantum dot above the metal, Å.
    pub qd_height_a: f64,
    /// Height of the molecules' plane above the metal, Å.
    pub molecule_height_a: f64,
    /// Gating efficiency alpha0.
    pub alpha0: f64,
    /// Dip positions far from any charge, V.
    pub v_minus0: f64,
    /// Dip positions far from any charge, V.
    pub v_plus0: f64,
    /// Relative change of alpha over the molecule's apparent height (before the scale s).
    pub topo_gamma: f64,
    /// Width of each atom's contribution to the apparent height, Å.
    pub topo_sigma_a: f64,
    /// The largest change between neighbouring pixels of either map, in dip widths. The design
    /// note asks this of line-to-line changes; the tip dwells on each pixel, so a step along the
    /// line is as hard for the ESC as one across lines, and both are bounded (the line-to-line
    /// maximum then lands at or a little below this).
    pub max_line_step_widths: f64,
    /// Adatom dipoles are drawn in this range, debye.
    pub adatom_dipole_debye: (f64, f64),
    /// Seeds the random surface and R2's adatom dipoles.
    pub seed: u64,
    /// Number of point charges of the random surface.
    pub random_charges: usize,
    /// Geometry of PTCDA (`Z x y z q` in Å and e); absent = the bundled one.
    pub ptcda_path: Option<PathBuf>,
    /// Maps read from files (`surface_file`); when given they are the surface and `kind` is not
    /// used. `pitch_nm` then overrides the files' pitch.
    pub maps: Vec<crate::surface_file::MapFile>,
}

impl Default for SurfaceConfig {
    fn default() -> Self {
        Self {
            kind: SurfaceKind::R1,
            pixels_x: None,
            pixels_y: None,
            pitch_nm: None,
            qd_height_a: 10.0,
            molecule_height_a: 2.9,
            alpha0: 0.2,
            v_minus0: -1.0,
            v_plus0: 1.5,
            topo_gamma: 0.1,
            topo_sigma_a: 3.0,
            max_line_step_widths: 2.0,
            adatom_dipole_debye: (0.5, 1.0),
            seed: 1,
            random_charges: 6,
            ptcda_path: None,
            maps: Vec::new(),
        }
    }
}

/// The raster (same convention as the proto's `GridGeometry`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Grid {
    /// Pixels per line.
    pub width: usize,
    /// Lines.
    pub height: usize,
    /// Pixel pitch along x, nm.
    pub pitch_x_nm: f64,
    /// Line pitch along y, nm.
    pub pitch_y_nm: f64,
    /// Position of pixel 0 of line 0, nm.
    pub origin_x_nm: f64,
    /// Position of pixel 0 of line 0, nm.
    pub origin_y_nm: f64,
}

impl Grid {
    /// Position of pixel `(i, line)`, nm.
    pub fn position(&self, i: usize, line: usize) -> (f64, f64) {
        (
            self.origin_x_nm + i as f64 * self.pitch_x_nm,
            self.origin_y_nm + line as f64 * self.pitch_y_nm,
        )
    }
}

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

/// A built surface: the dip centres and the reference (the spectrum's argmin) per pixel.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Surface {
    /// A name for reports ("r1", "r2", "random-7").
    pub name: String,
    /// The raster.
    pub grid: Grid,
    /// The config it was built from.
    pub config: SurfaceConfig,
    /// The solved potential scale s.
    pub scale: f64,
    /// Dip centres of V-, row-major (line * width + pixel), V.
    pub centre_minus: Vec<f64>,
    /// Dip centres of V+, V.
    pub centre_plus: Vec<f64>,
    /// Reference V-(r): argmin of df over Vb < 0, V.
    pub reference_minus: Vec<f64>,
    /// Reference V+(r), V.
    pub reference_plus: Vec<f64>,
}

impl Surface {
    /// Builds the surface `cfg` describes with the spectrum of `plant`.
    pub fn build(cfg: &SurfaceConfig, plant: &PlantConfig) -> Result<Self, SurfaceError> {
        if !cfg.maps.is_empty() {
            return Ok(crate::surface_file::load(cfg, plant)?);
        }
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
                    let q =
                        rng.random_range(0.1..0.3) * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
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
        Ok(Self::from_centres(
            name,
            grid,
            cfg.clone(),
            scale,
            (centre_minus, centre_plus),
            plant,
        ))
    }

    /// A surface with these dip centres (V-, V+ row-major); its reference is the spectrum's
    /// argmin at each pixel.
    pub fn from_centres(
        name: String,
        grid: Grid,
        config: SurfaceConfig,
        scale: f64,
        (centre_minus, centre_plus): (Vec<f64>, Vec<f64>),
        plant: &PlantConfig,
    ) -> Self {
        let reference = |dip| {
            centre_minus
                .iter()
                .zip(&centre_plus)
                .map(|(&m, &p)| plant.true_minimum(dip, m, p))
                .collect()
        };
        Self {
            name,
            grid,
            reference_minus: reference(Dip::Minus),
            reference_plus: reference(Dip::Plus),
            config,
            scale,
            centre_minus,
            centre_plus,
        }
    }

    /// The reference map of `dip`.
    pub fn reference(&self, dip: Dip) -> &[f64] {
        match dip {
            Dip::Minus => &self.reference_minus,
            Dip::Plus => &self.reference_plus,
        }
    }

    /// Largest |V(x, y+1) - V(x, y)| of `dip`'s reference, V.
    pub fn max_line_step(&self, dip: Dip) -> f64 {
        max_line_step(self.reference(dip), self.grid.width, self.grid.height)
    }

    /// Lines `first .. first + count` as a surface of their own (named `r2-lines20-79`): a band
    /// of the same image, to bound the cost of learner scans on large surfaces.
    pub fn band(&self, first: usize, count: usize) -> Result<Surface, SurfaceError> {
        let (w, h) = (self.grid.width, self.grid.height);
        if count < 2 || first + count > h {
            return Err(SurfaceError::Config(format!(
                "band {first}+{count} does not fit in {h} lines"
            )));
        }
        let cut = |v: &[f64]| v[first * w..(first + count) * w].to_vec();
        let mut grid = self.grid;
        grid.height = count;
        grid.origin_y_nm += first as f64 * grid.pitch_y_nm;
        Ok(Surface {
            name: format!("{}-lines{first}-{}", self.name, first + count - 1),
            grid,
            config: self.config.clone(),
            scale: self.scale,
            centre_minus: cut(&self.centre_minus),
            centre_plus: cut(&self.centre_plus),
            reference_minus: cut(&self.reference_minus),
            reference_plus: cut(&self.reference_plus),
        })
    }

    /// Writes the surface as JSON.
    pub fn save_json(&self, path: &Path) -> std::io::Result<()> {
        let f = std::io::BufWriter::new(std::fs::File::create(path)?);
        serde_json::to_writer(f, self).map_err(std::io::Error::other)
    }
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

/// Largest change between neighbouring pixels, along or across lines, of a row-major map.
pub fn max_neighbour_step(map: &[f64], w: usize, h: usize) -> f64 {
    let mut m = max_line_step(map, w, h);
    for line in 0..h {
        for i in 1..w {
            m = m.max((map[line * w + i] - map[line * w + i - 1]).abs());
        }
    }
    m
}

/// Largest |V(x, y+1) - V(x, y)| of a row-major map.
pub fn max_line_step(map: &[f64], w: usize, h: usize) -> f64 {
    let mut m = 0.0_f64;
    for line in 1..h {
        for i in 0..w {
            m = m.max((map[line * w + i] - map[(line - 1) * w + i]).abs());
        }
    }
    m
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

    #[test]
    fn random_surface_is_scaled_and_dips_differ() {
        let plant = PlantConfig::default();
        let cfg = SurfaceConfig {
            kind: SurfaceKind::Random,
            seed: 3,
            ..Default::default()
        };
        let s = Surface::build(&cfg, &plant).unwrap();
        let step = (max_neighbour_step(&s.centre_minus, 24, 24)).max(max_neighbour_step(
            &s.centre_plus,
            24,
            24,
        ));
        assert!((step / plant.dip_width_v - 2.0).abs() < 1e-6, "{step}");
        // The topography term moves V- and V+ apart: their deviations are not the same map.
        let dm: Vec<f64> = s
            .reference_minus
            .iter()
            .map(|v| v - s.reference_minus[0])
            .collect();
        let dp: Vec<f64> = s
            .reference_plus
            .iter()
            .map(|v| v - s.reference_plus[0])
            .collect();
        let diff = dm
            .iter()
            .zip(&dp)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(diff > 1e-3, "{diff}");
        let again = Surface::build(&cfg, &plant).unwrap();
        assert_eq!(s.reference_plus, again.reference_plus);
    }
}
