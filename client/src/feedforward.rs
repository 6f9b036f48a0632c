//! The feedforward part of the 2DOF controller: where `V_FF(., y+1)` comes from.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::plant::Dip;
use crate::surface::Grid;

/// A feedforward source failed (the scan stops with this error; it is not an abort of the ESC).
#[derive(Debug, Error)]
pub enum FeedforwardError {
    /// The learner service failed.
    #[error("learner: {0}")]
    Learner(String),
    /// The source was built for another surface or grid.
    #[error("feedforward config: {0}")]
    Config(String),
}

/// Which prediction a line was scanned with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FfKind {
    /// A constant line (ESC only, and every source on line 0).
    Constant,
    /// The previous measured line.
    Previous,
    /// Linear extrapolation from the last two lines.
    Linear,
    /// The learner's provisional prediction (the refined one missed the backward-scan time).
    Provisional,
    /// The learner's refined prediction.
    Refined,
    /// The learner gave nothing in time: previous line.
    Fallback,
    /// The true next line (the `oracle` source: the limit of any line-wise feedforward).
    Oracle,
}

/// What the learner did for one line, measured in wall-clock time.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct LearnerLineStats {
    /// Backward-scan time available (the budget sent with the line), s.
    pub budget_s: f64,
    /// From sending the line to the provisional prediction, s.
    pub provisional_s: Option<f64>,
    /// From sending the line to the refined prediction, if it came within the budget, s.
    pub refined_s: Option<f64>,
    /// The learner's compute time for the line: until the refined prediction, or the whole budget
    /// when it did not come in time, s.
    pub compute_s: f64,
    /// The server's own account of its fit, s.
    pub fit_seconds: Option<f64>,
    /// The server's fit stopped at the deadline.
    pub deadline_hit: bool,
    /// Model version of the prediction used.
    pub model_version: u64,
    /// Training points of the model used.
    pub points_used: u32,
    /// The model's hyperparameters by name (physical units: nm, V).
    pub hyperparameters: Vec<(String, f64)>,
    /// Which predictor the server says made the prediction's mean (`gp`, `previous_line`,
    /// `linear`).
    #[serde(default)]
    pub predictor: Option<String>,
    /// The learner could not be reached for this line (its stream broke, or re-opening it is
    /// still failing): the scan used the fallback feedforward.
    #[serde(default)]
    pub learner_unavailable: bool,
}

/// A prediction of the next line.
#[derive(Clone, Debug, Default)]
pub struct Prediction {
    /// V per pixel; `None` = no prediction (the scan then uses the previous line).
    pub values: Option<Vec<f64>>,
    /// How it was made.
    pub kind: Option<FfKind>,
    /// The learner's timing for this line, if a learner made it.
    pub learner: Option<LearnerLineStats>,
    /// The learner's predictive standard deviation per pixel (latent), V, if a learner made it.
    pub std: Option<Vec<f64>>,
    /// The dwell the source recommends for the line, if it does (`scan --adaptive` follows it).
    pub dwell: Option<DwellAdvice>,
}

/// A recommended pixel dwell for the next line and why.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DwellAdvice {
    /// Pixel dwell, s.
    pub pixel_dwell_s: f64,
    /// What set it (`variance`, `change`, `esc-margin`, `limit`).
    pub reason: String,
    /// The feedforward error the recommendation allows for, V (the learner's bound).
    pub expected_error_v: f64,
}

/// A pixelwise source's answer after a pixel: the feedforward for the pixels ahead on the line.
#[derive(Clone, Debug, PartialEq)]
pub struct PixelAnswer {
    /// V_FF for pixels `pixel + 1..width` of the line in progress, V.
    pub ahead: Vec<f64>,
    /// Wall-clock time from sending the pixel to receiving this, s (taken from the next pixel's
    /// dwell by the scan).
    pub latency_s: f64,
}

