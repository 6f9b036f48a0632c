//! A session's live feed: the small events a browser watching the scan draws from, fanned out
//! without ever making the session wait.
//!
//! - [`Feed::publish`] is synchronous and O(1) in the number of watchers: one `Arc` pushed into a
//!   `tokio::sync::broadcast` ring of [`FRAMES_PER_SESSION`] frames shared by all of them. A
//!   watcher that falls behind by more than the ring loses its oldest frames (it sees
//!   `Lagged` and resynchronises from a [`Snapshot`]); the sender never waits for it. Memory per
//!   session is the ring plus the history, whatever the number of watchers.
//! - Each frame is serialised to JSON once, by the first watcher that sends it, not by the
//!   session's thread.
//! - The history keeps what a page needs after a reload and nothing more: per line the
//!   measured values, the prediction that was served for it last and its fit; the pixels of the
//!   line in progress. All bounded by the grid.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, OnceLock};

use serde::Serialize;
use tokio::sync::broadcast;

use crate::session::guard::GuardReason;
use crate::session::{
    FitSummary, LinePrediction, PixelPrediction, PredictionKind, Predictor, ScanLine,
};

/// Frames a watcher may fall behind before it drops the oldest.
pub const FRAMES_PER_SESSION: usize = 256;

/// Watchers one session serves at once; one more is refused (its memory is the server's).
pub const MAX_WATCHERS: usize = 64;

/// A measured line, with how well the feedforward it was scanned with matched it.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct LineEvent {
    /// Line index.
    pub index: u32,
    /// Measured values, V; `null` where the pixel was flagged invalid.
    pub measured: Vec<f64>,
    /// The line's fit budget (its backward-scan time), seconds.
    pub budget_seconds: f64,
    /// Which predictor's mean was served last for this line (`null` if none was).
    pub predictor: Option<&'static str>,
    /// "refined", "provisional" or "client" (the feedforward the client reported); `null` if
    /// none is known.
    pub fed: Option<&'static str>,
    /// RMS of measured minus fed-forward over the valid pixels, V.
    pub ff_rms_error: Option<f64>,
}

/// A prediction of a line as served.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct PredictionEvent {
    /// The line predicted.
    pub target_line: u32,
    /// The line whose arrival or fit produced it.
    pub source_line: u32,
    /// "provisional" or "refined".
    pub kind: &'static str,
    /// Mean per pixel, V.
    pub mean: Vec<f64>,
    /// Latent standard deviation per pixel, V.
    pub std: Vec<f64>,
    /// sigma_n, V.
    pub noise_std: f64,
    /// Which predictor made the mean.
    pub predictor: &'static str,
    /// The model that made it.
    pub model_version: u64,
    /// Training points of that model.
    pub points_used: u32,
    /// Why the served-value guard replaced it with the measured line, `null` if it passed.
    pub guard: Option<&'static str>,
    /// What the feedforward policy chose by: each predictor's recent RMS one-line-ahead error,
    /// V.
    pub predictor_errors: Vec<(&'static str, f64)>,
}

/// How a line's hyperparameter fit ended.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct FitEvent {
    /// The newest line when the fit ended (the line whose deadline it ran against).
    pub line: u32,
    /// complete, cut, shared, skipped, late (or none).
    pub status: &'static str,
    /// Why it was cut, shared, skipped or late.
    pub reason: String,
    /// CG evaluations.
    pub evaluations: u32,
    /// Seconds the fit ran.
    pub fit_seconds: f64,
    /// The line's budget, seconds.
    pub budget_seconds: f64,
    /// Hyperparameters after it, physical units.
    pub hyperparameters: Vec<(String, f64)>,
    /// NLML, `null` if not finite.
    pub nlml: Option<f64>,
}

