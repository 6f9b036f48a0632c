//! What the selector does per line: scores the candidates when a line is measured, chooses one
//! when a line is predicted.

use std::collections::BTreeMap;

use super::{DEFAULT_SELECTION_LINES, EscLag, MAX_CORRECTED_LINES, Policy, Predictor, Selector};

impl Selector {
    /// A fresh selector; `lag`: score against lag-corrected lines.
    pub fn new(policy: Policy, lag: Option<EscLag>) -> Self {
        Self {
            policy,
            stated: lag,
            lag,
            history: BTreeMap::new(),
            dwells: BTreeMap::new(),
            served_means: BTreeMap::new(),
            corrected: BTreeMap::new(),
            pending: BTreeMap::new(),
            scores: BTreeMap::new(),
            served: BTreeMap::new(),
            last_pick: None,
            last_choice: None,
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
        self.observe_at(index, values, valid, feedforward, None);
    }

    /// [`Self::observe`] for a line measured at its own pixel dwell (`None`: the session's):
    /// its lag is undone, and its candidates scored, at that dwell.
    pub fn observe_at(
        &mut self,
        index: u32,
        values: &[f64],
        valid: &[bool],
        feedforward: Option<&[f64]>,
        pixel_dwell_s: Option<f64>,
    ) {
        let window = self.window();
        let mut used = None;
        match pixel_dwell_s {
            Some(d) => self.dwells.insert(index, d),
            None => self.dwells.remove(&index),
        };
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
                let lag = self.lag.unwrap_or(lag).at_dwell(pixel_dwell_s);
                self.corrected.insert(index, lag.undo(values, &ff));
            }
            self.corrected = self.corrected.split_off(&old);
            self.dwells = self.dwells.split_off(&old);
            used = Some((self.lag.unwrap_or(lag).at_dwell(pixel_dwell_s), ff));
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

    /// Served line `index` as measured and the feedforward it was scanned with (the last
    /// [`MAX_CORRECTED_LINES`], while a lag is known): what a model with the lag in its
    /// likelihood conditions on.
    pub fn measured_with_feedforward(&self, index: u32) -> Option<(&[f64], &[f64])> {
        self.history
            .get(&index)
            .map(|(m, f, _)| (m.as_slice(), f.as_slice()))
    }

    /// Line `index` was scanned with `feedforward` (the pixel path's refreshed V_FF, sent by
    /// the client), not with the mean last served for it: [`Self::observe`] undoes the lag with it.
    pub fn feedforward_used(&mut self, index: u32, feedforward: Vec<f64>) {
        if self.lag.is_some() {
            self.served_means.insert(index, feedforward);
        }
    }

    /// Line `index` with the ESC's lag undone, under SELECT with a known lag (what the GP
    /// trains on and the simple predictors extrapolate); `None` otherwise (the measured line).
    pub fn corrected(&self, index: u32) -> Option<&[f64]> {
        match self.policy {
            Policy::Select { .. } => self.corrected.get(&index).map(Vec::as_slice),
            Policy::Gp => None,
        }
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

    /// The predictor the last prediction chose (before the guard).
    pub fn last_choice(&self) -> Option<Predictor> {
        self.last_choice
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
        self.choose_with_prior(target, gp, previous, before, None)
    }

    /// [`Self::choose`] with the prior map's prediction as one more candidate (`None`: no prior,
    /// or rejected).
    pub fn choose_with_prior(
        &mut self,
        target: u32,
        gp: Vec<f64>,
        previous: Option<&[f64]>,
        before: Option<&[f64]>,
        prior: Option<Vec<f64>>,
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
        if let Some(p) = prior.filter(|p| p.len() == n && p.iter().all(|v| v.is_finite())) {
            cands.push((Predictor::Prior, p));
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
        self.last_choice = Some(pick);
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
        // The prior map: before any line is scored the client's map is the best guess there is;
        // after, it competes on its recent error like the others.
        if has(Predictor::Prior) && mse(baseline).is_none() {
            return Predictor::Prior;
        }
        let best = match (best, mse(Predictor::Prior)) {
            (Some((_, e)), Some(p)) if p < e => Some((Predictor::Prior, p)),
            (None, Some(p)) => Some((Predictor::Prior, p)),
            (b, _) => b,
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
