//! A prior map: another scan of the same grid (usually the other dip) as one more feedforward
//! candidate, with the check that keeps a map that does not fit from being served.
//!
//! Both dips move with the same potential, `V±(r) = (alpha0 V±_0 - s Phi(r)) / alpha(r)`: where
//! alpha changes little, a change of one dip (along a line or from line to line) is a fixed
//! multiple of the other's. So the candidate is the line measured last plus the map's change to
//! the next line, scaled: `V(., y+1) = V(., y) + a (P(., y+1) - P(., y))`. It carries the residual
//! of the affine map `a P + b` (what alpha(r) adds) from the line measured last, so only `a` is
//! fitted, by least squares on the measured lines' changes against the map's (along and across
//! lines), shrunk towards 1 (the physics' value where alpha is constant) while there are few.
//! Why this and not a two-output GP: `docs/design/primed-dips.md`.
//!
//! A map that does not explain the measured changes is rejected for the rest of the scan, as is
//! one whose prediction keeps scoring worse than the line measured last: the session then learns
//! alone. Pure: no I/O, no clocks.

use std::sync::Arc;

use super::config::PriorMap;

/// Recent lines the scale is fitted on.
const FIT_LINES: usize = 5;
/// Pseudo-differences pulling the scale towards 1: they steady the first pixels' fit and fade
/// within the first line (48-200 real differences).
const PSEUDO_POINTS: f64 = 2.0;
/// Below this RMS, V, a misfit is measurement noise and the ESC's jitter (a twentieth of the
/// simulated dip width): too small to judge the map by.
pub const NOISE_FLOOR_V: f64 = 2e-3;
/// A map that explains less of the measured changes than this is rejected.
pub const MIN_EXPLAINED: f64 = 0.5;
/// Consecutive scored lines the prior may predict worse than the line measured last before it
/// is rejected.
pub const LOSSES_TO_REJECT: u32 = 2;

/// Whether the prior is still offered.
#[derive(Debug, Clone, PartialEq)]
pub enum PriorStatus {
    /// Offered as a candidate.
    InUse,
    /// Rejected for the rest of the scan, and why.
    Rejected(String),
}

/// What a client sees of the prior.
#[derive(Debug, Clone, PartialEq)]
pub struct PriorReport {
    /// In use or rejected.
    pub status: PriorStatus,
    /// The learned scale `a` (1 before any line).
    pub scale: f64,
    /// Fraction of the measured changes the scaled map explains (0 before any line).
    pub explained: f64,
    /// Lines the prior's prediction was served for.
    pub lines_served: u32,
}

/// The session's prior map and what it learned of it.
#[derive(Debug, Clone, PartialEq)]
pub struct PriorModel {
    map: Arc<PriorMap>,
    width: usize,
    lines: usize,
    scale: f64,
    explained: f64,
    status: PriorStatus,
    losses: u32,
    served: u32,
}

impl PriorModel {
    /// A prior on a grid of `width x lines` (the map was checked against it).
    pub fn new(map: Arc<PriorMap>, width: usize, lines: usize) -> Self {
        Self {
            map,
            width,
            lines,
            scale: 1.0,
            explained: 0.0,
            status: PriorStatus::InUse,
            losses: 0,
            served: 0,
        }
    }

    /// Whether the prior is offered.
    pub fn in_use(&self) -> bool {
        self.status == PriorStatus::InUse
    }

    /// The learned scale.
    pub fn scale(&self) -> f64 {
        self.scale
    }

    /// The report a client sees.
    pub fn report(&self) -> PriorReport {
        PriorReport {
            status: self.status.clone(),
            scale: self.scale,
            explained: self.explained,
            lines_served: self.served,
        }
    }

    /// The map at pixel `i` of line `line`, if valid.
    fn at(&self, line: usize, i: usize) -> Option<f64> {
        if line >= self.lines || i >= self.width {
            return None;
        }
        let k = line * self.width + i;
        self.map.is_valid(k).then(|| self.map.values[k])
    }

    /// The map's change from `(from_line, from_i)` to `(line, i)`, where both are valid.
    fn change(
        &self,
        (from_line, from_i): (usize, usize),
        (line, i): (usize, usize),
    ) -> Option<f64> {
        Some(self.at(line, i)? - self.at(from_line, from_i)?)
    }

