//! Assembles and runs both servers: gRPC (Learner + health + reflection) and HTTP (axum).
//!
//! Shutdown (mini-redis style: one watch channel tells every task to stop): readiness goes 503
//! and health NOT_SERVING first (for `unready_grace`), then open Scan streams end with status OK, both listeners stop
//! accepting and drain in-flight requests for at most `drain` before their tasks are aborted;
//! queued fits are dropped.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use thiserror::Error;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio::task::JoinHandle;
use tonic::transport::server::TcpIncoming;
use tonic_health::ServingStatus;
use tonic_health::server::HealthReporter;

use crate::auth::{Guard, SecurityConfig};
use crate::grpc::LearnerService;
use crate::http::{HttpState, router};
use crate::metrics::Metrics;
use crate::proto::learner_server::LearnerServer;
use crate::service::{Limits, Service, ServiceConfig, ServiceError, evict_idle_sessions};
use crate::session::{SessionDefaults, SessionLimits};
use crate::store::{MemoryStore, Store};
use crate::tls::TlsIdentity;

/// The gRPC listener's connections with `TCP_NODELAY` set. `Server::tcp_nodelay` (on by default)
/// only applies to sockets tonic binds itself, not to an incoming stream we hand it; without it a
/// prediction (a few hundred bytes) could wait for the client's delayed ACK under Nagle: the
/// ~40 ms provisional p99 the load test showed at R1, where the server's own p99 was <= 5 ms.
fn grpc_incoming(listener: TcpListener) -> TcpIncoming {
    TcpIncoming::from(listener).with_nodelay(Some(true))
}
/// The gRPC service name health reports on, besides "".
pub const SERVICE_NAME: &str = "sqdm.learner.v1.Learner";

/// How to run the server.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// gRPC listen address (port 0 = any free port).
    pub grpc_addr: SocketAddr,
    /// HTTP listen address (port 0 = any free port).
    pub http_addr: SocketAddr,
    /// Sessions, message size, points per Predict.
    pub limits: Limits,
    /// Fit worker threads.
    pub fit_threads: usize,
    /// Idle sessions are evicted after this.
    pub session_ttl: Duration,
    /// CG evaluations per fit when a config says 0.
    pub default_max_evaluations: u32,
    /// Fit budget when a line says 0.
    pub default_budget: Duration,
    /// At most this long for in-flight requests at shutdown.
    pub drain: Duration,
    /// At shutdown, how long readiness (503) and health (NOT_SERVING) are withdrawn while the
    /// listeners still serve, so a load balancer stops routing before connections are refused.
    pub unready_grace: Duration,
    /// Where sessions persist; `None` = in memory.
    pub store: Option<Arc<dyn Store>>,
    /// API keys, sessions per key, rate limits (see [`crate::auth`]).
    pub security: SecurityConfig,
    /// TLS on the gRPC listener; `None` = plaintext. HTTP stays plain (see [`crate::tls`]).
    pub tls: Option<TlsIdentity>,
    /// This replica's id, prefixed to every new session id (deploy/README.md, routing).
    pub replica_id: Option<String>,
    /// Pixel chunks per second per session (pixelwise streaming); 0 = no limit.
    pub max_chunks_per_second: f64,
    /// Points per line, grid, inducing set and memory budget of one session
    /// (docs/design/limits.md). Its `max_points` is `limits.max_points`'s.
    pub session_limits: SessionLimits,
}

impl Default for ServeConfig {
    fn default() -> Self {
        let svc = ServiceConfig::default();
        Self {
            grpc_addr: SocketAddr::from(([127, 0, 0, 1], 50051)),
            http_addr: SocketAddr::from(([127, 0, 0, 1], 8080)),
            limits: svc.limits,
            fit_threads: svc.fit_threads,
            session_ttl: svc.session_ttl,
            default_max_evaluations: svc.defaults.max_evaluations,
            default_budget: svc.defaults.budget,
            drain: Duration::from_secs(5),
            unready_grace: Duration::from_millis(500),
            store: None,
            security: SecurityConfig::default(),
            tls: None,
            replica_id: None,
            max_chunks_per_second: svc.defaults.max_chunks_per_second,
            session_limits: svc.defaults.limits,
        }
    }
}

impl ServeConfig {
    /// Both servers on 127.0.0.1, free ports: for tests and benchmarks.
    pub fn loopback() -> Self {
        Self {
            grpc_addr: SocketAddr::from(([127, 0, 0, 1], 0)),
            http_addr: SocketAddr::from(([127, 0, 0, 1], 0)),
            ..Self::default()
        }
    }
}

