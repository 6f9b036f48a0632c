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

use std::time::{Duration, Instant};

use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::esc::{Esc, EscConfig};
use crate::feedforward::{Feedforward, FeedforwardError, FfKind, LearnerLineStats};
use crate::plant::{Dip, PlantConfig, Sensor, SimRng};
use crate::surface::Surface;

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
        }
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

/// Runs one scan of `dip` on `surface`. `progress(lines_done, lines_total)` is called per line.
pub fn run_scan(
    surface: &Surface,
    dip: Dip,
    plant: &PlantConfig,
    esc_cfg: &EscConfig,
    cfg: &ScanConfig,
    ff: &mut dyn Feedforward,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<ScanOutcome, ScanError> {
    if !(cfg.scan_time_s > 0.0 && cfg.scan_time_s.is_finite()) {
        return Err(ScanError::Config("scan_time_s must be > 0".into()));
    }
    esc_cfg.check().map_err(ScanError::Config)?;
    let grid = surface.grid;
    let (w, h) = (grid.width, grid.height);
    let reference = surface.reference(dip);
    let mut esc = Esc::new(esc_cfg, plant, 0.0);
    let dt = esc.dt();
    let timing = Timing::new(cfg.scan_time_s, w, h, dt);
    let n_px = timing.steps_per_pixel;
    let settle_from = n_px / 2;
    let lost_after = (cfg.abort_pixels * timing.pixel_s / dt).floor() as usize;
    let lost_band = cfg.abort_widths * plant.dip_width_v;
    let mut rng = SimRng::seed_from_u64(cfg.seed);
    let mut sensor = Sensor::new(plant, dt, 0.0);
    let wall0 = Instant::now();

    ff.start(&grid, dip, timing.backward_s)?;
    let mut measured: Vec<Vec<f64>> = Vec::with_capacity(h);
    let mut lines = Vec::with_capacity(h);
    let mut aborted = None;
    let v00 = reference[0] + cfg.start_offset_v;
    let (mut vff, mut kind) = match ff.first_line(v00)? {
        Some(v) if v.len() == w && v.iter().all(|x| x.is_finite()) => (v, FfKind::Provisional),
        _ => (vec![v00; w], FfKind::Constant),
    };
    let mut learner: Option<LearnerLineStats> = None;
    let mut feedforward = Vec::with_capacity(h);
    let mut predicted_std = Vec::with_capacity(h);

    'scan: for line in 0..h {
        let mut std = None;
        if line > 0 {
            let pred = ff.predict_next(&measured, timing.backward_s)?;
            learner = pred.learner;
            match pred.values {
                Some(v) if v.len() == w && v.iter().all(|x| x.is_finite()) => {
                    vff = v;
                    kind = pred.kind.unwrap_or(FfKind::Previous);
                    std = pred
                        .std
                        .filter(|s| s.len() == w && s.iter().all(|x| x.is_finite()));
                }
                _ => {
                    vff = measured[line - 1].clone();
                    kind = FfKind::Fallback;
                }
            }
            if cfg.real_time {
                sleep_until(wall0, line as f64 * timing.line_s);
            }
        }
        if line == 0 || cfg.reset_each_line {
            esc.reset(0.0);
        }
        let k0 = line * w;
        sensor.reset(plant.df(
            vff[0] + esc.u,
            surface.centre_minus[k0],
            surface.centre_plus[k0],
        ));
        let mut values = Vec::with_capacity(w);
        let mut max_err = 0.0_f64;
        let mut out_steps = 0usize;
        // Pixelwise: the refreshed feedforward of the pixels ahead and the simulation step of
        // the current pixel's dwell at which it arrives (its latency is taken from the dwell).
        let line_start_vff = vff.clone();
        let mut pending: Option<(Vec<f64>, usize)> = None;
        let mut px_stats = PixelLineStats::default();
        let mut latencies = Vec::new();
        for i in 0..w {
            let mut v_ff = vff[i];
            let k = k0 + i;
            let (cm, cp, v_true) = (
                surface.centre_minus[k],
                surface.centre_plus[k],
                reference[k],
            );
            let mut sum = 0.0;
            for s in 0..n_px {
                if let Some((_, at)) = &pending
                    && s >= *at
                {
                    let (ahead, _) = pending.take().expect("pending");
                    vff[i..].copy_from_slice(&ahead[..w - i]);
                    v_ff = vff[i];
                }
                let vb = v_ff + esc.u + esc.dither();
                let m = sensor.step(plant.df(vb, cm, cp), &mut rng);
                esc.update(m);
                let centre = v_ff + esc.u;
                let err = (centre - v_true).abs();
                max_err = max_err.max(err);
                if err > lost_band {
                    out_steps += 1;
                    if out_steps > lost_after {
                        aborted = Some(Abort {
                            line,
                            pixel: i,
                            time_s: line as f64 * timing.line_s + (i * n_px + s + 1) as f64 * dt,
                            error_v: err,
                        });
                        break 'scan;
                    }
                } else {
                    out_steps = 0;
                }
                if s >= settle_from {
                    sum += centre;
                }
            }
            values.push(sum / (n_px - settle_from) as f64);
            if ff.is_pixelwise() {
                // Every pixel goes to the learner (line 0's answers are errors: no model yet; the
                // last pixel completes the line). An answer refreshes the pixels ahead from the
                // moment it arrives, its latency taken from the next pixel's dwell; a late one
                // (more than a dwell, or none) leaves the last prediction in use.
                // V_FF at the end of the dwell: an answer that came in its first half set the
                // V_FF of the half the value averages.
                let answer = ff.pixel_measured(line, i, values[i], v_ff)?;
                if line > 0 && i + 1 < w {
                    match answer {
                        Some(a)
                            if a.ahead.len() == w - i - 1
                                && a.ahead.iter().all(|x| x.is_finite())
                                && ((a.latency_s / dt).ceil() as usize) < n_px =>
                        {
                            pending = Some((a.ahead, (a.latency_s / dt).ceil() as usize));
                            px_stats.answers += 1;
                            latencies.push(a.latency_s);
                        }
                        _ => px_stats.late += 1,
                    }
                }
            }
            if cfg.real_time {
                sleep_until(
                    wall0,
                    line as f64 * timing.line_s + (i + 1) as f64 * timing.pixel_s,
                );
            }
        }
        let refl = &reference[k0..k0 + w];
        lines.push(LineRecord {
            line,
            ff_kind: kind,
            ff_rms_error_v: rms(vff.iter().zip(refl).map(|(a, b)| a - b)),
            max_tracking_error_v: max_err,
            rms_error_v: rms(values.iter().zip(refl).map(|(a, b)| a - b)),
            learner: learner.take(),
            pixelwise: ff.is_pixelwise().then(|| {
                latencies.sort_by(f64::total_cmp);
                px_stats.latency_p50_s = latencies.get(latencies.len() / 2).copied().unwrap_or(0.0);
                px_stats.latency_max_s = latencies.last().copied().unwrap_or(0.0);
                px_stats.line_start_ff_rms_error_v =
                    rms(line_start_vff.iter().zip(refl).map(|(a, b)| a - b));
                px_stats
            }),
        });
        measured.push(values);
        feedforward.push(vff.clone());
        predicted_std.push(std);
        progress(line + 1, h);
    }
    ff.finish();
    Ok(ScanOutcome {
        measured,
        aborted,
        lines,
        timing,
        feedforward,
        predicted_std,
    })
}

