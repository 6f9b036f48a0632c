//! One simulated 2DOF scan: `Vb = V_FF + u + dither`, the ESC tracking one dip pixel by pixel.
//!
//! Timing (`plant-model.md`, "What is measured"): `t_line = T / H`, the forward half takes data,
//! `t_px = t_line / (2 W)`; the backward half is the learner's time and is not simulated (the tip
//! retraces the line with the ESC locked and ends at pixel 0). The tip steps from pixel to pixel
//! and dwells `t_px` on each (the true V is the pixel's reference value for the whole dwell).
//!
//! Start of a scan: an initial spectrum at pixel (0, 0) locates the dip, so line 0 is scanned with
//! a constant `V_FF = V(0, 0) + start_offset_v` and the ESC alone, for every feedforward source
//! but a learner primed with a map of the surface (the other dip's scan), whose line 0 comes from
//! that map and `V(0, 0)`.
//! Start of each later line: `V_FF` is the source's prediction (the previous line where it has
//! none) and the ESC integrator is reset to zero, i.e. to the feedforward; the high-pass restarts
//! and the sensor reads the settled spectrum at the new bias (the backward scan was long).

//!
//! Lost lines (`max_rescans` > 0): when the instrument's own signals say the dip is being lost
//! ([`loss`]: the observed dip depth, never the truth), the line is abandoned and scanned again
//! from its start at a longer dwell, up to `max_rescans` times; the truth's abort rule still
//! ends the image if the dip is lost before the instrument sees it. Lines of varying dwell (a
//! rescan, or `adaptive`: the dwell the source recommends) take their own time; the scan's
//! clock, the budgets and the learner's lag correction follow each line's dwell.
//!
//! Parts: this module (the config and the results), [`loss`] (the detector), [`run`] (the
//! scan itself).

pub mod loss;
pub mod run;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::feedforward::{FeedforwardError, FfKind, LearnerLineStats};

pub use run::run_scan;

/// Scan parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScanConfig {
    /// Total scan time T of the image (forward and backward), s.
    pub scan_time_s: f64,
    /// The dip is lost when |V_FF + u - V_true| exceeds this many dip widths ...
    pub abort_widths: f64,
    /// ... for longer than this many pixel dwells.
    pub abort_pixels: f64,
    /// Error of the initial spectrum's estimate of V(0, 0), V.
    pub start_offset_v: f64,
    /// Reset the ESC integrator to the feedforward at the start of each line.
    pub reset_each_line: bool,
    /// Sleep so simulated time tracks wall-clock time.
    pub real_time: bool,
    /// Seeds the measurement noise.
    pub seed: u64,
    /// Rescans a line may have when the instrument sees the dip being lost (0 = none: the
    /// image is lost instead, the behaviour of a fixed-speed scan).
    pub max_rescans: u32,
    /// Each rescan multiplies the line's pixel dwell by this (> 1).
    pub rescan_slowdown: f64,
    /// The dip is being lost when its observed depth stays below this fraction of the plant's
    /// depth for a quarter of a pixel dwell ([`loss`]).
    pub loss_depth_fraction: f64,
    /// Scan each line at the dwell the source recommends (a learner source's
    /// `DwellAdvice`), within `min_pixel_dwell_s` .. `max_pixel_dwell_s`.
    pub adaptive: bool,
    /// Shortest pixel dwell an adaptive scan may use, s; 0 = the fixed dwell / 8.
    pub min_pixel_dwell_s: f64,
    /// Longest, s; 0 = the fixed dwell x 4.
    pub max_pixel_dwell_s: f64,
}

impl Default for ScanConfig {
    fn default() -> Self {
        Self {
            scan_time_s: 1200.0,
            abort_widths: 3.0,
            abort_pixels: 1.0,
            start_offset_v: 0.0,
            reset_each_line: true,
            real_time: false,
            seed: 1,
            max_rescans: 0,
            rescan_slowdown: 2.0,
            loss_depth_fraction: 0.15,
            adaptive: false,
            min_pixel_dwell_s: 0.0,
            max_pixel_dwell_s: 0.0,
        }
    }
}

impl ScanConfig {
    /// The adaptive dwell limits for a fixed dwell of `pixel_s`, s.
    pub fn dwell_limits(&self, pixel_s: f64) -> (f64, f64) {
        let lo = if self.min_pixel_dwell_s > 0.0 {
            self.min_pixel_dwell_s
        } else {
            pixel_s / 8.0
        };
        let hi = if self.max_pixel_dwell_s > 0.0 {
            self.max_pixel_dwell_s
        } else {
            pixel_s * 4.0
        };
        (lo, hi.max(lo))
    }

