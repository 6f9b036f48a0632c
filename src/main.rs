//! The `sqdm-learner` binary: `sqdm-learner serve`.

use std::net::SocketAddr;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use std::path::PathBuf;
use std::sync::Arc;

use sqdm_learner::auth::{RateLimit, Secret, SecurityConfig};
use sqdm_learner::server::{self, ServeConfig};
use sqdm_learner::service::Limits;
use sqdm_learner::session::SessionLimits;
use sqdm_learner::session::budget::MIB;
use sqdm_learner::store::DiskStore;
use sqdm_learner::tls::TlsIdentity;

#[derive(Debug, Parser)]
#[command(
    name = "sqdm-learner",
    version,
    about = "Online GP learner for SQDM scans"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Runs the gRPC and HTTP servers until SIGINT/SIGTERM.
    Serve(ServeArgs),
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum LogFormat {
    Text,
    Json,
}

#[derive(Debug, clap::Args)]
struct ServeArgs {
    /// gRPC listen address.
    #[arg(long, env = "SQDM_GRPC_ADDR", default_value = "127.0.0.1:50051")]
    grpc_addr: SocketAddr,
    /// HTTP listen address (health, metrics, views).
    #[arg(long, env = "SQDM_HTTP_ADDR", default_value = "127.0.0.1:8080")]
    http_addr: SocketAddr,
    /// Live sessions at most.
    #[arg(long, env = "SQDM_MAX_SESSIONS", default_value_t = Limits::default().max_sessions)]
    max_sessions: usize,
    /// Seconds after which an idle session is evicted.
    #[arg(long, env = "SQDM_SESSION_TTL", default_value_t = 3600.0)]
    session_ttl: f64,
    /// Largest gRPC message accepted, bytes.
    #[arg(long, env = "SQDM_MAX_MESSAGE_BYTES", default_value_t = Limits::default().max_message_bytes)]
    max_message_bytes: usize,
    /// Points per Predict request at most.
    #[arg(long, env = "SQDM_MAX_POINTS", default_value_t = Limits::default().max_points)]
    max_points: usize,
    /// Pixels per line a session's grid may have at most (docs/design/limits.md).
    #[arg(long, env = "SQDM_MAX_PIXELS_PER_LINE", default_value_t = SessionLimits::default().max_pixels_per_line)]
    max_pixels_per_line: u32,
    /// Pixels (pixels per line x lines) a session's grid may have at most: bounds its stored
    /// lines and its GSF and PNG views.
    #[arg(long, env = "SQDM_MAX_GRID_PIXELS", default_value_t = SessionLimits::default().max_grid_pixels)]
    max_grid_pixels: u64,
    /// FITC inducing inputs or SSGPR spectral points at most: m grows with the active set
    /// (config.inducing_ratio of it) only up to this.
    #[arg(long, env = "SQDM_MAX_INDUCING", default_value_t = SessionLimits::default().max_inducing)]
    max_inducing: usize,
    /// Memory one session may grow to, MiB (its lines, model, pixel window and largest view,
    /// estimated from its config when it is created and checked again as it grows).
    #[arg(long, env = "SQDM_SESSION_MEMORY_MIB", default_value_t = SessionLimits::default().memory_budget / MIB)]
    session_memory_mib: u64,
    /// Memory all live sessions together may hold, MiB: the sum of their estimated footprints,
    /// charged when a session is created or restored and as it stores lines.
    #[arg(long, env = "SQDM_SERVER_MEMORY_MIB", default_value_t = Limits::default().memory_budget / MIB)]
    server_memory_mib: u64,
    /// Fit worker threads, run below the provisional path's CPU priority (default: available
    /// cores minus one, at least one).
    #[arg(long, env = "SQDM_FIT_THREADS")]
    fit_threads: Option<usize>,
    /// Fit budget of a line that gives none, seconds.
    #[arg(long, env = "SQDM_DEFAULT_BUDGET_SECONDS", default_value_t = 9.5)]
    default_budget_seconds: f64,
    /// CG evaluations per fit of a session that gives none.
    #[arg(long, env = "SQDM_DEFAULT_MAX_EVALUATIONS", default_value_t = 100)]
    default_max_evaluations: u32,
    /// At most this long to drain in-flight requests at shutdown, seconds.
    #[arg(long, env = "SQDM_DRAIN_SECONDS", default_value_t = 5.0)]
    drain_seconds: f64,
    /// At shutdown, seconds of 503 / NOT_SERVING before the listeners close.
    #[arg(long, env = "SQDM_UNREADY_GRACE_SECONDS", default_value_t = 0.5)]
    unready_grace_seconds: f64,
    /// Keep sessions in this directory (redb file `sessions.redb`, mode 0600); a restarted
    /// server restores them. Without it sessions live in memory only.
    #[arg(long, env = "SQDM_DATA_DIR")]
    data_dir: Option<PathBuf>,
    /// Memory the session store (--data-dir) may keep as its page cache, MiB.
    #[arg(long, env = "SQDM_STORE_CACHE_MIB", default_value_t = 32, value_parser = clap::value_parser!(u32).range(1..=65536))]
    store_cache_mib: u32,
    /// API key required (as gRPC metadata `authorization: Bearer <key>`) to create and list
    /// sessions and for the HTTP session views.
    #[arg(
        long,
        env = "SQDM_API_KEY",
        hide_env_values = true,
        conflicts_with = "api_key_file"
    )]
    api_key: Option<Secret>,
    /// File of API keys, one per line (`#` comments allowed).
    #[arg(long, env = "SQDM_API_KEY_FILE")]
    api_key_file: Option<PathBuf>,
    /// Live sessions per API key (without keys only --max-sessions applies); 0 = no limit.
    #[arg(long, env = "SQDM_MAX_SESSIONS_PER_KEY", default_value_t = 16)]
    max_sessions_per_key: usize,
    /// Requests per second per session (every call and Scan line); 0 = unlimited.
    #[arg(long, env = "SQDM_SESSION_RATE", default_value_t = 200.0)]
    session_rate: f64,
    /// Requests per second per API key for CreateSession and ListSessions; 0 = unlimited.
    #[arg(long, env = "SQDM_KEY_RATE", default_value_t = 20.0)]
    key_rate: f64,
    /// Burst of both rate limits (requests at once from a full bucket).
    #[arg(long, env = "SQDM_RATE_BURST", default_value_t = 100)]
    rate_burst: u32,
    /// TLS certificate chain for the gRPC listener, PEM (needs --tls-key).
    #[arg(long, env = "SQDM_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// TLS private key, PEM.
    #[arg(long, env = "SQDM_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// This replica's id (1-16 of [a-z0-9], e.g. `r0`), prefixed to every new session id as
    /// `<id>-...` so a router sends each session's calls to the replica holding it
    /// (deploy/README.md). Without it ids carry no replica.
    #[arg(long, env = "SQDM_REPLICA_ID")]
    replica_id: Option<String>,
    /// Log format.
    #[arg(long, env = "SQDM_LOG_FORMAT", value_enum, default_value = "text")]
    log_format: LogFormat,
}