/// A source of `V_FF` for the next line.
pub trait Feedforward: Send {
    /// A short name for reports.
    fn name(&self) -> String;
    /// Called once before line 0 with the raster and the backward-scan time per line.
    fn start(&mut self, _grid: &Grid, _dip: Dip, _backward_s: f64) -> Result<(), FeedforwardError> {
        Ok(())
    }
    /// Line 0's feedforward, from the initial spectrum's estimate `v00` of its first pixel
    /// (a source with a prior map of the surface); `None` = the constant `v00` (every other
    /// source).
    fn first_line(&mut self, _v00: f64) -> Result<Option<Vec<f64>>, FeedforwardError> {
        Ok(None)
    }
    /// Line `line` (the last of `measured`) is complete; predict line `line + 1` within
    /// `backward_s` seconds. Not called after the last line.
    fn predict_next(
        &mut self,
        measured: &[Vec<f64>],
        backward_s: f64,
    ) -> Result<Prediction, FeedforwardError>;
    /// Whether [`Self::pixel_measured`] talks to a learner (the scan then sends every pixel).
    fn is_pixelwise(&self) -> bool {
        false
    }
    /// The ESC time constant this source tells its learner, s (`None`: it tells none).
    fn stated_esc_tau_s(&self) -> Option<f64> {
        None
    }
    /// Pixelwise sources: pixel `pixel` of line `line` was measured as `value` with V_FF
    /// `feedforward` (the learner undoes the ESC's lag with it). `Some` refreshes the feedforward
    /// of the pixels ahead on this line; `None` (line-wise sources, or no answer within the pixel
    /// dwell) leaves the last prediction in use.
    fn pixel_measured(
        &mut self,
        _line: usize,
        _pixel: usize,
        _value: f64,
        _feedforward: f64,
    ) -> Result<Option<PixelAnswer>, FeedforwardError> {
        Ok(None)
    }
    /// Line `line` is about to be scanned at pixel dwell `pixel_dwell_s` (it may differ from
    /// line to line: adaptive scans, rescans).
    fn line_dwell(&mut self, _line: usize, _pixel_dwell_s: f64) {}
    /// The attempt at line `line` was abandoned (the dip was being lost); it is scanned again
    /// from its start.
    fn line_lost(&mut self, _line: usize) {}
    /// Called once after the scan (finished or aborted).
    fn finish(&mut self) {}
}

/// No feedforward: the ESC alone. Each line starts at the value the ESC held at the end of the
/// previous backward scan, i.e. the measured value of the previous line's first pixel, and is
/// held constant along the line.
#[derive(Debug, Default)]
pub struct EscOnly;

impl Feedforward for EscOnly {
    fn name(&self) -> String {
        "none".into()
    }
    fn predict_next(
        &mut self,
        measured: &[Vec<f64>],
        _: f64,
    ) -> Result<Prediction, FeedforwardError> {
        let last = measured.last().map(Vec::as_slice).unwrap_or(&[]);
        Ok(Prediction {
            values: last.first().map(|&v0| vec![v0; last.len()]),
            kind: Some(FfKind::Constant),
            learner: None,
            std: None,
            dwell: None,
        })
    }
}

/// `V_FF(., y+1) = V(., y)`: what the instrument uses today.
#[derive(Debug, Default)]
pub struct PreviousLine;

impl Feedforward for PreviousLine {
    fn name(&self) -> String {
        "previous".into()
    }
    fn predict_next(
        &mut self,
        measured: &[Vec<f64>],
        _: f64,
    ) -> Result<Prediction, FeedforwardError> {
        Ok(Prediction {
            values: measured.last().cloned(),
            kind: Some(FfKind::Previous),
            learner: None,
            std: None,
            dwell: None,
        })
    }
}

/// `V_FF(., y+1) = 2 V(., y) - V(., y-1)`; the previous line while only one line exists.
#[derive(Debug, Default)]
pub struct LinearExtrapolation;

impl Feedforward for LinearExtrapolation {
    fn name(&self) -> String {
        "linear".into()
    }
    fn predict_next(
        &mut self,
        measured: &[Vec<f64>],
        _: f64,
    ) -> Result<Prediction, FeedforwardError> {
        let n = measured.len();
        if n < 2 {
            return PreviousLine.predict_next(measured, 0.0);
        }
        let (a, b) = (&measured[n - 1], &measured[n - 2]);
        Ok(Prediction {
            values: Some(a.iter().zip(b).map(|(a, b)| 2.0 * a - b).collect()),
            kind: Some(FfKind::Linear),
            learner: None,
            std: None,
            dwell: None,
        })
    }
}
