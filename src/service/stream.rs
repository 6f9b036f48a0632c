//! A session's stream of events, and the fit scheduling it drives.
//!
//! A transport opens a stream with [`Service::attach`] (the latest stream wins), hands each line
//! to [`Service::stream_line`] and forwards the [`StreamEvent`]s from its channel in order; the
//! gRPC adapter turns them into `ScanResponse`s. The service decides when a fit runs.
//!
//! Ordering guarantees, per stream (the channel is FIFO, so "sent before" is "received before"):
//! - Each line gets exactly one event (provisional prediction, last-line acknowledgement or line
//!   error), in the order the lines were handed in: `stream_line` is awaited line by line, and it
//!   waits for room in the channel (backpressure on the client's own stream).
//! - A refined prediction never overtakes its provisional one: a line schedules its fit only
//!   after its own event is in the channel; a fit whose data moved on meanwhile (a newer line
//!   arrived) sends nothing (it is stale; only its warm start is kept); and a coalesced follow-up
//!   fit, whose job is made from the newest data when the previous fit ends, may finish while the
//!   newest line's event still waits for room: its refined prediction is then held and sent
//!   right after that event (`Service::delivered`).
//! - A refined prediction is dropped, never waited for, when the channel is full: a fit worker
//!   never blocks on a slow client, and the provisional prediction stands.
//!
//! Fits: at most one per session runs or is queued; a line that arrives meanwhile only sets a
//! pending marker, and when the fit ends the next one starts on the newest data (coalescing: no
//! queue of stale fits). Fits run on the [`super::pool::FitPool`], earliest deadline first,
//! warm-started from the session's last solution, for the newest line's deadline (its arrival +
//! its budget): when a worker takes the fit, [`super::deadline::plan`] gives the optimiser the
//! time that leaves the measured conditioning, prediction and the session's transport margin
//! before the deadline (a fair share of it when other fits wait), or skips the fit when that
//! buys no evaluation. A refined prediction ready after its deadline is withheld, never sent
//! late. Each decision is in the prediction's and the view's `FitSummary` (status, reason).

use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::mpsc;

use super::deadline::{Plan, on_time, plan};
use super::pool::Taken;
use super::slot::{Slot, SlotState};
use super::{Service, ServiceError, closed};
use crate::session::{
    FitJob, FitOutcome, FitResult, FitStatus, LineInput, LineOutcome, LinePrediction,
    PixelPrediction, PixelsInput, ServedPath, Session, SessionError,
};

/// What a session's stream carries, in order.
#[derive(Debug, Clone, PartialEq)]
pub enum StreamEvent {
    /// The stream is bound to the session.
    Opened(Opened),
    /// A line's provisional prediction of the next line.
    Provisional(LinePrediction),
    /// A fit's refined prediction of the next line.
    Refined(LinePrediction),
    /// A pixel chunk's prediction of the rest of its line and the next line.
    Pixels(PixelPrediction),
    /// The grid's last line is stored: there is no next line to predict.
    LastLine {
        /// The line.
        line_index: u32,
        /// Distinct lines held.
        lines_received: u32,
        /// The model version after the line.
        model_version: u64,
    },
    /// A line was refused or gave no prediction; the stream carries on.
    LineError {
        /// The line (0 when the request named none).
        line_index: u32,
        /// Why.
        error: ServiceError,
    },
    /// The stream ends with this error.
    End(ServiceError),
}

/// Where a session's stream events go.
pub type Subscriber = mpsc::Sender<StreamEvent>;

/// What `open` on a stream reports back.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Opened {
    /// The session id.
    pub session_id: String,
    /// Lines the session holds.
    pub lines_received: u32,
    /// Highest line index received, -1 if none.
    pub last_line_index: i32,
}

impl Service {
    /// Binds a stream to a session: refined predictions go to `tx` from now on.
    pub fn attach(&self, slot: &Slot, tx: Subscriber) -> Result<Opened, ServiceError> {
        let mut st = slot.lock();
        if st.closed {
            return Err(self.count(closed(slot.id())));
        }
        st.subscriber = Some(tx);
        // The lines so far had their events on earlier streams (or none, after a restart).
        st.delivered_version = st.session.data_version();
        Ok(Opened {
            session_id: slot.id().to_string(),
            lines_received: st.session.lines().len() as u32,
            last_line_index: st
                .session
                .lines()
                .keys()
                .next_back()
                .map_or(-1, |&k| k as i32),
        })
    }

