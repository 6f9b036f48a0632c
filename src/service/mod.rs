//! The layer around [`Session`] that knows about many sessions and about time: the registry of
//! live sessions, authorisation, limits, the stream of each session's events and the fit
//! scheduling behind it ([`stream`]), idle eviction. Transport-agnostic: it speaks domain types
//! and [`StreamEvent`]s; the gRPC and HTTP adapters encode them.
//!
//! Locks: the registry `Mutex<HashMap>` is held only to look up, insert or remove (never across
//! an `.await`, never while taking a session's lock); a session's own lock is held while a line
//! is validated, committed and conditioned on (milliseconds, on a blocking thread) and while a
//! finished fit is applied, never during the fit itself.

pub mod deadline;
mod error;
pub mod pool;
mod slot;
pub mod stream;

use std::collections::HashMap;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use rand::Rng;

pub use deadline::{Clock, SystemClock};
pub use error::ServiceError;
pub use slot::Slot;
pub use stream::{Opened, StreamEvent, Subscriber};

use crate::metrics::Metrics;
use crate::session::budget::PREDICT_CHUNK;
use crate::session::spec::MAX_ABS_NM;
use crate::session::{Session, SessionConfig, SessionDefaults, SessionInfo, SessionSpec};
use crate::store::{ModelState, Store};

/// Server limits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Live sessions at most; one more is RESOURCE_EXHAUSTED.
    pub max_sessions: usize,
    /// Largest decoded gRPC message, bytes.
    pub max_message_bytes: usize,
    /// Points in one Predict request at most.
    pub max_points: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_sessions: 64,
            max_message_bytes: 4 << 20,
            max_points: 100_000,
        }
    }
}

/// Everything the service needs besides its store.
#[derive(Debug, Clone, PartialEq)]
pub struct ServiceConfig {
    /// Limits.
    pub limits: Limits,
    /// Defaults for zero config fields.
    pub defaults: SessionDefaults,
    /// Fit worker threads (they run at a lower CPU priority than the provisional path).
    pub fit_threads: usize,
    /// Sessions idle this long are evicted.
    pub session_ttl: Duration,
    /// This replica's name (see [`check_replica_id`]); when set, every new session id is
    /// `<replica_id>-<rest>`, so a router can send the id to its replica without a hash ring.
    pub replica_id: Option<String>,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        Self {
            limits: Limits::default(),
            defaults: SessionDefaults::default(),
            // One core is left to the provisional path (and the runtime), so a line's
            // conditioning never waits behind fits for a CPU.
            fit_threads: std::thread::available_parallelism().map_or(1, |n| n.get().max(2) - 1),
            session_ttl: Duration::from_secs(3600),
            replica_id: None,
        }
    }
}

/// Runs a fit job on a fit worker: [`crate::session::FitJob::run`]; a test puts a faulty one in
/// its place.
type FitFn = dyn Fn(&crate::session::FitJob) -> crate::session::FitResult + Send + Sync;

struct Inner {
    cfg: ServiceConfig,
    registry: Mutex<HashMap<String, Arc<Slot>>>,
    store: Arc<dyn Store>,
    pool: pool::FitPool,
    metrics: Metrics,
    clock: Arc<dyn Clock>,
    fit: Arc<FitFn>,
}

/// The service. Cheap to clone.
#[derive(Clone)]
pub struct Service {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for Service {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Service")
            .field("cfg", &self.inner.cfg)
            .finish_non_exhaustive()
    }
}

