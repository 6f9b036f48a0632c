//! The layer around [`crate::session::Session`] that knows about many sessions and about time:
//! the registry of live sessions, authorisation, limits, the stream of each session's events and
//! the fit scheduling behind it ([`stream`]), idle eviction. Transport-agnostic: it speaks domain
//! types and [`StreamEvent`]s; the gRPC and HTTP adapters encode them.
//!
//! Parts: `ids` (session ids, tokens, replica ids), `registry` (create, restore, authorise,
//! close, evict), `predict` (`Predict` at points), `prime` (another session's lines as a prior map), `slot` (one live session and its marks),
//! `event` (what a stream carries), [`stream`] (a stream's lines, chunks and events, in order),
//! `fits` (the fit scheduling), [`deadline`] (the deadline policy), [`pool`] (the fit workers),
//! `memory` (the server-wide memory budget).
//!
//! Locks: the registry `Mutex<HashMap>` is held only to look up, insert or remove (never across
//! an `.await`, never while taking a session's lock); a session's own lock is held while a line
//! is validated, committed and conditioned on (milliseconds, on a blocking thread) and while a
//! finished fit is applied, never during the fit itself.

pub mod deadline;
mod error;
mod event;
mod fits;
mod ids;
mod memory;
pub mod pool;
mod predict;
mod prime;
mod registry;
mod slot;
pub mod stream;

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

pub use deadline::{Clock, SystemClock};
pub use error::ServiceError;
pub use event::{Opened, StreamEvent, Subscriber};
pub use ids::{AFFINITY_HEADER, check_replica_id, check_requested_id};
pub use predict::PointPrediction;
pub use prime::PriorSessionRef;
pub use registry::{Created, evict_idle_sessions};
pub use slot::Slot;

use crate::metrics::Metrics;
use crate::session::SessionDefaults;
use crate::store::Store;

/// Server limits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Live sessions at most; one more is RESOURCE_EXHAUSTED.
    pub max_sessions: usize,
    /// Largest decoded gRPC message, bytes.
    pub max_message_bytes: usize,
    /// Points in one Predict request at most.
    pub max_points: usize,
    /// Memory all live sessions together may hold, bytes (`--server-memory-mib`): the sum of
    /// their footprints as the per-session budget estimates them. A create, restore or line
    /// beyond it is RESOURCE_EXHAUSTED.
    pub memory_budget: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_sessions: 64,
            max_message_bytes: 4 << 20,
            max_points: 100_000,
            // 16 GiB: a 24 GiB machine keeps 8 GiB for the runtime, the fit workers' stacks
            // and the page cache, whatever the sessions' sizes.
            memory_budget: 16 << 30,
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
    /// The live sessions' memory against the server-wide budget.
    memory: memory::Ledger,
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
                memory: memory::Ledger::new(
                    cfg.limits.memory_budget,
                    metrics.sessions_memory.clone(),
                ),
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

    /// Live sessions.
    pub fn len(&self) -> usize {
        self.registry().len()
    }

    /// No live session.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Bytes the live sessions are charged against the server's memory budget (the sum of
    /// their estimated footprints).
    pub fn sessions_memory(&self) -> u64 {
        self.inner.memory.total()
    }

    /// The error for a session or a line that would take the live sessions past the server's
    /// memory budget (`would`: the total it would make).
    fn over_server_budget(&self, what: &str, would: u64, then: &str) -> ServiceError {
        self.count(ServiceError::ResourceExhausted(format!(
            "{what} would take the live sessions' memory to ~{}, above the server's memory \
             budget of {} (--server-memory-mib){then}",
            memory::mib(would),
            memory::mib(self.inner.memory.limit())
        )))
    }

    /// Stops the fit workers (queued fits are dropped; running ones end at their deadline).
    pub fn stop(&self) {
        self.inner.pool.stop();
    }
}

/// The error for a session closed meanwhile.
fn closed(id: &str) -> ServiceError {
    ServiceError::NotFound(format!("session_id {id:?} was closed"))
}

#[cfg(test)]
mod tests;