    /// Unbinds `tx` if it is still the session's stream.
    pub fn detach(&self, slot: &Slot, tx: &Subscriber) {
        let mut st = slot.lock();
        if st.subscriber.as_ref().is_some_and(|s| s.same_channel(tx)) {
            st.subscriber = None;
        }
    }

    /// Whether the session's next line will most likely be cheap to take: its last one reused
    /// the previous factorisation (a full window sliding at unchanged hyperparameters). A guess:
    /// a lost pixel or a refit in between makes the next one a full conditioning after all.
    fn expects_cheap_line(&self, slot: &Slot) -> bool {
        let st = slot.lock();
        // A FITC session on the pixel path refactors its pixel model on every line (the inducing
        // inputs slid): O(n m^2), not cheap. SSGPR's and SoD's pixel models do not, but they
        // are counted the same: a guess that errs towards the expensive side only.
        st.session.last_conditioning_reused() == Some(true) && !st.session.pixel_path_in_use()
    }

    /// Handles one line of a stream: [`Self::receive_line`], its event to `tx` (waiting for
    /// room), then the fit it calls for. Returns `false` when the stream should end (the session
    /// is gone or the stream closed).
    pub async fn stream_line(
        &self,
        slot: &Arc<Slot>,
        line: LineInput,
        arrived: Instant,
        tx: &Subscriber,
    ) -> bool {
        let index = line.index;
        // A line the session will most likely condition on by reusing its factorisation (under
        // a millisecond at R2 size) runs here: the hop to a blocking thread and back would cost
        // a third as much again. Anything that may need a full conditioning (O(n m^2), ~10 ms at
        // R2) goes to the blocking pool, off the runtime's threads.
        let outcome = if self.expects_cheap_line(slot) {
            self.receive_line(slot, line, arrived)
        } else {
            let svc = self.clone();
            let s = slot.clone();
            match tokio::task::spawn_blocking(move || svc.receive_line(&s, line, arrived)).await {
                Ok(o) => o,
                Err(e) => Err(ServiceError::Internal(format!("worker failed: {e}"))),
            }
        };
        let event = match outcome {
            Ok(LineOutcome::Predicted(p)) => StreamEvent::Provisional(p),
            Ok(LineOutcome::EndOfGrid {
                lines_received,
                model_version,
            }) => StreamEvent::LastLine {
                line_index: index,
                lines_received,
                model_version,
            },
            Ok(LineOutcome::NoData(why)) => StreamEvent::LineError {
                line_index: index,
                error: ServiceError::FailedPrecondition(why),
            },
            Ok(LineOutcome::NoModel(why)) => StreamEvent::LineError {
                line_index: index,
                error: ServiceError::Internal(why),
            },
            Err(e @ ServiceError::NotFound(_)) => {
                let _ = tx.send(StreamEvent::End(e)).await;
                return false;
            }
            Err(error) => StreamEvent::LineError {
                line_index: index,
                error,
            },
        };
        let predicted = match &event {
            StreamEvent::Provisional(p) => Some((p.predictor, p.guard)),
            _ => None,
        };
        if tx.send(event).await.is_err() {
            return false;
        }
        self.delivered(slot);
        if let Some((predictor, guard)) = predicted {
            let m = self.metrics();
            m.provisional.increment(1);
            m.predictor(predictor);
            if let Some(why) = guard {
                m.guard(ServedPath::Line, why);
            }
            m.provisional_latency
                .record(arrived.elapsed().as_secs_f64());
            // Only now: the refined prediction must not overtake the provisional one.
            self.schedule_fit(slot);
        }
        true
    }

