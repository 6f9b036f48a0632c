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

use std::time::Instant;

use faer::Mat;

use super::config::SessionDefaults;
use super::error::{SessionError, invalid};
use super::guard::{self, GuardReason, ServedPath};
use super::line::{LineInput, MAX_ABS_VOLTS, ScanLine, check_feedforward};
use super::machine::Session;
use super::spec::method_name;
use crate::gp::exact::IncrementalExact;
use crate::gp::fitc::{IncrementalFitc, IncrementalOptions, RefactorCounts};
use crate::gp::model::{Hyperparameters, Method, Predictive};
use crate::gp::ssgpr::IncrementalSsgpr;

/// The methods with a pixel path (named by the error that refuses the rest).
const PIXEL_METHODS: [Method; 3] = [Method::Fitc, Method::Ssgpr, Method::SodSlidingWindow];

/// Whether `m` has a pixel path: the methods of [`PIXEL_METHODS`], one [`PixelModel`] each.
fn has_pixel_path(m: Method) -> bool {
    matches!(m, Method::Fitc | Method::Ssgpr | Method::SodSlidingWindow)
}

/// The pixel path's incremental posterior, by the session's method (an enum, not a trait
/// object: three known models, and `carry_counts` needs two of the same kind).
#[derive(Debug, Clone)]
pub(crate) enum PixelModel {
    /// FITC at fixed inducing inputs.
    Fitc(IncrementalFitc),
    /// SSGPR at fixed spectral points.
    Ssgpr(IncrementalSsgpr),
    /// The exact GP on the sliding window (SoD).
    Sod(IncrementalExact),
}

/// Calls the same method on whichever model it is.
macro_rules! each {
    ($model:expr, $m:ident => $e:expr) => {
        match $model {
            PixelModel::Fitc($m) => $e,
            PixelModel::Ssgpr($m) => $e,
            PixelModel::Sod($m) => $e,
        }
    };
}

impl PixelModel {
    /// An empty model of `method` at `hyp` with a window of `cap` (`z`: FITC's inducing inputs).
    /// `Invalid` for a method without a pixel path.
    fn new(
        method: Method,
        hyp: &Hyperparameters,
        z: Option<faer::MatRef<'_, f64>>,
        cap: usize,
    ) -> Result<Self, SessionError> {
        let opts = IncrementalOptions::default();
        Ok(match (method, z) {
            (Method::Fitc, Some(z)) => Self::Fitc(IncrementalFitc::new(hyp, z, cap, opts)?),
            (Method::Fitc, None) => return Err(SessionError::NoModel),
            (Method::Ssgpr, _) => Self::Ssgpr(IncrementalSsgpr::new(hyp, cap, opts)?),
            (Method::SodSlidingWindow, _) => Self::Sod(IncrementalExact::new(hyp, 2, cap, opts)?),
            (m, _) => return Err(no_pixel_path(m)),
        })
    }

    fn len(&self) -> usize {
        each!(self, m => m.len())
    }

    fn capacity(&self) -> usize {
        each!(self, m => m.capacity())
    }

    fn window(&self) -> (Mat<f64>, Vec<f64>) {
        each!(self, m => m.window())
    }

    fn memory_bytes(&self) -> usize {
        each!(self, m => m.memory_bytes())
    }

    fn refactors(&self) -> RefactorCounts {
        each!(self, m => m.refactors())
    }

    fn updates_since_refactor(&self) -> usize {
        each!(self, m => m.updates_since_refactor())
    }

    fn push(&mut self, x: &[f64], y: f64) -> crate::gp::Result<()> {
        each!(self, m => m.push(x, y))
    }

    fn refactor(&mut self) -> crate::gp::Result<()> {
        each!(self, m => m.refactor())
    }

    fn reset_window(&mut self, x: faer::MatRef<'_, f64>, y: &[f64]) -> crate::gp::Result<()> {
        each!(self, m => m.reset_window(x, y))
    }

    fn track(&mut self, xs: faer::MatRef<'_, f64>) -> crate::gp::Result<()> {
        each!(self, m => m.track(xs))
    }

