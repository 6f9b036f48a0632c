//! The feedforward policy: which predictor's line the microscope gets.
//!
//! The GP is far more accurate than the previous line where it works, but at the shortest scan
//! times it can extrapolate the ESC's lag and lose the dip where the instrument's previous-line
//! feedforward still completes (`docs/results/robustness/README.md`). The selector keeps, per target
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
    /// The last measured line as measured, with no lag correction: the guard's fallback, and
    /// with the lag known the baseline of SELECT.
    MeasuredLine,
}

impl Predictor {
    /// Every predictor, in the order ties are broken (the GP first).
    pub const ALL: [Predictor; 4] = [
        Predictor::Gp,
        Predictor::PreviousLine,
        Predictor::Linear,
        Predictor::MeasuredLine,
    ];

    /// Lower-case name for metrics labels and views.
    pub fn name(self) -> &'static str {
        match self {
            Predictor::Gp => "gp",
            Predictor::PreviousLine => "previous_line",
            Predictor::Linear => "linear",
            Predictor::MeasuredLine => "measured_line",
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
/// 0.95x and one more; R1 V- at 5 min then reaches nMSE < 1e-5 (`docs/results/robustness/README.md`).
pub const DEFAULT_LINEAR_MARGIN: f64 = 0.4;

/// Default of `selection_lines`: two lines react within a line to a GP that starts to drift and
/// still average out one unlucky line.
pub const DEFAULT_SELECTION_LINES: u32 = 2;
/// Largest `selection_lines` accepted.
pub const MAX_SELECTION_LINES: u32 = 64;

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
        let r = self.pixel_dwell_s / self.tau_s;
        let a = (-r).exp();
        // For small r the difference of exponentials cancels: its series is exact to 1e-13.
        let c = if r < 1e-4 {
            1.0 - 0.75 * r + 7.0 / 24.0 * r * r
        } else {
            (2.0 / r) * ((-r / 2.0).exp() - a)
        };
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

/// Lines whose lag-corrected values a selector keeps (more than any active set).
pub const MAX_CORRECTED_LINES: u32 = 64;

/// Served lines the check of the stated lag looks back over.
pub const LAG_CHECK_LINES: usize = 8;
/// The time constants the check weighs: the stated one times `2^(j/2)`, `|j| <= 4` (a quarter
/// to four times).
const LAG_CHECK_STEPS: i32 = 4;
/// A time constant replaces the one in force only if it makes consecutive corrected lines
/// this much more alike (the one in force, and the stated one first, win near-ties).
const LAG_CHECK_TOLERANCE: f64 = 1.1;

/// What the selector keeps between lines.
#[derive(Debug, Clone, PartialEq)]
pub struct Selector {
    policy: Policy,
    /// The lag the client stated.
    stated: Option<EscLag>,
    /// The lag in force: the stated one unless the measured lines contradict it
    /// ([`Self::check_lag`]).
    lag: Option<EscLag>,
    /// Per served line (the last [`MAX_CORRECTED_LINES`]): as measured, the feedforward it was
    /// scanned with, its valid flags.
    history: BTreeMap<u32, (Vec<f64>, Vec<f64>, Vec<bool>)>,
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
    /// The predictor [`Self::choose`] picked last (the guard may still replace it).
    last_pick: Option<Predictor>,
    /// Linear extrapolation is the replacement candidate over the GP only below this fraction
    /// of the GP's recent error.
    linear_margin: f64,
}

impl Selector {
    /// A fresh selector; `lag`: score against lag-corrected lines.
    pub fn new(policy: Policy, lag: Option<EscLag>) -> Self {
        Self {
            policy,
            stated: lag,
            lag,
            history: BTreeMap::new(),
            served_means: BTreeMap::new(),
            corrected: BTreeMap::new(),
            pending: BTreeMap::new(),
            scores: BTreeMap::new(),
            served: BTreeMap::new(),
            last_pick: None,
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
    /// With a lag, scores are in measurement space: a candidate `p` is scored by what the
    /// instrument would have measured had `p` been the truth, `ff + L (p - ff)` ([`EscLag::apply`]),
    /// against what it did measure, given the feedforward `ff` really used. That needs no
    /// inversion of the lag, and the candidate that was fed forward scores its true tracking
    /// error `m - ff` whatever lag was stated: a wrong time constant cannot make an overshooting
    /// line look good once it has been served. `ff` is `feedforward` if the client sent it (its
    /// own fallback or an earlier prediction), else the mean last served for the line, or for a
    /// line never served (the scan's first), a constant at its first value (a scan starts with a
    /// spectrum that locates the dip at its first pixel). The line with the lag undone
    /// ([`EscLag::undo`]) is kept for training and extrapolation.
    pub fn observe(
        &mut self,
        index: u32,
        values: &[f64],
        valid: &[bool],
        feedforward: Option<&[f64]>,
    ) {
        let window = self.window();
        let mut used = None;
        if let Some(lag) = self.lag {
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
            self.served_means = self.served_means.split_off(&(index + 1));
            // A line never served (the first, scanned with a constant feedforward far from
            // the surface) is kept as measured for training and extrapolation: its errors
            // are beyond the first-order model (the ESC is slower outside +-w). The
            // feedforward a client sends changes what is undone, not which lines are.
            let old = index.saturating_sub(MAX_CORRECTED_LINES);
            if served.is_some() {
                self.history
                    .insert(index, (values.to_vec(), ff.clone(), valid.to_vec()));
                self.history = self.history.split_off(&old);
                self.check_lag();
                let lag = self.lag.unwrap_or(lag);
                self.corrected.insert(index, lag.undo(values, &ff));
            }
            self.corrected = self.corrected.split_off(&old);
            used = Some((self.lag.unwrap_or(lag), ff));
        }
        if let Some(cands) = self.pending.remove(&index) {
            for (p, pred) in cands {
                // What the instrument would have measured with `pred` as the truth.
                let expected = match &used {
                    Some((lag, ff)) => {
                        let e: Vec<f64> = pred.iter().zip(ff).map(|(p, f)| p - f).collect();
                        lag.apply(&e).iter().zip(ff).map(|(l, f)| f + l).collect()
                    }
                    None => pred,
                };
                let (mut s, mut n, mut worst) = (0.0, 0usize, 0.0_f64);
                for (i, (a, b)) in expected.iter().zip(values).enumerate() {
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

    /// Checks the lag in force against the measured lines and replaces it where they
    /// contradict it.
    ///
    /// Under the right time constant, undoing the lag gives the true lines, whatever
    /// feedforward each was scanned with: consecutive corrected lines differ only by the
    /// surface's own change (and amplified noise). Under a wrong one each corrected line keeps
    /// a residue of its own feedforward error, which differs from line to line. So among the
    /// stated time constant times a quarter to four, the one in force is the one that makes the
    /// corrected lines of the last [`LAG_CHECK_LINES`] served lines most alike (mean squared
    /// change of valid pixels between adjacent lines), with near-ties to the stated one, then
    /// to the one in force. Noise, amplified more by the longer time constants, tilts the
    /// choice towards less correction: the safe side. Needs two adjacent pairs.
    fn check_lag(&mut self) {
        let Some(stated) = self.stated else {
            return;
        };
        let recent: Vec<_> = self.history.iter().rev().take(LAG_CHECK_LINES).collect();
        let pairs: Vec<_> = recent
            .windows(2)
            .filter(|w| *w[0].0 == *w[1].0 + 1)
            .map(|w| (w[1].1, w[0].1))
            .collect();
        if pairs.len() < 2 {
            return;
        }
        let cost = |lag: EscLag| -> f64 {
            let (mut sum, mut n) = (0.0, 0usize);
            for ((m0, f0, v0), (m1, f1, v1)) in &pairs {
                let (c0, c1) = (lag.undo(m0, f0), lag.undo(m1, f1));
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
        let pick = if stated_cost <= LAG_CHECK_TOLERANCE * best.1 {
            stated
        } else if cost(current) <= LAG_CHECK_TOLERANCE * best.1 {
            current
        } else {
            best.0
        };
        if pick != current {
            self.lag = Some(pick);
            self.corrected = self
                .history
                .iter()
                .map(|(k, (m, f, _))| (*k, pick.undo(m, f)))
                .collect();
        }
    }

    /// The lag in force (the stated one, or the one the measured lines support better).
    pub fn lag(&self) -> Option<EscLag> {
        self.lag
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

    /// The recent one-line-ahead MSE of the instrument's own feedforward (the measured line
    /// with the lag known, else the previous line), V^2: the variance the guard gives its
    /// fallback.
    pub fn baseline_mse(&self) -> Option<f64> {
        self.recent_mse(Predictor::MeasuredLine)
            .or_else(|| self.recent_mse(Predictor::PreviousLine))
    }

    /// The guard replaced the prediction of `target` by `mean`, the measured line: it is what
    /// was served, so it is counted and scored as that.
    pub fn guard_replaced(&mut self, target: u32, mean: &[f64]) {
        if let Some(cands) = self.pending.get_mut(&target) {
            cands.retain(|(p, _)| *p != Predictor::MeasuredLine);
            cands.push((Predictor::MeasuredLine, mean.to_vec()));
        }
        if let Some(p) = self.last_pick.take()
            && let Some(n) = self.served.get_mut(&p)
        {
            *n -= 1;
            if *n == 0 {
                self.served.remove(&p);
            }
        }
        *self.served.entry(Predictor::MeasuredLine).or_default() += 1;
        if self.lag.is_some() {
            self.served_means.insert(target, mean.to_vec());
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
        let n = gp.len();
        let measured = previous.filter(|p| p.len() == n).map(<[f64]>::to_vec);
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
        if let Some(prev) = previous.filter(|p| p.len() == n) {
            cands.push((Predictor::PreviousLine, prev.to_vec()));
            if let Some(b) = before.filter(|b| b.len() == prev.len()) {
                cands.push((
                    Predictor::Linear,
                    prev.iter().zip(b).map(|(a, b)| 2.0 * a - b).collect(),
                ));
            }
        }
        // With the lag known, the measured line itself competes: it needs no lag model.
        if self.lag.is_some()
            && let Some(m) = measured
        {
            cands.push((Predictor::MeasuredLine, m));
        }
        let pick = match self.policy {
            Policy::Gp => Predictor::Gp,
            Policy::Select { margin, .. } => self.select(&cands, margin),
        };
        let chosen = cands
            .iter()
            .find(|(p, _)| *p == pick)
            .map(|(_, v)| v.clone())
            .unwrap_or_else(|| cands[0].1.clone());
        *self.served.entry(pick).or_default() += 1;
        self.last_pick = Some(pick);
        if self.lag.is_some() {
            self.served_means.insert(target, chosen.clone());
        }
        self.pending.insert(target, cands);
        (chosen, pick)
    }
}

impl Selector {
    /// SELECT's choice among `cands` (the GP first; the previous line, linear extrapolation
    /// and the measured line when there are lines to make them from).
    ///
    /// The baseline is the instrument's own feedforward: the measured line when the lag is
    /// known, else the previous line. With the lag known the corrected previous line replaces
    /// the measured one as baseline only where it has scored better, on the mean and on its
    /// worst pixels: under a mis-stated lag the correction overshoots and the measured line
    /// stays. The GP or linear extrapolation replace the baseline only below `margin` of its
    /// recent error (and, with the lag known, no worse on their worst pixels). Before any score:
    /// the baseline.
    fn select(&self, cands: &[(Predictor, Vec<f64>)], margin: f64) -> Predictor {
        let has = |p: Predictor| cands.iter().any(|(c, _)| *c == p);
        let mse = |p: Predictor| has(p).then(|| self.recent_mse(p)).flatten();
        let worst = |p: Predictor| self.recent_worst(p);
        let baseline = if has(Predictor::MeasuredLine) {
            match (mse(Predictor::PreviousLine), mse(Predictor::MeasuredLine)) {
                (Some(c), Some(m))
                    if c < m
                        && worst(Predictor::PreviousLine) <= worst(Predictor::MeasuredLine) =>
                {
                    Predictor::PreviousLine
                }
                _ => Predictor::MeasuredLine,
            }
        } else if has(Predictor::PreviousLine) {
            Predictor::PreviousLine
        } else {
            return Predictor::Gp;
        };
        // The GP or linear extrapolation; linear only if clearly better than the GP (smooth
        // surfaces: the GP extrapolates better, a 2-line score is noisy).
        let best = match (mse(Predictor::Gp), mse(Predictor::Linear)) {
            (Some(g), Some(l)) if l < self.linear_margin * g => Some((Predictor::Linear, l)),
            (Some(g), _) => Some((Predictor::Gp, g)),
            (None, l) => l.map(|l| (Predictor::Linear, l)),
        };
        // The ESC loses the dip on the worst pixel, not on the RMS: with the lag known (short
        // scan times) a replacement must also not have been further off than the baseline on
        // its worst pixels.
        let no_worse_at_worst = |p: Predictor| {
            self.lag.is_none()
                || match (worst(p), worst(baseline)) {
                    (Some(w), Some(bw)) => w <= bw,
                    _ => true,
                }
        };
        match (best, mse(baseline)) {
            (Some((p, e)), Some(be)) if e < margin * be && no_worse_at_worst(p) => p,
            _ => baseline,
        }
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
                Predictor::MeasuredLine => panic!("a candidate only with the lag known"),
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
        assert!(!honest.contains(&Predictor::Gp), "{honest:?}");
        // Scored in measurement space the GP is not below half the baseline's error.
        let ratio = s.recent_mse(Predictor::Gp).unwrap() / s.baseline_mse().unwrap();
        assert!(ratio > 0.5, "{ratio}");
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
                    // The previous-line candidate of line 2 is the corrected line 1; the
                    // measured line 1 competes beside it.
                    let (mean, p) = s.choose(2, vec![9.0; 16], Some(&m1), Some(&m0));
                    let cand = |q: Predictor| {
                        s.pending[&2]
                            .iter()
                            .find(|(c, _)| *c == q)
                            .unwrap()
                            .1
                            .clone()
                    };
                    assert_eq!(cand(Predictor::PreviousLine), c);
                    assert_eq!(cand(Predictor::MeasuredLine), m1);
                    assert_eq!(mean, cand(p));
                    assert_ne!(p, Predictor::Gp);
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
        assert!(
            honest[..3]
                .iter()
                .all(|p| matches!(p, Predictor::PreviousLine | Predictor::MeasuredLine)),
            "{honest:?}"
        );
    }

    #[test]
    fn the_forward_lag_is_what_undo_inverts_and_matches_the_integrated_esc() {
        let truth: Vec<f64> = (0..32).map(|i| 0.03 * (i as f64 / 4.0).sin()).collect();
        let ff = vec![0.01; 32];
        for (dwell, tau) in [(0.013, 0.04), (0.06, 0.04), (0.004, 0.04)] {
            let lag = EscLag {
                pixel_dwell_s: dwell,
                tau_s: tau,
            };
            let e: Vec<f64> = truth.iter().zip(&ff).map(|(t, f)| t - f).collect();
            let model: Vec<f64> = lag.apply(&e).iter().zip(&ff).map(|(l, f)| f + l).collect();
            let fine = lagged(&truth, &ff, dwell, tau);
            let off = model
                .iter()
                .zip(&fine)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(off < 1e-5, "dwell {dwell}: forward model off by {off}");
            if lag.gain() < MAX_LAG_GAIN {
                let back = lag.undo(&model, &ff);
                let err = back
                    .iter()
                    .zip(&truth)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max);
                assert!(err < 1e-12, "dwell {dwell}: undo(apply) off by {err}");
            }
        }
    }

    /// Undoing the lag amplifies noise by 1 / (1 - c); beyond MAX_LAG_GAIN (a dwell far below
    /// tau, e.g. 1e-8 s against 1 s) the correction is partial and its gain stays at the cap,
    /// so a unit error in a measured pixel moves the corrected line by at most MAX_LAG_GAIN.
    #[test]
    fn an_ill_conditioned_lag_is_undone_only_in_part() {
        let gain = |dwell: f64, tau: f64| {
            EscLag {
                pixel_dwell_s: dwell,
                tau_s: tau,
            }
            .gain()
        };
        assert!(
            (gain(0.013, 0.04) - 4.5).abs() < 0.2,
            "{}",
            gain(0.013, 0.04)
        );
        assert!(
            gain(3.8e-3, 0.04) < MAX_LAG_GAIN,
            "a 63-pixel scan at 30 s is fully undone"
        );
        for (dwell, tau) in [(1.0366e-8, 1.0), (1e-6, 10.0), (1e-3, 1.0)] {
            assert_eq!(gain(dwell, tau), MAX_LAG_GAIN);
            let lag = EscLag {
                pixel_dwell_s: dwell,
                tau_s: tau,
            };
            let mut measured = vec![0.5; 16];
            let base = lag.undo(&measured, &[0.5; 16]);
            measured[3] += 1e-3;
            let bumped = lag.undo(&measured, &[0.5; 16]);
            let moved = bumped
                .iter()
                .zip(&base)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(
                moved <= 1e-3 * MAX_LAG_GAIN * (1.0 + 1e-9),
                "{dwell}/{tau}: {moved}"
            );
            assert!(bumped.iter().all(|v| v.is_finite()));
        }
    }

    /// The ESC tracks faster, or slower, than the client said (a quarter or four times the
    /// stated time constant): undone with the stated one, the corrected line overshoots (or
    /// undershoots), and fed forward an overshoot would grow line after line. What is served is
    /// never much further from the truth than the measured line, the instrument's own
    /// feedforward, and over the scan no further.
    #[test]
    fn under_a_mis_stated_lag_the_served_line_stays_as_good_as_the_measured_one() {
        let dwell = 0.02;
        for (stated, real) in [(0.04, 0.01), (0.01, 0.04), (0.04, 0.04)] {
            let truth = |k: u32| -> Vec<f64> {
                (0..48)
                    .map(|i| {
                        let (x, y) = (i as f64, f64::from(k));
                        0.3 + 0.04 * (x / 5.0 + y / 3.0).sin() + 0.02 * (x / 2.0 - y / 4.0).cos()
                    })
                    .collect()
            };
            let worst = |a: &[f64], b: &[f64]| {
                a.iter()
                    .zip(b)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0, f64::max)
            };
            let mut s = Selector::new(
                Policy::Select {
                    lines: 2,
                    margin: 0.5,
                },
                Some(EscLag {
                    pixel_dwell_s: dwell,
                    tau_s: stated,
                }),
            );
            let mut measured = vec![lagged(&truth(0), &[truth(0)[0]; 48], dwell, real)];
            s.observe(0, &measured[0], &[], None);
            let (mut served_sum, mut measured_sum) = (0.0, 0.0);
            for k in 1..30u32 {
                let prev = measured[k as usize - 1].clone();
                let before = (k >= 2).then(|| measured[k as usize - 2].clone());
                // A GP that learned the corrected lines: it predicts the corrected previous line.
                let gp = s.corrected(k - 1).map_or(prev.clone(), <[f64]>::to_vec);
                let (mean, p) = s.choose(k, gp, Some(&prev), before.as_deref());
                let served_err = worst(&mean, &truth(k));
                let measured_err = worst(&prev, &truth(k));
                assert!(
                    served_err <= 1.5 * measured_err + 1e-3,
                    "{stated}/{real}, line {k}: served {p:?} {served_err} V off, the measured \
                     line {measured_err}"
                );
                if k >= 5 {
                    served_sum += served_err;
                    measured_sum += measured_err;
                }
                let m = lagged(&truth(k), &mean, dwell, real);
                s.observe(k, &m, &[], Some(&mean));
                measured.push(m);
            }
            assert!(
                served_sum <= measured_sum,
                "{stated}/{real}: served {served_sum}, measured {measured_sum}"
            );
            // Over-correction (the dangerous side: it overshoots) is found and undone; the check
            // never corrects more than the real lag. Under-correction makes consecutive lines
            // look alike (a lagged line resembles its feedforward), so a time constant stated
            // too short may stand: the correction is then partial, the safe side.
            let tau = s.lag().unwrap().tau_s;
            assert!(
                tau <= real * 1.42,
                "{stated}/{real}: the lag in force is {tau} s"
            );
            if real < stated {
                assert!(
                    (tau / real - 1.0).abs() < 0.42,
                    "{stated}/{real}: the lag in force is {tau} s"
                );
            }
        }
    }
}
