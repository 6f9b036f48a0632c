//! A session's stream of events: binding a stream, taking its lines and chunks in order, and
//! delivering refined predictions behind their lines' events (the fits behind them: `super::fits`).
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

use std::sync::Arc;
use std::time::Instant;

use super::deadline::on_time;
use super::event::{Opened, StreamEvent, Subscriber};
use super::slot::{Slot, SlotState};
use super::{Service, ServiceError, closed};
use crate::session::{
    FitStatus, LineInput, LineOutcome, LinePrediction, PixelsInput, ServedPath, Session,
    SessionError,
};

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
            line_in_progress: st.session.line_in_progress(),
            pixels_per_line: st.session.spec().grid.pixels_per_line,
        })
    }

    /// Whether `tx` is the session's stream: a later `open` supersedes it (the latest wins).
    fn is_current_stream(st: &SlotState, tx: &Subscriber) -> bool {
        st.subscriber.as_ref().is_some_and(|s| s.same_channel(tx))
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
            // The line is stored; the GP could not model the data so far. More lines change
            // that: a matter of the session's state, not a server fault.
            Ok(LineOutcome::NoModel(why)) => StreamEvent::LineError {
                line_index: index,
                error: ServiceError::FailedPrecondition(format!(
                    "line stored; no model: {why}; the session predicts again once a model \
                     builds on its lines"
                )),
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
        let (first, values, valid) = (chunk.first_pixel, chunk.values.clone(), chunk.valid.clone());
        // `Err((e, true))` ends the stream.
        let outcome = {
            slot.touch();
            let mut st = slot.lock();
            if st.closed {
                Err((self.count(closed(slot.id())), true))
            } else if !Self::is_current_stream(&st, tx) {
                // Checked under the lock `attach` takes: once a new stream has reported the
                // pixels held, no chunk of an older one lands behind its back (the resend from
                // `pixels_received` would overlap it). The old stream ends.
                let e = ServiceError::FailedPrecondition(
                    "pixels: a later `open` of this session superseded this stream; send the \
                     chunks on the new stream (from its ScanOpened.pixels_received)"
                        .into(),
                );
                Err((self.count(e), true))
            } else {
                st.session
                    .accept_pixels(chunk, arrived, &self.inner.cfg.defaults)
                    .map_err(|e| (self.count(e.into()), false))
            }
        };
        let outcome = match outcome {
            Ok(o) => o,
            Err((e, true)) => {
                let _ = tx.send(StreamEvent::End(e)).await;
                return false;
            }
            Err((error, false)) => {
                let event = StreamEvent::LineError {
                    line_index: index,
                    error,
                };
                return tx.send(event).await.is_ok();
            }
        };
        let predicted = matches!(outcome.prediction, Some(Ok(_)));
        let answer = outcome.prediction.as_ref().and_then(|p| p.as_ref().ok());
        slot.feed().pixels(index, first, &values, &valid, answer);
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
        let new_line = !st.session.lines().contains_key(&line.index);
        let limits = &self.inner.cfg.defaults.limits;
        st.session
            .check_growth(limits, new_line, st.store_lines)
            .map_err(|e| self.count(e.into()))?;
        let (before, grown) = (
            st.footprint,
            st.session
                .footprint(limits, u64::from(new_line), st.store_lines + 1)
                .total(),
        );
        self.inner.memory.change(before, grown).map_err(|would| {
            self.over_server_budget("the line", would, "; the line is not stored")
        })?;
        if let Err(e) = self.inner.store.commit_line(slot.id(), &line) {
            let _ = self.inner.memory.change(grown, before);
            return Err(self.count(e.into()));
        }
        st.footprint = grown;
        st.store_lines += 1;
        self.inner.metrics.lines.increment(1);
        let shape = |s: &Session| {
            s.hyperparameters()
                .map(|h| h.points.as_ref().map(|p| p.nrows()))
        };
        let before = shape(&st.session);
        let index = line.index;
        let t0 = Instant::now();
        let out = st.session.accept_line(line, arrived);
        let took = t0.elapsed();
        if let Some(l) = st.session.lines().get(&index) {
            slot.feed().line(l);
        }
        if let LineOutcome::Predicted(p) = &out {
            slot.feed()
                .prediction(p, &st.session.predictor_rms_errors());
        }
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
            self.send_refined(slot, &mut st, pred, deadline);
        }
    }

    /// Sends a refined prediction if it is still in time for its line's `deadline`; a late one
    /// is withheld and counted (the provisional prediction stands, the view says why). Never
    /// blocks a fit worker on a slow client: a full stream drops the refined prediction.
    pub(super) fn send_refined(
        &self,
        slot: &Slot,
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
            slot.publish_fit(st);
            return;
        }
        let Some(tx) = &st.subscriber else {
            return;
        };
        let (predictor, guard) = (pred.predictor, pred.guard);
        pred.fit.status = st.session.last_fit().status;
        pred.fit.reason.clone_from(&st.session.last_fit().reason);
        let served = pred.clone();
        match tx.try_send(StreamEvent::Refined(pred)) {
            Ok(()) => {
                slot.feed()
                    .prediction(&served, &st.session.predictor_rms_errors());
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
}
