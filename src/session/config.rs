//! A session's config as a client asks for it ([`SessionConfig`], zeros meaning "default"), the
//! server's defaults its zero fields fall back to ([`SessionDefaults`]) and the operator's limits
//! it is held to ([`SessionLimits`]). Domain types only; [`super::spec::SessionSpec`] checks it.

use std::time::Duration;

use faer::Mat;

use super::forecast::FeedforwardPolicy;
use crate::gp::prior::Prior;
use crate::gp::types::{KernelForm, Method};

/// Upper bound on `pixels_per_line` and on `lines`: keeps one session's memory and its image
/// bounded whatever a client asks for.
pub const MAX_GRID_SIDE: u32 = 65_536;
/// Largest |x| or |y| of a grid position or a `Predict` point, nm: a kilometre, beyond any
/// scan and far from where the kernel's squared distances overflow.
pub const MAX_ABS_NM: f64 = 1e12;
/// Upper bound on the label length, bytes.
pub const MAX_LABEL_BYTES: usize = 256;

/// Server-side defaults a config's zero fields fall back to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SessionDefaults {
    /// CG function evaluations per fit.
    pub max_evaluations: u32,
    /// Fit budget of a line whose `budget_seconds` is 0.
    pub budget: Duration,
    /// Pixel chunks per second a session may send (sustained, with a second's worth of burst);
    /// above it a chunk is RESOURCE_EXHAUSTED. 0 = no limit.
    pub max_chunks_per_second: f64,
    /// The operator's limits on a session's size; a config or line beyond them is
    /// RESOURCE_EXHAUSTED.
    pub limits: SessionLimits,
}

impl Default for SessionDefaults {
    fn default() -> Self {
        Self {
            max_evaluations: 100,
            // R1's backward-scan time (63 lines in 20 min), the paper's smaller setting.
            budget: Duration::from_secs_f64(9.5),
            // Two one-pixel chunks per pixel of a 200-pixel line scanned in 20 ms: far above any
            // SQDM (R2 dwells ~10 ms per pixel), low enough to stop a runaway client.
            max_chunks_per_second: 20_000.0,
            limits: SessionLimits::default(),
        }
    }
}

/// The raster geometry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    /// Pixels per line (x).
    pub pixels_per_line: u32,
    /// Lines (y).
    pub lines: u32,
    /// nm between pixels.
    pub pitch_x: f64,
    /// nm between lines.
    pub pitch_y: f64,
    /// Position of pixel 0 of line 0, nm.
    pub origin_x: f64,
    /// Position of pixel 0 of line 0, nm.
    pub origin_y: f64,
}

impl Grid {
    /// Position of pixel `i` of line `line`, nm.
    pub fn position(&self, i: u32, line: u32) -> (f64, f64) {
        (
            self.origin_x + f64::from(i) * self.pitch_x,
            self.origin_y + f64::from(line) * self.pitch_y,
        )
    }

    /// The inputs of one whole line, `pixels_per_line x 2`.
    pub fn line_inputs(&self, line: u32) -> Mat<f64> {
        Mat::from_fn(self.pixels_per_line as usize, 2, |i, j| {
            let (x, y) = self.position(i as u32, line);
            if j == 0 { x } else { y }
        })
    }
}

/// Which conductance dip the controller tracks (kept for the views; the learner does not care).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Dip {
    /// Not given.
    #[default]
    Unspecified,
    /// The dip at negative bias.
    VMinus,
    /// The dip at positive bias.
    VPlus,
}

/// User-given starting hyperparameters, physical units.
#[derive(Debug, Clone, PartialEq)]
pub struct InitialHyperparameters {
    /// One (isotropic) or two (ARD, x then y) length-scales, nm.
    pub length_scales: Vec<f64>,
    /// sigma_f, volts.
    pub signal_std: f64,
    /// sigma_n, volts.
    pub noise_std: f64,
    /// Constant mean, volts.
    pub mean: f64,
}

/// A prior as the client asked for it: a parameter name and, if given, the prior.
#[derive(Debug, Clone, PartialEq)]
pub struct PriorConfig {
    /// `log_ell`, `log_ell_x`, `log_ell_y`, `log_sf`, `log_sn` or `mean`.
    pub parameter: String,
    /// `None`: the client gave neither a Gaussian nor a clamp (an error).
    pub prior: Option<Prior>,
}

/// Subset-of-data options as asked for; zeros take the defaults.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SodConfig {
    /// Error threshold, volts.
    pub error_threshold: f64,
    /// Predictive-std threshold, volts.
    pub std_threshold: f64,
    /// Clusters of the clustered SoD.
    pub clusters: u32,
    /// Capacity of the evolving active set, and of the sliding window (the line path's and
    /// the pixel path's); 0 = `active_lines x pixels_per_line` (the line path's sliding window:
    /// two lines' worth of the active set).
    pub active_size: u32,
}