    fn tracked_inputs(&self) -> Option<faer::MatRef<'_, f64>> {
        each!(self, m => m.tracked_inputs())
    }

    fn predict_tracked(&self, range: std::ops::Range<usize>) -> crate::gp::Result<Predictive> {
        each!(self, m => m.predict_tracked(range))
    }

    fn untrack(&mut self) {
        each!(self, m => m.untrack())
    }

    /// New hyperparameters (and FITC's inducing inputs `z`): the window conditioned afresh.
    fn set_hyperparameters(
        &mut self,
        hyp: &Hyperparameters,
        z: Option<faer::MatRef<'_, f64>>,
    ) -> Result<(), SessionError> {
        match (self, z) {
            (Self::Fitc(m), Some(z)) => m.set_hyperparameters(hyp, z)?,
            (Self::Fitc(_), None) => return Err(SessionError::NoModel),
            (Self::Ssgpr(m), _) => m.set_hyperparameters(hyp)?,
            (Self::Sod(m), _) => m.set_hyperparameters(hyp)?,
        }
        Ok(())
    }

    /// Takes over `old`'s refactorisation counts (a model of the same kind).
    fn carry_counts(&mut self, old: &Self) {
        match (self, old) {
            (Self::Fitc(a), Self::Fitc(b)) => a.carry_counts(b),
            (Self::Ssgpr(a), Self::Ssgpr(b)) => a.carry_counts(b),
            (Self::Sod(a), Self::Sod(b)) => a.carry_counts(b),
            _ => {}
        }
    }
}

/// The error for a chunk on a session whose method has no pixel path.
fn no_pixel_path(m: Method) -> SessionError {
    let [first @ .., last] = PIXEL_METHODS.map(method_name);
    invalid(format!(
        "pixels: the pixel path needs config.method {} or {last} (an incremental posterior \
         over a sliding window), this session uses {}",
        first.join(", "),
        method_name(m)
    ))
}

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
}

/// The pixel path's state in a session.
#[derive(Debug, Default)]
pub(crate) struct PixelState {
    /// The line in progress.
    line: Option<LineInProgress>,
    /// Lines completed by chunks with the ESC's lag undone pixel by pixel (the newest
    /// `active_lines + 2`): the line path trains on them too.
    corrected: std::collections::BTreeMap<u32, Vec<f64>>,
    inc: Option<PixelModel>,
    /// The hyperparameters `inc` conditions at.
    inc_hyp: Option<Hyperparameters>,
    /// The line the tracked test set is for.
    tracked: Option<u32>,
    /// A line completed by chunks, on its way through the line path (not pushed twice).
    completed: Option<u32>,
    /// Token bucket of the chunk rate: tokens and when it was last filled.
    bucket: Option<(f64, Instant)>,
    /// Chunks and refactorisations so far.
    pub(crate) chunks: u64,
    /// Bumped whenever the window is replaced (built, rebuilt, a failed push): a rebuild made
    /// off the lock for an older epoch is not swapped in.
    epoch: u64,
    /// Points pushed into the window in this epoch (a rebuild replays the ones after its copy).
    pushed: u64,
    /// A [`PixelRebuild`] for the session's hyperparameters is on its way: until it is swapped
    /// in, chunks go on with the model they have instead of refactoring on the pixel path.
    rebuild_pending: bool,
}

/// The pixel model conditioned afresh at new hyperparameters (after a fit), made from a copy of
/// the window so the O(n m^2) factorisation runs without the session's lock
/// ([`Session::pixel_rebuild_job`], [`PixelRebuild::run`], [`Session::install_pixel_rebuild`]).
#[derive(Debug)]
pub struct PixelRebuild {
    hyp: Hyperparameters,
    epoch: u64,
    pushed: u64,
    tracked: Option<u32>,
    inc: Result<PixelModel, SessionError>,
    /// Inputs of the rebuild, consumed by `run`.
    input: Option<RebuildInput>,
}

#[derive(Debug)]
struct RebuildInput {
    method: Method,
    /// FITC's inducing inputs.
    z: Option<Mat<f64>>,
    x: Mat<f64>,
    y: Vec<f64>,
    tracked_xs: Option<Mat<f64>>,
    cap: usize,
}

