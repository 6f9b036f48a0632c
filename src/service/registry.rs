//! The registry of live sessions: creating, restoring, authorising, closing and evicting them,
//! and what of a session the store keeps besides its lines.

use std::collections::HashMap;
use std::sync::{Arc, MutexGuard};
use std::time::Duration;

use super::ids::{AFFINITY_HEADER, check_replica_id, check_requested_id, random_hex};
use super::{Service, ServiceError, Slot, closed};
use crate::session::{Session, SessionConfig, SessionInfo, SessionSpec};
use crate::store::ModelState;

/// A new session.
#[derive(Debug, Clone)]
pub struct Created {
    /// Its id.
    pub session_id: String,
    /// The secret every later call presents.
    pub token: String,
    /// The config with every default filled in.
    pub spec: SessionSpec,
}

/// Why a slot could not be inserted.
enum InsertError {
    /// The registry holds `max` sessions.
    Full,
    /// The id is taken.
    Taken,
}

impl Service {
    pub(super) fn load(&self) -> Result<(), ServiceError> {
        if let Some(r) = &self.inner.cfg.replica_id {
            check_replica_id(r)?;
        }
        for s in self.inner.store.load_all()? {
            if let Some(r) = &self.inner.cfg.replica_id
                && !s.id.starts_with(&format!("{r}-"))
            {
                // A router that routes on the prefix will not send the session's calls here.
                tracing::warn!(session = %s.id, replica = %r, "restored session id does not carry this replica's id");
            }
            let store_lines = s.lines.len() as u64;
            let spec = match SessionSpec::new(Some(&s.config), &self.inner.cfg.defaults) {
                Ok(spec) => spec,
                // Limits lowered since the session was made: it stays in the store (raising
                // them again restores it) but is not served.
                Err(e @ crate::session::SessionError::Limit(_)) => {
                    tracing::warn!(session = %s.id, "not restored: {e}");
                    continue;
                }
                Err(e) => return Err(e.into()),
            };
            let mut session = Session::restore(spec, s.lines, s.hyperparameters)?;
            if let Err(why) = session.resume(s.model_version, s.points_anchor) {
                tracing::warn!(session = %s.id, "restored without a model: {why}");
            }
            // A server restarted with a smaller memory budget leaves out what does not fit, as
            // for the per-session limits.
            let charge = session
                .footprint(&self.inner.cfg.defaults.limits, 0, store_lines)
                .total();
            if let Err(would) = self.inner.memory.change(0, charge) {
                let e = self.over_server_budget("restoring it", would, "");
                tracing::warn!(session = %s.id, "not restored: {e}");
                continue;
            }
            tracing::info!(session = %s.id, lines = session.lines().len(), "session restored");
            match self.insert(s.id, s.token, session, charge, None) {
                Ok(slot) => {
                    slot.lock().store_lines = store_lines;
                    self.schedule_fit(&slot);
                }
                Err(_) => {
                    let _ = self.inner.memory.change(charge, 0);
                }
            }
        }
        Ok(())
    }

    fn insert(
        &self,
        id: String,
        token: String,
        session: Session,
        charge: u64,
        max: Option<usize>,
    ) -> Result<Arc<Slot>, InsertError> {
        let slot = Arc::new(Slot::new(id.clone(), token, session));
        slot.lock().footprint = charge;
        let mut reg = self.registry();
        if max.is_some_and(|m| reg.len() >= m) {
            return Err(InsertError::Full);
        }
        if reg.contains_key(&id) {
            return Err(InsertError::Taken);
        }
        reg.insert(id, slot.clone());
        self.inner.metrics.sessions.set(reg.len() as f64);
        Ok(slot)
    }