fn random_hex<const N: usize>() -> String {
    let bytes: [u8; N] = rand::rng().random();
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Request metadata a Kubernetes/Envoy deployment hashes to route every call of a session to
/// one replica (deploy/README.md). On CreateSession its value becomes the session id.
pub const AFFINITY_HEADER: &str = "x-sqdm-session-id";

/// A client-chosen session id must be 16-64 characters of `[A-Za-z0-9_-]` (a UUID or 128-bit
/// hex fits): it appears in URLs, logs and store keys, and a short one would collide.
pub fn check_requested_id(id: &str) -> Result<(), ServiceError> {
    let ok_char = |c: char| c.is_ascii_alphanumeric() || c == '-' || c == '_';
    if (16..=64).contains(&id.len()) && id.chars().all(ok_char) {
        Ok(())
    } else {
        Err(ServiceError::InvalidArgument(format!(
            "metadata {AFFINITY_HEADER} must be 16-64 characters of [A-Za-z0-9_-] (it becomes \
             the session id), got {id:?}"
        )))
    }
}

/// A replica id is 1-16 characters of `[a-z0-9]` (e.g. `r0`): it prefixes session ids (with a
/// `-`, which it may not contain, so `r1-` never matches `r10-...`) and a router's
/// header-prefix match.
pub fn check_replica_id(id: &str) -> Result<(), ServiceError> {
    let ok_char = |c: char| c.is_ascii_lowercase() || c.is_ascii_digit();
    if (1..=16).contains(&id.len()) && id.chars().all(ok_char) {
        Ok(())
    } else {
        Err(ServiceError::InvalidArgument(format!(
            "replica id must be 1-16 characters of [a-z0-9], got {id:?}"
        )))
    }
}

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

/// Predictions at a client's points.
#[derive(Debug, Clone, PartialEq)]
pub struct PointPrediction {
    /// Mean per point, volts.
    pub mean: Vec<f64>,
    /// Latent variance per point, V^2.
    pub variance: Vec<f64>,
    /// sigma_n^2.
    pub noise_variance: f64,
    /// The model that made them.
    pub model_version: u64,
    /// Per point: why the session's guard replaced its mean, if it did.
    pub guard: Vec<Option<crate::session::GuardReason>>,
}

/// Why a slot could not be inserted.
enum InsertError {
    /// The registry holds `max` sessions.
    Full,
    /// The id is taken.
    Taken,
}

impl Service {
    /// A service with its own fit workers. Sessions in `store` are loaded.
    pub fn new(
        cfg: ServiceConfig,
        store: Arc<dyn Store>,
        metrics: Metrics,
    ) -> Result<Self, ServiceError> {
        Self::with_clock(cfg, store, metrics, Arc::new(SystemClock))
    }

    /// [`Self::new`] with the clock the fit scheduling reads deadlines against (a fake one in
    /// tests).
    pub fn with_clock(
        cfg: ServiceConfig,
        store: Arc<dyn Store>,
        metrics: Metrics,
        clock: Arc<dyn Clock>,
    ) -> Result<Self, ServiceError> {
        Self::build(cfg, store, metrics, clock, Arc::new(|job| job.run()))
    }

    fn build(
        mut cfg: ServiceConfig,
        store: Arc<dyn Store>,
        metrics: Metrics,
        clock: Arc<dyn Clock>,
        fit: Arc<FitFn>,
    ) -> Result<Self, ServiceError> {
        // A session's budget counts its largest Predict: the service's own limit.
        cfg.defaults.limits.max_points = cfg.limits.max_points;
        let svc = Self {
            inner: Arc::new(Inner {
                pool: pool::FitPool::new(cfg.fit_threads, clock.clone()),
                cfg,
                registry: Mutex::new(HashMap::new()),
                store,
                metrics,
                clock,
                fit,
            }),
        };
        svc.load()?;
        Ok(svc)
    }

    fn load(&self) -> Result<(), ServiceError> {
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
            tracing::info!(session = %s.id, lines = session.lines().len(), "session restored");
            if let Ok(slot) = self.insert(s.id, s.token, session, None) {
                slot.lock().store_lines = store_lines;
                self.schedule_fit(&slot);
            }
        }
        Ok(())
    }

    fn insert(
        &self,
        id: String,
        token: String,
        session: Session,
        max: Option<usize>,
    ) -> Result<Arc<Slot>, InsertError> {
        let slot = Arc::new(Slot::new(id.clone(), token, session));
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

    fn registry(&self) -> MutexGuard<'_, HashMap<String, Arc<Slot>>> {
        self.inner
            .registry
            .lock()
            .unwrap_or_else(|e| e.into_inner())
    }

    /// The service's config.
    pub fn config(&self) -> &ServiceConfig {
        &self.inner.cfg
    }

    /// The metrics.
    pub fn metrics(&self) -> &Metrics {
        &self.inner.metrics
    }

    /// Counts an error by kind and passes it on.
    pub fn count(&self, e: ServiceError) -> ServiceError {
        self.inner.metrics.error(e.kind());
        e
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
        // Check and insert under one registry lock, so concurrent creates cannot overshoot.
        self.insert(id.clone(), token.clone(), session, Some(max))
            .map_err(|why| {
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

    fn save_model(&self, slot: &Slot, session: &Session) {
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

    /// Predicts at `points` (x, y in nm) from the session's current model. Blocking.
    pub fn predict(
        &self,
        id: &str,
        token: &str,
        points: &[(f64, f64)],
    ) -> Result<PointPrediction, ServiceError> {
        let slot = self.authorize(id, token)?;
        let max = self.inner.cfg.limits.max_points;
        if points.len() > max {
            return Err(self.count(ServiceError::ResourceExhausted(format!(
                "points has {} entries, above the server's limit of {max} points per Predict \
                 (--max-points): split the request",
                points.len()
            ))));
        }
        if let Some(i) = points.iter().position(|p| !(within(p.0) && within(p.1))) {
            return Err(self.count(ServiceError::InvalidArgument(format!(
                "points[{i}] must be finite and within {MAX_ABS_NM:e} nm of the origin, got \
                 ({}, {})",
                points[i].0, points[i].1
            ))));
        }
        let (post, version, (bounds, references)) = {
            let st = slot.lock();
            if st.closed {
                return Err(self.count(closed(id)));
            }
            let no_model = || self.count(crate::session::SessionError::NoModel.into());
            let post = st.session.posterior().ok_or_else(no_model)?;
            let refs = st.session.point_references(points).ok_or_else(no_model)?;
            (post, st.session.model_version(), refs)
        };
        // Predict outside the session lock: the posterior is immutable and shared. In chunks,
        // so the cross-covariances (points x m, or x n) stay a chunk's, whatever the request.
        let mut out = PointPrediction {
            mean: Vec::with_capacity(points.len()),
            variance: Vec::with_capacity(points.len()),
            noise_variance: (2.0 * post.hyperparameters().log_sn).exp(),
            model_version: version,
            guard: Vec::with_capacity(points.len()),
        };
        for chunk in points.chunks(PREDICT_CHUNK) {
            let p = crate::session::predict_with(post.as_ref(), chunk)
                .map_err(|e| self.count(e.into()))?;
            out.mean.extend(p.mean);
            out.variance.extend(p.var);
            out.noise_variance = p.noise_var;
        }
        // The session's guard, with the bounds and references taken under the lock, checks
        // every point before it leaves.
        out.guard = crate::session::guard::guard_points(
            bounds,
            &mut out.mean,
            &mut out.variance,
            &references,
        );
        if out.guard.iter().any(Option::is_some) {
            slot.lock().session.count_point_replacements(&out.guard);
            for why in out.guard.iter().flatten() {
                self.metrics()
                    .guard(crate::session::ServedPath::Points, *why);
            }
        }
        Ok(out)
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

    fn remove(&self, slot: &Slot) {
        {
            let mut reg = self.registry();
            reg.remove(slot.id());
            self.inner.metrics.sessions.set(reg.len() as f64);
        }
        let mut st = slot.lock();
        if st.fit_running {
            self.inner.metrics.pending_fits.decrement(1.0);
        }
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

    /// Live sessions.
    pub fn len(&self) -> usize {
        self.registry().len()
    }

    /// No live session.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Stops the fit workers (queued fits are dropped; running ones end at their deadline).
    pub fn stop(&self) {
        self.inner.pool.stop();
    }
}

fn within(v: f64) -> bool {
    v.is_finite() && v.abs() <= MAX_ABS_NM
}

fn closed(id: &str) -> ServiceError {
    ServiceError::NotFound(format!("session_id {id:?} was closed"))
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

#[cfg(test)]
mod tests {
    use std::time::Instant;

    use tokio::sync::mpsc;

    use super::*;
    use crate::gp::types::Method;
    use crate::session::{FitStatus, Grid, LineInput, LineOutcome, PredictionKind, SessionState};
    use crate::store::MemoryStore;

    fn config(ppl: u32, lines: u32) -> SessionConfig {
        SessionConfig {
            grid: Some(Grid {
                pixels_per_line: ppl,
                lines,
                pitch_x: 1.0,
                pitch_y: 1.0,
                origin_x: 0.0,
                origin_y: 0.0,
            }),
            ..Default::default()
        }
    }

    fn service(max_sessions: usize, ttl: Duration) -> Service {
        let cfg = ServiceConfig {
            limits: Limits {
                max_sessions,
                ..Limits::default()
            },
            fit_threads: 1,
            session_ttl: ttl,
            ..ServiceConfig::default()
        };
        Service::new(cfg, Arc::new(MemoryStore::new()), Metrics::new().unwrap()).unwrap()
    }

    #[test]
    fn a_replica_id_prefixes_every_new_session_id_and_a_bad_one_is_refused() {
        let cfg = ServiceConfig {
            fit_threads: 1,
            replica_id: Some("r2".into()),
            ..ServiceConfig::default()
        };
        let svc = Service::new(cfg, Arc::new(MemoryStore::new()), Metrics::new().unwrap()).unwrap();
        let random = svc.create(Some(&config(4, 4)), None).unwrap().session_id;
        assert!(
            random.starts_with("r2-") && random.len() == 3 + 32,
            "{random}"
        );
        let asked = svc
            .create(Some(&config(4, 4)), Some("0123456789abcdef"))
            .unwrap()
            .session_id;
        assert_eq!(asked, "r2-0123456789abcdef");
        assert!(svc.get(&asked).is_some());
        // A call that reached the wrong replica says where the session is.
        let e = svc.authorize("r1-0123456789abcdef", "t").unwrap_err();
        assert!(
            matches!(&e, ServiceError::NotFound(m) if m.contains("replica \"r1\"") && m.contains(AFFINITY_HEADER)),
            "{e}"
        );
        let e = svc.authorize("r2-ffffffffffffffff", "t").unwrap_err();
        assert!(
            matches!(&e, ServiceError::NotFound(m) if m.contains("not a live session")),
            "{e}"
        );
        for bad in ["", "R0", "r-1", "r0.x", "abcdefghijklmnopq"] {
            let e = check_replica_id(bad).unwrap_err();
            assert!(e.to_string().contains("replica id"), "{e}");
        }
        let cfg = ServiceConfig {
            fit_threads: 1,
            replica_id: Some("r-1".into()),
            ..ServiceConfig::default()
        };
        assert!(matches!(
            Service::new(cfg, Arc::new(MemoryStore::new()), Metrics::new().unwrap()),
            Err(ServiceError::InvalidArgument(_))
        ));
    }

    #[test]
    fn ids_and_tokens_are_random_hex_of_the_right_length() {
        let svc = service(4, Duration::from_secs(60));
        let Created {
            session_id: id1,
            token: tok1,
            ..
        } = svc.create(Some(&config(4, 4)), None).unwrap();
        let Created {
            session_id: id2,
            token: tok2,
            ..
        } = svc.create(Some(&config(4, 4)), None).unwrap();
        assert_eq!(id1.len(), 32);
        assert_eq!(tok1.len(), 64);
        assert!(
            id1.chars()
                .chain(tok1.chars())
                .all(|c| c.is_ascii_hexdigit())
        );
        assert_ne!(id1, id2);
        assert_ne!(tok1, tok2);
    }

    #[test]
    fn tokens_limits_and_close() {
        let svc = service(2, Duration::from_secs(60));
        let Created {
            session_id: id,
            token: tok,
            spec,
        } = svc.create(Some(&config(4, 4)), None).unwrap();
        assert_eq!(spec.active_lines, 4);
        svc.create(Some(&config(4, 4)), None).unwrap();
        assert!(matches!(
            svc.create(Some(&config(4, 4)), None),
            Err(ServiceError::ResourceExhausted(_))
        ));
        assert!(matches!(
            svc.authorize(&id, "00"),
            Err(ServiceError::PermissionDenied(_))
        ));
        assert!(matches!(
            svc.authorize("nope", &tok),
            Err(ServiceError::NotFound(_))
        ));
        let info = svc.info(&id, &tok).unwrap();
        assert_eq!(info.state, SessionState::Waiting);
        assert_eq!(info.last_line, None);
        assert_eq!(svc.infos().len(), 2);
        svc.close(&id, &tok).unwrap();
        assert!(matches!(
            svc.info(&id, &tok),
            Err(ServiceError::NotFound(_))
        ));
        assert_eq!(svc.infos().len(), 1);
        // The freed place can be taken again.
        svc.create(Some(&config(4, 4)), None).unwrap();
        let text = svc.metrics().render();
        assert!(
            text.contains("sqdm_errors_total{kind=\"resource_exhausted\"} 1"),
            "{text}"
        );
        assert!(
            text.contains("sqdm_errors_total{kind=\"permission_denied\"} 1"),
            "{text}"
        );
        assert!(text.contains("sqdm_sessions 2"), "{text}");
    }

    #[test]
    fn a_bad_line_leaves_the_session_untouched() {
        let svc = service(2, Duration::from_secs(60));
        let Created {
            session_id: id,
            token: tok,
            ..
        } = svc.create(Some(&config(4, 4)), None).unwrap();
        let slot = svc.authorize(&id, &tok).unwrap();
        let bad = LineInput {
            index: 0,
            values: vec![0.0; 3],
            ..Default::default()
        };
        let e = svc.receive_line(&slot, bad, Instant::now()).unwrap_err();
        assert!(matches!(e, ServiceError::InvalidArgument(_)), "{e:?}");
        assert!(
            e.to_string().starts_with("line.values has 3 entries"),
            "{e}"
        );
        assert!(slot.lock().session.lines().is_empty());
    }

    #[test]
    fn idle_sessions_are_evicted_after_the_ttl() {
        let ttl = Duration::from_secs(1);
        let svc = service(4, ttl);
        let idle = svc.create(Some(&config(4, 4)), None).unwrap().session_id;
        let Created {
            session_id: busy,
            token: busy_tok,
            ..
        } = svc.create(Some(&config(4, 4)), None).unwrap();
        // The eviction is judged against each slot's own last use, read back: no wall-clock
        // margin. `busy` is used once more after the clock has moved past `idle`'s last use.
        let t_idle = svc.get(&idle).unwrap().idle_since();
        while tokio::time::Instant::now() <= t_idle {
            std::thread::yield_now();
        }
        svc.authorize(&busy, &busy_tok).unwrap();
        let t_busy = svc.get(&busy).unwrap().idle_since();
        assert!(t_busy > t_idle);
        let tick = Duration::from_nanos(1);
        assert_eq!(svc.evict_idle(t_idle + ttl - tick), 0);
        assert!(svc.get(&idle).is_some());
        // At its TTL exactly `idle` goes; `busy`, used later, stays until its own.
        assert_eq!(svc.evict_idle(t_idle + ttl), 1);
        assert!(svc.get(&idle).is_none());
        assert!(matches!(
            svc.info(&idle, ""),
            Err(ServiceError::NotFound(_))
        ));
        assert!(svc.get(&busy).is_some());
        assert_eq!(svc.evict_idle(t_busy + ttl - tick), 0);
        assert_eq!(svc.evict_idle(t_busy + ttl), 1);
        assert!(svc.is_empty());
    }

    fn exact_config(ppl: u32, lines: u32, optimize: bool) -> SessionConfig {
        SessionConfig {
            method: Some(Method::Exact),
            optimize: Some(optimize),
            max_evaluations: 10,
            ..config(ppl, lines)
        }
    }

    fn smooth_line(k: u32, ppl: u32) -> LineInput {
        LineInput {
            index: k,
            values: (0..ppl)
                .map(|i| (0.4 * f64::from(i)).sin() + 0.3 * (0.5 * f64::from(k)).cos())
                .collect(),
            valid: Vec::new(),
            budget_seconds: 10.0,
            feedforward: Vec::new(),
        }
    }

    fn refined(rx: &mut mpsc::Receiver<StreamEvent>) -> Vec<u32> {
        let mut v = Vec::new();
        while let Ok(e) = rx.try_recv() {
            match e {
                StreamEvent::Refined(p) => {
                    assert_eq!(p.kind, PredictionKind::Refined);
                    v.push(p.source_line);
                }
                other => panic!("only refined predictions come from fits, got {other:?}"),
            }
        }
        v
    }

    fn wait_idle(slot: &Slot) {
        let t0 = Instant::now();
        while slot.lock().fit_running {
            assert!(t0.elapsed() < Duration::from_secs(20), "fit never finished");
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    #[test]
    fn lines_during_a_fit_coalesce_into_one_fit_of_the_newest_data() {
        let svc = service(2, Duration::from_secs(60));
        let Created {
            session_id: id,
            token: tok,
            ..
        } = svc.create(Some(&exact_config(6, 8, true)), None).unwrap();
        let slot = svc.authorize(&id, &tok).unwrap();
        let (tx, mut rx) = mpsc::channel(16);
        svc.attach(&slot, tx).unwrap();
        // Occupy the only fit worker so the session's fit waits in the queue.
        let (release, blocked) = std::sync::mpsc::channel::<()>();
        svc.inner.pool.submit(None, move |_| {
            let _ = blocked.recv();
        });
        let t0 = Instant::now();
        while svc.inner.pool.queued() > 0 {
            assert!(t0.elapsed() < Duration::from_secs(5));
            std::thread::sleep(Duration::from_millis(1));
        }
        for k in 0..3 {
            let out = svc
                .receive_line(&slot, smooth_line(k, 6), Instant::now())
                .unwrap();
            assert!(matches!(out, LineOutcome::Predicted(_)), "{out:?}");
            // As `stream_line` does once the provisional prediction is on the stream.
            svc.delivered(&slot);
            svc.schedule_fit(&slot);
            let st = slot.lock();
            assert!(st.fit_running);
            assert_eq!(st.fit_pending, k > 0);
        }
        // One job of the session at most is queued, whatever the number of lines.
        assert_eq!(svc.inner.pool.queued(), 1);
        let v0 = slot.lock().session.model_version();
        release.send(()).unwrap();
        wait_idle(&slot);
        // The fit of line 0's data came back stale: no refined prediction for lines 0 and 1;
        // the coalesced fit of the newest data refined line 2's prediction.
        assert_eq!(refined(&mut rx), vec![2]);
        assert_eq!(slot.lock().session.model_version(), v0 + 1);
        let text = svc.metrics().render();
        assert!(
            text.contains("sqdm_fits_total{outcome=\"stale\"} 1"),
            "{text}"
        );
        assert!(text.contains("sqdm_fits_total{outcome=\"ok\"} 1"), "{text}");
        assert!(text.contains("sqdm_pending_fits 0"), "{text}");
        assert!(text.contains("sqdm_lines_received_total 3"), "{text}");
    }

    /// A fit that panics (the first one here, injected in the fit function) leaves its session
    /// with its provisional model, counted, its `last_fit` saying so and no fit marked running;
    /// the next line's fit runs and refines as usual.
    #[test]
    fn a_fit_that_panics_clears_its_state_and_the_next_line_fits_again() {
        let calls = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let seen = calls.clone();
        let fit: Arc<FitFn> = Arc::new(move |job| {
            if seen.fetch_add(1, std::sync::atomic::Ordering::SeqCst) == 0 {
                panic!("injected fault");
            }
            job.run()
        });
        let cfg = ServiceConfig {
            fit_threads: 1,
            ..ServiceConfig::default()
        };
        let svc = Service::build(
            cfg,
            Arc::new(MemoryStore::new()),
            Metrics::new().unwrap(),
            Arc::new(SystemClock),
            fit,
        )
        .unwrap();
        let c = svc.create(Some(&exact_config(6, 8, true)), None).unwrap();
        let slot = svc.authorize(&c.session_id, &c.token).unwrap();
        let (tx, mut rx) = mpsc::channel(16);
        svc.attach(&slot, tx).unwrap();
        svc.receive_line(&slot, smooth_line(0, 6), Instant::now())
            .unwrap();
        svc.delivered(&slot);
        let v0 = slot.lock().session.model_version();
        svc.schedule_fit(&slot);
        wait_idle(&slot);
        assert_eq!(calls.load(std::sync::atomic::Ordering::SeqCst), 1);
        assert!(refined(&mut rx).is_empty());
        {
            let st = slot.lock();
            assert!(!st.fit_pending);
            assert_eq!(
                st.session.model_version(),
                v0,
                "the provisional model stands"
            );
            assert!(
                st.session
                    .last_fit()
                    .failure
                    .contains("the fit panicked: injected fault"),
                "{:?}",
                st.session.last_fit()
            );
        }
        assert!(!slot.info().unwrap().fitting);
        let text = svc.metrics().render();
        assert!(text.contains("sqdm_fit_panics_total 1"), "{text}");
        assert!(text.contains("# HELP sqdm_fit_panics_total"), "{text}");
        assert!(text.contains("sqdm_pending_fits 0"), "{text}");
        // The next line fits again, and its refined prediction comes.
        let out = svc
            .receive_line(&slot, smooth_line(1, 6), Instant::now())
            .unwrap();
        assert!(matches!(out, LineOutcome::Predicted(_)), "{out:?}");
        svc.delivered(&slot);
        svc.schedule_fit(&slot);
        assert!(slot.lock().fit_running);
        wait_idle(&slot);
        assert_eq!(calls.load(std::sync::atomic::Ordering::SeqCst), 2);
        assert_eq!(refined(&mut rx), vec![1]);
        assert_eq!(slot.lock().session.model_version(), v0 + 2);
        let text = svc.metrics().render();
        assert!(text.contains("sqdm_fits_total{outcome=\"ok\"} 1"), "{text}");
        assert!(text.contains("sqdm_fit_panics_total 1"), "{text}");
    }

    /// A line the GP cannot model (hyperparameters so small that the covariance underflows to
    /// zero) is stored and answered FAILED_PRECONDITION, never INTERNAL: the client's data,
    /// not a server fault.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_line_the_gp_cannot_model_is_failed_precondition() {
        let svc = service(2, Duration::from_secs(60));
        let cfg = SessionConfig {
            initial: Some(crate::session::InitialHyperparameters {
                length_scales: vec![1.0, 1.0],
                signal_std: 1e-300,
                noise_std: 1e-300,
                mean: 0.0,
            }),
            ..exact_config(6, 8, false)
        };
        let c = svc.create(Some(&cfg), None).unwrap();
        let slot = svc.authorize(&c.session_id, &c.token).unwrap();
        let (tx, mut rx) = mpsc::channel(16);
        svc.attach(&slot, tx.clone()).unwrap();
        assert!(
            svc.stream_line(&slot, smooth_line(0, 6), Instant::now(), &tx)
                .await
        );
        match rx.try_recv().unwrap() {
            StreamEvent::LineError { line_index, error } => {
                assert_eq!(line_index, 0);
                assert!(
                    matches!(&error, ServiceError::FailedPrecondition(m) if m.starts_with("line stored; no model")),
                    "{error:?}"
                );
            }
            other => panic!("expected a line error, got {other:?}"),
        }
        assert_eq!(slot.lock().session.lines().len(), 1, "the line is stored");
        // Predict on it: no model, FAILED_PRECONDITION too.
        let e = svc
            .predict(&c.session_id, &c.token, &[(0.0, 0.0)])
            .unwrap_err();
        assert!(matches!(e, ServiceError::FailedPrecondition(_)), "{e:?}");
    }

    /// Predict: over `max_points` is RESOURCE_EXHAUSTED naming the flag, a point beyond any
    /// grid INVALID_ARGUMENT naming it; a request larger than a chunk is answered in full.
    #[test]
    fn predict_limits_and_chunks() {
        let cfg = ServiceConfig {
            limits: Limits {
                max_points: 3000,
                ..Limits::default()
            },
            fit_threads: 1,
            ..ServiceConfig::default()
        };
        let svc = Service::new(cfg, Arc::new(MemoryStore::new()), Metrics::new().unwrap()).unwrap();
        let c = svc.create(Some(&exact_config(6, 8, false)), None).unwrap();
        let slot = svc.authorize(&c.session_id, &c.token).unwrap();
        svc.receive_line(&slot, smooth_line(0, 6), Instant::now())
            .unwrap();
        let e = svc
            .predict(&c.session_id, &c.token, &vec![(0.0, 0.0); 3001])
            .unwrap_err();
        assert!(
            matches!(&e, ServiceError::ResourceExhausted(m) if m.contains("--max-points")),
            "{e:?}"
        );
        let e = svc
            .predict(&c.session_id, &c.token, &[(0.0, 0.0), (2e12, 0.0)])
            .unwrap_err();
        assert!(
            matches!(&e, ServiceError::InvalidArgument(m) if m.starts_with("points[1]")),
            "{e:?}"
        );
        // 3000 points: three chunks, the values of one point at a time (to rounding), in order.
        let pts: Vec<(f64, f64)> = (0..3000).map(|k| (f64::from(k % 6), 0.0)).collect();
        let all = svc.predict(&c.session_id, &c.token, &pts).unwrap();
        assert_eq!((all.mean.len(), all.variance.len()), (3000, 3000));
        for k in [0, 1023, 1024, 1025, 2999] {
            let one = svc.predict(&c.session_id, &c.token, &[pts[k]]).unwrap();
            assert!((one.mean[0] - all.mean[k]).abs() < 1e-12, "point {k}");
            assert!(
                (one.variance[0] - all.variance[k]).abs() < 1e-12,
                "point {k}"
            );
        }
        assert_ne!(
            all.mean[1024], all.mean[1025],
            "different points, different means"
        );
    }

    /// A config beyond a limit is RESOURCE_EXHAUSTED naming its flag; a session that keeps
    /// rescanning grows its store until its memory budget refuses the next line (not stored).
    #[test]
    fn the_memory_budget_is_checked_at_creation_and_as_the_session_grows() {
        let mut cfg = ServiceConfig {
            limits: Limits {
                max_points: 10,
                ..Limits::default()
            },
            fit_threads: 1,
            ..ServiceConfig::default()
        };
        let session = exact_config(6, 8, false);
        cfg.defaults.limits.max_points = 10;
        let bound = SessionSpec::new(Some(&session), &cfg.defaults)
            .unwrap()
            .footprint_bound(&cfg.defaults.limits)
            .total();
        // Room for 20 rescans of a 6-pixel line (17 bytes a pixel plus 256 a line) beyond the
        // whole grid.
        cfg.defaults.limits.memory_budget = bound + 20 * (6 * 17 + 256);
        let svc = Service::new(cfg, Arc::new(MemoryStore::new()), Metrics::new().unwrap()).unwrap();
        let e = svc
            .create(Some(&exact_config(6, 80, false)), None)
            .unwrap_err();
        assert!(
            matches!(&e, ServiceError::ResourceExhausted(m) if m.contains("--session-memory-mib")),
            "{e:?}"
        );
        let c = svc.create(Some(&session), None).unwrap();
        let slot = svc.authorize(&c.session_id, &c.token).unwrap();
        for k in 0..8 {
            svc.receive_line(&slot, smooth_line(k, 6), Instant::now())
                .unwrap();
        }
        let mut rescans = 0;
        let e = loop {
            match svc.receive_line(&slot, smooth_line(3, 6), Instant::now()) {
                Ok(_) => rescans += 1,
                Err(e) => break e,
            }
            assert!(rescans < 100, "the budget never refused a rescan");
        };
        assert!(
            matches!(&e, ServiceError::ResourceExhausted(m) if m.contains("--session-memory-mib") && m.contains("not stored")),
            "{e:?}"
        );
        assert_eq!(rescans, 20);
        assert_eq!(slot.lock().store_lines, 8 + 20);
    }

    /// Sessions stored under larger limits are not served by a server with smaller ones (and
    /// stay in the store); the server starts anyway.
    #[test]
    fn a_stored_session_beyond_the_limits_is_left_out_at_start() {
        let store = Arc::new(MemoryStore::new());
        let big = Service::new(
            ServiceConfig {
                fit_threads: 1,
                ..ServiceConfig::default()
            },
            store.clone(),
            Metrics::new().unwrap(),
        )
        .unwrap();
        let kept = big.create(Some(&config(8, 8)), None).unwrap().session_id;
        let left = big.create(Some(&config(64, 8)), None).unwrap().session_id;
        big.stop();
        let mut cfg = ServiceConfig {
            fit_threads: 1,
            ..ServiceConfig::default()
        };
        cfg.defaults.limits.max_pixels_per_line = 32;
        let small = Service::new(cfg, store.clone(), Metrics::new().unwrap()).unwrap();
        assert!(small.get(&kept).is_some());
        assert!(small.get(&left).is_none());
        assert_eq!(store.load_all().unwrap().len(), 2);
    }

    #[test]
    fn without_optimize_only_provisional_predictions_are_made() {
        let svc = service(2, Duration::from_secs(60));
        let Created {
            session_id: id,
            token: tok,
            ..
        } = svc.create(Some(&exact_config(6, 8, false)), None).unwrap();
        let slot = svc.authorize(&id, &tok).unwrap();
        let (tx, mut rx) = mpsc::channel(16);
        svc.attach(&slot, tx).unwrap();
        for k in 0..3 {
            let out = svc
                .receive_line(&slot, smooth_line(k, 6), Instant::now())
                .unwrap();
            let LineOutcome::Predicted(p) = out else {
                panic!("{out:?}")
            };
            assert_eq!(p.model_version, u64::from(k) + 1);
            svc.schedule_fit(&slot);
            assert!(!slot.lock().fit_running);
        }
        std::thread::sleep(Duration::from_millis(50));
        assert!(refined(&mut rx).is_empty());
        // Predict uses the current model, at most max_points points.
        let p = svc.predict(&id, &tok, &[(1.0, 2.0)]).unwrap();
        assert_eq!(p.model_version, 3);
        assert!((p.mean[0] - smooth_line(2, 6).values[1]).abs() < 0.2);
    }

    /// The service schedules the fits of a stream itself, and each line's event comes before any
    /// refined prediction of it: a bad line, a provisional prediction per good line, refined
    /// ones after their provisional one, the last line's acknowledgement.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_stream_gets_one_event_per_line_and_refined_after_provisional() {
        let svc = service(2, Duration::from_secs(60));
        let Created {
            session_id: id,
            token: tok,
            ..
        } = svc.create(Some(&exact_config(6, 4, true)), None).unwrap();
        let slot = svc.authorize(&id, &tok).unwrap();
        let (tx, mut rx) = mpsc::channel(16);
        svc.attach(&slot, tx.clone()).unwrap();
        let bad = LineInput {
            index: 1,
            values: vec![0.0; 5],
            ..Default::default()
        };
        assert!(svc.stream_line(&slot, bad, Instant::now(), &tx).await);
        let mut events = Vec::new();
        for k in 0..4 {
            assert!(
                svc.stream_line(&slot, smooth_line(k, 6), Instant::now(), &tx)
                    .await
            );
            // Let the fit of line k finish before the next line, so it is not stale.
            let t0 = Instant::now();
            while slot.lock().fit_running {
                assert!(t0.elapsed() < Duration::from_secs(20), "fit never finished");
                tokio::time::sleep(Duration::from_millis(2)).await;
            }
            while let Ok(e) = rx.try_recv() {
                events.push(e);
            }
        }
        let names: Vec<String> = events
            .iter()
            .map(|e| match e {
                StreamEvent::LineError { line_index, error } => {
                    assert!(matches!(error, ServiceError::InvalidArgument(_)), "{error}");
                    format!("error {line_index}")
                }
                StreamEvent::Provisional(p) => format!("provisional {}", p.source_line),
                StreamEvent::Refined(p) => format!("refined {}", p.source_line),
                StreamEvent::LastLine { line_index, .. } => format!("last {line_index}"),
                other => panic!("unexpected {other:?}"),
            })
            .collect();
        assert_eq!(
            names,
            [
                "error 1",
                "provisional 0",
                "refined 0",
                "provisional 1",
                "refined 1",
                "provisional 2",
                "refined 2",
                "last 3"
            ]
        );
        let text = svc.metrics().render();
        assert!(text.contains("sqdm_fits_total{outcome=\"ok\"} 3"), "{text}");
        assert!(
            text.contains("sqdm_predictions_sent_total{kind=\"refined\"} 3"),
            "{text}"
        );
        // Every prediction sent, provisional and refined, is counted under the predictor that
        // made its mean.
        let predictors: Vec<_> = events
            .iter()
            .filter_map(|e| match e {
                StreamEvent::Provisional(p) | StreamEvent::Refined(p) => Some(p.predictor),
                _ => None,
            })
            .collect();
        assert_eq!(predictors.len(), 6);
        let counted: f64 = text
            .lines()
            .filter(|l| l.starts_with("sqdm_feedforward_predictions_total{"))
            .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
            .sum();
        assert_eq!(counted, 6.0, "{text}");
        for p in predictors {
            let label = format!(
                "sqdm_feedforward_predictions_total{{predictor=\"{}\"}}",
                p.name()
            );
            assert!(text.contains(&label), "{label} in {text}");
        }
    }

    /// A coalesced fit that finishes before the newest line's event is on the stream holds its
    /// refined prediction until that event is: it never overtakes the provisional one.
    #[test]
    fn a_refined_prediction_waits_for_its_lines_event() {
        let svc = service(2, Duration::from_secs(60));
        let Created {
            session_id: id,
            token: tok,
            ..
        } = svc.create(Some(&exact_config(6, 8, true)), None).unwrap();
        let slot = svc.authorize(&id, &tok).unwrap();
        let (tx, mut rx) = mpsc::channel(16);
        svc.attach(&slot, tx).unwrap();
        svc.receive_line(&slot, smooth_line(0, 6), Instant::now())
            .unwrap();
        svc.delivered(&slot);
        // Line 1 is taken, but its event is not on the stream yet when the fit of it ends.
        svc.receive_line(&slot, smooth_line(1, 6), Instant::now())
            .unwrap();
        svc.schedule_fit(&slot);
        wait_idle(&slot);
        assert!(refined(&mut rx).is_empty(), "held back");
        assert!(slot.lock().held_refined.is_some());
        svc.delivered(&slot);
        assert_eq!(refined(&mut rx), vec![1]);
        // Held, then made stale by a newer line: dropped.
        svc.receive_line(&slot, smooth_line(2, 6), Instant::now())
            .unwrap();
        svc.schedule_fit(&slot);
        wait_idle(&slot);
        assert!(slot.lock().held_refined.is_some());
        svc.receive_line(&slot, smooth_line(3, 6), Instant::now())
            .unwrap();
        svc.delivered(&slot);
        assert!(refined(&mut rx).is_empty());
        assert!(slot.lock().held_refined.is_none());
    }

    fn service_at(clock: Arc<dyn Clock>) -> Service {
        let cfg = ServiceConfig {
            fit_threads: 1,
            ..ServiceConfig::default()
        };
        Service::with_clock(
            cfg,
            Arc::new(MemoryStore::new()),
            Metrics::new().unwrap(),
            clock,
        )
        .unwrap()
    }

    fn timed_line(k: u32, budget_seconds: f64) -> LineInput {
        LineInput {
            budget_seconds,
            ..smooth_line(k, 6)
        }
    }

    /// A fit taken up after its line's deadline (the fake clock says 5 s after a 1 s budget) is
    /// skipped: no refined prediction, the provisional model stands, and the next prediction,
    /// the view and the metrics say so.
    #[test]
    fn a_fit_past_its_deadline_is_skipped_and_the_provisional_model_stands() {
        let t0 = Instant::now();
        let clock = deadline::fake::ScriptedClock::at(t0 + Duration::from_secs(5));
        let svc = service_at(Arc::new(clock));
        let c = svc.create(Some(&exact_config(6, 8, true)), None).unwrap();
        let slot = svc.authorize(&c.session_id, &c.token).unwrap();
        let (tx, mut rx) = mpsc::channel(16);
        svc.attach(&slot, tx).unwrap();
        svc.receive_line(&slot, timed_line(0, 1.0), t0).unwrap();
        svc.delivered(&slot);
        let v0 = slot.lock().session.model_version();
        let h0 = slot.lock().session.hyperparameters().cloned();
        svc.schedule_fit(&slot);
        wait_idle(&slot);
        assert!(refined(&mut rx).is_empty());
        {
            let st = slot.lock();
            assert_eq!(st.session.model_version(), v0);
            assert_eq!(st.session.hyperparameters().cloned(), h0);
            let f = st.session.last_fit();
            assert_eq!(f.status, FitStatus::Skipped);
            assert!(
                f.reason.starts_with("no time before the deadline"),
                "{}",
                f.reason
            );
            assert_eq!(f.evaluations, 0);
        }
        assert_eq!(slot.info().unwrap().timeliness.skipped, 1);
        // GetSession carries the counters too, not only the HTTP view.
        let wire = crate::proto::SessionInfo::from(&slot.info().unwrap());
        assert_eq!((wire.refined_skipped, wire.refined_on_time), (1, 0));
        // The next line's provisional prediction carries why.
        let out = svc.receive_line(&slot, timed_line(1, 1.0), t0).unwrap();
        let LineOutcome::Predicted(p) = out else {
            panic!("{out:?}")
        };
        assert_eq!(p.fit.status, FitStatus::Skipped);
        let text = svc.metrics().render();
        assert!(
            text.contains("sqdm_refined_predictions_total{outcome=\"skipped\"} 1"),
            "{text}"
        );
        assert!(
            text.contains("sqdm_fits_total{outcome=\"skipped\"} 1"),
            "{text}"
        );
        assert!(!text.contains("outcome=\"on_time\""), "{text}");
    }

    /// A fit that runs but whose prediction is ready after the deadline (the fake clock jumps
    /// 20 s between the plan and the send) is withheld: the model is taken up, nothing is sent
    /// late, and it is counted late.
    #[test]
    fn a_refined_prediction_ready_after_its_deadline_is_withheld() {
        let t0 = Instant::now();
        // The clock is read when the fit is queued, when a worker takes it, when it is planned
        // and when its prediction would be sent.
        let late = t0 + Duration::from_secs(20);
        let clock = deadline::fake::ScriptedClock::new([t0, t0, t0, late]);
        let svc = service_at(Arc::new(clock));
        let c = svc.create(Some(&exact_config(6, 8, true)), None).unwrap();
        let slot = svc.authorize(&c.session_id, &c.token).unwrap();
        let (tx, mut rx) = mpsc::channel(16);
        svc.attach(&slot, tx).unwrap();
        svc.receive_line(&slot, timed_line(0, 10.0), t0).unwrap();
        svc.delivered(&slot);
        let v0 = slot.lock().session.model_version();
        svc.schedule_fit(&slot);
        wait_idle(&slot);
        assert!(refined(&mut rx).is_empty(), "never sent late");
        let st = slot.lock();
        assert_eq!(
            st.session.model_version(),
            v0 + 1,
            "the fitted model is taken up"
        );
        assert_eq!(st.session.last_fit().status, FitStatus::Late);
        assert!(st.session.last_fit().reason.contains("withheld"));
        assert_eq!(st.timeliness.late, 1);
        drop(st);
        let text = svc.metrics().render();
        assert!(
            text.contains("sqdm_refined_predictions_total{outcome=\"late\"} 1"),
            "{text}"
        );
        assert!(
            text.contains("sqdm_refined_slack_seconds_count 0"),
            "{text}"
        );
    }

    /// In time: sent, counted on time, its slack (deadline minus the fake send time) recorded,
    /// its evaluations counted, its status in the prediction.
    #[test]
    fn a_refined_prediction_in_time_is_sent_and_counted() {
        let t0 = Instant::now();
        let clock = deadline::fake::ScriptedClock::at(t0 + Duration::from_secs(1));
        let svc = service_at(Arc::new(clock));
        let c = svc.create(Some(&exact_config(6, 8, true)), None).unwrap();
        let slot = svc.authorize(&c.session_id, &c.token).unwrap();
        let (tx, mut rx) = mpsc::channel(16);
        svc.attach(&slot, tx).unwrap();
        svc.receive_line(&slot, timed_line(0, 10.0), t0).unwrap();
        svc.delivered(&slot);
        svc.schedule_fit(&slot);
        wait_idle(&slot);
        let Ok(StreamEvent::Refined(p)) = rx.try_recv() else {
            panic!("a refined prediction")
        };
        assert!(
            matches!(p.fit.status, FitStatus::Complete | FitStatus::Cut),
            "{:?}",
            p.fit.status
        );
        assert!(p.fit.evaluations >= 1);
        assert_eq!(slot.info().unwrap().timeliness.on_time, 1);
        let wire = crate::proto::SessionInfo::from(&slot.info().unwrap());
        assert_eq!((wire.refined_on_time, wire.refined_late), (1, 0));
        let text = svc.metrics().render();
        assert!(
            text.contains("sqdm_refined_predictions_total{outcome=\"on_time\"} 1"),
            "{text}"
        );
        // 9 s of slack: in the (5, 10] bucket, not the (2.5, 5] one.
        assert!(
            text.contains("sqdm_refined_slack_seconds_bucket{le=\"5\"} 0"),
            "{text}"
        );
        assert!(
            text.contains("sqdm_refined_slack_seconds_bucket{le=\"10\"} 1"),
            "{text}"
        );
        assert!(text.contains("sqdm_fit_evaluations_count 1"), "{text}");
        assert!(
            text.contains("sqdm_fit_queue_wait_seconds_count 1"),
            "{text}"
        );
    }

    #[tokio::test]
    async fn the_eviction_task_runs_until_shutdown() {
        let svc = service(4, Duration::from_millis(40));
        svc.create(Some(&config(4, 4)), None).unwrap();
        let (shutdown_tx, shutdown_rx) = tokio::sync::watch::channel(false);
        let task = tokio::spawn(evict_idle_sessions(svc.clone(), shutdown_rx));
        let t0 = std::time::Instant::now();
        while !svc.is_empty() && t0.elapsed() < Duration::from_secs(5) {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        assert!(svc.is_empty());
        shutdown_tx.send(true).unwrap();
        tokio::time::timeout(Duration::from_secs(5), task)
            .await
            .unwrap()
            .unwrap();
    }
}