impl PixelRebuild {
    /// Conditions the copied window at the new hyperparameters (and tracks the copied test
    /// set): CPU-bound, call it off the session's lock.
    pub fn run(mut self) -> Self {
        if let Some(i) = self.input.take() {
            self.inc = (|| {
                let z = i.z.as_ref().map(Mat::as_ref);
                let mut inc = conditioned(i.method, &self.hyp, z, i.cap, i.x.as_ref(), &i.y)?;
                if let Some(xs) = &i.tracked_xs {
                    inc.track(xs.as_ref())?;
                }
                Ok(inc)
            })();
        }
        self
    }
}

impl PixelState {
    /// Whether a chunk was ever received (the line path then keeps the pixel window current).
    pub(crate) fn in_use(&self) -> bool {
        self.chunks > 0 || self.line.is_some() || self.completed.is_some()
    }

    /// Bytes the pixel path holds (window, factors, tracked set, the line in progress, the
    /// corrected lines).
    pub(crate) fn memory_bytes(&self) -> usize {
        self.inc.as_ref().map_or(0, |i| i.memory_bytes())
            + self.line.as_ref().map_or(0, |l| {
                (l.values.len() + l.train.len() + l.feedforward.as_ref().map_or(0, Vec::len)) * 8
                    + l.valid.len()
            })
            + self.corrected.values().map(|v| v.len() * 8).sum::<usize>()
    }

    /// Line `index` with the ESC's lag undone by the pixel path, if it came in as chunks with
    /// its feedforward and the lag is known.
    pub(crate) fn corrected_line(&self, index: u32) -> Option<&[f64]> {
        self.corrected.get(&index).map(Vec::as_slice)
    }
}

impl Session {
    /// Takes a chunk of pixels: checks it, stores it on the line in progress, updates the
    /// incremental posterior pixel by pixel and predicts the rest of the line and the next one.
    /// A bad chunk is `Err` and changes nothing. A stored chunk may still get no prediction:
    /// `NoModel` before the session has hyperparameters (before its first line).
    pub fn accept_pixels(
        &mut self,
        chunk: PixelsInput,
        arrived: Instant,
        defaults: &SessionDefaults,
    ) -> Result<PixelsOutcome, SessionError> {
        self.check_chunk(&chunk)?;
        self.take_chunk_token(arrived, defaults)?;
        let g = self.spec.grid;
        let n = g.pixels_per_line as usize;
        let (index, first) = (chunk.line_index, chunk.first_pixel as usize);
        let valid = if chunk.valid.is_empty() {
            vec![true; chunk.values.len()]
        } else {
            chunk.valid
        };
        let starting = self.pixels.line.is_none();
        if starting {
            let with_ff = !chunk.feedforward.is_empty();
            self.pixels.line = Some(LineInProgress {
                index,
                values: Vec::with_capacity(n),
                valid: Vec::with_capacity(n),
                feedforward: with_ff.then(|| Vec::with_capacity(n)),
                train: Vec::with_capacity(n),
                corrected: with_ff && self.selector.lag().is_some() && self.posterior.is_some(),
            });
        }
        // The incremental model first (built on the pixels before this chunk, refactored if the
        // hyperparameters moved), then the chunk, pixel by pixel. A rescanned line's old pixels
        // leave the window when its first chunk comes (the window is rebuilt without them).
        let mut model = self.sync_incremental(false);
        if starting && self.lines.contains_key(&index) && model.is_ok() {
            model = self.rebuild_window();
        }
        self.pixels.chunks += 1;
        let lag = self.selector.lag();
        let line = self.pixels.line.as_mut().expect("line in progress");
        line.values.extend_from_slice(&chunk.values);
        line.valid.extend_from_slice(&valid);
        match (&mut line.feedforward, lag) {
            (Some(ff), Some(lag)) if line.corrected => {
                ff.extend_from_slice(&chunk.feedforward);
                // The undo is causal: the pixels before this chunk come out as they did.
                let undone = lag.undo(&line.values, ff);
                line.train.extend_from_slice(&undone[first..]);
            }
            (ff, _) => {
                if let Some(ff) = ff {
                    ff.extend_from_slice(&chunk.feedforward);
                }
                line.train.extend_from_slice(&chunk.values);
            }
        }
        let filled = line.values.len();
        if model.is_ok()
            && let Some(inc) = self.pixels.inc.as_mut()
        {
            for (k, (&v, &ok)) in line.train[first..].iter().zip(&valid).enumerate() {
                if ok {
                    let (x, y) = g.position((first + k) as u32, index);
                    self.pixels.pushed += 1;
                    if let Err(e) = inc.push(&[x, y], v) {
                        self.pixels.epoch += 1;
                        model = Err(e.into());
                        break;
                    }
                }
            }
        }
        self.updated_at = std::time::SystemTime::now();
        let completed = (filled == n).then(|| {
            let l = self.pixels.line.take().expect("line in progress");
            self.pixels.completed = Some(l.index);
            if l.corrected {
                self.pixels.corrected.insert(l.index, l.train);
                let keep = self.spec.active_lines as usize + 2;
                while self.pixels.corrected.len() > keep {
                    self.pixels.corrected.pop_first();
                }
                if let Some(ff) = l.feedforward {
                    // SELECT scores the line against its lag undone with what was really used.
                    self.selector.feedforward_used(l.index, ff);
                }
            } else {
                self.pixels.corrected.remove(&l.index);
            }
            LineInput {
                index: l.index,
                values: l.values,
                valid: l.valid,
                budget_seconds: chunk.budget_seconds,
                feedforward: Vec::new(),
            }
        });
        let prediction = if chunk.no_prediction {
            None
        } else {
            // The line's pixels so far, for the guard's reference of the next line.
            let so_far = match (&completed, &self.pixels.line) {
                (Some(c), _) => guard::filled(&c.values, &c.valid),
                (None, Some(l)) => guard::filled(&l.values, &l.valid),
                (None, None) => None,
            };
            Some(model.and_then(|()| self.pixel_prediction(index, filled as u32, so_far)))
        };
        Ok(PixelsOutcome {
            prediction,
            completed,
        })
    }

