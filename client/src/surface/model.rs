//! What a surface is: its config, its grid, the built maps, and the errors of building one.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::maps::{MapFile, SurfaceFileError};
use crate::plant::{Dip, PlantConfig};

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
    File(#[from] SurfaceFileError),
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
    /// Maps read from files (`surface::file`); when given they are the surface and `kind` is not
    /// used. `pitch_nm` then overrides the files' pitch.
    pub maps: Vec<MapFile>,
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
