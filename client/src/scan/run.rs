//! The scan loop: per line the source's prediction, the line's dwell (fixed, recommended, or a
//! rescan's longer one), the ESC tracking the dip pixel by pixel, and the line abandoned and
//! scanned again when the instrument sees the dip being lost.

use std::time::{Duration, Instant};

use rand::SeedableRng;

use super::loss::LossDetector;
use super::{
    Abort, LineRecord, PixelLineStats, Rescan, ScanConfig, ScanError, ScanOutcome, Timing,
};
use crate::esc::{Esc, EscConfig};
use crate::feedforward::{DwellAdvice, Feedforward, FfKind, LearnerLineStats};
use crate::plant::{Dip, PlantConfig, Sensor, SimRng};
use crate::surface::Surface;

/// How one attempt at a line ended.
enum Attempt {
    /// Every pixel measured.
    Done {
        values: Vec<f64>,
        max_err: f64,
        px_stats: PixelLineStats,
        latencies: Vec<f64>,
    },
    /// The instrument saw the dip being lost at this pixel.
    Lost { pixel: usize, depth_hz: f64 },
    /// The truth's rule: the dip was lost.
    Aborted(Abort),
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
    cfg.check()?;
    esc_cfg.check().map_err(ScanError::Config)?;
    let grid = surface.grid;
    let (w, h) = (grid.width, grid.height);
    let reference = surface.reference(dip);
    let mut esc = Esc::new(esc_cfg, plant, 0.0);
    let dt = esc.dt();
    let timing = Timing::new(cfg.scan_time_s, w, h, dt);
    let (dwell_lo, dwell_hi) = cfg.dwell_limits(timing.pixel_s);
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
    let mut rescans = Vec::new();
    // Simulated time at the start of the line, s.
    let mut clock = 0.0;
    // The dwell of the line scanned last (its backward half is the learner's budget).
    let mut last_dwell = timing.pixel_s;

    'scan: for line in 0..h {
        let mut std = None;
        let mut advice: Option<DwellAdvice> = None;
        if line > 0 {
            // The backward half of a line is as long as its forward half.
            let backward_s = if last_dwell == timing.pixel_s {
                timing.backward_s
            } else {
                last_dwell * w as f64
            };
            let pred = ff.predict_next(&measured, backward_s)?;
            learner = pred.learner;
            advice = pred.dwell;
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
                sleep_until(wall0, clock);
            }
        }
        let mut dwell = match &advice {
            Some(a) if cfg.adaptive && a.pixel_dwell_s.is_finite() && a.pixel_dwell_s > 0.0 => {
                a.pixel_dwell_s.clamp(dwell_lo, dwell_hi)
            }
            _ => timing.pixel_s,
        };
        let line_start_vff = vff.clone();
        let mut tries = 0u32;
        let done = loop {
            ff.line_dwell(line, dwell);
            let detect = tries < cfg.max_rescans;
            let attempt = scan_line(
                &LineCtx {
                    surface,
                    reference,
                    plant,
                    esc_cfg,
                    cfg,
                    line,
                    dwell,
                    dt,
                    lost_band,
                    detect,
                    clock,
                    wall0,
                },
                &line_start_vff,
                &mut vff,
                &mut esc,
                &mut sensor,
                &mut rng,
                ff,
            )?;
            match attempt {
                Attempt::Lost { pixel, depth_hz } => {
                    rescans.push(Rescan {
                        line,
                        pixel,
                        pixel_dwell_s: dwell,
                        depth_hz,
                    });
                    ff.line_lost(line);
                    clock += 2.0 * w as f64 * dwell;
                    vff.copy_from_slice(&line_start_vff);
                    dwell *= cfg.rescan_slowdown;
                    tries += 1;
                }
                Attempt::Aborted(a) => {
                    aborted = Some(a);
                    break 'scan;
                }
                Attempt::Done {
                    values,
                    max_err,
                    px_stats,
                    latencies,
                } => break (values, max_err, px_stats, latencies),
            }
        };
        let (values, max_err, mut px_stats, mut latencies) = done;
        clock += 2.0 * w as f64 * dwell;
        last_dwell = dwell;
        let refl = &reference[line * w..(line + 1) * w];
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
            pixel_dwell_s: dwell,
            rescans: tries,
            dwell_advice: advice,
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
        rescans,
        elapsed_s: clock,
    })
}

/// What one line attempt needs besides the state it changes.
struct LineCtx<'a> {
    surface: &'a Surface,
    reference: &'a [f64],
    plant: &'a PlantConfig,
    esc_cfg: &'a EscConfig,
    cfg: &'a ScanConfig,
    line: usize,
    /// Pixel dwell of this attempt, s.
    dwell: f64,
    dt: f64,
    lost_band: f64,
    /// Watch for the dip being lost ([`LossDetector`]).
    detect: bool,
    /// Simulated time at the line's start, s.
    clock: f64,
    wall0: Instant,
}

/// Scans line `c.line` from its start with `vff` (refreshed in place by a pixelwise source).
#[allow(clippy::too_many_arguments)]
fn scan_line(
    c: &LineCtx,
    line_start_vff: &[f64],
    vff: &mut [f64],
    esc: &mut Esc,
    sensor: &mut Sensor,
    rng: &mut SimRng,
    ff: &mut dyn Feedforward,
) -> Result<Attempt, ScanError> {
    let (surface, plant, cfg, line, dt) = (c.surface, c.plant, c.cfg, c.line, c.dt);
    let w = surface.grid.width;
    let n_px = ((c.dwell / dt).round() as usize).max(1);
    let settle_from = n_px / 2;
    let lost_after = (cfg.abort_pixels * c.dwell / dt).floor() as usize;
    let mut detector = c.detect.then(|| {
        LossDetector::new(
            plant,
            c.esc_cfg.dither_hz,
            cfg.loss_depth_fraction,
            c.dwell,
            dt,
        )
    });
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
    // Pixelwise: the refreshed feedforward of the pixels ahead and the simulation step of the
    // current pixel's dwell at which it arrives (its latency is taken from the dwell).
    let mut pending: Option<(Vec<f64>, usize)> = None;
    let mut px_stats = PixelLineStats::default();
    let mut latencies = Vec::new();
    debug_assert_eq!(line_start_vff.len(), w);
    for i in 0..w {
        let mut v_ff = vff[i];
        let k = k0 + i;
        let (cm, cp, v_true) = (
            surface.centre_minus[k],
            surface.centre_plus[k],
            c.reference[k],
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
            let m = sensor.step(plant.df(vb, cm, cp), rng);
            esc.update(m);
            let centre = v_ff + esc.u;
            let err = (centre - v_true).abs();
            max_err = max_err.max(err);
            if err > c.lost_band {
                out_steps += 1;
                if out_steps > lost_after {
                    return Ok(Attempt::Aborted(Abort {
                        line,
                        pixel: i,
                        time_s: c.clock + (i * n_px + s + 1) as f64 * dt,
                        error_v: err,
                    }));
                }
            } else {
                out_steps = 0;
            }
            if let Some(d) = detector.as_mut()
                && d.step(LossDetector::observed_depth(plant, vb, m))
            {
                return Ok(Attempt::Lost {
                    pixel: i,
                    depth_hz: d.depth(),
                });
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
            sleep_until(c.wall0, c.clock + (i + 1) as f64 * c.dwell);
        }
    }
    Ok(Attempt::Done {
        values,
        max_err,
        px_stats,
        latencies,
    })
}

pub(crate) fn rms(it: impl Iterator<Item = f64>) -> f64 {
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