    /// The line in progress: its index and pixels received.
    pub fn line_in_progress(&self) -> Option<(u32, u32)> {
        self.pixels
            .line
            .as_ref()
            .map(|l| (l.index, l.values.len() as u32))
    }

    /// Whether the pixel path is in use (a chunk was received).
    pub fn pixel_path_in_use(&self) -> bool {
        self.pixels.in_use()
    }

    /// Points in the pixel path's window (0 if it is not in use).
    pub fn pixel_window_points(&self) -> usize {
        self.pixels.inc.as_ref().map_or(0, |i| i.len())
    }

    /// Bytes the pixel path holds: bounded by the window (O(n (m + d) + m^2 + m ns)).
    pub fn pixel_memory_bytes(&self) -> usize {
        self.pixels.memory_bytes()
    }

    /// Refactorisations of the pixel path's model so far (`None` if it is not in use).
    pub fn pixel_refactors(&self) -> Option<RefactorCounts> {
        self.pixels.inc.as_ref().map(|i| i.refactors())
    }

    /// Called by the line path for every accepted line: a line that did not come in as chunks
    /// (a `line` message) joins the pixel window too, and replaces a partial line of its index.
    /// After a rescan (`rescan`: the index was stored before) the window is rebuilt from the
    /// active lines, so the line's old pixels are not in it twice.
    pub(super) fn pixels_after_line(&mut self, line: &ScanLine, rescan: bool) {
        let by_chunks = self.pixels.completed.take() == Some(line.index);
        if !by_chunks {
            // Measured values: a correction from an earlier scan of the line no longer holds.
            self.pixels.corrected.remove(&line.index);
        }
        if self
            .pixels
            .line
            .as_ref()
            .is_some_and(|l| l.index == line.index)
        {
            self.pixels.line = None;
        }
        // The tracked set (this line's rest and the next line) is done with: not refreshed by
        // the refactor below, and the next line's is made here, off the pixel path.
        if let Some(inc) = self.pixels.inc.as_mut() {
            inc.untrack();
        }
        self.pixels.tracked = None;
        let had = self.pixels.inc.is_some();
        let synced = self.sync_incremental(true);
        if had && rescan && synced.is_ok() {
            // A GP failure here leaves the window as it was; the next chunk resyncs.
            let _ = self.rebuild_window();
        } else if had && !by_chunks && !rescan {
            self.push_line(line);
        }
        // Its pixels are in the window already (by chunks, or built just now); only the
        // hyperparameters may have moved. If the next line would reach the stability bound on
        // the pixel path (fixed inducing inputs: nothing else refactors), refactor here.
        let per_line = 2 * self.spec.grid.pixels_per_line as usize;
        if let Some(inc) = self.pixels.inc.as_mut()
            && inc.updates_since_refactor() + per_line >= IncrementalOptions::default().max_updates
        {
            let _ = inc.refactor();
        }
        let next = line.index + 1;
        if next < self.spec.grid.lines && self.pixels.inc.is_some() {
            let _ = self.track_line(next);
        }
    }