    /// Checks the values [`run_scan`] needs in range.
    pub fn check(&self) -> Result<(), ScanError> {
        let bad = |m: &str| Err(ScanError::Config(m.into()));
        if !(self.scan_time_s > 0.0 && self.scan_time_s.is_finite()) {
            return bad("scan_time_s must be > 0");
        }
        if !(self.rescan_slowdown > 1.0 && self.rescan_slowdown.is_finite()) {
            return bad("rescan_slowdown must be > 1");
        }
        if !(self.loss_depth_fraction > 0.0 && self.loss_depth_fraction < 1.0) {
            return bad("loss_depth_fraction must be in (0, 1)");
        }
        if !(self.min_pixel_dwell_s >= 0.0 && self.max_pixel_dwell_s >= 0.0)
            || !(self.min_pixel_dwell_s.is_finite() && self.max_pixel_dwell_s.is_finite())
        {
            return bad("min_pixel_dwell_s and max_pixel_dwell_s must be >= 0");
        }
        Ok(())
    }
}

/// The timing a scan config implies on a grid.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    /// Time per line, forward and backward, s.
    pub line_s: f64,
    /// Backward-scan time (the learner's budget), s.
    pub backward_s: f64,
    /// Pixel dwell, s.
    pub pixel_s: f64,
    /// Simulation steps per pixel (at least 1).
    pub steps_per_pixel: usize,
}

impl Timing {
    /// Timing of a `width x height` scan in `scan_time_s` with simulation step `dt`.
    pub fn new(scan_time_s: f64, width: usize, height: usize, dt: f64) -> Self {
        let line_s = scan_time_s / height as f64;
        let pixel_s = line_s / (2.0 * width as f64);
        Self {
            line_s,
            backward_s: line_s / 2.0,
            pixel_s,
            steps_per_pixel: ((pixel_s / dt).round() as usize).max(1),
        }
    }
}

/// Where the ESC lost the dip.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Abort {
    /// Line index.
    pub line: usize,
    /// Pixel index in the line.
    pub pixel: usize,
    /// Simulated time since the scan started, s.
    pub time_s: f64,
    /// |V_FF + u - V_true| at that moment, V.
    pub error_v: f64,
}

/// One scanned line.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LineRecord {
    /// Line index.
    pub line: usize,
    /// What V_FF was.
    pub ff_kind: FfKind,
    /// RMS of V_FF - V_reference over the line, V.
    pub ff_rms_error_v: f64,
    /// Largest |V_FF + u - V_true| seen during the line, V.
    pub max_tracking_error_v: f64,
    /// RMS of measured - reference over the line, V.
    pub rms_error_v: f64,
    /// Learner timing for the prediction this line was scanned with.
    pub learner: Option<LearnerLineStats>,
    /// Pixelwise sources: how the per-pixel answers went on this line.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pixelwise: Option<PixelLineStats>,
    /// Pixel dwell the line was measured at, s.
    #[serde(default)]
    pub pixel_dwell_s: f64,
    /// Times the line was started again at a longer dwell (the dip was being lost).
    #[serde(default)]
    pub rescans: u32,
    /// The dwell the source recommended for this line and why, if it did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dwell_advice: Option<crate::feedforward::DwellAdvice>,
}

/// A line abandoned because the instrument saw the dip being lost.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rescan {
    /// Line index.
    pub line: usize,
    /// Pixel at which it was abandoned.
    pub pixel: usize,
    /// Pixel dwell of the abandoned attempt, s.
    pub pixel_dwell_s: f64,
    /// The observed dip depth then, Hz (low-passed).
    pub depth_hz: f64,
}

/// A pixelwise source's answers over one line.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct PixelLineStats {
    /// Pixels whose answer came within the next pixel's dwell and refreshed the feedforward.
    pub answers: usize,
    /// Pixels whose answer came too late (or not at all): the last prediction stayed in use.
    pub late: usize,
    /// Median and largest wall-clock latency of the answers that came, s.
    pub latency_p50_s: f64,
    /// Largest.
    pub latency_max_s: f64,
    /// RMS of V_FF - V_reference over the line of the line-start prediction alone (what the
    /// line-wise source would have used), V: against `ff_rms_error_v`, what the refreshes did.
    pub line_start_ff_rms_error_v: f64,
}

/// A scan's outcome.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ScanOutcome {
    /// The measured lines (all of them when the scan completed), V.
    pub measured: Vec<Vec<f64>>,
    /// Where the scan aborted, if it did.
    pub aborted: Option<Abort>,
    /// Per line.
    pub lines: Vec<LineRecord>,
    /// The timing used.
    pub timing: Timing,
    /// `V_FF` each measured line was scanned with, V.
    #[serde(default)]
    pub feedforward: Vec<Vec<f64>>,
    /// The learner's predictive standard deviation for each measured line, V, where the line was
    /// scanned with a learner's prediction.
    #[serde(default)]
    pub predicted_std: Vec<Option<Vec<f64>>>,
    /// Lines abandoned and scanned again.
    #[serde(default)]
    pub rescans: Vec<Rescan>,
    /// Simulated time the scan took, forward and backward halves of every line (abandoned
    /// attempts as whole lines), s: `scan_time_s` for a fixed-speed scan without rescans.
    #[serde(default)]
    pub elapsed_s: f64,
}

/// A scan could not run (distinct from an abort, which is a result).
#[derive(Debug, Error)]
pub enum ScanError {
    /// The feedforward source failed.
    #[error(transparent)]
    Feedforward(#[from] FeedforwardError),
    /// A config value is out of range.
    #[error("invalid scan config: {0}")]
    Config(String),
}
