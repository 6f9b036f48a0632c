//! The ESC's first-order lag along a line, and the check of the stated time constant against
//! the measured lines.

use super::Selector;

/// Largest amplification of measurement noise [`EscLag::undo`] may cause (`1 / (1 - c)`): beyond
/// it (dwell below ~tau / 15) the correction undoes only part of the lag. Undoing a lag that
/// strong divides by a number near 0, so a time constant stated a little too long turns into a
/// large overshoot; 20 keeps every rung of a 63-pixel scan from 30 s (`1 / (1 - c)` = 14.6 at
/// tau = 40 ms) fully corrected.
pub const MAX_LAG_GAIN: f64 = 20.0;

/// The ESC's lag along a line, as the session was told it (`pixel_dwell_s`, `esc_tau_s`).
///
/// Near the dip the ESC is first order (`plant-model.md`): within a line its integrator `u`
/// starts at 0 (reset to the feedforward) and relaxes towards `e = V_true - V_FF` with time
/// constant `tau_s`, and a pixel's value is `V_FF + mean(u)` over the second half of its dwell.
/// At short scan times (dwell ~ tau / 3) a measured line is the true line low-passed along x,
/// the more so the worse its feedforward was; scoring predictors against it flatters
/// extrapolators (`docs/results/robustness/README.md`). [`EscLag::undo`] inverts that model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EscLag {
    /// Dwell per pixel, s (> 0).
    pub pixel_dwell_s: f64,
    /// The ESC's time constant, s (> 0).
    pub tau_s: f64,
}

impl EscLag {
    /// The same lag for a line measured at `pixel_dwell_s` (`None`: the session's dwell).
    pub fn at_dwell(self, pixel_dwell_s: Option<f64>) -> Self {
        Self {
            pixel_dwell_s: pixel_dwell_s.unwrap_or(self.pixel_dwell_s),
            ..self
        }
    }

    /// The line the ESC was tracking, from the `measured` line and the `feedforward` it was
    /// scanned with (same length; a shorter feedforward is padded with its last value).
    /// Exact for the first-order model; measurement noise grows by about `1 / (1 - c)`
    /// (`c` below: 4.5x at dwell = tau / 3, 1.3x at dwell = 3 tau).
    ///
    /// Where that amplification would exceed [`MAX_LAG_GAIN`], `c` is lowered to
    /// `1 - 1 / MAX_LAG_GAIN`: the lag is undone only in part, and noise grows at most 20x.
    pub fn undo(&self, measured: &[f64], feedforward: &[f64]) -> Vec<f64> {
        let (a, c) = self.coefficients();
        let c = c.min(1.0 - 1.0 / MAX_LAG_GAIN);
        if !(c.is_finite() && a.is_finite()) {
            return measured.to_vec();
        }
        let mut u0 = 0.0;
        let mut out = Vec::with_capacity(measured.len());
        for (i, &m) in measured.iter().enumerate() {
            let ff = feedforward
                .get(i)
                .or(feedforward.last())
                .copied()
                .unwrap_or(m);
            let e = ((m - ff) - c * u0) / (1.0 - c);
            u0 = (1.0 - a) * e + a * u0;
            out.push(ff + e);
        }
        out
    }

    /// `(a, c)` of the first-order model: the mean of `u` over the second half of a dwell is
    /// `(1 - c) e + c u0`, `u` at its end `(1 - a) e + a u0`.
    fn coefficients(&self) -> (f64, f64) {
        // The GP's lag operator uses the same coefficients: one model on both sides.
        let (a, c, _, _) = crate::gp::lag::lag_coefficients(self.pixel_dwell_s / self.tau_s);
        (a, c)
    }

    /// How much [`Self::undo`] amplifies measurement noise: `1 / (1 - c)`, capped at
    /// [`MAX_LAG_GAIN`].
    pub fn gain(&self) -> f64 {
        let (_, c) = self.coefficients();
        (1.0 / (1.0 - c)).min(MAX_LAG_GAIN)
    }

    /// What the ESC adds to the feedforward along a line whose feedforward error is `error`
    /// (`V_true - V_FF` per pixel): the forward model [`Self::undo`] inverts, `L e`. It only
    /// smooths, so it is well conditioned at any dwell and time constant.
    pub fn apply(&self, error: &[f64]) -> Vec<f64> {
        let (a, c) = self.coefficients();
        let mut u0 = 0.0;
        error
            .iter()
            .map(|&e| {
                let m = (1.0 - c) * e + c * u0;
                u0 = (1.0 - a) * e + a * u0;
                m
            })
            .collect()
    }
}