/// A client's session config in domain types, as a transport decoded it. Zero and `None`
/// fields take the defaults; [`SessionSpec::new`] checks every field.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SessionConfig {
    /// Raster; required.
    pub grid: Option<Grid>,
    /// Which dip.
    pub dip: Dip,
    /// `None`: FITC.
    pub method: Option<Method>,
    /// `None`: the method's default.
    pub kernel: Option<KernelForm>,
    /// 0: 5 for FITC and SSGPR, else 2 (capped by the grid).
    pub active_lines: u32,
    /// 0: 1/3.
    pub inducing_ratio: f64,
    /// `None`: data-driven.
    pub initial: Option<InitialHyperparameters>,
    /// Priors by parameter name.
    pub priors: Vec<PriorConfig>,
    /// Fixed FITC inducing inputs (nm); empty = learned.
    pub inducing_inputs: Vec<(f64, f64)>,
    /// `None`: retrain after each line.
    pub optimize: Option<bool>,
    /// 0: the server's default.
    pub max_evaluations: u32,
    /// Seeds random choices.
    pub seed: u64,
    /// Subset-of-data options.
    pub sod: Option<SodConfig>,
    /// Free-form label.
    pub label: String,
    /// `None`: [`FeedforwardPolicy::Select`].
    pub feedforward: Option<FeedforwardPolicy>,
    /// Select: lines the one-line-ahead error is averaged over; 0 = 2, at most 64.
    pub selection_lines: u32,
    /// Select: fraction of the previous line's recent error another predictor must beat; 0 =
    /// 0.5, else in (0, 1].
    pub selection_margin: f64,
    /// Seconds a refined prediction needs from the server to the microscope, reserved before
    /// each line's deadline; `None`: [`DEFAULT_TRANSPORT_MARGIN`]. In [0, 10].
    pub transport_margin_seconds: Option<f64>,
    /// Pixel dwell of the scan, s; with `esc_tau_s` the selector scores against lines with the
    /// ESC's lag undone. 0 = unknown (both 0, or both > 0).
    pub pixel_dwell_s: f64,
    /// The ESC's time constant, s; 0 = unknown.
    pub esc_tau_s: f64,
    /// The GP conditions through the ESC's lag in its likelihood and learns its time constant.
    pub esc_likelihood: bool,
    /// Share of each line's budget a fit's optimiser may run from its start; 0 = the
    /// default ([`DEFAULT_FIT_BUDGET_FRACTION`] under SELECT with `max_evaluations` 0, else 1).
    pub fit_budget_fraction: f64,
    /// Select: fraction of the GP's recent error linear extrapolation must beat to be chosen
    /// over it; 0 = [`super::forecast::DEFAULT_LINEAR_MARGIN`], else in (0, 1].
    pub selection_linear_margin: f64,
    /// Bias limits of the instrument, V: every served mean lies within them. Both 0 = not set
    /// (the guard derives its envelope from the measured lines).
    pub bias_min_v: f64,
    /// See `bias_min_v`.
    pub bias_max_v: f64,
    /// Largest served change from the line measured last, V; 0 = derived.
    pub max_step_v: f64,
    /// Adaptive line speed: the shortest and longest pixel dwell the server may recommend, s;
    /// both 0 = no recommendation.
    pub min_pixel_dwell_s: f64,
    /// See `min_pixel_dwell_s`.
    pub max_pixel_dwell_s: f64,
    /// The feedforward error the ESC may be left with, V; 0 = the default.
    pub dwell_margin_v: f64,
    /// A map of the same grid the session starts from ([`super::prior`]); shared, never copied.
    pub prior: Option<std::sync::Arc<PriorMap>>,
}

/// A prior map: the other dip's scan, or any map of the same grid, row-major.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PriorMap {
    /// `pixels_per_line x lines` values, V.
    pub values: Vec<f64>,
    /// One per value, or empty = all valid.
    pub valid: Vec<bool>,
    /// The session the map was taken from; empty for a map the client sent.
    pub source_session_id: String,
}

impl PriorMap {
    /// Whether pixel `k` (row-major) holds a value.
    pub fn is_valid(&self, k: usize) -> bool {
        self.valid.get(k).copied().unwrap_or(true)
            && self.values.get(k).is_some_and(|v| v.is_finite())
    }

    /// Valid pixels.
    pub fn valid_pixels(&self) -> usize {
        (0..self.values.len()).filter(|&k| self.is_valid(k)).count()
    }
}

/// The default share of a line's budget a SELECT session's fit may use when the client left
/// `max_evaluations` to the server. Measured on the development seeds at 60 and 90 s
/// (`docs/results/robustness/README.md`, "Compute per line"): a warm-started fit gains a median
/// ~2 nats, most of it in its first evaluations; 0.05 of the budget gave the MSE of fits using
/// the whole budget, 0.02 1.05x; 0.03 keeps a line's compute at ~3 % of the backward scan.
pub const DEFAULT_FIT_BUDGET_FRACTION: f64 = 0.03;

/// Default transport margin: loopback or a LAN delivers a prediction in well under this.
pub const DEFAULT_TRANSPORT_MARGIN: Duration = Duration::from_millis(5);
/// Largest transport margin a session may ask for, seconds.
pub const MAX_TRANSPORT_MARGIN_SECONDS: f64 = 10.0;

/// One MiB.
pub const MIB: u64 = 1 << 20;

/// The operator's limits on one session (server flags). What all sessions together hold is
/// the server-wide budget's (`--server-memory-mib`, `crate::service::Limits`).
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
            // A default FITC session on a 512 x 512 grid is priced ~627 MiB (measured peak
            // 463 MiB with the pixel path): default FITC squares up to 746 x 746 fit. The server-wide
            // budget, not this one, bounds the sum.
            memory_budget: 1024 * MIB,
        }
    }
}
