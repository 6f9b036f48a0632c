//! What a load test runs with: its parameters and the checks that refuse what it cannot run
//! with (naming the field), the paper's size presets, and the loopback guard.

use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::source::Source;
use crate::surface::SurfaceError;

/// Why the load test could not run (failed calls during it are counted, not returned).
#[derive(Debug, Error)]
pub enum LoadError {
    /// A server that is not on loopback without `--allow-remote`.
    #[error("{0} is not a loopback address; pass --allow-remote to load a remote server")]
    NotLoopback(String),
    /// A source the learner does not compute.
    #[error("the load test needs a learner method (fitc, ssgpr, ...), not {0}")]
    NotALearnerMethod(Source),
    /// A setting out of range (the message names it).
    #[error("{0}")]
    Config(String),
    /// A microscope's surface could not be built.
    #[error(transparent)]
    Surface(#[from] SurfaceError),
}

/// Load-test parameters.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoadConfig {
    /// Concurrent microscopes.
    pub microscopes: usize,
    /// How long to run, s.
    pub duration_s: f64,
    /// Time between two lines of one microscope, s; the budget is half of it.
    pub line_period_s: f64,
    /// Pixels per line and lines per image.
    pub pixels: usize,
    /// Learner method.
    pub method: Source,
    /// Noise added to each line, V.
    pub noise_v: f64,
    /// Seeds the surfaces and noise.
    pub seed: u64,
    /// Fit budget per line, s; `None`: half the line period.
    pub budget_s: Option<f64>,
    /// CG evaluations per fit; 0: the server's default.
    pub max_evaluations: u32,
    /// The server's HTTP address, to read its CPU time from /metrics before and after.
    pub metrics_addr: Option<SocketAddr>,
    /// Lines at the start of each image sent every `min(budget, 1 s)` and not counted, so the
    /// counted lines see a full active set (FITC's 5 lines) within a short run.
    pub warmup_lines: usize,
    /// How many microscopes (the first ones) stream their counted lines as pixel chunks; the
    /// first line of each image and the warm-up lines still go as lines.
    pub pixel_microscopes: usize,
    /// Pixels per chunk of a pixel-streaming microscope.
    pub pixel_chunk: usize,
    /// Microscope 0 drops its stream (mid-line when it streams pixels) at its first line this
    /// long after the start, and resumes `disconnect_for_s` later; `None`: never.
    pub disconnect_at_s: Option<f64>,
    /// How long the dropped stream stays away, s.
    pub disconnect_for_s: f64,
    /// One JSON record per counted line, error and resume is appended here; `None`: none.
    pub events_path: Option<PathBuf>,
    /// Lines of each image (the session's grid is `pixels x image_lines`): the image ends after
    /// them, its session closes and the next image starts with a new one, at the same line
    /// period. Successive images take successive bands of the microscope's surface. `None`:
    /// `pixels` lines, the whole surface.
    pub image_lines: Option<usize>,
    /// Microscope `i` starts `i / microscopes` of an image's scan time after the first, so
    /// images end spread over time rather than all at once (a lab's microscopes do not start
    /// together).
    pub stagger: bool,
}

impl Default for LoadConfig {
    fn default() -> Self {
        Self {
            microscopes: 4,
            duration_s: 10.0,
            line_period_s: 1.0,
            pixels: 32,
            method: Source::FITC,
            noise_v: 2e-4,
            seed: 1,
            budget_s: None,
            max_evaluations: 0,
            metrics_addr: None,
            warmup_lines: 0,
            pixel_microscopes: 0,
            pixel_chunk: 20,
            disconnect_at_s: None,
            disconnect_for_s: 5.0,
            events_path: None,
            image_lines: None,
            stagger: false,
        }
    }
}

/// Scan sizes and speeds of the paper's two settings, line periods from real scan times.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
pub enum Preset {
    /// R1: 63 x 63 pixels, a 5 min image: 4.76 s lines (budget 2.38 s); FITC on 5 lines is
    /// n = 315 training points.
    R1,
    /// R2: 200 x 200 pixels, a 45 min image: 13.5 s lines (budget 6.75 s); n = 1000.
    R2,
}