    /// Refits the scale on the recent lines (`(index, values, valid)`, ascending; values as the
    /// session trains on them) and rejects a map that explains too little of them.
    pub fn refit(&mut self, recent: &[(u32, &[f64], &[bool])]) {
        let recent = &recent[recent.len().saturating_sub(FIT_LINES)..];
        let ok = |valid: &[bool], i: usize| valid.get(i).copied().unwrap_or(true);
        let (mut sxy, mut sxx, mut syy, mut n) = (0.0, 0.0, 0.0, 0usize);
        let mut add = |dy: f64, dp: Option<f64>| {
            if let Some(dp) = dp
                && dy.is_finite()
            {
                sxy += dy * dp;
                sxx += dp * dp;
                syy += dy * dy;
                n += 1;
            }
        };
        for (k, &(line, values, valid)) in recent.iter().enumerate() {
            let l = line as usize;
            for i in 1..values.len().min(self.width) {
                if ok(valid, i) && ok(valid, i - 1) {
                    add(values[i] - values[i - 1], self.change((l, i - 1), (l, i)));
                }
            }
            if k > 0 {
                let (before, bvalues, bvalid) = recent[k - 1];
                if before + 1 == line {
                    for i in 0..values.len().min(bvalues.len()).min(self.width) {
                        if ok(valid, i) && ok(bvalid, i) {
                            add(values[i] - bvalues[i], self.change((l - 1, i), (l, i)));
                        }
                    }
                }
            }
        }
        if n == 0 || sxx <= 0.0 {
            return;
        }
        let pull = PSEUDO_POINTS * sxx / n as f64;
        let a = (sxy + pull) / (sxx + pull);
        let misfit = (syy - 2.0 * a * sxy + a * a * sxx).max(0.0);
        self.scale = a;
        self.explained = if syy > 0.0 { 1.0 - misfit / syy } else { 0.0 };
        let misfit_rms = (misfit / n as f64).sqrt();
        if self.in_use() && self.explained < MIN_EXPLAINED && misfit_rms > NOISE_FLOOR_V {
            self.status = PriorStatus::Rejected(format!(
                "the map explains {:.0} % of the measured changes (RMS misfit {:.1} mV), below {:.0} %",
                100.0 * self.explained.max(0.0),
                1e3 * misfit_rms,
                100.0 * MIN_EXPLAINED
            ));
        }
    }

    /// A line was scored: the prior's recent mean squared error against the line measured
    /// last's (`baseline`), V^2. Rejects a prior that lost [`LOSSES_TO_REJECT`] times running
    /// by more than noise.
    pub fn scored(&mut self, prior: Option<f64>, baseline: Option<f64>) {
        let (Some(p), Some(b)) = (prior, baseline) else {
            return;
        };
        if !self.in_use() {
            return;
        }
        if p > b && p > NOISE_FLOOR_V * NOISE_FLOOR_V {
            self.losses += 1;
        } else {
            self.losses = 0;
        }
        if self.losses >= LOSSES_TO_REJECT {
            self.status = PriorStatus::Rejected(format!(
                "its prediction was worse than the line measured last on {} lines running \
                 (RMS {:.1} mV against {:.1} mV)",
                self.losses,
                1e3 * p.sqrt(),
                1e3 * b.sqrt()
            ));
        }
    }

    /// The model with its scale fitted on the line in progress too (`train`: its pixels so far),
    /// for the scan's first line, when nothing is stored yet.
    pub fn with_line_in_progress(&self, index: u32, train: &[f64]) -> Self {
        let mut m = self.clone();
        m.refit(&[(index, train, &[])]);
        m
    }

    /// Counts a line (or pixel prediction) served by the prior.
    pub fn served(&mut self) {
        self.served += 1;
    }

    /// The candidate for line `target` from line `target - 1` as `previous` (as the session
    /// extrapolates it); `None` when the prior is rejected. Where the map has no value the
    /// pixel keeps the previous line's.
    pub fn predict_line(&self, target: u32, previous: &[f64]) -> Option<Vec<f64>> {
        if !self.in_use() || target == 0 {
            return None;
        }
        let t = target as usize;
        Some(
            previous
                .iter()
                .enumerate()
                .map(|(i, &v)| {
                    v + self
                        .change((t - 1, i), (t, i))
                        .map_or(0.0, |d| self.scale * d)
                })
                .collect(),
        )
    }