/// Served lines the check of the stated lag looks back over.
pub const LAG_CHECK_LINES: usize = 8;
/// The time constants the check weighs: the stated one times `2^(j/2)`, `|j| <= 4` (a quarter
/// to four times).
const LAG_CHECK_STEPS: i32 = 4;
/// A time constant replaces the one in force only if it makes consecutive corrected lines
/// this much more alike (the one in force, and the stated one first, win near-ties).
const LAG_CHECK_TOLERANCE: f64 = 1.1;
/// Adjacent pairs of served lines from which a time constant in force shorter than the stated
/// one keeps near-ties: with two or three the amplified noise alone can make a shorter one
/// look 10-20 % better under the right one, and that should not stand for the whole scan.
pub(super) const LAG_CHECK_FIRM_PAIRS: usize = 4;

impl Selector {
    /// Checks the lag in force against the measured lines and replaces it where they
    /// contradict it.
    ///
    /// Under the right time constant, undoing the lag gives the true lines, whatever
    /// feedforward each was scanned with: consecutive corrected lines differ only by the
    /// surface's own change (and amplified noise). Under a wrong one each corrected line keeps
    /// a residue of its own feedforward error, which differs from line to line. So among the
    /// stated time constant times a quarter to four, the one in force is the one that makes the
    /// corrected lines of the last [`LAG_CHECK_LINES`] served lines most alike (mean squared
    /// change of valid pixels between adjacent lines). Noise, amplified more by the longer time
    /// constants, tilts the choice towards less correction: the safe side. Needs two adjacent
    /// pairs.
    ///
    /// Near-ties go to the stated time constant, then to the one in force; except that, from
    /// [`LAG_CHECK_FIRM_PAIRS`] pairs on, a time constant in force shorter than the stated one
    /// (put there because the lines showed over-correction) keeps them before the stated one. The evidence against a lag comes
    /// from lines fed forward badly: once a well-corrected GP feeds forward within a few mV,
    /// every time constant undoes about the same small error and the costs tie. Going back to
    /// the stated lag on such a tie would over-correct again, and the next line with a large
    /// error (a steep part of the surface) would then be corrected with the wrong lag, trained
    /// on and fed forward.
    pub(super) fn check_lag(&mut self) {
        let Some(stated) = self.stated else {
            return;
        };
        let recent: Vec<_> = self.history.iter().rev().take(LAG_CHECK_LINES).collect();
        let pairs: Vec<_> = recent
            .windows(2)
            .filter(|w| *w[0].0 == *w[1].0 + 1)
            .map(|w| ((*w[1].0, w[1].1), (*w[0].0, w[0].1)))
            .collect();
        let dwell = |k: u32| self.dwells.get(&k).copied();
        if pairs.len() < 2 {
            return;
        }
        let cost = |lag: EscLag| -> f64 {
            let (mut sum, mut n) = (0.0, 0usize);
            for ((k0, (m0, f0, v0)), (k1, (m1, f1, v1))) in &pairs {
                let (c0, c1) = (
                    lag.at_dwell(dwell(*k0)).undo(m0, f0),
                    lag.at_dwell(dwell(*k1)).undo(m1, f1),
                );
                for (i, (a, b)) in c1.iter().zip(&c0).enumerate() {
                    let ok = |v: &Vec<bool>| v.get(i).copied().unwrap_or(true);
                    if ok(v0) && ok(v1) && (a - b).is_finite() {
                        sum += (a - b).powi(2);
                        n += 1;
                    }
                }
            }
            if n == 0 {
                f64::INFINITY
            } else {
                sum / n as f64
            }
        };
        let with_tau = |j: i32| EscLag {
            pixel_dwell_s: stated.pixel_dwell_s,
            tau_s: stated.tau_s * 2f64.powf(f64::from(j) / 2.0),
        };
        let mut best = (stated, cost(stated));
        let stated_cost = best.1;
        for j in (-LAG_CHECK_STEPS..=LAG_CHECK_STEPS).filter(|j| *j != 0) {
            let lag = with_tau(j);
            let c = cost(lag);
            if c < best.1 {
                best = (lag, c);
            }
        }
        let current = self.lag.unwrap_or(stated);
        let current_ties = cost(current) <= LAG_CHECK_TOLERANCE * best.1;
        let firm = pairs.len() >= LAG_CHECK_FIRM_PAIRS && current.tau_s < stated.tau_s;
        let pick = if firm && current_ties {
            current
        } else if stated_cost <= LAG_CHECK_TOLERANCE * best.1 {
            stated
        } else if current_ties {
            current
        } else {
            best.0
        };
        if pick != current {
            self.lag = Some(pick);
            self.corrected = self
                .history
                .iter()
                .map(|(k, (m, f, _))| (*k, pick.at_dwell(dwell(*k)).undo(m, f)))
                .collect();
        }
    }

    /// The lag in force (the stated one, or the one the measured lines support better).
    pub fn lag(&self) -> Option<EscLag> {
        self.lag
    }
}