impl Preset {
    /// (pixels per line and lines, line period s).
    pub fn size_and_period(self) -> (usize, f64) {
        match self {
            Self::R1 => (63, 300.0 / 63.0),
            Self::R2 => (200, 2700.0 / 200.0),
        }
    }
}

impl LoadConfig {
    /// The fit budget of each line, s.
    pub fn budget(&self) -> f64 {
        self.budget_s.unwrap_or(self.line_period_s / 2.0)
    }

    /// Lines of each image.
    pub fn lines_per_image(&self) -> usize {
        self.image_lines.unwrap_or(self.pixels.max(2))
    }

    /// How long one image's lines take to send, s: the warm-up lines at `min(budget, 1 s)`,
    /// the rest at the line period.
    pub fn image_seconds(&self) -> f64 {
        let n = self.lines_per_image();
        let warm = self.warmup_lines.min(n - 1);
        warm as f64 * self.budget().min(1.0) + (n - warm) as f64 * self.line_period_s
    }
}

/// Refuses anything but loopback unless `allow_remote`.
pub fn check_loopback(url: &str, allow_remote: bool) -> Result<(), LoadError> {
    if allow_remote {
        return Ok(());
    }
    let rest = url.split("://").nth(1).unwrap_or(url);
    let host = rest.split('/').next().unwrap_or("");
    let host = if let Some(h) = host.strip_prefix('[') {
        h.split(']').next().unwrap_or("")
    } else {
        host.rsplit_once(':').map(|(h, _)| h).unwrap_or(host)
    };
    let ok = host == "localhost"
        || host
            .parse::<IpAddr>()
            .map(|a| a.is_loopback())
            .unwrap_or(false);
    if ok {
        Ok(())
    } else {
        Err(LoadError::NotLoopback(url.to_string()))
    }
}

impl LoadConfig {
    /// Refuses settings the test cannot run with, naming the field.
    pub fn check(&self) -> Result<(), LoadError> {
        // Named as the flags are (--microscopes, --duration, --line-period).
        if self.microscopes == 0 {
            return Err(LoadError::Config("microscopes must be >= 1, got 0".into()));
        }
        for (name, v) in [
            ("duration", self.duration_s),
            ("line period", self.line_period_s),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(LoadError::Config(format!("{name} must be > 0 s, got {v}")));
            }
        }
        let b = self.budget();
        if !(b > 0.0 && b <= self.line_period_s) {
            return Err(LoadError::Config(format!(
                "budget_s must be in (0, line_period_s], got {b}"
            )));
        }
        if self.method.method().is_none() {
            return Err(LoadError::NotALearnerMethod(self.method));
        }
        if self.pixel_microscopes > self.microscopes {
            return Err(LoadError::Config(format!(
                "pixel microscopes must be <= microscopes ({}), got {}",
                self.microscopes, self.pixel_microscopes
            )));
        }
        if let Some(n) = self.image_lines {
            let most = self.pixels.max(2);
            if !(2..=most).contains(&n) {
                return Err(LoadError::Config(format!(
                    "image lines must be in [2, {most}] (the surface's lines), got {n}"
                )));
            }
        }
        if self.pixel_chunk == 0 {
            return Err(LoadError::Config("pixel chunk must be >= 1, got 0".into()));
        }
        if let Some(at) = self.disconnect_at_s {
            if !(at >= 0.0 && at.is_finite()) {
                return Err(LoadError::Config(format!(
                    "disconnect at must be >= 0 s, got {at}"
                )));
            }
        }
        if !(self.disconnect_for_s >= 0.0 && self.disconnect_for_s.is_finite()) {
            return Err(LoadError::Config(format!(
                "disconnect for must be >= 0 s, got {}",
                self.disconnect_for_s
            )));
        }
        Ok(())
    }
}
