//! What one session may hold: the operator's limits ([`SessionLimits`]) and the memory a session
//! can grow to ([`Footprint`]), checked when the session is created (its worst case: every line
//! of the grid stored, the largest active set and model its spec allows, one view) and again
//! each time it grows (a new line stored, a larger model).
//!
//! The footprint is an upper estimate in bytes, from the sizes that dominate: per stored pixel
//! its value, validity and feedforward (twice: the session's copy and the store's), per model
//! the matrices its conditioning and its fit hold at once (FITC and SSGPR O(n m), the exact GP
//! and subset-of-data O(n^2), Kronecker O(ppl^2 + lines^2)), the pixel path's window and the
//! model a rebuild conditions beside it, and the largest view of the session (the GSF or PNG of
//! the whole grid, a `Predict` of the most points allowed). The factors are the matrices each
//! method keeps alive at the same time, rounded up; `tests/limits.rs` checks the real server's
//! peak RSS against the budget at the largest grids a config accepts.

use super::error::{SessionError, over_limit};
use super::machine::Session;
use super::spec::SessionSpec;
use crate::gp::types::Method;

/// One MiB.
pub const MIB: u64 = 1 << 20;

/// The operator's limits on one session (server flags; the defaults keep 64 sessions, the
/// default `--max-sessions`, within 16 GiB).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SessionLimits {
    /// Pixels per line at most (`--max-pixels-per-line`).
    pub max_pixels_per_line: u32,
    /// Pixels of the grid (pixels per line x lines) at most (`--max-grid-pixels`).
    pub max_grid_pixels: u64,
    /// FITC inducing inputs or SSGPR spectral points at most (`--max-inducing`): `m` grows
    /// with the active set (`inducing_ratio` of it) only up to this.
    pub max_inducing: usize,
    /// Points of one `Predict` at most (`--max-points`).
    pub max_points: usize,
    /// Memory one session may grow to, bytes (`--session-memory-mib`).
    pub memory_budget: u64,
}

impl Default for SessionLimits {
    fn default() -> Self {
        Self {
            // Ten times the widest line of the paper's scans; the grid and the budget below
            // bound what a wide line costs.
            max_pixels_per_line: 4096,
            // 2048 x 2048: a 100 MiB share of the budget for the lines at most.
            max_grid_pixels: 1 << 22,
            // Three times the paper's R2 setting (m = 333 for n = 1000).
            max_inducing: 1024,
            max_points: 100_000,
            // 64 sessions x 256 MiB = 16 GiB: a 24 GiB machine keeps 8 GiB for the rest.
            memory_budget: 256 * MIB,
        }
    }
}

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

impl Session {
    /// What the session holds now, by the same estimate as [`SessionSpec::footprint_bound`]:
    /// its lines with `extra_lines` more, `store_lines` lines in the store, the model of its
    /// current training set.
    pub fn footprint(
        &self,
        limits: &SessionLimits,
        extra_lines: u64,
        store_lines: u64,
    ) -> Footprint {
        let spec = &self.spec;
        let ppl = u64::from(spec.grid.pixels_per_line);
        let bound = spec.footprint_bound(limits);
        let stored = self.lines.len() as u64 + extra_lines;
        let n =
            (self.model_points() as u64).max(u64::from(spec.active_lines.min(stored as u32)) * ppl);
        let m = self
            .hyp
            .as_ref()
            .and_then(|h| h.points.as_ref())
            .map_or(spec.inducing_for(n as usize) as u64, |p| p.nrows() as u64);
        let n_sod = (spec.sod_capacity() as u64).min(n);
        Footprint {
            lines: (stored + store_lines) * (ppl * PIXEL_BYTES + LINE_BYTES),
            model: model_bytes(spec, n, n_sod, m),
            pixels: bound.pixels,
            view: bound.view,
        }
    }

    /// Checks that taking one more line (`new_line`: its index is not held yet; the store,
    /// holding `store_lines`, keeps it either way) keeps the session within its memory budget.
    pub fn check_growth(
        &self,
        limits: &SessionLimits,
        new_line: bool,
        store_lines: u64,
    ) -> Result<(), SessionError> {
        let now = self.footprint(limits, u64::from(new_line), store_lines + 1);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::session::spec::{Grid, SessionConfig, SessionDefaults};

    fn spec(method: Method, ppl: u32, lines: u32) -> Result<SessionSpec, SessionError> {
        let cfg = SessionConfig {
            grid: Some(Grid {
                pixels_per_line: ppl,
                lines,
                pitch_x: 1.0,
                pitch_y: 1.0,
                origin_x: 0.0,
                origin_y: 0.0,
            }),
            method: Some(method),
            ..Default::default()
        };
        SessionSpec::new(Some(&cfg), &SessionDefaults::default())
    }

    fn limit_message(r: Result<SessionSpec, SessionError>) -> String {
        match r {
            Err(SessionError::Limit(m)) => m,
            other => panic!("expected a limit, got {other:?}"),
        }
    }

    #[test]
    fn the_paper_settings_fit_well_within_the_default_budget() {
        let l = SessionLimits::default();
        for method in [Method::Fitc, Method::Ssgpr, Method::SodSlidingWindow] {
            let s = spec(method, 200, 200).unwrap();
            let need = s.footprint_bound(&l).total();
            assert!(need < l.memory_budget, "{method:?}: {need}");
        }
    }

    #[test]
    fn each_limit_is_named_with_its_flag() {
        let m = limit_message(spec(Method::Fitc, 4097, 4));
        assert!(m.contains("--max-pixels-per-line"), "{m}");
        let m = limit_message(spec(Method::Fitc, 1024, 8192));
        assert!(m.contains("--max-grid-pixels"), "{m}");
        // FITC at 4096 pixels per line: m is capped at 1024, n = 5 x 4096: over the budget.
        let m = limit_message(spec(Method::Fitc, 4096, 16));
        assert!(m.contains("--session-memory-mib"), "{m}");
        let m = limit_message(spec(Method::Exact, 2048, 4));
        assert!(m.contains("--session-memory-mib"), "{m}");
    }

    #[test]
    fn the_inducing_set_stops_growing_at_its_cap() {
        let s = spec(Method::Fitc, 200, 200).unwrap();
        assert_eq!(s.inducing_for(1000), 333);
        assert_eq!(s.inducing_for(100_000), 1024);
        assert_eq!(s.model_spec().max_inducing, 1024);
    }
}
