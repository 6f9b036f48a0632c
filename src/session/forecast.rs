//! The feedforward policy: which predictor's line the microscope gets (issue 12).
//!
//! The GP is far more accurate than the previous line where it works, but at the shortest scan
//! times it can extrapolate the ESC's lag and lose the dip where the instrument's previous-line
//! feedforward still completes (`docs/feedforward-robustness.md`). The selector keeps, per target
//! line, what each candidate (the GP's mean, the previous line, linear extrapolation) predicted;
//! when the line is measured it scores each by its one-line-ahead RMS error against it, and the
//! next line is served by the candidate with the smallest mean squared error over the last few
//! lines. So the GP serves wherever it has recently been the best predictor, and the scan is never
//! left with a GP that has been predicting worse than the previous line.
//!
//! When the session knows the pixel dwell and the ESC's time constant ([`EscLag`]), SELECT works
//! on the measured lines with the ESC's lag undone: the scores are against them (honest
//! one-line-ahead errors), the GP trains on them and the simple predictors extrapolate them, and
//! a candidate replaces the previous line only if it was no worse on its worst pixels either.
//!
//! Pure: no I/O, no clocks, no transport types; the session calls [`Selector::observe`] per
//! measured line and [`Selector::choose`] per prediction. `proto::convert` maps the enums.

use std::collections::BTreeMap;

/// A candidate predictor of the next line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Predictor {
    /// The GP's posterior mean.
    Gp,
    /// The last measured line.
    PreviousLine,
    /// `2 V(., y) - V(., y-1)`.
    Linear,
}

impl Predictor {
    /// Every candidate, in the order ties are broken (the GP first).
    pub const ALL: [Predictor; 3] = [Predictor::Gp, Predictor::PreviousLine, Predictor::Linear];

    /// Lower-case name for metrics labels and views.
    pub fn name(self) -> &'static str {
        match self {
            Predictor::Gp => "gp",
            Predictor::PreviousLine => "previous_line",
            Predictor::Linear => "linear",
        }
    }
}

/// The feedforward policy a client asks for (the config's `feedforward`; `None` there means
/// [`FeedforwardPolicy::Select`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FeedforwardPolicy {
    /// The GP's mean, always (the paper's method).
    Gp,
    /// Per line, the candidate with the smallest recent one-line-ahead error.
    Select,
}

/// How a session makes its feedforward.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Policy {
    /// The GP's mean, always (the paper's method).
    Gp,
    /// The candidate with the smallest recent one-line-ahead error.
    Select {
        /// Measured lines the error is averaged over (>= 1).
        lines: u32,
        /// Another predictor replaces the previous line only if its recent MSE is below this
        /// fraction of the previous line's, in (0, 1].
        margin: f64,
    },
}

/// Default of `selection_margin`: the measured lines lag the surface (the ESC's time constant is
/// several pixel dwells at short scan times), and a score against them flatters extrapolating
/// predictors, so the previous line is left only for a predictor with half its recent MSE.
pub const DEFAULT_SELECTION_MARGIN: f64 = 0.5;

/// Default of `selection_linear_margin`: on the development seeds (79, 103-106, 60-240 s) 0.4
/// gave 0.97x the MSE of 1 (the smaller recent error wins) and two more completing scans, 0.7
/// 0.95x and one more; R1 V- at 5 min then reaches nMSE < 1e-5 (`docs/feedforward-robustness.md`).
pub const DEFAULT_LINEAR_MARGIN: f64 = 0.4;

/// Default of `selection_lines`: two lines react within a line to a GP that starts to drift and
/// still average out one unlucky line.
pub const DEFAULT_SELECTION_LINES: u32 = 2;
/// Largest `selection_lines` accepted.
pub const MAX_SELECTION_LINES: u32 = 64;

/// The ESC's lag along a line, as the session was told it (`pixel_dwell_s`, `esc_tau_s`).
///
/// Near the dip the ESC is first order (`plant-model.md`): within a line its integrator `u`
/// starts at 0 (reset to the feedforward) and relaxes towards `e = V_true - V_FF` with time
/// constant `tau_s`, and a pixel's value is `V_FF + mean(u)` over the second half of its dwell.
/// At short scan times (dwell ~ tau / 3) a measured line is the true line low-passed along x,
/// the more so the worse its feedforward was; scoring predictors against it flatters
/// extrapolators (`docs/feedforward-robustness.md`). [`EscLag::undo`] inverts that model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EscLag {
    /// Dwell per pixel, s (> 0).
    pub pixel_dwell_s: f64,
    /// The ESC's time constant, s (> 0).
    pub tau_s: f64,
}