    /// Handles one pixel chunk of a stream: the session's pixel path answers at once (the chunk
    /// never waits for a fit: O(m^2) per pixel, run here on the runtime thread), then a chunk that
    /// completed its line goes on as a `line` ([`Self::stream_line`]). A bad chunk is a
    /// `LineError` and the stream carries on. Returns `false` when the stream should end.
    pub async fn stream_pixels(
        &self,
        slot: &Arc<Slot>,
        chunk: PixelsInput,
        arrived: Instant,
        tx: &Subscriber,
    ) -> bool {
        let index = chunk.line_index;
        self.metrics().pixel_chunks.increment(1);
        let outcome = {
            slot.touch();
            let mut st = slot.lock();
            if st.closed {
                Err(self.count(closed(slot.id())))
            } else {
                st.session
                    .accept_pixels(chunk, arrived, &self.inner.cfg.defaults)
                    .map_err(|e| self.count(e.into()))
            }
        };
        let outcome = match outcome {
            Ok(o) => o,
            Err(e @ ServiceError::NotFound(_)) => {
                let _ = tx.send(StreamEvent::End(e)).await;
                return false;
            }
            Err(error) => {
                let event = StreamEvent::LineError {
                    line_index: index,
                    error,
                };
                return tx.send(event).await.is_ok();
            }
        };
        let predicted = matches!(outcome.prediction, Some(Ok(_)));
        let event = match outcome.prediction {
            None => None,
            Some(Ok(p)) => {
                for why in [p.current_guard, p.next_guard].into_iter().flatten() {
                    self.metrics().guard(ServedPath::Pixel, why);
                }
                Some(StreamEvent::Pixels(p))
            }
            Some(Err(e)) => {
                let error = match e {
                    // Stored, but nothing to predict with yet.
                    SessionError::NoModel => ServiceError::FailedPrecondition(
                        "pixels stored; no model yet: the session predicts from its first \
                         completed line on"
                            .into(),
                    ),
                    other => other.into(),
                };
                Some(StreamEvent::LineError {
                    line_index: index,
                    error: self.count(error),
                })
            }
        };
        if let Some(event) = event
            && tx.send(event).await.is_err()
        {
            return false;
        }
        if predicted {
            self.metrics()
                .pixel_latency
                .record(arrived.elapsed().as_secs_f64());
        }
        match outcome.completed {
            Some(line) => self.stream_line(slot, line, arrived, tx).await,
            None => true,
        }
    }

    /// Validates a line, commits it to the store, conditions the model on it and predicts the
    /// next line. Blocking (the GP runs here): call from a blocking thread. Schedules no fit
    /// (that is [`Self::stream_line`]'s, after the provisional prediction is sent).
    pub fn receive_line(
        &self,
        slot: &Slot,
        line: LineInput,
        arrived: Instant,
    ) -> Result<LineOutcome, ServiceError> {
        slot.touch();
        let mut st = slot.lock();
        if st.closed {
            return Err(self.count(closed(slot.id())));
        }
        let line = st
            .session
            .validate_line(line, &self.inner.cfg.defaults)
            .map_err(|e| self.count(e.into()))?;
        self.inner
            .store
            .commit_line(slot.id(), &line)
            .map_err(|e| self.count(e.into()))?;
        self.inner.metrics.lines.increment(1);
        let shape = |s: &Session| {
            s.hyperparameters()
                .map(|h| h.points.as_ref().map(|p| p.nrows()))
        };
        let before = shape(&st.session);
        let t0 = Instant::now();
        let out = st.session.accept_line(line, arrived);
        let took = t0.elapsed();
        if let Some(reused) = st.session.last_conditioning_reused() {
            self.inner.metrics.conditioning(reused);
            if !reused {
                // A fresh conditioning costs what a fit's final one does: the first fit's
                // estimate.
                st.costs.conditioning.observe(took);
            }
        }
        // The first model, or a re-placed point set: save it, so a restart conditions on exactly
        // these hyperparameters (plain slides are replayed from the anchor).
        if shape(&st.session).is_some() && shape(&st.session) != before {
            self.save_model(slot, &st.session);
        }
        match &out {
            LineOutcome::NoModel(why) => {
                self.inner.metrics.error("model_failed");
                tracing::warn!(session = %slot.id(), "no model: {why}");
            }
            LineOutcome::NoData(why) => {
                self.inner.metrics.error("no_data");
                tracing::info!(session = %slot.id(), "no model yet: {why}");
            }
            _ => {}
        }
        Ok(out)
    }

    /// The newest line's event is on the stream: a refined prediction held back for it follows,
    /// unless a newer line made it stale meanwhile.
    pub(super) fn delivered(&self, slot: &Slot) {
        let mut st = slot.lock();
        st.delivered_version = st.session.data_version();
        if let Some((version, pred, deadline)) = st.held_refined.take()
            && version == st.delivered_version
        {
            self.send_refined(&mut st, pred, deadline);
        }
    }

