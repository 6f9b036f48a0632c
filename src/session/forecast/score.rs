//! The one-line-ahead errors SELECT chooses by.

use super::{Predictor, Selector};

impl Selector {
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

    /// The recent one-line-ahead MSE of the instrument's own feedforward (the measured line
    /// with the lag known, else the previous line), V^2: the variance the guard gives its
    /// fallback.
    pub fn baseline_mse(&self) -> Option<f64> {
        self.recent_mse(Predictor::MeasuredLine)
            .or_else(|| self.recent_mse(Predictor::PreviousLine))
    }

    /// Each predictor's RMS one-line-ahead error over its scored window, V (for the view).
    pub fn rms_errors(&self) -> Vec<(Predictor, f64)> {
        Predictor::ALL
            .iter()
            .filter_map(|p| self.recent_mse(*p).map(|e| (*p, e.sqrt())))
            .collect()
    }
}
