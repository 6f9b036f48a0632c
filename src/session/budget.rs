//! What one session may hold: the memory a session can grow to ([`Footprint`]) against the
//! operator's limits ([`SessionLimits`], from [`super::config`]), checked when the session is
//! created (its worst case: every line of the grid stored, the largest active set and model its
//! spec allows, one view) and again each time it grows (a new line stored, a larger model).
//!
//! The footprint is an upper estimate in bytes, from the sizes that dominate: per stored pixel
//! its value, validity and feedforward (twice: the session's copy and the store's), per model
//! the matrices its conditioning and its fit hold at once (FITC and SSGPR O(n m), the exact GP
//! and subset-of-data O(n^2), Kronecker O(ppl^2 + lines^2)), the pixel path's window and the
//! model a rebuild conditions beside it, and the largest view of the session (the GSF or PNG of
//! the whole grid, a `Predict` of the most points allowed). The factors are the matrices each
//! method keeps alive at the same time, rounded up; `tests/limits.rs` checks the real server's
//! peak RSS against the budget at the largest grids a config accepts.

pub use super::config::{MIB, SessionLimits};
use super::error::{SessionError, over_limit};
use super::spec::SessionSpec;
use crate::gp::types::Method;

/// Bytes one pixel of a line takes where it is kept: value (f64), validity (bool), feedforward
/// (f64). Each line is kept twice: by the session and by the store, which keeps every line
/// received (a rescan too: the store replays them in order at a restart).
const PIXEL_BYTES: u64 = 8 + 1 + 8;
/// Bytes of one kept line besides its pixels (vectors, map node or store entry).
const LINE_BYTES: u64 = 256;
/// Points one `Predict` chunk evaluates at once (see [`crate::session::predict_with`]).
pub const PREDICT_CHUNK: usize = 1024;

/// An upper estimate of a session's memory, bytes, by part.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Footprint {
    /// The lines stored.
    pub lines: u64,
    /// The line path's model: its conditioning and its fit.
    pub model: u64,
    /// The pixel path's window and the rebuild beside it.
    pub pixels: u64,
    /// The largest view: GSF, PNG or `Predict`.
    pub view: u64,
}

impl Footprint {
    /// Every part.
    pub fn total(&self) -> u64 {
        self.lines + self.model + self.pixels + self.view
    }
}

fn mib(b: u64) -> String {
    format!("{:.1} MiB", b as f64 / MIB as f64)
}

impl std::fmt::Display for Footprint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "~{} (lines {}, model {}, pixel window {}, views {})",
            mib(self.total()),
            mib(self.lines),
            mib(self.model),
            mib(self.pixels),
            mib(self.view)
        )
    }
}

/// Bytes of the line path's model on `n` training points of which `n_sod` a subset-of-data
/// method keeps, with `m` inducing inputs or spectral points.
fn model_bytes(spec: &SessionSpec, n: u64, n_sod: u64, m: u64) -> u64 {
    let al = u64::from(spec.active_lines);
    let ppl = u64::from(spec.grid.pixels_per_line);
    // The training set, copied for the conditioning, the fit job and the pixel path.
    let data = 4 * 3 * 8 * n;
    let dense = match spec.method {
        // Kuf, V, the fit's workspace copies and gradient terms (n x m), Kuu, its factor and
        // inverse (m x m).
        Method::Fitc => 12 * n * m + 16 * m * m,
        // Phi (n x 2m) and its fit's copies, A = Phi' Phi (2m x 2m), factor and inverse.
        Method::Ssgpr => 6 * n * 2 * m + 8 * 4 * m * m,
        // K, its factor and inverse, the gradient's per-parameter n x n terms (ARD: five).
        Method::Exact => 24 * n * n,
        Method::SodSlidingWindow | Method::SodEvolving | Method::SodClustered => 24 * n_sod * n_sod,
        // Kx, Ky, their eigenvectors and the fit's copies.
        Method::Kronecker => 12 * (ppl * ppl + al * al) + 16 * n,
    };
    8 * dense + data
}

/// Bytes of the pixel path's window of `cap` points (twice: the model in use and the one a
/// rebuild conditions beside it).
fn pixel_bytes(spec: &SessionSpec, cap: u64, m: u64) -> u64 {
    let one = match spec.method {
        Method::Fitc => 6 * cap * m + 9 * m * m,
        Method::Ssgpr => 2 * cap * 2 * m + 3 * 4 * m * m,
        Method::SodSlidingWindow => 6 * cap * cap,
        _ => return 0,
    };
    2 * 8 * one + 2 * 3 * 8 * cap
}

impl SessionSpec {
    /// Pixels of the grid.
    pub fn grid_pixels(&self) -> u64 {
        u64::from(self.grid.pixels_per_line) * u64::from(self.grid.lines)
    }

    /// Inducing inputs or spectral points for `n` training points: the fixed ones, or
    /// `inducing_ratio` of `n` capped at `--max-inducing`.
    pub fn inducing_for(&self, n: usize) -> usize {
        if !self.inducing_inputs.is_empty() {
            return self.inducing_inputs.len();
        }
        match self.method {
            Method::Fitc | Method::Ssgpr => crate::gp::spec::inducing_count(n, self.inducing_ratio)
                .min(self.max_inducing.max(1)),
            _ => 0,
        }
    }

