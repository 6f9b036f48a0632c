//! The training grid: points of a 2-D Cartesian grid read off a dataset, lost pixels masked.

use faer::Mat;

use crate::error::{GpError, Result};
use crate::types::Dataset;

/// Training data on a 2-D grid: line `i` at `ys[i]`, pixel `j` at `xs[j]`.
#[derive(Debug, Clone, PartialEq)]
pub struct GridData {
    /// Pixel positions (the x axis), n_x, strictly increasing.
    pub xs: Vec<f64>,
    /// Line positions (the y axis), n_y, strictly increasing.
    pub ys: Vec<f64>,
    /// Targets, n_y x n_x; entries of invalid cells are ignored.
    pub values: Mat<f64>,
    /// Validity mask, line-major (`valid[i * n_x + j]`): false for a pixel the ESC lost.
    pub valid: Vec<bool>,
}

impl GridData {
    /// Checks shapes, order and finiteness; at least one cell must be valid.
    pub fn new(xs: Vec<f64>, ys: Vec<f64>, values: Mat<f64>, valid: Vec<bool>) -> Result<Self> {
        let (ny, nx) = (ys.len(), xs.len());
        if nx == 0 || ny == 0 {
            return Err(GpError::InvalidInput("empty grid axis".into()));
        }
        if values.nrows() != ny || values.ncols() != nx || valid.len() != nx * ny {
            return Err(GpError::InvalidInput(format!(
                "grid values are {}x{} with {} mask entries, axes need {ny}x{nx}",
                values.nrows(),
                values.ncols(),
                valid.len()
            )));
        }
        for axis in [&xs, &ys] {
            if axis.iter().any(|v| !v.is_finite()) || axis.windows(2).any(|w| w[1] <= w[0]) {
                return Err(GpError::InvalidInput(
                    "grid axes must be finite and strictly increasing".into(),
                ));
            }
        }
        if !valid.iter().any(|&v| v) {
            return Err(GpError::InvalidInput("no valid grid cell".into()));
        }
        for i in 0..ny {
            for j in 0..nx {
                if valid[i * nx + j] && !values[(i, j)].is_finite() {
                    return Err(GpError::InvalidInput("non-finite grid value".into()));
                }
            }
        }
        Ok(Self {
            xs,
            ys,
            values,
            valid,
        })
    }

    /// A full grid (no lost pixels).
    pub fn full(xs: Vec<f64>, ys: Vec<f64>, values: Mat<f64>) -> Result<Self> {
        let n = xs.len() * ys.len();
        Self::new(xs, ys, values, vec![true; n])
    }

    /// Reconstructs the grid from points `(x, y)` (columns 0 and 1 of `data.x`) in any order,
    /// typically line-major with lost pixels left out. The axes are the distinct x and y values
    /// (merged within 1e-9 of the axis scale); absent cells are marked invalid.
    ///
    /// Errors if a cell appears twice, or if fewer than half the cells are observed (then the
    /// points are not a grid with a few lost pixels, and the Schur-complement cost would exceed
    /// a dense exact GP's).
    pub fn from_dataset(data: &Dataset) -> Result<Self> {
        if data.dim() != 2 {
            return Err(GpError::Unsupported(format!(
                "the Kronecker method needs 2-D inputs, got {}",
                data.dim()
            )));
        }
        let col = |c: usize| (0..data.len()).map(|i| data.x[(i, c)]).collect::<Vec<_>>();
        let (px, py) = (col(0), col(1));
        let xs = distinct(&px);
        let ys = distinct(&py);
        let (nx, ny) = (xs.len(), ys.len());
        if data.len() * 2 < nx * ny {
            return Err(GpError::Unsupported(format!(
                "{} points on a {ny}x{nx} grid: not a grid with a few lost pixels",
                data.len()
            )));
        }
        let mut values = Mat::zeros(ny, nx);
        let mut valid = vec![false; nx * ny];
        for k in 0..data.len() {
            let j = locate(&xs, px[k]);
            let i = locate(&ys, py[k]);
            if valid[i * nx + j] {
                return Err(GpError::InvalidInput(format!(
                    "grid cell (line {i}, pixel {j}) appears twice"
                )));
            }
            valid[i * nx + j] = true;
            values[(i, j)] = data.y[k];
        }
        Self::new(xs, ys, values, valid)
    }

    /// The observed cells as a dataset, line-major (x in column 0, y in column 1).
    pub fn to_dataset(&self) -> Result<Dataset> {
        let nx = self.xs.len();
        let cells: Vec<(usize, usize)> = (0..self.ys.len())
            .flat_map(|i| (0..nx).map(move |j| (i, j)))
            .filter(|&(i, j)| self.valid[i * nx + j])
            .collect();
        let x = Mat::from_fn(cells.len(), 2, |r, c| {
            let (i, j) = cells[r];
            if c == 0 { self.xs[j] } else { self.ys[i] }
        });
        let y = cells.iter().map(|&(i, j)| self.values[(i, j)]).collect();
        Dataset::new(x, y)
    }

    /// Observed cells.
    pub fn n_observed(&self) -> usize {
        self.valid.iter().filter(|&&v| v).count()
    }
}

/// Sorted distinct values, merging those within 1e-9 of the axis scale (positions computed as
/// `x0 + j dx` on different lines may differ in the last bits).
fn distinct(v: &[f64]) -> Vec<f64> {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let scale = s.iter().fold(0.0f64, |m, x| m.max(x.abs())).max(1.0);
    let tol = 1e-9 * scale;
    let mut out: Vec<f64> = Vec::new();
    for x in s {
        match out.last() {
            Some(&l) if x - l <= tol => {}
            _ => out.push(x),
        }
    }
    out
}

/// Index of the axis value nearest `x` (`x` is within tolerance of one by construction).
fn locate(axis: &[f64], x: f64) -> usize {
    let p = axis.partition_point(|&a| a < x);
    if p == 0 {
        0
    } else if p == axis.len() || (x - axis[p - 1]) <= (axis[p] - x) {
        p - 1
    } else {
        p
    }
}