    /// A `line` message's valid pixels into the window.
    fn push_line(&mut self, line: &ScanLine) {
        let g = self.spec.grid;
        let values = match self.lines.get(&line.index) {
            Some(_) => self.training_values(line.index).to_vec(),
            None => line.values.clone(),
        };
        if let Some(inc) = self.pixels.inc.as_mut() {
            for (k, (&v, &ok)) in values.iter().zip(&line.valid).enumerate() {
                if ok {
                    let (x, y) = g.position(k as u32, line.index);
                    self.pixels.pushed += 1;
                    // A GP failure here leaves the previous window; the next chunk resyncs.
                    if inc.push(&[x, y], v).is_err() {
                        self.pixels.epoch += 1;
                    }
                }
            }
        }
    }

    fn check_chunk(&self, c: &PixelsInput) -> Result<(), SessionError> {
        let g = &self.spec.grid;
        if !has_pixel_path(self.spec.method) {
            return Err(no_pixel_path(self.spec.method));
        }
        if c.line_index >= g.lines {
            return Err(invalid(format!(
                "pixels.line_index must be < config.grid.lines ({}), got {}",
                g.lines, c.line_index
            )));
        }
        let n = g.pixels_per_line as usize;
        if c.values.is_empty() {
            return Err(invalid("pixels.values is empty: send at least one pixel"));
        }
        let end = c.first_pixel as usize + c.values.len();
        if end > n {
            return Err(invalid(format!(
                "pixels.values: pixels {}..{end} go beyond the line's end ({n} pixels)",
                c.first_pixel
            )));
        }
        match self.pixels.line.as_ref().map(|l| (l.index, &l.values)) {
            Some((i, _)) if i != c.line_index => {
                return Err(invalid(format!(
                    "pixels.line_index is {}, but line {i} is in progress: finish it (or send it \
                     as a `line`) first",
                    c.line_index
                )));
            }
            Some((_, v)) if (c.first_pixel as usize) < v.len() => {
                return Err(invalid(format!(
                    "pixels.first_pixel {} overlaps pixels already received (the line has {})",
                    c.first_pixel,
                    v.len()
                )));
            }
            Some((_, v)) if c.first_pixel as usize > v.len() => {
                return Err(invalid(format!(
                    "pixels.first_pixel {} is out of order: expected {}",
                    c.first_pixel,
                    v.len()
                )));
            }
            None if c.first_pixel != 0 => {
                return Err(invalid(format!(
                    "pixels.first_pixel must be 0 to start line {}, got {}",
                    c.line_index, c.first_pixel
                )));
            }
            _ => {}
        }
        if let Some(i) = c.values.iter().position(|v| !v.is_finite()) {
            return Err(invalid(format!(
                "pixels.values[{i}] is {}, values must be finite",
                c.values[i]
            )));
        }
        if let Some(i) = c.values.iter().position(|v| v.abs() > MAX_ABS_VOLTS) {
            return Err(invalid(format!(
                "pixels.values[{i}] is {:e} V, outside the physical range [-{MAX_ABS_VOLTS}, {MAX_ABS_VOLTS}] V",
                c.values[i]
            )));
        }
        if !c.valid.is_empty() && c.valid.len() != c.values.len() {
            return Err(invalid(format!(
                "pixels.valid has {} entries, expected 0 (all valid) or {} (one per value)",
                c.valid.len(),
                c.values.len()
            )));
        }
        check_feedforward(
            "pixels.feedforward",
            &c.feedforward,
            c.values.len(),
            "not sent",
        )?;
        if let Some(l) = &self.pixels.line
            && l.feedforward.is_some() == c.feedforward.is_empty()
        {
            return Err(invalid(format!(
                "pixels.feedforward: send it on every chunk of line {} or on none (its earlier \
                 chunks {} it)",
                l.index,
                if l.feedforward.is_some() {
                    "had"
                } else {
                    "did not have"
                }
            )));
        }
        if !(0.0..=86_400.0).contains(&c.budget_seconds) {
            return Err(invalid(format!(
                "pixels.budget_seconds must be in [0, 86400], got {}",
                c.budget_seconds
            )));
        }
        Ok(())
    }