fn seconds(name: &str, v: f64) -> anyhow::Result<Duration> {
    Duration::try_from_secs_f64(v)
        .with_context(|| format!("--{name} must be >= 0 and finite, got {v}"))
}

fn rate(name: &str, per_second: f64, burst: u32) -> anyhow::Result<Option<RateLimit>> {
    anyhow::ensure!(
        per_second.is_finite() && per_second >= 0.0,
        "--{name} must be >= 0 and finite, got {per_second}"
    );
    anyhow::ensure!(burst >= 1, "--rate-burst must be >= 1");
    Ok((per_second > 0.0).then_some(RateLimit { per_second, burst }))
}

fn security(args: &ServeArgs) -> anyhow::Result<SecurityConfig> {
    let mut api_keys = Vec::new();
    if let Some(k) = &args.api_key {
        anyhow::ensure!(!k.expose().trim().is_empty(), "--api-key must not be empty");
        api_keys.push(Secret::new(k.expose().trim()));
    }
    if let Some(p) = &args.api_key_file {
        api_keys.extend(SecurityConfig::read_key_file(p)?);
    }
    Ok(SecurityConfig {
        api_keys,
        max_sessions_per_key: args.max_sessions_per_key,
        session_rate: rate("session-rate", args.session_rate, args.rate_burst)?,
        key_rate: rate("key-rate", args.key_rate, args.rate_burst)?,
    })
}

fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt().with_env_filter(filter);
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