/// A pixel chunk of the line in progress with the pixel path's prediction of the rest.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct PixelsEvent {
    /// The line in progress.
    pub line_index: u32,
    /// First pixel of `values`.
    pub first_pixel: u32,
    /// Measured values of the chunk, V (`null` = invalid).
    pub values: Vec<f64>,
    /// First pixel `mean` covers.
    pub predicted_from: u32,
    /// Mean of the rest of the line, V.
    pub mean: Vec<f64>,
    /// Its latent standard deviation, V.
    pub std: Vec<f64>,
    /// sigma_n, V.
    pub noise_std: f64,
    /// Why the served-value guard replaced the rest of the line, `null` if it passed.
    pub guard: Option<&'static str>,
}

/// One event of the feed.
#[derive(Debug, Clone, Serialize, PartialEq)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum LiveEvent {
    /// A line was taken.
    Line(LineEvent),
    /// A prediction was served.
    Prediction(PredictionEvent),
    /// A fit ended (or was skipped, or its prediction withheld).
    Fit(FitEvent),
    /// A pixel chunk was answered.
    Pixels(PixelsEvent),
    /// The session was closed or evicted: nothing more comes.
    Closed,
}

/// An event with its place in the feed.
#[derive(Debug)]
pub struct Frame {
    /// Increases by one per event of the session's feed.
    pub seq: u64,
    /// The event.
    pub event: LiveEvent,
    json: OnceLock<String>,
}

#[derive(Serialize)]
struct Sequenced<'a> {
    seq: u64,
    #[serde(flatten)]
    event: &'a LiveEvent,
}

impl Frame {
    /// The frame as JSON (`{"seq":..,"type":..,...}`), serialised once however many watch.
    pub fn json(&self) -> &str {
        self.json.get_or_init(|| {
            serde_json::to_string(&Sequenced {
                seq: self.seq,
                event: &self.event,
            })
            .unwrap_or_else(|e| format!("{{\"seq\":{},\"error\":\"{e}\"}}", self.seq))
        })
    }
}

/// What a page needs to draw the session as it stands.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Snapshot {
    /// The last frame the snapshot includes; frames up to it are to be skipped.
    pub seq: u64,
    /// Frames dropped for this watcher before the snapshot (0 for the first one).
    pub dropped: u64,
    /// The measured lines, in order.
    pub lines: Vec<LineEvent>,
    /// The prediction served last for each line, in order of target line.
    pub predictions: Vec<PredictionEvent>,
    /// Each line's fit, in order of line.
    pub fits: Vec<FitEvent>,
    /// The line in progress on the pixel path: its pixels so far and the latest prediction.
    pub pixels: Option<PixelsEvent>,
}

#[derive(Debug, Default)]
struct History {
    seq: u64,
    lines: BTreeMap<u32, LineEvent>,
    predictions: BTreeMap<u32, PredictionEvent>,
    fits: BTreeMap<u32, FitEvent>,
    pixels: Option<PixelsEvent>,
    closed: bool,
}

/// One session's feed.
#[derive(Debug)]
pub struct Feed {
    tx: broadcast::Sender<Arc<Frame>>,
    history: Mutex<History>,
}

impl Default for Feed {
    fn default() -> Self {
        Self::with_capacity(FRAMES_PER_SESSION)
    }
}

fn std_of(variance: &[f64]) -> Vec<f64> {
    variance.iter().map(|v| v.max(0.0).sqrt()).collect()
}

fn kind_name(k: PredictionKind) -> &'static str {
    match k {
        PredictionKind::Provisional => "provisional",
        PredictionKind::Refined => "refined",
    }
}

/// Measured values with invalid pixels as NaN (serialised `null`).
fn measured(line: &ScanLine) -> Vec<f64> {
    line.values
        .iter()
        .zip(&line.valid)
        .map(|(&v, &ok)| if ok { v } else { f64::NAN })
        .collect()
}

fn rms_error(measured: &[f64], fed: &[f64]) -> Option<f64> {
    let (mut sum, mut n) = (0.0, 0usize);
    for (m, f) in measured.iter().zip(fed) {
        if m.is_finite() && f.is_finite() {
            sum += (m - f) * (m - f);
            n += 1;
        }
    }
    (n > 0 && measured.len() == fed.len()).then(|| (sum / n as f64).sqrt())
}