    /// The rest of line `index` from pixel `so_far.len()` (the pixels measured so far, at least
    /// one): from the line before (`previous`, if stored) moved by the map's change and by the
    /// misfit at the last measured pixel; on the scan's first line, from the last measured pixel
    /// moved by the map's change along the line. `None` when rejected or nothing is measured.
    pub fn predict_rest(
        &self,
        index: u32,
        so_far: &[f64],
        previous: Option<&[f64]>,
    ) -> Option<Vec<f64>> {
        let from = so_far.len();
        if !self.in_use() || from == 0 || from > self.width {
            return None;
        }
        let (l, last) = (index as usize, from - 1);
        let anchor = so_far[last];
        let rest = match previous.filter(|p| p.len() == self.width && index > 0) {
            Some(prev) => {
                let step = |i: usize| {
                    prev[i]
                        + self
                            .change((l - 1, i), (l, i))
                            .map_or(0.0, |d| self.scale * d)
                };
                let misfit = anchor - step(last);
                (from..self.width).map(|i| step(i) + misfit).collect()
            }
            None => (from..self.width)
                .map(|i| {
                    anchor
                        + self
                            .change((l, last), (l, i))
                            .map_or(0.0, |d| self.scale * d)
                })
                .collect(),
        };
        Some(rest)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model(values: Vec<f64>, w: usize, h: usize) -> PriorModel {
        PriorModel::new(
            Arc::new(PriorMap {
                values,
                ..Default::default()
            }),
            w,
            h,
        )
    }

    /// A smooth bump, row-major.
    fn bump(w: usize, h: usize) -> Vec<f64> {
        (0..w * h)
            .map(|k| {
                let (x, y) = ((k % w) as f64, (k / w) as f64);
                0.1 * (-((x - 8.0).powi(2) + (y - 6.0).powi(2)) / 20.0).exp()
            })
            .collect()
    }

    #[test]
    fn an_affine_map_is_learned_and_predicts_the_next_line_exactly() {
        let (w, h) = (16, 12);
        let p = bump(w, h);
        let truth: Vec<f64> = p.iter().map(|v| 1.7 * v - 0.4).collect();
        let mut m = model(p, w, h);
        let line = |y: usize| truth[y * w..(y + 1) * w].to_vec();
        let (l0, l1) = (line(0), line(1));
        m.refit(&[(0, &l0, &[]), (1, &l1, &[])]);
        // Shrunk towards 1 by the pseudo-points only.
        assert!((m.scale() - 1.7).abs() < 0.15, "{}", m.scale());
        let many: Vec<Vec<f64>> = (0..6).map(line).collect();
        let recent: Vec<(u32, &[f64], &[bool])> = many
            .iter()
            .enumerate()
            .map(|(k, v)| (k as u32, v.as_slice(), &[][..]))
            .collect();
        m.refit(&recent);
        assert!(m.report().explained > 0.99);
        let pred = m.predict_line(6, &many[5]).unwrap();
        let err = pred
            .iter()
            .zip(line(6))
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        // Exact up to the remaining shrinkage of the scale.
        assert!(err < 0.02 * 0.1, "{err}");
        assert!(m.in_use());
    }

    #[test]
    fn a_map_that_explains_nothing_is_rejected_and_predicts_nothing() {
        let (w, h) = (16, 12);
        let mut m = model(bump(w, h), w, h);
        // Lines that zig-zag where the map is smooth.
        let l0: Vec<f64> = (0..w)
            .map(|i| if i % 2 == 0 { 0.05 } else { -0.05 })
            .collect();
        m.refit(&[(0, &l0, &[])]);
        assert!(
            matches!(m.report().status, PriorStatus::Rejected(_)),
            "{:?}",
            m.report()
        );
        assert!(m.predict_line(1, &l0).is_none());
        assert!(m.predict_rest(1, &l0[..3], Some(&l0)).is_none());
    }

    #[test]
    fn a_prior_that_keeps_losing_is_rejected_but_noise_is_not_a_loss() {
        let (w, h) = (8, 8);
        let mut m = model(bump(w, h), w, h);
        m.scored(Some(1e-7), Some(1e-8));
        m.scored(Some(1e-7), Some(1e-8));
        assert!(m.in_use(), "below the noise floor");
        m.scored(Some(1e-4), Some(1e-5));
        assert!(m.in_use());
        m.scored(Some(1e-4), Some(1e-5));
        assert!(!m.in_use());
    }

    #[test]
    fn the_rest_of_a_line_follows_the_map_from_the_last_pixel() {
        let (w, h) = (10, 4);
        let p: Vec<f64> = (0..w * h).map(|k| (k % w) as f64 * 0.01).collect();
        let m = model(p, w, h);
        // First line: from pixel 2's value along the map's slope (scale 1).
        let rest = m.predict_rest(0, &[0.5, 0.51, 0.52], None).unwrap();
        assert_eq!(rest.len(), 7);
        assert!((rest[0] - 0.53).abs() < 1e-12 && (rest[6] - 0.59).abs() < 1e-12);
        // A later line: the previous line moved by the map (no change across lines here) and by
        // the misfit at the last pixel.
        let prev: Vec<f64> = (0..w).map(|i| 1.0 + i as f64 * 0.01).collect();
        let rest = m.predict_rest(1, &[1.1, 1.11], Some(&prev)).unwrap();
        assert!((rest[0] - (prev[2] + 0.1)).abs() < 1e-12);
    }
}