/// Why the server could not start.
#[derive(Debug, Error)]
pub enum ServeError {
    /// A listener could not bind (the message says which, and what to try).
    #[error("cannot listen for {what} on {addr} ({flag}): {error}{}", bind_hint(.error, .flag))]
    Bind {
        /// `gRPC` or `HTTP`.
        what: &'static str,
        /// The flag that sets the address.
        flag: &'static str,
        /// The address.
        addr: SocketAddr,
        /// Why (not a `source`: the message already says it).
        error: std::io::Error,
    },
    /// The metrics recorder could not be built.
    #[error("metrics: {0}")]
    Metrics(#[from] metrics_exporter_prometheus::BuildError),
    /// The reflection service could not be built.
    #[error("reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    /// The TLS certificate or key was refused.
    #[error("TLS ({files}): {message}")]
    Tls {
        /// The files.
        files: String,
        /// Why.
        message: String,
    },
    /// Loading the stored sessions failed.
    #[error("loading sessions: {0}")]
    Load(#[from] ServiceError),
}

/// A started server.
#[derive(Debug)]
pub struct RunningServer {
    /// Where gRPC listens.
    pub grpc_addr: SocketAddr,
    /// Where HTTP listens.
    pub http_addr: SocketAddr,
    svc: Service,
    health: HealthReporter,
    ready: Arc<AtomicBool>,
    shutdown: watch::Sender<bool>,
    drain: Duration,
    unready_grace: Duration,
    tasks: Vec<JoinHandle<()>>,
}

/// What to try when a listener cannot bind, for the kinds a person can act on.
fn bind_hint(e: &std::io::Error, flag: &str) -> String {
    use std::io::ErrorKind as K;
    match e.kind() {
        K::AddrInUse => format!(
            "; another process listens there (another sqdm-learner?): stop it or choose \
             another port with {flag}"
        ),
        K::AddrNotAvailable => format!(
            "; no interface of this machine has that address: use 127.0.0.1, 0.0.0.0 or one of \
             its own addresses with {flag}"
        ),
        K::PermissionDenied => {
            format!("; ports below 1024 need privileges: choose a higher port with {flag}")
        }
        _ => String::new(),
    }
}

async fn bind(
    what: &'static str,
    flag: &'static str,
    addr: SocketAddr,
) -> Result<TcpListener, ServeError> {
    TcpListener::bind(addr)
        .await
        .map_err(|error| ServeError::Bind {
            what,
            flag,
            addr,
            error,
        })
}

/// Binds both listeners, spawns the servers and returns at once.
pub async fn start(cfg: ServeConfig) -> Result<RunningServer, ServeError> {
    let grpc_listener = bind("gRPC", "--grpc-addr", cfg.grpc_addr).await?;
    let http_listener = bind("HTTP", "--http-addr", cfg.http_addr).await?;
    let local = |l: &TcpListener, what, flag, addr| {
        l.local_addr().map_err(|error| ServeError::Bind {
            what,
            flag,
            addr,
            error,
        })
    };
    let grpc_addr = local(&grpc_listener, "gRPC", "--grpc-addr", cfg.grpc_addr)?;
    let http_addr = local(&http_listener, "HTTP", "--http-addr", cfg.http_addr)?;

    let metrics = Metrics::new()?;
    let store: Arc<dyn Store> = cfg
        .store
        .clone()
        .unwrap_or_else(|| Arc::new(MemoryStore::new()));
    let svc = Service::new(
        ServiceConfig {
            limits: cfg.limits,
            defaults: SessionDefaults {
                max_evaluations: cfg.default_max_evaluations,
                budget: cfg.default_budget,
                max_chunks_per_second: cfg.max_chunks_per_second,
                limits: cfg.session_limits,
            },
            fit_threads: cfg.fit_threads,
            session_ttl: cfg.session_ttl,
            replica_id: cfg.replica_id.clone(),
        },
        store,
        metrics,
    )?;
    let (shutdown, shutdown_rx) = watch::channel(false);
    let ready = Arc::new(AtomicBool::new(true));

    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<LearnerServer<LearnerService>>().await;
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(crate::proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let guard = Arc::new(Guard::new(cfg.security.clone()));
    let learner = LearnerServer::new(
        LearnerService::new(svc.clone(), shutdown_rx.clone()).with_guard(guard.clone()),
    )
    .max_decoding_message_size(cfg.limits.max_message_bytes);
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = &cfg.tls {
        builder = builder
            .tls_config(tls.server_config())
            .map_err(|e| ServeError::Tls {
                files: tls.describe(),
                message: format!(
                    "{e}: {}",
                    std::error::Error::source(&e).map_or(String::new(), |s| s.to_string())
                ),
            })?;
    }

    let mut stop = shutdown_rx.clone();
    let grpc = tokio::spawn(async move {
        let result = builder
            .add_service(health_service)
            .add_service(reflection)
            .add_service(learner)
            .serve_with_incoming_shutdown(grpc_incoming(grpc_listener), async move {
                let _ = stop.wait_for(|v| *v).await;
            })
            .await;
        if let Err(e) = result {
            tracing::error!("gRPC server failed: {e}");
        }
    });

    let mut stop = shutdown_rx.clone();
    let app = router(HttpState::new(svc.clone(), ready.clone())).layer(
        axum::middleware::from_fn_with_state(guard, Guard::http_views),
    );
    let http = tokio::spawn(async move {
        let result = axum::serve(http_listener, app)
            .with_graceful_shutdown(async move {
                let _ = stop.wait_for(|v| *v).await;
            })
            .await;
        if let Err(e) = result {
            tracing::error!("HTTP server failed: {e}");
        }
    });
    let evict = tokio::spawn(evict_idle_sessions(svc.clone(), shutdown_rx));
    tracing::info!(%grpc_addr, %http_addr, tls = cfg.tls.is_some(), api_keys = cfg.security.api_keys.len(), "sqdm-learner serving");
    Ok(RunningServer {
        grpc_addr,
        http_addr,
        svc,
        health,
        ready,
        shutdown,
        drain: cfg.drain,
        unready_grace: cfg.unready_grace,
        tasks: vec![grpc, http, evict],
    })
}

impl RunningServer {
    /// The service (for in-process inspection, e.g. by tests and benchmarks).
    pub fn service(&self) -> &Service {
        &self.svc
    }

    /// Graceful shutdown: NOT_SERVING and 503 first, then streams end, bounded drain.
    pub async fn shutdown(self) {
        tracing::info!("shutting down");
        self.ready.store(false, Ordering::SeqCst);
        self.health
            .set_service_status("", ServingStatus::NotServing)
            .await;
        self.health
            .set_not_serving::<LearnerServer<LearnerService>>()
            .await;
        tokio::time::sleep(self.unready_grace).await;
        let _ = self.shutdown.send(true);
        self.svc.stop();
        let deadline = tokio::time::Instant::now() + self.drain;
        for mut t in self.tasks {
            if tokio::time::timeout_at(deadline, &mut t).await.is_err() {
                tracing::warn!("drain of {:?} exceeded; aborting", self.drain);
                t.abort();
            }
        }
        tracing::info!("shut down");
    }

    /// Runs until `signal` resolves (see [`shutdown_signal`]), then shuts down gracefully.
    pub async fn wait_for(self, signal: impl std::future::Future<Output = ()>) {
        signal.await;
        self.shutdown().await;
    }

    /// Runs until SIGINT or SIGTERM, then shuts down gracefully. The handlers are installed
    /// only now; a binary should install them before [`start`] and use [`Self::wait_for`].
    pub async fn wait(self) {
        match shutdown_signal() {
            Ok(signal) => self.wait_for(signal).await,
            Err(e) => {
                tracing::error!("cannot install signal handlers: {e}; shutting down");
                self.shutdown().await;
            }
        }
    }
}

/// Installs the SIGINT and SIGTERM handlers now and returns a future that resolves on either.
/// Call it before [`start`]: a signal that arrives between start-up and the first poll of a
/// lazily installed handler would otherwise kill the process with the default disposition.
pub fn shutdown_signal() -> std::io::Result<impl std::future::Future<Output = ()>> {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        let mut term = signal(SignalKind::terminate())?;
        let mut int = signal(SignalKind::interrupt())?;
        Ok(async move {
            tokio::select! {
                _ = term.recv() => {},
                _ = int.recv() => {},
            }
        })
    }
    #[cfg(not(unix))]
    Ok(async {
        let _ = tokio::signal::ctrl_c().await;
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against Nagle's algorithm meeting a delayed ACK (a small prediction held for ~40 ms).
    #[tokio::test]
    async fn accepted_grpc_connections_have_tcp_nodelay_set() {
        use tokio_stream::StreamExt;
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let raw = tokio::net::TcpStream::connect(addr).await.unwrap();
        assert!(
            !raw.nodelay().unwrap(),
            "a plain socket starts with Nagle on"
        );
        let mut incoming = grpc_incoming(listener);
        let accepted = tokio::time::timeout(Duration::from_secs(10), incoming.next())
            .await
            .unwrap()
            .unwrap()
            .unwrap();
        assert!(accepted.nodelay().unwrap());
    }

    #[tokio::test]
    async fn a_taken_port_names_the_listener_the_flag_and_what_to_try() {
        let taken = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = taken.local_addr().unwrap();
        let e = start(ServeConfig {
            http_addr: addr,
            ..ServeConfig::loopback()
        })
        .await
        .unwrap_err()
        .to_string();
        assert!(
            e.starts_with(&format!("cannot listen for HTTP on {addr} (--http-addr): ")),
            "{e}"
        );
        assert!(
            e.contains("another process listens there") && e.ends_with("with --http-addr"),
            "{e}"
        );
    }
}