impl Feed {
    /// A feed whose watchers may fall `frames` behind.
    pub fn with_capacity(frames: usize) -> Self {
        let (tx, _) = broadcast::channel(frames.max(1));
        Self {
            tx,
            history: Mutex::new(History::default()),
        }
    }

    fn history(&self) -> std::sync::MutexGuard<'_, History> {
        self.history.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Records `event` and hands it to every watcher. Never blocks on a watcher.
    fn publish(&self, h: &mut History, event: LiveEvent) {
        h.seq += 1;
        // Nobody watching: the history is all a later page needs.
        if self.tx.receiver_count() > 0 {
            let _ = self.tx.send(Arc::new(Frame {
                seq: h.seq,
                event,
                json: OnceLock::new(),
            }));
        }
    }

    /// Watchers right now.
    pub fn watchers(&self) -> usize {
        self.tx.receiver_count()
    }

    /// A new watcher, with the snapshot to start from; `None` once the feed is closed or
    /// [`MAX_WATCHERS`] watch already. `lines` are the session's lines (what a restart kept),
    /// read by the caller under the session's lock.
    pub fn watch(
        &self,
        lines: &BTreeMap<u32, ScanLine>,
    ) -> Option<(broadcast::Receiver<Arc<Frame>>, Snapshot)> {
        let h = self.history();
        if h.closed || self.tx.receiver_count() >= MAX_WATCHERS {
            return None;
        }
        // Subscribed under the history's lock: every frame after the snapshot's seq reaches it.
        let rx = self.tx.subscribe();
        Some((rx, self.snapshot_locked(&h, lines, 0)))
    }

    /// The state as it stands, for a watcher that lagged `dropped` frames.
    pub fn snapshot(&self, lines: &BTreeMap<u32, ScanLine>, dropped: u64) -> Snapshot {
        self.snapshot_locked(&self.history(), lines, dropped)
    }

    fn snapshot_locked(
        &self,
        h: &History,
        lines: &BTreeMap<u32, ScanLine>,
        dropped: u64,
    ) -> Snapshot {
        // The session's lines are the truth (they survive a restart; the feed does not).
        let lines = lines
            .iter()
            .map(|(k, l)| {
                h.lines.get(k).cloned().unwrap_or_else(|| LineEvent {
                    index: *k,
                    measured: measured(l),
                    budget_seconds: l.budget.as_secs_f64(),
                    predictor: None,
                    fed: None,
                    ff_rms_error: None,
                })
            })
            .collect();
        Snapshot {
            seq: h.seq,
            dropped,
            lines,
            predictions: h.predictions.values().cloned().collect(),
            fits: h.fits.values().cloned().collect(),
            pixels: h.pixels.clone(),
        }
    }

    /// A line was taken (`line` as stored, with the feedforward the client reported, if any).
    pub fn line(&self, line: &ScanLine) {
        let mut h = self.history();
        let values = measured(line);
        let served = h.predictions.get(&line.index);
        let (fed, error, predictor) = if !line.feedforward.is_empty() {
            (
                Some("client"),
                rms_error(&values, &line.feedforward),
                served.map(|p| p.predictor),
            )
        } else if let Some(p) = served {
            (
                Some(if p.kind == "refined" {
                    "refined"
                } else {
                    "provisional"
                }),
                rms_error(&values, &p.mean),
                Some(p.predictor),
            )
        } else {
            (None, None, None)
        };
        if h.pixels
            .as_ref()
            .is_some_and(|p| p.line_index <= line.index)
        {
            h.pixels = None;
        }
        let event = LineEvent {
            index: line.index,
            measured: values,
            budget_seconds: line.budget.as_secs_f64(),
            predictor,
            fed,
            ff_rms_error: error,
        };
        h.lines.insert(line.index, event.clone());
        self.publish(&mut h, LiveEvent::Line(event));
    }