    /// Sends a refined prediction if it is still in time for its line's `deadline`; a late one
    /// is withheld and counted (the provisional prediction stands, the view says why). Never
    /// blocks a fit worker on a slow client: a full stream drops the refined prediction.
    fn send_refined(
        &self,
        st: &mut SlotState,
        mut pred: LinePrediction,
        deadline: Option<Instant>,
    ) {
        let m = &self.inner.metrics;
        let now = self.inner.clock.now();
        if let Some(d) = deadline
            && !on_time(now, d)
        {
            let why = format!(
                "ready {:.1} ms after the line's deadline: withheld",
                (now - d).as_secs_f64() * 1e3
            );
            st.session.mark_fit(FitStatus::Late, why);
            st.timeliness.late += 1;
            m.refined_outcome("late");
            return;
        }
        let Some(tx) = &st.subscriber else {
            return;
        };
        let (predictor, guard) = (pred.predictor, pred.guard);
        pred.fit.status = st.session.last_fit().status;
        pred.fit.reason.clone_from(&st.session.last_fit().reason);
        match tx.try_send(StreamEvent::Refined(pred)) {
            Ok(()) => {
                m.refined.increment(1);
                m.predictor(predictor);
                if let Some(why) = guard {
                    m.guard(ServedPath::Line, why);
                }
                if let Some(d) = deadline {
                    m.refined_outcome("on_time");
                    m.refined_slack
                        .record(d.saturating_duration_since(now).as_secs_f64());
                    st.timeliness.on_time += 1;
                }
            }
            Err(_) => m.error("refined_dropped"),
        }
    }

    /// Starts a fit of the session's newest data, or marks one pending if a fit is running.
    pub(super) fn schedule_fit(&self, slot: &Arc<Slot>) {
        let mut st = slot.lock();
        if st.closed || !st.session.spec().optimize {
            return;
        }
        if st.fit_running {
            st.fit_pending = true;
            return;
        }
        if self.submit_fit(slot, &st) {
            st.fit_running = true;
            self.inner.metrics.pending_fits.increment(1.0);
        }
    }

    fn submit_fit(&self, slot: &Arc<Slot>, st: &SlotState) -> bool {
        let Some(job) = st.session.fit_job() else {
            return false;
        };
        let svc = self.clone();
        let slot = slot.clone();
        let deadline = job.budget.deadline;
        let margin = st.session.spec().transport_margin;
        let ok = self.inner.pool.submit(deadline, move |taken| {
            svc.run_fit(&slot, job, deadline, margin, taken);
        });
        self.inner
            .metrics
            .fit_queue
            .set(self.inner.pool.queued() as f64);
        ok
    }

    /// A fit worker took the job: plan it against its line's deadline, run it or skip it.
    fn run_fit(
        &self,
        slot: &Arc<Slot>,
        mut job: FitJob,
        deadline: Option<Instant>,
        margin: Duration,
        taken: Taken,
    ) {
        let m = &self.inner.metrics;
        m.fit_queue.set(self.inner.pool.queued() as f64);
        m.fit_queue_wait.record(taken.waited.as_secs_f64());
        let costs = slot.lock().costs;
        let mut shared = None;
        if let Some(d) = deadline {
            let now = self.inner.clock.now();
            match plan(now, d, &costs, margin, taken.behind, taken.threads) {
                Plan::Skip(why) => return self.skip_fit(slot, &job, why),
                Plan::Run { stop_at, shared: s } => {
                    job.budget.deadline = Some(stop_at);
                    shared = s;
                }
            }
        }
        let t0 = Instant::now();
        let result = job.run();
        let tail = costs.tail() + margin;
        let plan = Planned {
            deadline,
            shared,
            reserved: tail,
        };
        self.finish_fit(slot, job, result, t0.elapsed(), plan);
    }

    /// The fit could not buy one evaluation before its deadline: the provisional prediction
    /// stands, and the session's `last_fit` says why.
    fn skip_fit(&self, slot: &Arc<Slot>, job: &FitJob, why: String) {
        let mut st = slot.lock();
        if st.closed {
            return;
        }
        let m = &self.inner.metrics;
        m.fit("skipped", Duration::ZERO);
        if !st.session.is_stale(job) {
            tracing::debug!(session = %slot.id(), "fit skipped: {why}");
            st.session.skip_fit(why);
            st.timeliness.skipped += 1;
            m.refined_outcome("skipped");
        }
        self.fit_done(slot, &mut st);
    }

    /// The session's fit ended: the pending one starts (`true`), or the session has none.
    fn fit_done(&self, slot: &Arc<Slot>, st: &mut SlotState) -> bool {
        if st.fit_pending {
            st.fit_pending = false;
            if self.submit_fit(slot, st) {
                return true;
            }
        }
        st.fit_running = false;
        self.inner.metrics.pending_fits.decrement(1.0);
        false
    }

