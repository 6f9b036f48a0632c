//! The pixel path: partial lines (chunks of pixels, down to one) as the tip measures them, each
//! answered from an incremental posterior over a window of the last `active_lines` lines' worth
//! of valid pixels, sliding pixel by pixel: [`crate::gp::fitc::IncrementalFitc`] for FITC,
//! [`crate::gp::ssgpr::IncrementalSsgpr`] for SSGPR, [`crate::gp::exact::IncrementalExact`] for
//! the sliding-window SoD (its window `sod.active_size` points when set). The other methods have
//! no sliding window to update (the exact GP on all points, the evolving and clustered subsets,
//! Kronecker on a full grid): their chunks are refused.
//!
//! The pixel path never waits for a fit: it conditions at the session's current hyperparameters
//! and inducing inputs, and when those change (a fit ended, or a completed line slid the learned
//! inducing inputs with the active set) the incremental posterior is refactored on its window.
//! A chunk that completes its line hands the line to the line path ([`PixelsOutcome::completed`]),
//! which then goes on as for a `line` message (provisional, then refined prediction).
//!
//! Rules for a chunk (each violation is [`SessionError::Invalid`] naming the field; nothing is
//! stored): a line starts at pixel 0; the next chunk of the line in progress starts where the
//! previous ended (no overlap, no gap); chunks of another line are refused while one is in
//! progress (a `line` message for the line in progress replaces it and ends it); values finite
//! and within [`MAX_ABS_VOLTS`]; `valid` empty or one flag per value. Over the server's chunk rate
//! the chunk is [`SessionError::RateLimited`].
//!
//! Parts: `model` (the incremental posterior by method), `chunk` (a chunk's checks), `accept`
//! (a chunk in, its prediction out), `window` (the window kept in step with the lines and the
//! hyperparameters), `rebuild` (the refactor after a fit, made off the session's lock). The
//! session hands each call what it reads of itself ([`SessionView`]); nothing here reaches into
//! the `Session`.

mod accept;
mod chunk;
mod model;
mod rebuild;
mod window;

use std::collections::BTreeMap;

use faer::Mat;

use super::error::SessionError;
use super::forecast::Selector;
use super::guard::{Guard, GuardReason};
use super::line::{LineInput, ScanLine};
use super::rate::TokenBucket;
use super::spec::SessionSpec;
use crate::gp::incremental::RefactorCounts;
use crate::gp::types::Hyperparameters;
use model::PixelModel;
pub use rebuild::PixelRebuild;

/// A chunk of pixels as a transport decoded it, unchecked.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PixelsInput {
    /// The line the pixels belong to.
    pub line_index: u32,
    /// Index of the chunk's first pixel in its line.
    pub first_pixel: u32,
    /// One value per pixel.
    pub values: Vec<f64>,
    /// One flag per value, or empty (all valid).
    pub valid: Vec<bool>,
    /// The client does not want a prediction for this chunk.
    pub no_prediction: bool,
    /// Fit budget of the line if this chunk completes it, seconds; 0 = the server's default.
    pub budget_seconds: f64,
    /// V_FF each pixel was measured with (empty, or one per value; every chunk of a line or
    /// none): with the ESC's lag known the pixel path trains on the values with the lag undone.
    pub feedforward: Vec<f64>,
    /// The line's pixel dwell, s; 0 = the session's (the line's first chunk's holds).
    pub pixel_dwell_s: f64,
}

/// The pixel path's answer to a chunk: the rest of the line in progress and the next line.
#[derive(Debug, Clone, PartialEq)]
pub struct PixelPrediction {
    /// The line in progress.
    pub line_index: u32,
    /// The first pixel `current_mean` covers (the pixels received so far on the line).
    pub first_pixel: u32,
    /// Mean of pixels `first_pixel..pixels_per_line` of the line in progress, V.
    pub current_mean: Vec<f64>,
    /// Their latent variance, V^2.
    pub current_variance: Vec<f64>,
    /// The next line, if the grid has one.
    pub next_line: Option<u32>,
    /// Its mean per pixel (empty without a next line).
    pub next_mean: Vec<f64>,
    /// Its latent variance per pixel.
    pub next_variance: Vec<f64>,
    /// sigma_n^2.
    pub noise_variance: f64,
    /// The session's model version (hyperparameters and line conditionings).
    pub model_version: u64,
    /// Points in the incremental window.
    pub points_used: u32,
    /// Why the guard replaced `current_mean` (by the line measured last), if it did.
    pub current_guard: Option<GuardReason>,
    /// Which predictor made the means: the GP, the prior, or the measured line (the guard).
    pub predictor: crate::session::forecast::Predictor,
    /// Why the guard replaced `next_mean` (by the line in progress so far, then the line
    /// measured last), if it did.
    pub next_guard: Option<GuardReason>,
}

/// What a chunk did.
#[derive(Debug, Clone, PartialEq)]
pub struct PixelsOutcome {
    /// The prediction (absent if the client opted out), or why there is none although the
    /// chunk was stored (no model yet, or the GP failed).
    pub prediction: Option<Result<PixelPrediction, SessionError>>,
    /// The chunk completed its line: the line, for the line path.
    pub completed: Option<LineInput>,
}