    pub(super) fn registry(&self) -> MutexGuard<'_, HashMap<String, Arc<Slot>>> {
        self.inner
            .registry
            .lock()
            .unwrap_or_else(|e| e.into_inner())
    }

    /// Creates a session.
    ///
    /// `requested_id` (the client's affinity key, see [`check_requested_id`]) becomes the session
    /// id if given (prefixed by the replica id, when the service has one), so that the id alone
    /// routes to the session's replica; else a random one.
    pub fn create(
        &self,
        cfg: Option<&SessionConfig>,
        requested_id: Option<&str>,
    ) -> Result<Created, ServiceError> {
        if let Some(id) = requested_id {
            check_requested_id(id).map_err(|e| self.count(e))?;
        }
        let spec =
            SessionSpec::new(cfg, &self.inner.cfg.defaults).map_err(|e| self.count(e.into()))?;
        let session = Session::new(spec.clone()).map_err(|e| self.count(e.into()))?;
        let base = requested_id.map_or_else(random_hex::<16>, str::to_owned);
        let id = match &self.inner.cfg.replica_id {
            Some(r) => format!("{r}-{base}"),
            None => base,
        };
        let token = random_hex::<32>();
        let max = self.inner.cfg.limits.max_sessions;
        // What it holds from the start (its pixel window and largest view included), against
        // what the live sessions hold.
        let charge = session
            .footprint(&self.inner.cfg.defaults.limits, 0, 0)
            .total();
        self.inner.memory.change(0, charge).map_err(|would| {
            self.over_server_budget(
                &format!("a session of this config (~{})", super::memory::mib(charge)),
                would,
                ": close a session first, or use a smaller config",
            )
        })?;
        // Check and insert under one registry lock, so concurrent creates cannot overshoot.
        self.insert(id.clone(), token.clone(), session, charge, Some(max))
            .map_err(|why| {
                let _ = self.inner.memory.change(charge, 0);
                self.count(match why {
                    InsertError::Full => ServiceError::ResourceExhausted(format!(
                        "the server holds its maximum of {max} sessions; close one first"
                    )),
                    InsertError::Taken => ServiceError::AlreadyExists(format!(
                        "session_id {id:?} (metadata {AFFINITY_HEADER}) is taken; pick another key"
                    )),
                })
            })?;
        if let Err(e) = self.inner.store.create(&id, &token, &spec.to_config()) {
            if let Some(slot) = self.get(&id) {
                self.remove(&slot);
            }
            return Err(self.count(e.into()));
        }
        tracing::info!(session = %id, "session created");
        Ok(Created {
            session_id: id,
            token,
            spec,
        })
    }

    /// Looks a session up by id without checking a token (the HTTP views).
    pub fn get(&self, id: &str) -> Option<Arc<Slot>> {
        self.registry().get(id).cloned()
    }

    /// The replica an id names when it is not this one (ids are `<replica>-...`).
    fn other_replica<'a>(&self, id: &'a str) -> Option<&'a str> {
        let me = self.inner.cfg.replica_id.as_deref()?;
        let (owner, _) = id.split_once('-')?;
        (owner != me && check_replica_id(owner).is_ok()).then_some(owner)
    }

    /// Looks a session up and checks its token (constant time).
    pub fn authorize(&self, id: &str, token: &str) -> Result<Arc<Slot>, ServiceError> {
        let slot = self.get(id).ok_or_else(|| {
            self.count(ServiceError::NotFound(match self.other_replica(id) {
                Some(owner) => format!(
                    "session_id {id:?} belongs to replica {owner:?}, this is {:?}: send the id \
                     as metadata {AFFINITY_HEADER} so the router sends the call there",
                    self.inner.cfg.replica_id.as_deref().unwrap_or_default()
                ),
                None => format!("session_id {id:?} is not a live session"),
            }))
        })?;
        if !slot.token_matches(token) {
            return Err(self.count(ServiceError::PermissionDenied(format!(
                "token does not match session_id {id:?}"
            ))));
        }
        slot.touch();
        Ok(slot)
    }

    pub(super) fn save_model(&self, slot: &Slot, session: &Session) {
        let Some(h) = session.hyperparameters() else {
            return;
        };
        let state = ModelState {
            version: session.model_version(),
            points_anchor: session.points_anchor(),
        };
        if let Err(e) = self.inner.store.save_model(slot.id(), h, state) {
            tracing::warn!(session = %slot.id(), "saving the model failed: {e}");
        }
    }

    /// The session's info (token checked).
    pub fn info(&self, id: &str, token: &str) -> Result<SessionInfo, ServiceError> {
        let slot = self.authorize(id, token)?;
        slot.info().ok_or_else(|| self.count(closed(id)))
    }

    /// Every live session's info, sorted by creation time then id.
    pub fn infos(&self) -> Vec<SessionInfo> {
        let slots: Vec<Arc<Slot>> = self.registry().values().cloned().collect();
        let mut v: Vec<SessionInfo> = slots.iter().filter_map(|s| s.info()).collect();
        v.sort_by(|a, b| (a.created_at, &a.session_id).cmp(&(b.created_at, &b.session_id)));
        v
    }

    /// Closes a session (token checked).
    pub fn close(&self, id: &str, token: &str) -> Result<(), ServiceError> {
        let slot = self.authorize(id, token)?;
        self.remove(&slot);
        tracing::info!(session = %id, "session closed");
        Ok(())
    }

    pub(super) fn remove(&self, slot: &Slot) {
        {
            let mut reg = self.registry();
            reg.remove(slot.id());
            self.inner.metrics.sessions.set(reg.len() as f64);
        }
        let mut st = slot.lock();
        if st.fit_running {
            self.inner.metrics.pending_fits.decrement(1.0);
        }
        let _ = self
            .inner
            .memory
            .change(std::mem::take(&mut st.footprint), 0);
        st.closed = true;
        st.fit_running = false;
        st.fit_pending = false;
        st.subscriber = None;
        st.held_refined = None;
        drop(st);
        slot.feed().close();
        if let Err(e) = self.inner.store.remove(slot.id()) {
            tracing::warn!(session = %slot.id(), "removing from the store failed: {e}");
        }
    }

    /// Evicts sessions idle since before `now - ttl`; returns how many.
    pub fn evict_idle(&self, now: tokio::time::Instant) -> usize {
        let ttl = self.inner.cfg.session_ttl;
        let idle: Vec<Arc<Slot>> = self
            .registry()
            .values()
            .filter(|s| now.saturating_duration_since(s.idle_since()) >= ttl)
            .cloned()
            .collect();
        for s in &idle {
            tracing::info!(session = %s.id(), "session evicted after {ttl:?} idle");
            self.remove(s);
        }
        idle.len()
    }
}

/// Evicts idle sessions every quarter TTL until `shutdown` fires.
pub async fn evict_idle_sessions(svc: Service, mut shutdown: tokio::sync::watch::Receiver<bool>) {
    let period = (svc.config().session_ttl / 4).max(Duration::from_millis(10));
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = tick.tick() => { svc.evict_idle(tokio::time::Instant::now()); }
            _ = shutdown.changed() => return,
        }
    }
}