impl EscLag {
    /// The line the ESC was tracking, from the `measured` line and the `feedforward` it was
    /// scanned with (same length; a shorter feedforward is padded with its last value).
    /// Exact for the first-order model; measurement noise grows by about `1 / (1 - c)`
    /// (`c` below: 4.5x at dwell = tau / 3, 1.3x at dwell = 3 tau).
    pub fn undo(&self, measured: &[f64], feedforward: &[f64]) -> Vec<f64> {
        let r = self.pixel_dwell_s / self.tau_s;
        // mean of u over the second half of a dwell = (1 - c) e + c u0; u at its end =
        // (1 - a) e + a u0.
        let a = (-r).exp();
        let c = (2.0 / r) * ((-r / 2.0).exp() - a);
        if !(c.is_finite() && a.is_finite() && c < 1.0 - 1e-9) {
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
}

/// Lines whose lag-corrected values a selector keeps (more than any active set).
pub const MAX_CORRECTED_LINES: u32 = 64;

/// What the selector keeps between lines.
#[derive(Debug, Clone, PartialEq)]
pub struct Selector {
    policy: Policy,
    /// Scores against the measured lines with the ESC's lag undone, when the session knows it.
    lag: Option<EscLag>,
    /// Per target line: the mean served for it (the feedforward it was scanned with), kept
    /// while a lag is known.
    served_means: BTreeMap<u32, Vec<f64>>,
    /// Per measured line (the last [`MAX_CORRECTED_LINES`]): the line with the lag undone.
    corrected: BTreeMap<u32, Vec<f64>>,
    /// Per target line: each candidate's prediction of it (the latest one made).
    pending: BTreeMap<u32, Vec<(Predictor, Vec<f64>)>>,
    /// Per candidate: (line, mean squared error, largest absolute error) of its last scored
    /// lines, oldest first.
    scores: BTreeMap<Predictor, Vec<(u32, f64, f64)>>,
    /// Predictions served per predictor.
    served: BTreeMap<Predictor, u64>,
    /// Linear extrapolation is the replacement candidate over the GP only below this fraction
    /// of the GP's recent error.
    linear_margin: f64,
}

impl Selector {
    /// A fresh selector; `lag`: score against lag-corrected lines.
    pub fn new(policy: Policy, lag: Option<EscLag>) -> Self {
        Self {
            policy,
            lag,
            served_means: BTreeMap::new(),
            corrected: BTreeMap::new(),
            pending: BTreeMap::new(),
            scores: BTreeMap::new(),
            served: BTreeMap::new(),
            linear_margin: 1.0,
        }
    }

    /// The same with linear extrapolation chosen over the GP only below `margin` times the GP's
    /// recent error (1: the smaller error wins).
    pub fn with_linear_margin(mut self, margin: f64) -> Self {
        self.linear_margin = margin;
        self
    }

    /// The policy.
    pub fn policy(&self) -> Policy {
        self.policy
    }

    fn window(&self) -> usize {
        match self.policy {
            Policy::Gp => DEFAULT_SELECTION_LINES as usize,
            Policy::Select { lines, .. } => lines.max(1) as usize,
        }
    }

    /// Line `index` was measured: scores every candidate's prediction of it over the valid
    /// pixels (`valid` empty = all valid). Predictions of lines before it are dropped.
    ///
    /// With a lag, the score is against the line with the lag undone ([`EscLag::undo`]): the
    /// feedforward it was scanned with is `feedforward` if the client sent it (its own fallback
    /// or an earlier prediction), else the mean last served for it, or for a line never served
    /// (the scan's first), a constant at its first value (a scan starts with a spectrum that
    /// locates the dip at its first pixel).
    pub fn observe(
        &mut self,
        index: u32,
        values: &[f64],
        valid: &[bool],
        feedforward: Option<&[f64]>,
    ) {
        let window = self.window();
        let corrected;
        let values = match self.lag {
            Some(lag) => {
                let served = self
                    .served_means
                    .remove(&index)
                    .filter(|f| f.len() == values.len());
                let sent = feedforward.filter(|f| f.len() == values.len());
                let ff = match (sent, &served) {
                    (Some(f), _) => f.to_vec(),
                    (None, Some(f)) => f.clone(),
                    (None, None) => vec![values.first().copied().unwrap_or(0.0); values.len()],
                };
                corrected = lag.undo(values, &ff);
                self.served_means = self.served_means.split_off(&(index + 1));
                // A line never served (the first, scanned with a constant feedforward far from
                // the surface) is kept as measured for training and extrapolation: its errors
                // are beyond the first-order model (the ESC is slower outside +-w). The
                // feedforward a client sends changes what is undone, not which lines are.
                if served.is_some() {
                    self.corrected.insert(index, corrected.clone());
                }
                let old = index.saturating_sub(MAX_CORRECTED_LINES);
                self.corrected = self.corrected.split_off(&old);
                corrected.as_slice()
            }
            None => values,
        };
        if let Some(cands) = self.pending.remove(&index) {
            for (p, pred) in cands {
                let (mut s, mut n, mut worst) = (0.0, 0usize, 0.0_f64);
                for (i, (a, b)) in pred.iter().zip(values).enumerate() {
                    if valid.get(i).copied().unwrap_or(true) && a.is_finite() && b.is_finite() {
                        s += (a - b).powi(2);
                        worst = worst.max((a - b).abs());
                        n += 1;
                    }
                }
                if n == 0 {
                    continue;
                }
                let v = self.scores.entry(p).or_default();
                v.retain(|(l, _, _)| *l != index);
                v.push((index, s / n as f64, worst));
                let excess = v.len().saturating_sub(window);
                v.drain(..excess);
            }
        }
        self.pending = self.pending.split_off(&(index + 1));
    }

    /// Line `index` was scanned with `feedforward` (the pixel path's refreshed V_FF, sent by
    /// the client), not with the mean last served for it: [`Self::observe`] undoes the lag with it.
    pub fn feedforward_used(&mut self, index: u32, feedforward: Vec<f64>) {
        if self.lag.is_some() {
            self.served_means.insert(index, feedforward);
        }
    }

    /// Mean squared one-line-ahead error of `p` over its scored window, V^2.
    pub fn recent_mse(&self, p: Predictor) -> Option<f64> {
        let v = self.scores.get(&p)?;
        (!v.is_empty()).then(|| v.iter().map(|(_, e, _)| e).sum::<f64>() / v.len() as f64)
    }

    /// Mean over its scored window of `p`'s largest absolute one-line-ahead error on a line, V.
    pub fn recent_worst(&self, p: Predictor) -> Option<f64> {
        let v = self.scores.get(&p)?;
        (!v.is_empty()).then(|| v.iter().map(|(_, _, w)| w).sum::<f64>() / v.len() as f64)
    }

    /// Line `index` with the ESC's lag undone, under SELECT with a known lag (what the GP
    /// trains on and the simple predictors extrapolate); `None` otherwise (the measured line).
    pub fn corrected(&self, index: u32) -> Option<&[f64]> {
        match self.policy {
            Policy::Select { .. } => self.corrected.get(&index).map(Vec::as_slice),
            Policy::Gp => None,
        }
    }

    /// Predictions served per predictor.
    pub fn served(&self) -> &BTreeMap<Predictor, u64> {
        &self.served
    }

    /// The prediction of line `target`: `gp` is the GP's mean, `previous` the last measured line
    /// (line `target - 1`), `before` the one before it. Records every available candidate for
    /// scoring when `target` is measured and returns the chosen mean and its predictor.
    ///
    /// Select: the candidate with the smallest recent error among those scored on the same
    /// lines as the GP; before any candidate has a score, the previous line (the instrument's own
    /// choice) if there is one. Gp: always the GP.
    pub fn choose(
        &mut self,
        target: u32,
        gp: Vec<f64>,
        previous: Option<&[f64]>,
        before: Option<&[f64]>,
    ) -> (Vec<f64>, Predictor) {
        // Under SELECT with a known lag, the simple predictors work on the lines with the lag
        // undone: extrapolating the lag is the loop that loses the dip.
        let source = target.checked_sub(1);
        let previous = source.and_then(|k| self.corrected(k)).or(previous);
        let before = source
            .and_then(|k| k.checked_sub(1))
            .and_then(|k| self.corrected(k))
            .or(before);
        let (previous, before) = (previous.map(<[f64]>::to_vec), before.map(<[f64]>::to_vec));
        let (previous, before) = (previous.as_deref(), before.as_deref());
        let mut cands: Vec<(Predictor, Vec<f64>)> = vec![(Predictor::Gp, gp)];
        if let Some(prev) = previous.filter(|p| p.len() == cands[0].1.len()) {
            cands.push((Predictor::PreviousLine, prev.to_vec()));
            if let Some(b) = before.filter(|b| b.len() == prev.len()) {
                cands.push((
                    Predictor::Linear,
                    prev.iter().zip(b).map(|(a, b)| 2.0 * a - b).collect(),
                ));
            }
        }
        let pick = match self.policy {
            Policy::Gp => Predictor::Gp,
            Policy::Select { margin, .. } => {
                let scored: Vec<(Predictor, f64)> = cands
                    .iter()
                    .filter_map(|(p, _)| self.recent_mse(*p).map(|e| (*p, e)))
                    .collect();
                let prev = scored
                    .iter()
                    .find(|(p, _)| *p == Predictor::PreviousLine)
                    .map(|(_, e)| *e);
                // The GP or linear extrapolation; linear only if clearly better than the GP
                // (smooth surfaces: the GP extrapolates better, a 2-line score is noisy).
                let gp_e = scored.iter().find(|(p, _)| *p == Predictor::Gp);
                let lin_e = scored.iter().find(|(p, _)| *p == Predictor::Linear);
                let best = match (gp_e, lin_e) {
                    (Some(g), Some(l)) if l.1 < self.linear_margin * g.1 => Some(l),
                    (Some(g), _) => Some(g),
                    (None, l) => l,
                };
                // The ESC loses the dip on the worst pixel, not on the RMS: with the lag known
                // (short scan times, noisy corrected lines) a replacement must also not have
                // been further off than the previous line on its worst pixels.
                let no_worse_at_worst = |p: Predictor| {
                    self.lag.is_none()
                        || match (
                            self.recent_worst(p),
                            self.recent_worst(Predictor::PreviousLine),
                        ) {
                            (Some(w), Some(pw)) => w <= pw,
                            _ => true,
                        }
                };
                match (best, prev) {
                    (Some((p, e)), Some(pe)) if *e < margin * pe && no_worse_at_worst(*p) => *p,
                    (_, Some(_)) => Predictor::PreviousLine,
                    (Some((p, _)), None) => *p,
                    (None, None) if cands.len() > 1 => Predictor::PreviousLine,
                    (None, None) => Predictor::Gp,
                }
            }
        };
        let chosen = cands
            .iter()
            .find(|(p, _)| *p == pick)
            .map(|(_, v)| v.clone())
            .unwrap_or_else(|| cands[0].1.clone());
        *self.served.entry(pick).or_default() += 1;
        if self.lag.is_some() {
            self.served_means.insert(target, chosen.clone());
        }
        self.pending.insert(target, cands);
        (chosen, pick)
    }
}

impl Selector {
    /// Each predictor's RMS one-line-ahead error over its scored window, V (for the view).
    pub fn rms_errors(&self) -> Vec<(Predictor, f64)> {
        Predictor::ALL
            .iter()
            .filter_map(|p| self.recent_mse(*p).map(|e| (*p, e.sqrt())))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(v: f64, n: usize) -> Vec<f64> {
        vec![v; n]
    }

    #[test]
    fn the_gp_policy_always_serves_the_gp() {
        let mut s = Selector::new(Policy::Gp, None);
        for k in 1..5u32 {
            let prev = line(k as f64, 3);
            let (m, p) = s.choose(k + 1, line(100.0, 3), Some(&prev), None);
            assert_eq!((m, p), (line(100.0, 3), Predictor::Gp));
            s.observe(k + 1, &line(k as f64 + 1.0, 3), &[], None);
        }
        // It still scores: the view shows how far the GP was off.
        assert!(s.recent_mse(Predictor::Gp).unwrap() > 1e3);
        assert_eq!(s.served()[&Predictor::Gp], 4);
    }

    #[test]
    fn select_starts_with_the_previous_line_and_follows_the_best_recent_predictor() {
        let mut s = Selector::new(
            Policy::Select {
                lines: 2,
                margin: 1.0,
            },
            None,
        );
        // A surface rising by 1 a line; the GP predicts it exactly at first, then drifts away.
        let truth = |k: u32| line(k as f64, 4);
        let mut picks = Vec::new();
        for k in 0..10u32 {
            let target = k + 1;
            let gp_off = if k < 5 { 0.0 } else { 3.0 };
            let prev = truth(k);
            let before = k.checked_sub(1).map(truth);
            let gp: Vec<f64> = truth(target).iter().map(|v| v + gp_off).collect();
            let (m, p) = s.choose(target, gp, Some(&prev), before.as_deref());
            picks.push(p);
            // The chosen mean is the chosen predictor's line.
            match p {
                Predictor::PreviousLine => assert_eq!(m, prev),
                Predictor::Gp => assert_eq!(m[0], target as f64 + gp_off),
                Predictor::Linear => {}
            }
            s.observe(target, &truth(target), &[], None);
        }
        assert_eq!(picks[0], Predictor::PreviousLine, "no score yet");
        // Line 1 scored: GP exact, previous off by 1 -> GP.
        assert_eq!(picks[1], Predictor::Gp);
        // Linear is exact on a ramp too; the GP wins ties.
        assert_eq!(&picks[1..6], &[Predictor::Gp; 5]);
        // The GP drifts at k = 5 (target 6, off by 3); scored at line 6, from k = 6 on linear
        // (exact) is chosen over the GP.
        assert_eq!(picks[6], Predictor::Linear);
        assert_eq!(picks[9], Predictor::Linear);
    }

    #[test]
    fn invalid_pixels_do_not_count_and_stale_predictions_are_dropped() {
        let mut s = Selector::new(
            Policy::Select {
                lines: 3,
                margin: 1.0,
            },
            None,
        );
        let prev = vec![0.0, 0.0];
        s.choose(1, vec![0.0, 50.0], Some(&prev), None);
        s.choose(2, vec![9.0, 9.0], Some(&prev), None);
        // Pixel 1 invalid: the GP's 50 there is not held against it.
        s.observe(1, &[0.0, 1.0], &[true, false], None);
        assert_eq!(s.recent_mse(Predictor::Gp), Some(0.0));
        assert_eq!(s.recent_mse(Predictor::PreviousLine), Some(0.0));
        // Line 3 arrives before line 2 (a skipped line): line 2's predictions are gone.
        s.observe(3, &[0.0, 0.0], &[], None);
        s.observe(2, &[0.0, 0.0], &[], None);
        assert_eq!(s.recent_mse(Predictor::Gp), Some(0.0));
    }

    #[test]
    fn the_window_forgets_old_lines() {
        let mut s = Selector::new(
            Policy::Select {
                lines: 1,
                margin: 1.0,
            },
            None,
        );
        let prev = vec![0.0];
        s.choose(1, vec![10.0], Some(&prev), None);
        s.observe(1, &[0.0], &[], None);
        s.choose(2, vec![0.0], Some(&prev), None);
        s.observe(2, &[0.0], &[], None);
        assert_eq!(s.recent_mse(Predictor::Gp), Some(0.0));
    }

    /// The first-order model integrated finely (Euler, 2000 steps a dwell): what an ESC with
    /// time constant `tau` measures on `truth` fed forward with `ff`.
    fn lagged(truth: &[f64], ff: &[f64], dwell: f64, tau: f64) -> Vec<f64> {
        let steps = 2000;
        let dt = dwell / steps as f64;
        let mut u = 0.0;
        truth
            .iter()
            .zip(ff)
            .map(|(t, f)| {
                let (mut sum, mut n) = (0.0, 0);
                for s in 0..steps {
                    u += (t - f - u) * dt / tau;
                    if s >= steps / 2 {
                        sum += u;
                        n += 1;
                    }
                }
                f + sum / n as f64
            })
            .collect()
    }

    #[test]
    fn undoing_the_lag_recovers_the_line_the_esc_tracked() {
        let truth: Vec<f64> = (0..48)
            .map(|i| 0.02 * (i as f64 / 5.0).sin() + 0.01 * (i as f64 / 11.0).cos())
            .collect();
        let ff = vec![0.015; 48];
        for (dwell, tau) in [(0.013, 0.04), (0.026, 0.04), (0.06, 0.04)] {
            let lag = EscLag {
                pixel_dwell_s: dwell,
                tau_s: tau,
            };
            let m = lagged(&truth, &ff, dwell, tau);
            let worst = |a: &[f64]| {
                a.iter()
                    .zip(&truth)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max)
            };
            let before = worst(&m);
            let after = worst(&lag.undo(&m, &ff));
            assert!(before > 1e-3, "dwell {dwell}: the lag shows ({before})");
            assert!(after < 1e-4, "dwell {dwell}: undone to {after} V");
        }
    }

    #[test]
    fn with_the_lag_known_a_predictor_of_the_lagged_line_no_longer_wins_the_score() {
        // Each line adds a ripple of period 6 pixels to the one before. The "GP" predicts
        // exactly the line the ESC will measure when the previous line is fed forward: against
        // the measured line it is perfect, against the truth it is off by the lag, 0.87 of the
        // previous line's error (a first-order lag at dwell = tau / 3), which is not half.
        let (dwell, tau) = (0.013, 0.04);
        let truth = |k: u32| -> Vec<f64> {
            (0..48)
                .map(|i| 0.004 * k as f64 * (std::f64::consts::TAU * i as f64 / 6.0).sin())
                .collect()
        };
        let run = |lag: Option<EscLag>| {
            let mut s = Selector::new(
                Policy::Select {
                    lines: 2,
                    margin: 0.5,
                },
                lag,
            );
            let mut picks = Vec::new();
            for k in 0..3u32 {
                let prev = truth(k);
                let gp = lagged(&truth(k + 1), &prev, dwell, tau);
                let (mean, p) = s.choose(k + 1, gp, Some(&prev), None);
                picks.push(p);
                s.observe(k + 1, &lagged(&truth(k + 1), &mean, dwell, tau), &[], None);
            }
            (picks, s)
        };
        let (blind, _) = run(None);
        assert_eq!(&blind[..2], &[Predictor::PreviousLine, Predictor::Gp]);
        let (honest, s) = run(Some(EscLag {
            pixel_dwell_s: dwell,
            tau_s: tau,
        }));
        assert_eq!(honest, [Predictor::PreviousLine; 3]);
        let ratio =
            s.recent_mse(Predictor::Gp).unwrap() / s.recent_mse(Predictor::PreviousLine).unwrap();
        assert!(ratio > 0.6 && ratio < 0.9, "{ratio}");
    }

    /// Linear extrapolation 0.64x the GP's recent MSE: chosen over the GP with the margin 1 (the
    /// smaller error wins), not with a margin of 0.4; the previous line (far worse) loses to both.
    #[test]
    fn linear_extrapolation_replaces_the_gp_only_below_the_linear_margin() {
        let truth = |k: u32| vec![0.001 * f64::from(k * k); 4];
        let run = |linear_margin: f64| {
            let mut s = Selector::new(
                Policy::Select {
                    lines: 2,
                    margin: 0.5,
                },
                None,
            )
            .with_linear_margin(linear_margin);
            let mut picks = Vec::new();
            for k in 2..10 {
                let gp: Vec<f64> = truth(k).iter().map(|v| v + 0.0025).collect();
                let (_, p) = s.choose(k, gp, Some(&truth(k - 1)), Some(&truth(k - 2)));
                picks.push(p);
                s.observe(k, &truth(k), &[], None);
            }
            let ratio =
                s.recent_mse(Predictor::Linear).unwrap() / s.recent_mse(Predictor::Gp).unwrap();
            assert!((ratio - 0.64).abs() < 1e-9, "{ratio}");
            *picks.last().unwrap()
        };
        assert_eq!(run(1.0), Predictor::Linear);
        assert_eq!(run(0.4), Predictor::Gp);
    }

    /// The client scanned line 1 with its own feedforward (a fallback, or a provisional
    /// prediction when the refined one came late), not the mean served last: sent with the
    /// line, the correction undoes the lag with it and recovers the true line; without it the
    /// served mean gives a wrong line.
    #[test]
    fn with_the_lag_known_the_feedforward_the_client_sent_is_the_one_undone() {
        let (dwell, tau) = (0.013, 0.04);
        let lag = EscLag {
            pixel_dwell_s: dwell,
            tau_s: tau,
        };
        let truth: Vec<f64> = (0..16)
            .map(|i| 0.01 + 0.005 * (i as f64 / 3.0).sin())
            .collect();
        let select = Policy::Select {
            lines: 2,
            margin: 0.5,
        };
        let off = |c: &[f64]| {
            c.iter()
                .zip(&truth)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max)
        };
        // Served: 5 mV above the truth; really used: the truth shifted 8 mV down.
        let served: Vec<f64> = truth.iter().map(|v| v + 0.005).collect();
        let used: Vec<f64> = truth.iter().map(|v| v - 0.008).collect();
        let measured = lagged(&truth, &used, dwell, tau);
        let corrected = |sent: Option<&[f64]>| {
            let mut s = Selector::new(select, Some(lag));
            s.observe(0, &truth, &[], None);
            s.choose(1, served.clone(), Some(&truth), None);
            s.observe(1, &measured, &[], sent);
            s.corrected(1).unwrap().to_vec()
        };
        assert!(off(&corrected(Some(&used))) < 1e-4);
        assert!(off(&corrected(None)) > 1e-3);
        // A sent line of the wrong length is ignored (the session refuses it before).
        assert_eq!(corrected(Some(&used[..3])), corrected(None));
    }

    #[test]
    fn with_the_lag_known_select_keeps_corrected_lines_but_not_the_unserved_first() {
        let (dwell, tau) = (0.013, 0.04);
        let lag = EscLag {
            pixel_dwell_s: dwell,
            tau_s: tau,
        };
        let truth = |k: u32| -> Vec<f64> {
            (0..16)
                .map(|i| 0.01 * k as f64 + 0.005 * (i as f64 / 3.0).sin())
                .collect()
        };
        let select = Policy::Select {
            lines: 2,
            margin: 0.5,
        };
        for policy in [select, Policy::Gp] {
            let mut s = Selector::new(policy, Some(lag));
            // Line 0: scanned with a constant feedforward the server never served.
            let m0 = lagged(&truth(0), &[truth(0)[0]; 16], dwell, tau);
            s.observe(0, &m0, &[], None);
            assert_eq!(s.corrected(0), None);
            let (mean, _) = s.choose(1, vec![9.0; 16], Some(&m0), None);
            let m1 = lagged(&truth(1), &mean, dwell, tau);
            s.observe(1, &m1, &[], None);
            match policy {
                Policy::Gp => assert_eq!(s.corrected(1), None, "the paper's GP is untouched"),
                Policy::Select { .. } => {
                    let c = s.corrected(1).unwrap().to_vec();
                    let off = c
                        .iter()
                        .zip(truth(1))
                        .map(|(a, b)| (a - b).abs())
                        .fold(0.0, f64::max);
                    assert!(off < 1e-4, "{off}");
                    // The previous-line candidate of line 2 is the corrected line 1.
                    let (mean, p) = s.choose(2, vec![9.0; 16], Some(&m1), Some(&m0));
                    assert_eq!(p, Predictor::PreviousLine);
                    assert_eq!(mean, c);
                }
            }
        }
    }

    #[test]
    fn with_the_lag_known_a_replacement_must_not_be_worse_on_its_worst_pixel() {
        // Dwell >> tau: the lag is negligible and the corrected line is the measured one.
        let lag = EscLag {
            pixel_dwell_s: 1.0,
            tau_s: 1e-4,
        };
        let run = |lag: Option<EscLag>| {
            let mut s = Selector::new(
                Policy::Select {
                    lines: 2,
                    margin: 0.5,
                },
                lag,
            );
            let mut picks = Vec::new();
            for k in 0..4u32 {
                let truth = vec![0.02 * (k + 1) as f64; 48];
                // The previous line is 20 mV off everywhere; the GP is exact but 50 mV off on
                // one pixel: an eighth of the MSE, 2.5 times the worst error.
                let prev = vec![0.02 * k as f64; 48];
                let mut gp = truth.clone();
                gp[20] += 0.05;
                let (_, p) = s.choose(k + 1, gp, Some(&prev), None);
                picks.push(p);
                s.observe(k + 1, &truth, &[], None);
            }
            picks
        };
        assert_eq!(run(None)[1..], [Predictor::Gp; 3]);
        // (Linear extrapolation is exact on this ramp and may serve once it has two lines.)
        let honest = run(Some(lag));
        assert!(!honest.contains(&Predictor::Gp), "{honest:?}");
        assert_eq!(honest[..3], [Predictor::PreviousLine; 3]);
    }
}
