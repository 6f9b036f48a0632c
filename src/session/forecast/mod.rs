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
//!
//! Parts: [`lag`], the ESC's first-order lag ([`EscLag`]) and the check of the stated time
//! constant against the measured lines; `selector`, what [`Selector`] keeps per line and its
//! choice; `score`, the one-line-ahead errors the choice is made on.

use std::collections::BTreeMap;

pub mod lag;
mod score;
mod selector;
#[cfg(test)]
mod tests;

pub use lag::{EscLag, LAG_CHECK_LINES, MAX_LAG_GAIN};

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
    /// The prior map's prediction (`super::prior`).
    Prior,
}

impl Predictor {
    /// Every predictor, in the order ties are broken (the GP first).
    pub const ALL: [Predictor; 5] = [
        Predictor::Gp,
        Predictor::PreviousLine,
        Predictor::Linear,
        Predictor::MeasuredLine,
        Predictor::Prior,
    ];

    /// Lower-case name for metrics labels and views.
    pub fn name(self) -> &'static str {
        match self {
            Predictor::Gp => "gp",
            Predictor::PreviousLine => "previous_line",
            Predictor::Linear => "linear",
            Predictor::MeasuredLine => "measured_line",
            Predictor::Prior => "prior",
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

/// Lines whose lag-corrected values a selector keeps (more than any active set).
pub const MAX_CORRECTED_LINES: u32 = 64;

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
    /// Per line measured at a pixel dwell of its own (not the session's), that dwell, s: its
    /// lag is undone with it. Kept as long as `history`.
    dwells: BTreeMap<u32, f64>,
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
    /// The same, kept (the pixel path serves the prior while the line path chose it).
    last_choice: Option<Predictor>,
    /// Linear extrapolation is the replacement candidate over the GP only below this fraction
    /// of the GP's recent error.
    linear_margin: f64,
}