    /// Token bucket: `defaults.max_chunks_per_second` sustained, a second's worth of burst.
    fn take_chunk_token(
        &mut self,
        now: Instant,
        defaults: &SessionDefaults,
    ) -> Result<(), SessionError> {
        let rate = defaults.max_chunks_per_second;
        if rate <= 0.0 {
            return Ok(());
        }
        let (tokens, at) = self.pixels.bucket.get_or_insert((rate, now));
        let dt = now.saturating_duration_since(*at).as_secs_f64();
        *tokens = (*tokens + dt * rate).min(rate);
        *at = now;
        if *tokens < 1.0 {
            return Err(SessionError::RateLimited(format!(
                "pixels: more than {rate} chunks per second on this session"
            )));
        }
        *tokens -= 1.0;
        Ok(())
    }

    /// Brings the incremental posterior to the session's hyperparameters: built on the active
    /// lines' valid pixels (plus the line in progress) the first time, refactored when they
    /// changed. `NoModel` before the session has hyperparameters. Unless `force`, a model with a
    /// rebuild on its way stays as it is (the pixel path does not pay for the refactor).
    fn sync_incremental(&mut self, force: bool) -> Result<(), SessionError> {
        if !force && self.pixels.rebuild_pending && self.pixels.inc.is_some() {
            return Ok(());
        }
        let hyp = self.hyp.clone().ok_or(SessionError::NoModel)?;
        let z = self.inducing_of(&hyp)?;
        if self.pixels.inc_hyp.as_ref() == Some(&hyp) && self.pixels.inc.is_some() {
            return Ok(());
        }
        self.pixels.rebuild_pending = false;
        self.pixels.epoch += 1;
        self.pixels.pushed = 0;
        if let Some(inc) = self.pixels.inc.as_mut() {
            inc.set_hyperparameters(&hyp, z.as_ref().map(Mat::as_ref))?;
        } else {
            let cap = self.pixel_capacity();
            let (x, y) = self.window_points(cap);
            let z = z.as_ref().map(Mat::as_ref);
            let method = self.spec.method;
            self.pixels.inc = Some(conditioned(method, &hyp, z, cap, x.as_ref(), &y)?);
            self.pixels.tracked = None;
        }
        self.pixels.inc_hyp = Some(hyp);
        Ok(())
    }

    /// FITC's inducing inputs at `hyp`: the session's fixed ones, or the learned (`NoModel`
    /// without either). `None` for the other methods (SSGPR's spectral points are in `hyp`).
    fn inducing_of(&self, hyp: &Hyperparameters) -> Result<Option<Mat<f64>>, SessionError> {
        if self.spec.method != Method::Fitc {
            return Ok(None);
        }
        self.checked
            .fixed_inducing
            .as_ref()
            .or(hyp.points.as_ref())
            .cloned()
            .map(Some)
            .ok_or(SessionError::NoModel)
    }

    /// Points in the pixel window: for the sliding-window SoD its set's capacity (as the
    /// evolving GP's), else `active_lines` lines' worth.
    fn pixel_capacity(&self) -> usize {
        if self.spec.method == Method::SodSlidingWindow {
            self.spec.sod_capacity()
        } else {
            (self.spec.active_lines * self.spec.grid.pixels_per_line) as usize
        }
    }