    /// A prediction was served (`errors`: the predictors' recent RMS errors the policy chose
    /// by).
    pub fn prediction(&self, p: &LinePrediction, errors: &[(Predictor, f64)]) {
        let event = PredictionEvent {
            target_line: p.target_line,
            source_line: p.source_line,
            kind: kind_name(p.kind),
            mean: p.mean.clone(),
            std: std_of(&p.variance),
            noise_std: p.noise_variance.max(0.0).sqrt(),
            predictor: p.predictor.name(),
            model_version: p.model_version,
            points_used: p.points_used,
            guard: p.guard.map(GuardReason::name),
            predictor_errors: errors.iter().map(|(p, e)| (p.name(), *e)).collect(),
        };
        let mut h = self.history();
        h.predictions.insert(p.target_line, event.clone());
        self.publish(&mut h, LiveEvent::Prediction(event));
    }

    /// The fit of line `line` (budget `budget_seconds`) ended as `fit` says.
    pub fn fit(&self, line: u32, budget_seconds: f64, fit: &FitSummary) {
        let event = FitEvent {
            line,
            status: fit.status.name(),
            reason: fit.reason.clone(),
            evaluations: fit.evaluations,
            fit_seconds: fit.fit_seconds,
            budget_seconds,
            hyperparameters: fit.hyperparameters.clone(),
            nlml: fit.finite_nlml(),
        };
        let mut h = self.history();
        h.fits.insert(line, event.clone());
        self.publish(&mut h, LiveEvent::Fit(event));
    }

    /// A pixel chunk (`first_pixel`, `values`) of line `line_index` was taken, and answered with
    /// `p` unless the client asked for no prediction or there was no model yet.
    pub fn pixels(
        &self,
        line_index: u32,
        first_pixel: u32,
        values: &[f64],
        valid: &[bool],
        p: Option<&PixelPrediction>,
    ) {
        let values: Vec<f64> = values
            .iter()
            .enumerate()
            .map(|(i, &v)| {
                if valid.get(i).copied().unwrap_or(true) {
                    v
                } else {
                    f64::NAN
                }
            })
            .collect();
        let event = PixelsEvent {
            line_index,
            first_pixel,
            values,
            predicted_from: p.map_or(first_pixel, |p| p.first_pixel),
            mean: p.map_or_else(Vec::new, |p| p.current_mean.clone()),
            std: p.map_or_else(Vec::new, |p| std_of(&p.current_variance)),
            noise_std: p.map_or(0.0, |p| p.noise_variance.max(0.0).sqrt()),
            guard: p.and_then(|p| p.current_guard).map(GuardReason::name),
        };
        let mut h = self.history();
        // The history's copy is the whole line so far, with the latest prediction.
        let kept = match h.pixels.take() {
            Some(mut so_far) if so_far.line_index == event.line_index => {
                let end =
                    (event.first_pixel as usize + event.values.len()).max(so_far.values.len());
                so_far.values.resize(end, f64::NAN);
                so_far.values[event.first_pixel as usize..][..event.values.len()]
                    .copy_from_slice(&event.values);
                if !event.mean.is_empty() {
                    so_far.predicted_from = event.predicted_from;
                    so_far.mean.clone_from(&event.mean);
                    so_far.std.clone_from(&event.std);
                    so_far.noise_std = event.noise_std;
                    so_far.guard = event.guard;
                }
                so_far
            }
            _ => {
                let mut line = event.clone();
                line.values = vec![f64::NAN; event.first_pixel as usize];
                line.values.extend_from_slice(&event.values);
                line.first_pixel = 0;
                line
            }
        };
        h.pixels = Some(kept);
        self.publish(&mut h, LiveEvent::Pixels(event));
    }

