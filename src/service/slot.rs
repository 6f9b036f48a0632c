//! One live session in the registry: the learner behind its lock, with the service's own marks
//! (closed, fit running or pending, the stream that gets refined predictions). The state is
//! private to the service; views read it through [`Slot::info`] and [`Slot::read`].

use std::sync::{Mutex, MutexGuard};

use subtle::ConstantTimeEq;

use super::deadline::Costs;
use super::event::Subscriber;
use crate::live::feed::{Feed, Frame, Snapshot};
use crate::session::{LinePrediction, Session, SessionInfo, Timeliness};

/// The mutable part of a live session.
#[derive(Debug)]
pub(super) struct SlotState {
    /// The learner.
    pub(super) session: Session,
    /// Closed or evicted: every later use is NOT_FOUND.
    pub(super) closed: bool,
    /// A fit is queued or running.
    pub(super) fit_running: bool,
    /// A line arrived during the fit: fit again when it ends.
    pub(super) fit_pending: bool,
    /// Counts the fits submitted: a fit that panics clears `fit_running` only if no later fit
    /// took its place meanwhile.
    pub(super) fit_seq: u64,
    /// Lines the store holds for the session (every line received, rescans included): part
    /// of its memory budget.
    pub(super) store_lines: u64,
    /// Bytes the session is charged against the server's memory budget (its footprint when
    /// it was created, restored or last stored a line; 0 once closed).
    pub(super) footprint: u64,
    /// The stream that gets refined predictions (the latest `open` wins).
    pub(super) subscriber: Option<Subscriber>,
    /// The session's data version when the newest line's event was put on the stream.
    pub(super) delivered_version: u64,
    /// A refined prediction of data whose line's event is not on the stream yet, with that
    /// data version and its line's deadline: sent right after it if still in time (see
    /// `Service::delivered`).
    pub(super) held_refined: Option<(u64, LinePrediction, Option<std::time::Instant>)>,
    /// Measured costs of the session's conditioning, prediction and evaluations (the
    /// deadline policy's estimates, `service::deadline`).
    pub(super) costs: Costs,
    /// Its refined predictions by timeliness.
    pub(super) timeliness: Timeliness,
}

/// One live session in the registry. Its `Debug` leaves the token out.
pub struct Slot {
    id: String,
    token: String,
    state: Mutex<SlotState>,
    last_used: Mutex<tokio::time::Instant>,
    /// What browsers watching the scan are sent (its own lock, taken after the state's).
    feed: Feed,
}

impl std::fmt::Debug for Slot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Slot")
            .field("id", &self.id)
            .field("token", &"<redacted>")
            .finish_non_exhaustive()
    }
}

impl Slot {
    pub(super) fn new(id: String, token: String, session: Session) -> Self {
        Self {
            id,
            token,
            state: Mutex::new(SlotState {
                delivered_version: session.data_version(),
                store_lines: session.lines().len() as u64,
                footprint: 0,
                session,
                closed: false,
                fit_running: false,
                fit_pending: false,
                fit_seq: 0,
                subscriber: None,
                held_refined: None,
                costs: Costs::default(),
                timeliness: Timeliness::default(),
            }),
            last_used: Mutex::new(tokio::time::Instant::now()),
            feed: Feed::default(),
        }
    }

    /// The session's live feed.
    pub fn feed(&self) -> &Feed {
        &self.feed
    }

    /// The session's last fit, to the live feed, against its newest line's budget.
    pub(super) fn publish_fit(&self, st: &SlotState) {
        if let Some(k) = st.session.newest_line() {
            let budget = st
                .session
                .lines()
                .get(&k)
                .map_or(0.0, |l| l.budget.as_secs_f64());
            self.feed().fit(k, budget, st.session.last_fit());
        }
    }

    /// A new watcher of the live feed and the snapshot it starts from; `None` once the session
    /// is closed or the feed has its maximum of watchers.
    pub fn watch(
        &self,
    ) -> Option<(
        tokio::sync::broadcast::Receiver<std::sync::Arc<Frame>>,
        Snapshot,
    )> {
        let st = self.lock();
        if st.closed {
            return None;
        }
        self.feed.watch(st.session.lines())
    }

    /// The live state as it stands, for a watcher that lagged `dropped` frames.
    pub fn live_snapshot(&self, dropped: u64) -> Option<Snapshot> {
        self.read(|s| self.feed.snapshot(s.lines(), dropped))
    }

    /// Session id (128-bit hex, or the client's affinity key).
    pub fn id(&self) -> &str {
        &self.id
    }

    /// Locks the session state (a poisoned lock is recovered: the state is plain data).
    pub(super) fn lock(&self) -> MutexGuard<'_, SlotState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// What a client sees of the session; `None` once it is closed.
    pub fn info(&self) -> Option<SessionInfo> {
        let st = self.lock();
        (!st.closed).then(|| {
            let mut info = st.session.info(&self.id, st.fit_running);
            info.timeliness = st.timeliness;
            info
        })
    }

    /// Runs `f` on the session under its lock (keep it short: a line waits meanwhile); `None`
    /// once the session is closed.
    pub fn read<T>(&self, f: impl FnOnce(&Session) -> T) -> Option<T> {
        let st = self.lock();
        (!st.closed).then(|| f(&st.session))
    }

    pub(super) fn touch(&self) {
        *self.last_used.lock().unwrap_or_else(|e| e.into_inner()) = tokio::time::Instant::now();
    }

    pub(super) fn idle_since(&self) -> tokio::time::Instant {
        *self.last_used.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub(super) fn token_matches(&self, token: &str) -> bool {
        self.token.as_bytes().ct_eq(token.as_bytes()).into()
    }
}