    fn finish_fit(
        &self,
        slot: &Arc<Slot>,
        job: FitJob,
        result: FitResult,
        took: Duration,
        plan: Planned,
    ) {
        let Planned {
            deadline,
            shared,
            reserved,
        } = plan;
        let mut st = slot.lock();
        if st.closed {
            return;
        }
        let m = &self.inner.metrics;
        if let Ok((_, r)) = &result {
            // The reserve must cover a fresh factorisation: a reused one (the optimiser stopped
            // at its last evaluated point) costs a fraction and is not a sample of it.
            if !r.factors_reused {
                st.costs.conditioning.observe(r.conditioning);
            }
            if r.evals > 0 {
                let optimiser = r.elapsed.saturating_sub(r.conditioning);
                st.costs.evaluation.observe(optimiser / r.evals as u32);
            }
            m.fit_evaluations.record(r.evals as f64);
            // What each evaluation gained (`RUST_LOG=sqdm_fit=debug`): the evidence for how
            // much of a line's budget a warm-started fit needs.
            tracing::debug!(
                target: "sqdm_fit",
                session = %slot.id(),
                line = st.session.newest_line(),
                evals = r.evals,
                converged = r.converged,
                deadline_hit = r.deadline_hit,
                capped = job.cap.is_some(),
                optimiser_ms = r.elapsed.saturating_sub(r.conditioning).as_secs_f64() * 1e3,
                conditioning_ms = r.conditioning.as_secs_f64() * 1e3,
                trace = ?r.nlml_trace,
                "fit"
            );
        }
        // A share only cut the fit if its deadline stopped the optimiser.
        let cut = result.as_ref().is_ok_and(|(_, r)| r.deadline_hit);
        let evals = result.as_ref().map_or(0, |(_, r)| r.evals);
        let t0 = Instant::now();
        let outcome = st.session.apply_fit(&job, result);
        if let FitOutcome::Failed(e) = &outcome {
            tracing::warn!(session = %slot.id(), "fit failed: {e}");
        }
        m.fit(outcome.label(), took);
        if let FitOutcome::Fitted(Some(_)) = &outcome {
            st.costs.predict.observe(t0.elapsed());
            if let Some(why) = shared.filter(|_| cut) {
                st.session.mark_fit(FitStatus::Shared, why);
                st.timeliness.shared += 1;
                m.fits_shared.increment(1);
            } else if cut && let Some(d) = deadline {
                // Say why it stopped where it did: an evaluation is the optimiser's granularity.
                let left = d.saturating_duration_since(self.inner.clock.now());
                let ms = |d: Duration| d.as_secs_f64() * 1e3;
                let eval = st.costs.evaluation();
                st.session.mark_fit(
                    FitStatus::Cut,
                    format!(
                        "stopped after {} evaluations, {:.1} ms before the deadline: the next \
                         one (~{:.1} ms) would not have ended before the {:.1} ms reserved for \
                         conditioning, prediction and the transport margin",
                        evals,
                        ms(left),
                        ms(eval),
                        ms(reserved)
                    ),
                );
            }
        }
        let failed = matches!(outcome, FitOutcome::Failed(_));
        if !self.fit_done(slot, &mut st)
            && let FitOutcome::Fitted(Some(pred)) = outcome
        {
            if job.data_version > st.delivered_version {
                // Its line's own event is still on its way: this follows it.
                st.held_refined = Some((job.data_version, pred, deadline));
            } else {
                self.send_refined(&mut st, pred, deadline);
            }
        }
        // After the send: the store's write is not on the deadline's path.
        if !failed {
            self.save_model(slot, &st.session);
        }
        // The pixel model at the new hyperparameters, conditioned here without the lock and
        // swapped in, so no chunk pays for the refactor.
        let rebuild = st.session.pixel_rebuild_job();
        drop(st);
        if let Some(job) = rebuild {
            let built = job.run();
            let mut st = slot.lock();
            if !st.closed {
                let swapped = st.session.install_pixel_rebuild(built);
                self.inner.metrics.pixel_rebuild(swapped);
                tracing::debug!(session = %slot.id(), swapped, "pixel model rebuilt after a fit");
            }
        }
    }
}

/// What a fit worker decided before running a fit.
struct Planned {
    /// The line's deadline.
    deadline: Option<Instant>,
    /// Why the fit got only a share of its window, if it did.
    shared: Option<String>,
    /// Reserved after the optimiser: conditioning, prediction and the transport margin.
    reserved: Duration,
}