    /// The session is gone: watchers get [`LiveEvent::Closed`], new ones are refused.
    pub fn close(&self) {
        let mut h = self.history();
        if !h.closed {
            h.closed = true;
            self.publish(&mut h, LiveEvent::Closed);
        }
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    fn line(index: u32, v: f64) -> ScanLine {
        ScanLine {
            index,
            values: vec![v; 4],
            valid: vec![true, true, false, true],
            budget: Duration::from_millis(250),
            feedforward: Vec::new(),
            pixel_dwell_s: None,
        }
    }

    #[test]
    fn a_stalled_watcher_loses_the_oldest_frames_and_the_ring_stays_bounded() {
        let feed = Feed::with_capacity(8);
        let (mut rx, snap) = feed.watch(&BTreeMap::new()).unwrap();
        assert_eq!(snap.seq, 0);
        let mut session = BTreeMap::new();
        for k in 0..100 {
            let l = line(k, f64::from(k));
            feed.line(&l);
            session.insert(k, l);
        }
        // The ring kept the newest 8 frames; the watcher is told it lost the 92 before them.
        match rx.try_recv() {
            Err(broadcast::error::TryRecvError::Lagged(n)) => assert_eq!(n, 92),
            other => panic!("expected a lag, got {other:?}"),
        }
        let kept: Vec<u64> = std::iter::from_fn(|| rx.try_recv().ok().map(|f| f.seq)).collect();
        assert_eq!(kept, (93..=100).collect::<Vec<_>>());
        // A snapshot after the lag has every line, invalid pixels as null.
        let snap = feed.snapshot(&session, 92);
        assert_eq!((snap.lines.len(), snap.seq, snap.dropped), (100, 100, 92));
        let json = serde_json::to_string(&snap.lines[3]).unwrap();
        assert!(json.contains("\"measured\":[3.0,3.0,null,3.0]"), "{json}");
    }

    #[test]
    fn a_line_is_scored_against_the_prediction_served_for_it() {
        let feed = Feed::default();
        let p = LinePrediction {
            target_line: 1,
            source_line: 0,
            kind: PredictionKind::Refined,
            mean: vec![0.5; 4],
            variance: vec![0.04; 4],
            noise_variance: 0.01,
            model_version: 2,
            points_used: 4,
            fit: FitSummary::default(),
            predictor: Predictor::Gp,
            guard: None,
            dwell: None,
            prior: None,
        };
        feed.prediction(&p, &[(Predictor::Gp, 0.01)]);
        feed.line(&line(1, 0.6));
        let snap = feed.snapshot(&BTreeMap::from([(1, line(1, 0.6))]), 0);
        let l = &snap.lines[0];
        assert_eq!((l.fed, l.predictor), (Some("refined"), Some("gp")));
        assert!((l.ff_rms_error.unwrap() - 0.1).abs() < 1e-12);
        assert!((snap.predictions[0].std[0] - 0.2).abs() < 1e-12);
        assert!((snap.predictions[0].noise_std - 0.1).abs() < 1e-12);
    }

    #[test]
    fn the_line_in_progress_accumulates_and_a_closed_feed_refuses_watchers() {
        let feed = Feed::default();
        let p = PixelPrediction {
            line_index: 2,
            first_pixel: 2,
            current_mean: vec![1.0, 1.0],
            current_variance: vec![0.0, 0.0],
            next_line: Some(3),
            next_mean: vec![],
            next_variance: vec![],
            noise_variance: 0.0,
            model_version: 1,
            points_used: 3,
            current_guard: None,
            next_guard: None,
            predictor: Predictor::Gp,
        };
        feed.pixels(2, 0, &[0.1, 0.2], &[], Some(&p));
        let p2 = PixelPrediction {
            first_pixel: 3,
            current_mean: vec![1.5],
            current_variance: vec![0.25],
            ..p
        };
        feed.pixels(2, 2, &[0.3], &[false], Some(&p2));
        let px = feed.snapshot(&BTreeMap::new(), 0).pixels.unwrap();
        assert_eq!(px.values.len(), 3);
        assert!(px.values[2].is_nan() && px.values[1] == 0.2);
        assert_eq!((px.predicted_from, px.std[0]), (3, 0.5));
        // The completed line replaces the line in progress.
        feed.line(&line(2, 0.0));
        assert!(feed.snapshot(&BTreeMap::new(), 0).pixels.is_none());
        let (mut rx, _) = feed.watch(&BTreeMap::new()).unwrap();
        feed.close();
        assert_eq!(rx.try_recv().unwrap().event, LiveEvent::Closed);
        assert!(feed.watch(&BTreeMap::new()).is_none());
    }
}
