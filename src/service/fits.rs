//! The fit scheduling behind a session's stream.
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

use super::Service;
use super::deadline::{Plan, plan};
use super::pool::Taken;
use super::slot::{Slot, SlotState};
use crate::session::{FitJob, FitOutcome, FitResult, FitStatus};

impl Service {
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
        if self.submit_fit(slot, &mut st) {
            st.fit_running = true;
            self.inner.metrics.pending_fits.increment(1.0);
        }
    }

    fn submit_fit(&self, slot: &Arc<Slot>, st: &mut SlotState) -> bool {
        let Some(job) = st.session.fit_job() else {
            return false;
        };
        let svc = self.clone();
        let slot = slot.clone();
        let deadline = job.budget.deadline;
        let margin = st.session.spec().transport_margin;
        st.fit_seq += 1;
        let seq = st.fit_seq;
        let ok = self.inner.pool.submit(deadline, move |taken| {
            let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                svc.run_fit(&slot, job, deadline, margin, taken);
            }));
            if let Err(payload) = run {
                svc.fit_panicked(&slot, seq, panic_message(payload.as_ref()));
            }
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
        job.par = taken.par;
        let t0 = Instant::now();
        let result = (self.inner.fit)(&job);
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
            slot.publish_fit(&st);
        }
        self.fit_done(slot, &mut st);
    }

    /// A fit panicked (a bug, never a client's doing): the session keeps the model it had (its
    /// provisional one), says so in its `last_fit`, and fits again (the pending fit now, else
    /// on its next line). Only if fit `seq` is still the session's own: a panic after the fit
    /// ended, in its store write or pixel rebuild, leaves the fit that followed it alone.
    fn fit_panicked(&self, slot: &Arc<Slot>, seq: u64, why: String) {
        self.inner.metrics.fit_panics.increment(1);
        tracing::error!(session = %slot.id(), "fit panicked: {why}; the session keeps its model and fits again on its next line");
        let mut st = slot.lock();
        if st.closed || !st.fit_running || st.fit_seq != seq {
            return;
        }
        st.held_refined = None;
        st.session.fit_panicked(&why);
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
        if let (Some(learned), Some(lag)) =
            (st.session.last_fit().esc_tau_s, st.session.spec().esc_lag)
        {
            m.esc_tau_ratio.record(learned / lag.tau_s);
        }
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
        if let FitOutcome::Fitted(_) = &outcome {
            slot.publish_fit(&st);
        }
        if !self.fit_done(slot, &mut st)
            && let FitOutcome::Fitted(Some(pred)) = outcome
        {
            if job.data_version > st.delivered_version {
                // Its line's own event is still on its way: this follows it.
                st.held_refined = Some((job.data_version, pred, deadline));
            } else {
                self.send_refined(slot, &mut st, pred, deadline);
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

/// The text of a panic's payload (`panic!` gives a `&str` or a `String`).
fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic without a message".into())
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
