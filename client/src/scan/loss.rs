//! Whether the dip is being lost, from what the instrument observes: the depth of the dip under
//! the tip, the background it knows from its initial spectrum minus the measured frequency
//! shift. Tracking, the depth is about the plant's (the dither costs a few per cent); a few dip
//! widths off it falls to the background's level, long before the truth's abort rule (3 widths
//! for a pixel dwell) ends the image. Never the true dip position.

use crate::plant::PlantConfig;

/// The detector of one line attempt.
#[derive(Clone, Debug)]
pub struct LossDetector {
    /// `dt / T` of the low-pass on the depth.
    beta: f64,
    /// Low-passed observed depth, Hz.
    depth: f64,
    /// Below this depth the dip is being lost, Hz.
    threshold: f64,
    /// Steps below the threshold in a row.
    below: usize,
    /// Steps below it that say the dip is being lost.
    patience: usize,
}

impl LossDetector {
    /// A detector for a line at pixel dwell `pixel_s` and simulation step `dt`: depth low-passed
    /// over min(half a dither period, a quarter dwell), lost when below `fraction` of the
    /// plant's depth for a quarter of a dwell.
    pub fn new(plant: &PlantConfig, dither_hz: f64, fraction: f64, pixel_s: f64, dt: f64) -> Self {
        let t = (0.5 / dither_hz.max(1e-9)).min(pixel_s / 4.0).max(dt);
        Self {
            beta: (dt / t).min(1.0),
            depth: plant.dip_depth_hz,
            threshold: fraction * plant.dip_depth_hz,
            below: 0,
            patience: ((pixel_s / 4.0) / dt).ceil().max(1.0) as usize,
        }
    }

    /// The observed depth at bias `vb` with frequency shift `df_measured`: the background
    /// (`df0 - kappa (vb - Vcpd)^2`, known from the initial spectrum) minus the measurement.
    pub fn observed_depth(plant: &PlantConfig, vb: f64, df_measured: f64) -> f64 {
        let b = vb - plant.vcpd_v;
        plant.df0_hz - plant.kappa_hz_per_v2 * b * b - df_measured
    }

    /// One simulation step: `true` when the dip is being lost.
    pub fn step(&mut self, observed_depth: f64) -> bool {
        self.depth += self.beta * (observed_depth - self.depth);
        if self.depth < self.threshold {
            self.below += 1;
        } else {
            self.below = 0;
        }
        self.below >= self.patience
    }

    /// The low-passed depth, Hz.
    pub fn depth(&self) -> f64 {
        self.depth
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_depth_is_the_dip_when_tracking_and_falls_off_it() {
        let p = PlantConfig::default();
        let (c, w) = (0.5, p.dip_width_v);
        let at = |off: f64| LossDetector::observed_depth(&p, c + off, p.df(c + off, -0.8, c));
        assert!((at(0.0) - p.dip_depth_hz).abs() < 1e-3);
        assert!(at(3.0 * w) < 0.02 * p.dip_depth_hz);
        // A quarter dwell of 3 widths off is enough; at the centre never.
        let mut d = LossDetector::new(&p, 40.0, 0.25, 0.02, 1.0 / 1600.0);
        assert!((0..200).all(|_| !d.step(at(0.0))));
        let steps = (0..200).position(|_| d.step(at(3.0 * w))).unwrap();
        assert!(steps > 2 && steps < 32, "{steps}");
    }
}