    /// The window as a fresh build would have it, oldest first: the valid pixels of the active
    /// lines (their training values) but the one in progress, then the line in progress so far;
    /// at most the last `cap`.
    fn window_points(&self, cap: usize) -> (Mat<f64>, Vec<f64>) {
        let g = self.spec.grid;
        let current = self.pixels.line.as_ref();
        let mut pts: Vec<([f64; 2], f64)> = Vec::new();
        for k in self.active_lines() {
            if current.is_some_and(|l| l.index == k) {
                continue;
            }
            let l = &self.lines[&k];
            for (i, (&v, &ok)) in self.training_values(k).iter().zip(&l.valid).enumerate() {
                if ok {
                    let (x, y) = g.position(i as u32, k);
                    pts.push(([x, y], v));
                }
            }
        }
        if let Some(l) = current {
            for (i, (&v, &ok)) in l.train.iter().zip(&l.valid).enumerate() {
                if ok {
                    let (x, y) = g.position(i as u32, l.index);
                    pts.push(([x, y], v));
                }
            }
        }
        let skip = pts.len().saturating_sub(cap);
        let x = Mat::from_fn(pts.len() - skip, 2, |i, j| pts[skip + i].0[j]);
        (x, pts[skip..].iter().map(|p| p.1).collect())
    }

    /// Conditions the pixel model afresh on [`Self::window_points`] (after a rescan).
    fn rebuild_window(&mut self) -> Result<(), SessionError> {
        let Some(cap) = self.pixels.inc.as_ref().map(PixelModel::capacity) else {
            return Ok(());
        };
        let (x, y) = self.window_points(cap);
        let inc = self.pixels.inc.as_mut().expect("checked");
        self.pixels.epoch += 1;
        self.pixels.pushed = 0;
        inc.reset_window(x.as_ref(), &y)?;
        self.pixels.tracked = None;
        Ok(())
    }

    /// After a fit moved the hyperparameters: a copy of the pixel window to condition afresh
    /// at them off the lock ([`PixelRebuild::run`]), so that no chunk pays for it. `None` if the
    /// pixel path is not in use or already at them. Chunks meanwhile use the model they have.
    pub fn pixel_rebuild_job(&mut self) -> Option<PixelRebuild> {
        let inc = self.pixels.inc.as_ref()?;
        let hyp = self.hyp.clone()?;
        if self.pixels.inc_hyp.as_ref() == Some(&hyp) {
            return None;
        }
        let z = self.inducing_of(&hyp).ok()?;
        let (x, y) = inc.window();
        self.pixels.rebuild_pending = true;
        Some(PixelRebuild {
            hyp,
            epoch: self.pixels.epoch,
            pushed: self.pixels.pushed,
            tracked: self.pixels.tracked,
            inc: Err(SessionError::NoModel),
            input: Some(RebuildInput {
                method: self.spec.method,
                z,
                x,
                y,
                tracked_xs: inc.tracked_inputs().map(|t| t.to_owned()),
                cap: inc.capacity(),
            }),
        })
    }

    /// Swaps in a rebuilt pixel model: the points pushed since its copy are replayed on it
    /// (O(m^2) each). Discarded (`false`) if the session moved on meanwhile (other
    /// hyperparameters, a replaced window, a refactor the line path did); a later chunk or line
    /// then refactors as before.
    pub fn install_pixel_rebuild(&mut self, rebuilt: PixelRebuild) -> bool {
        let current = self.pixels.inc.as_ref();
        let fits = self.hyp.as_ref() == Some(&rebuilt.hyp)
            && self.pixels.inc_hyp.as_ref() != Some(&rebuilt.hyp)
            && self.pixels.epoch == rebuilt.epoch
            && current.is_some_and(|c| {
                (self.pixels.pushed - rebuilt.pushed) as usize <= c.len().min(c.capacity())
            });
        let Some(mut inc) = rebuilt.inc.ok().filter(|_| fits) else {
            self.pixels.rebuild_pending = false;
            return false;
        };
        let old = self.pixels.inc.as_ref().expect("checked");
        let (x, y) = old.window();
        let replay = (self.pixels.pushed - rebuilt.pushed) as usize;
        for i in y.len() - replay..y.len() {
            if inc.push(&[x[(i, 0)], x[(i, 1)]], y[i]).is_err() {
                self.pixels.rebuild_pending = false;
                return false;
            }
        }
        if self.pixels.tracked != rebuilt.tracked {
            inc.untrack();
        }
        inc.carry_counts(old);
        self.pixels.inc = Some(inc);
        if self.pixels.tracked != rebuilt.tracked {
            self.pixels.tracked = None;
        }
        self.pixels.inc_hyp = Some(rebuilt.hyp);
        self.pixels.rebuild_pending = false;
        true
    }