    /// The most the session can hold: every line of the grid stored, the largest model its
    /// spec allows, the largest view.
    pub fn footprint_bound(&self, limits: &SessionLimits) -> Footprint {
        let ppl = u64::from(self.grid.pixels_per_line);
        let n_line = u64::from(self.active_lines) * ppl;
        // The evolving GP's set lives for the scan and may take points from every line.
        let n_sod = match self.method {
            Method::SodEvolving => (self.sod_capacity() as u64).min(self.grid_pixels()),
            _ => (self.sod_capacity() as u64).min(n_line),
        };
        let m = self.inducing_for(n_line as usize) as u64;
        let cap = (self.sod_capacity() as u64).min(self.grid_pixels());
        let width = match self.method {
            Method::Fitc => m,
            Method::Ssgpr => 2 * m,
            Method::Exact | Method::Kronecker => n_line,
            _ => n_sod,
        };
        let points = limits.max_points as u64;
        // GSF: the f32 field and the file; PNG: the pixels and the encoded file (3 bytes each,
        // one image pixel per grid pixel at the largest grids); Predict: the points in and out
        // (request, domain, response) and one chunk's cross-covariances.
        let gsf = 8 * self.grid_pixels();
        let png = 8 * self.grid_pixels();
        let predict = 96 * points + 3 * 8 * PREDICT_CHUNK as u64 * width;
        Footprint {
            lines: 2 * u64::from(self.grid.lines) * (ppl * PIXEL_BYTES + LINE_BYTES),
            model: model_bytes(self, n_line, n_sod, m),
            pixels: pixel_bytes(self, cap, m),
            view: gsf.max(png).max(predict),
        }
    }

    /// Checks the spec against the operator's limits: the grid, the fixed inducing inputs and
    /// the session's worst-case memory. Errors name the limit and its flag.
    pub(crate) fn check_limits(&self, limits: &SessionLimits) -> Result<(), SessionError> {
        let g = self.grid;
        if g.pixels_per_line > limits.max_pixels_per_line {
            return Err(over_limit(format!(
                "config.grid.pixels_per_line {} is above the server's limit of {} pixels per \
                 line (--max-pixels-per-line)",
                g.pixels_per_line, limits.max_pixels_per_line
            )));
        }
        if self.grid_pixels() > limits.max_grid_pixels {
            return Err(over_limit(format!(
                "config.grid is {} x {} = {} pixels, above the server's limit of {} pixels per \
                 grid (--max-grid-pixels)",
                g.pixels_per_line,
                g.lines,
                self.grid_pixels(),
                limits.max_grid_pixels
            )));
        }
        if self.inducing_inputs.len() > limits.max_inducing {
            return Err(over_limit(format!(
                "config.inducing_inputs has {} entries, above the server's limit of {} \
                 inducing inputs (--max-inducing)",
                self.inducing_inputs.len(),
                limits.max_inducing
            )));
        }
        let need = self.footprint_bound(limits);
        if need.total() > limits.memory_budget {
            return Err(over_limit(format!(
                "a session of this config needs {need}, above the server's per-session memory \
                 budget of {} (--session-memory-mib): use a smaller grid, fewer \
                 config.active_lines, a smaller config.inducing_ratio or config.sod.active_size",
                mib(limits.memory_budget)
            )));
        }
        Ok(())
    }
}

/// What a session holds now, as [`SessionSpec::footprint_of`] counts it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Holding {
    /// Lines the session stores.
    pub lines: u64,
    /// Training points of its current model (0 before one).
    pub model_points: usize,
    /// Inducing inputs or spectral points its hyperparameters carry, if they carry any.
    pub points: Option<usize>,
}

impl SessionSpec {
    /// What a session holding `held` holds, by the same estimate as [`Self::footprint_bound`]:
    /// its lines with `extra_lines` more, `store_lines` lines in the store, the model of its
    /// current training set.
    pub fn footprint_of(
        &self,
        limits: &SessionLimits,
        held: Holding,
        extra_lines: u64,
        store_lines: u64,
    ) -> Footprint {
        let ppl = u64::from(self.grid.pixels_per_line);
        let bound = self.footprint_bound(limits);
        let stored = held.lines + extra_lines;
        let n =
            (held.model_points as u64).max(u64::from(self.active_lines.min(stored as u32)) * ppl);
        let m = held
            .points
            .map_or(self.inducing_for(n as usize) as u64, |p| p as u64);
        let n_sod = (self.sod_capacity() as u64).min(n);
        Footprint {
            lines: (stored + store_lines) * (ppl * PIXEL_BYTES + LINE_BYTES),
            model: model_bytes(self, n, n_sod, m),
            pixels: bound.pixels,
            view: bound.view,
        }
    }

    /// Checks that a session holding `held` taking one more line (`new_line`: its index is not
    /// held yet; the store, holding `store_lines`, keeps it either way) stays within its memory
    /// budget.
    pub fn check_growth(
        &self,
        limits: &SessionLimits,
        held: Holding,
        new_line: bool,
        store_lines: u64,
    ) -> Result<(), SessionError> {
        let now = self.footprint_of(limits, held, u64::from(new_line), store_lines + 1);
        if now.total() > limits.memory_budget {
            return Err(over_limit(format!(
                "the session would hold {now}, above the server's per-session memory budget of \
                 {} (--session-memory-mib); the line is not stored",
                mib(limits.memory_budget)
            )));
        }
        Ok(())
    }
}