/// The line in progress on the pixel path.
#[derive(Debug)]
struct LineInProgress {
    index: u32,
    values: Vec<f64>,
    valid: Vec<bool>,
    /// V_FF per pixel so far, when the client sends it (every chunk of the line or none).
    feedforward: Option<Vec<f64>>,
    /// What the pixel model trains on: `values` with the ESC's lag undone when `corrected`,
    /// else `values`.
    train: Vec<f64>,
    /// The session knows the lag and the feedforward, and served a prediction before the line
    /// started (the scan's first line is scanned at a constant the server never saw, beyond the
    /// first-order model: it stays as measured, as on the line path).
    corrected: bool,
    /// The line's pixel dwell, s (its first chunk's; 0 = the session's).
    pixel_dwell_s: f64,
}

/// What the pixel path reads (and, for the feedforward policy and the guard, updates) of its
/// session during one call.
pub(crate) struct SessionView<'a> {
    /// The session as run.
    pub(crate) spec: &'a SessionSpec,
    /// FITC's fixed inducing inputs, if the config fixed them.
    pub(crate) fixed_inducing: Option<&'a Mat<f64>>,
    /// The session's current hyperparameters.
    pub(crate) hyp: Option<&'a Hyperparameters>,
    /// The stored lines.
    pub(crate) lines: &'a BTreeMap<u32, ScanLine>,
    /// The lines of the active set, ascending.
    pub(crate) active_lines: Vec<u32>,
    /// The feedforward policy (the ESC's lag, the lines it corrected).
    pub(crate) selector: &'a mut Selector,
    /// The last check of every value served.
    pub(crate) guard: &'a mut Guard,
    /// Whether the session has a posterior (a prediction was served before).
    pub(crate) has_posterior: bool,
    /// The session's model version.
    pub(crate) model_version: u64,
    /// The prior map, if the session has one.
    pub(crate) prior: Option<&'a mut crate::session::prior::PriorModel>,
}

/// The pixel path's state in a session.
#[derive(Debug, Default)]
pub(crate) struct PixelState {
    /// The line in progress.
    line: Option<LineInProgress>,
    /// Lines completed by chunks with the ESC's lag undone pixel by pixel (the newest
    /// `active_lines + 2`): the line path trains on them too.
    corrected: BTreeMap<u32, Vec<f64>>,
    inc: Option<PixelModel>,
    /// The hyperparameters `inc` conditions at.
    inc_hyp: Option<Hyperparameters>,
    /// The line the tracked test set is for.
    tracked: Option<u32>,
    /// A line completed by chunks, on its way through the line path (not pushed twice).
    completed: Option<u32>,
    /// The chunk rate's bucket.
    bucket: Option<TokenBucket>,
    /// Chunks so far.
    chunks: u64,
    /// Bumped whenever the window is replaced (built, rebuilt, a failed push): a rebuild made
    /// off the lock for an older epoch is not swapped in.
    epoch: u64,
    /// Points pushed into the window in this epoch (a rebuild replays the ones after its copy).
    pushed: u64,
    /// A [`PixelRebuild`] for the session's hyperparameters is on its way: until it is swapped
    /// in, chunks go on with the model they have instead of refactoring on the pixel path.
    rebuild_pending: bool,
}

impl PixelState {
    /// Whether a chunk was ever received (the line path then keeps the pixel window current).
    pub(crate) fn in_use(&self) -> bool {
        self.chunks > 0 || self.line.is_some() || self.completed.is_some()
    }

    /// Bytes the pixel path holds (window, factors, tracked set, the line in progress, the
    /// corrected lines): bounded by the window (O(n (m + d) + m^2 + m ns)).
    pub(crate) fn memory_bytes(&self) -> usize {
        self.inc.as_ref().map_or(0, |i| i.memory_bytes())
            + self.line.as_ref().map_or(0, |l| {
                (l.values.len() + l.train.len() + l.feedforward.as_ref().map_or(0, Vec::len)) * 8
                    + l.valid.len()
            })
            + self.corrected.values().map(|v| v.len() * 8).sum::<usize>()
    }

    /// What stored line `line` trains on: with the ESC's lag undone where it was (by the pixel
    /// path, with the feedforward the client sent; or under SELECT with the mean served), else
    /// as measured.
    pub(crate) fn training_values<'a>(
        &'a self,
        line: &'a ScanLine,
        selector: &'a Selector,
    ) -> &'a [f64] {
        self.corrected
            .get(&line.index)
            .map(Vec::as_slice)
            .or_else(|| selector.corrected(line.index))
            .filter(|c| c.len() == line.values.len())
            .unwrap_or(&line.values)
    }

    /// The line in progress: its index and pixels received.
    pub(crate) fn line_in_progress(&self) -> Option<(u32, u32)> {
        self.line.as_ref().map(|l| (l.index, l.values.len() as u32))
    }

    /// Points in the window (0 if the pixel path is not in use).
    pub(crate) fn window_points(&self) -> usize {
        self.inc.as_ref().map_or(0, |i| i.len())
    }

    /// Refactorisations of the model so far (`None` if the pixel path is not in use).
    pub(crate) fn refactors(&self) -> Option<RefactorCounts> {
        self.inc.as_ref().map(|i| i.refactors())
    }
}