    /// Tracks line `index` and the next one (the pixel path's test set while `index` is
    /// scanned): O(m^2 ns), done by the line path when the line before ends.
    fn track_line(&mut self, index: u32) -> Result<(), SessionError> {
        let g = self.spec.grid;
        let n = g.pixels_per_line as usize;
        let inc = self.pixels.inc.as_mut().ok_or(SessionError::NoModel)?;
        let rows = if index + 1 < g.lines { 2 * n } else { n };
        let xs = Mat::from_fn(rows, 2, |r, j| {
            let (x, y) = g.position((r % n) as u32, index + (r / n) as u32);
            if j == 0 { x } else { y }
        });
        inc.track(xs.as_ref())?;
        self.pixels.tracked = Some(index);
        Ok(())
    }

    /// The rest of line `index` from pixel `from` and the next line, from the tracked set.
    ///
    /// Both pass the guard: the rest of this line is held against the line measured before it
    /// (the newest stored one for the scan's first line), the next line against `so_far`, the
    /// pixels of this line measured so far (invalid ones filled), followed by that line.
    fn pixel_prediction(
        &mut self,
        index: u32,
        from: u32,
        so_far: Option<Vec<f64>>,
    ) -> Result<PixelPrediction, SessionError> {
        let g = self.spec.grid;
        let n = g.pixels_per_line as usize;
        let next = (index + 1 < g.lines).then_some(index + 1);
        let tracked = self.pixels.inc.as_ref().and_then(|i| i.tracked_inputs());
        if self.pixels.tracked != Some(index) || tracked.is_none() {
            self.track_line(index)?;
        }
        let inc = self.pixels.inc.as_mut().ok_or(SessionError::NoModel)?;
        let cur = inc.predict_tracked(from as usize..n)?;
        let nxt = match next {
            Some(_) => Some(inc.predict_tracked(n..2 * n)?),
            None => None,
        };
        let points_used = inc.len() as u32;
        let (mut current_mean, mut current_variance) = (cur.mean, cur.var);
        let (mut next_mean, mut next_variance) = nxt.map(|p| (p.mean, p.var)).unwrap_or_default();
        // The guard, as on the line path: the line measured last (before the one in progress)
        // is the reference of the rest of this line; for the next line the pixels of this one
        // measured so far come first.
        let reference = index
            .checked_sub(1)
            .and_then(|k| self.measured_reference(k))
            .or_else(|| self.measured_reference(u32::MAX))
            .ok_or(SessionError::NoValidPixel)?;
        let fallback = self.selector.baseline_mse();
        let current_guard = self.guard.apply(
            ServedPath::Pixel,
            &mut current_mean,
            &mut current_variance,
            &reference[from as usize..],
            fallback,
        );
        let next_guard = match next {
            Some(_) => {
                let mut next_ref = reference.clone();
                if let Some(done) = so_far.filter(|d| d.len() <= next_ref.len()) {
                    next_ref[..done.len()].copy_from_slice(&done);
                }
                self.guard.apply(
                    ServedPath::Pixel,
                    &mut next_mean,
                    &mut next_variance,
                    &next_ref,
                    fallback,
                )
            }
            None => None,
        };
        Ok(PixelPrediction {
            line_index: index,
            first_pixel: from,
            current_mean,
            current_variance,
            next_line: next,
            next_mean,
            next_variance,
            noise_variance: cur.noise_var,
            model_version: self.model_version,
            points_used,
            current_guard,
            next_guard,
        })
    }
}

/// A pixel model of `method` at `hyp` (and FITC's `z`) with a window of `cap`, conditioned on
/// `(x, y)`.
fn conditioned(
    method: Method,
    hyp: &Hyperparameters,
    z: Option<faer::MatRef<'_, f64>>,
    cap: usize,
    x: faer::MatRef<'_, f64>,
    y: &[f64],
) -> Result<PixelModel, SessionError> {
    let mut inc = PixelModel::new(method, hyp, z, cap)?;
    inc.reset_window(x, y)?;
    Ok(inc)
}