fn rms(it: impl Iterator<Item = f64>) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for v in it {
        s += v * v;
        n += 1;
    }
    if n == 0 { 0.0 } else { (s / n as f64).sqrt() }
}

fn sleep_until(wall0: Instant, sim_s: f64) {
    let target = wall0 + Duration::from_secs_f64(sim_s.max(0.0));
    let now = Instant::now();
    if target > now {
        std::thread::sleep(target - now);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::feedforward::{PixelAnswer, Prediction};
    use crate::surface::{Grid, SurfaceConfig, SurfaceKind};

    /// A pixelwise source whose answer is the true rest of the line, after `latency_s`; lines
    /// start with the previous line.
    struct Ahead {
        reference: Vec<f64>,
        width: usize,
        latency_s: f64,
    }

    impl Feedforward for Ahead {
        fn name(&self) -> String {
            "ahead".into()
        }
        fn start(&mut self, grid: &Grid, _: Dip, _: f64) -> Result<(), FeedforwardError> {
            self.width = grid.width;
            Ok(())
        }
        fn predict_next(&mut self, m: &[Vec<f64>], _: f64) -> Result<Prediction, FeedforwardError> {
            Ok(Prediction {
                values: m.last().cloned(),
                kind: Some(FfKind::Previous),
                ..Default::default()
            })
        }
        fn is_pixelwise(&self) -> bool {
            true
        }
        fn pixel_measured(
            &mut self,
            line: usize,
            pixel: usize,
            _: f64,
            _: f64,
        ) -> Result<Option<PixelAnswer>, FeedforwardError> {
            let w = self.width;
            Ok(Some(PixelAnswer {
                ahead: self.reference[line * w + pixel + 1..(line + 1) * w].to_vec(),
                latency_s: self.latency_s,
            }))
        }
    }

    fn scan(latency_s: f64) -> ScanOutcome {
        let plant = PlantConfig::default();
        let cfg = SurfaceConfig {
            kind: SurfaceKind::Random,
            seed: 3,
            ..Default::default()
        };
        let s = Surface::build(&cfg, &plant).unwrap();
        let mut ff = Ahead {
            reference: s.reference(Dip::Plus).to_vec(),
            width: 0,
            latency_s,
        };
        let sc = ScanConfig {
            scan_time_s: 2400.0,
            ..Default::default()
        };
        run_scan(
            &s,
            Dip::Plus,
            &plant,
            &EscConfig::default(),
            &sc,
            &mut ff,
            &mut |_, _| {},
        )
        .unwrap()
    }

    #[test]
    fn answers_in_time_refresh_the_pixels_ahead_and_late_ones_leave_the_last_prediction() {
        let fast = scan(0.0);
        assert!(fast.lines.len() > 3);
        for l in &fast.lines[1..] {
            let p = l.pixelwise.as_ref().expect("pixelwise stats");
            let width = fast.measured[0].len();
            assert_eq!((p.answers, p.late), (width - 1, 0), "line {}", l.line);
            // Pixel 0 keeps the line-start prediction; every later one is the truth.
            assert!(
                l.ff_rms_error_v < p.line_start_ff_rms_error_v,
                "line {}",
                l.line
            );
        }
        // An answer slower than a pixel dwell is late every time: the line start stays.
        let slow = scan(fast.timing.pixel_s * 1.5);
        for l in &slow.lines[1..] {
            let p = l.pixelwise.as_ref().unwrap();
            assert_eq!(p.answers, 0);
            assert_eq!(p.late, slow.measured[0].len() - 1);
            assert_eq!(l.ff_rms_error_v, p.line_start_ff_rms_error_v);
        }
        // Line 0 is scanned at a constant feedforward for every source: no stats to speak of.
        assert_eq!(fast.lines[0].pixelwise.as_ref().unwrap().answers, 0);
    }
}