async fn serve(args: ServeArgs) -> anyhow::Result<()> {
    // A zero here would start a server that refuses every session, message or fit.
    for (flag, v) in [
        ("--max-sessions", args.max_sessions),
        ("--max-message-bytes", args.max_message_bytes),
        ("--max-points", args.max_points),
        ("--max-pixels-per-line", args.max_pixels_per_line as usize),
        (
            "--max-grid-pixels",
            args.max_grid_pixels.min(usize::MAX as u64) as usize,
        ),
        ("--max-inducing", args.max_inducing),
        (
            "--session-memory-mib",
            args.session_memory_mib.min(usize::MAX as u64) as usize,
        ),
        (
            "--server-memory-mib",
            args.server_memory_mib.min(usize::MAX as u64) as usize,
        ),
        (
            "--default-max-evaluations",
            args.default_max_evaluations as usize,
        ),
    ] {
        anyhow::ensure!(v >= 1, "{flag} must be >= 1, got {v}");
    }
    let mut cfg = ServeConfig {
        grpc_addr: args.grpc_addr,
        http_addr: args.http_addr,
        limits: Limits {
            max_sessions: args.max_sessions,
            max_message_bytes: args.max_message_bytes,
            max_points: args.max_points,
            memory_budget: args
                .server_memory_mib
                .checked_mul(MIB)
                .context("--server-memory-mib is too large")?,
        },
        session_ttl: seconds("session-ttl", args.session_ttl)?,
        default_budget: seconds("default-budget-seconds", args.default_budget_seconds)?,
        default_max_evaluations: args.default_max_evaluations,
        drain: seconds("drain-seconds", args.drain_seconds)?,
        unready_grace: seconds("unready-grace-seconds", args.unready_grace_seconds)?,
        session_limits: SessionLimits {
            max_pixels_per_line: args.max_pixels_per_line,
            max_grid_pixels: args.max_grid_pixels,
            max_inducing: args.max_inducing,
            max_points: args.max_points,
            memory_budget: args
                .session_memory_mib
                .checked_mul(MIB)
                .context("--session-memory-mib is too large")?,
        },
        ..ServeConfig::default()
    };
    if let Some(r) = &args.replica_id {
        sqdm_learner::service::check_replica_id(r).context("--replica-id")?;
        cfg.replica_id = Some(r.clone());
    }
    if let Some(n) = args.fit_threads {
        anyhow::ensure!(n >= 1, "--fit-threads must be >= 1");
        cfg.fit_threads = n;
    }
    cfg.security = security(&args)?;
    if let (Some(c), Some(k)) = (&args.tls_cert, &args.tls_key) {
        cfg.tls = Some(TlsIdentity::from_files(c, k)?);
    }
    if let Some(dir) = &args.data_dir {
        let store = DiskStore::open_with_cache(dir, (args.store_cache_mib as usize) << 20)
            .map_err(|e| anyhow::anyhow!("opening the session store: {e}"))?;
        tracing::info!(path = %store.path().display(), "session store opened");
        cfg.store = Some(Arc::new(store));
    }
    // Before binding: a SIGTERM right after start-up must drain, not kill.
    let signal = server::shutdown_signal().context("installing signal handlers")?;
    let running = server::start(cfg)
        .await
        .context("cannot start the server")?;
    running.wait_for(signal).await;
    Ok(())
}

/// Large blocks (a fit's n x m matrices, a line's views) go straight to the kernel and back.
/// glibc otherwise raises its mmap threshold after the first such block is freed and serves the
/// next ones from per-thread heaps it seldom returns: with fits on several threads the resident
/// set then creeps up for hours (docs/results/soak). A fixed threshold keeps it flat for about
/// 4 % more CPU per line; glibc's own `MALLOC_MMAP_THRESHOLD_` still wins when it is set.
fn fix_mmap_threshold() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if std::env::var_os("MALLOC_MMAP_THRESHOLD_").is_none() {
        // SAFETY: mallopt only sets an allocator parameter; it runs before any other thread.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 128 * 1024);
        }
    }
}

fn main() -> std::process::ExitCode {
    fix_mmap_threshold();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Serve(args) => {
            init_logging(args.log_format);
            tokio::runtime::Runtime::new()
                .context("starting the tokio runtime")
                .and_then(|rt| rt.block_on(serve(args)))
        }
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", sqdm_learner::cli::describe(e.as_ref()));
            std::process::ExitCode::FAILURE
        }
    }
}
