//! Load test: N simulated microscopes stream lines to one learner for a bounded time.
//!
//! Each microscope scans a seeded random surface: it sends the surface's reference line plus
//! measurement-like noise every `line_period_s`, with budget = half the period (the backward
//! scan) unless set, and times the PROVISIONAL and REFINED answers. A REFINED answer is on time
//! if it arrives within the budget, late if it arrives after (the client waits on until most of
//! the rest of the period), missing if it never comes (the server skipped the fit or withheld a
//! late result; the next prediction's `FitSummary` says which). When a microscope's image is
//! complete it closes the session and starts the next image. A transient failure (a restart, a
//! replica down behind the router) is counted as an error and the session resumed with bounded
//! backoff.
//!
//! Some microscopes may stream their counted lines as pixel chunks instead (`pixel_microscopes`):
//! each line goes out in chunks spread over the forward scan (the period minus the budget), each
//! chunk awaits its `PixelPrediction`, and the chunk that completes the line starts its budget.
//! One microscope may drop its stream mid-line and resume later (`disconnect_at_s`). Every resume
//! checks what the server kept: acknowledged lines (a prediction or `LastLineStored` came for
//! them) and acknowledged pixels (their chunk's `PixelPrediction` came) the server no longer holds
//! are counted as lost. With `events_path` each counted line, error and resume is also written
//! as one JSON record with its Unix time, for a long run's analysis (`scripts/soak.sh`).
//!
//! What a lab reads off it: the on-time fraction of refined predictions, the provisional p50/p99,
//! CG evaluations per refined prediction, and the server's CPU per line (from its /metrics
//! `process_cpu_seconds_total`, when a metrics URL is known). [`Preset`]s give R1- and R2-like
//! sizes at line periods from real scan times.

use std::io::Write;
use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use hdrhistogram::Histogram;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};
use sqdm_learner_client::proto::{self, GridGeometry, SessionConfig};
use sqdm_learner_client::{
    ClientError, LearnerSession, ReconnectPolicy, ScanEvent, ScanStream, scan_line,
};
use thiserror::Error;
use tokio::sync::Mutex;

use crate::learner::LearnerClient;
use crate::plant::{Dip, PlantConfig, SimRng};
use crate::source::Source;
use crate::step::{self, LineAnswers, Timed};
use crate::surface::{Grid, Surface, SurfaceConfig, SurfaceError, SurfaceKind};

/// Why the load test could not run (failed calls during it are counted, not returned).
#[derive(Debug, Error)]
pub enum LoadError {
    /// A server that is not on loopback without `--allow-remote`.
    #[error("{0} is not a loopback address; pass --allow-remote to load a remote server")]
    NotLoopback(String),
    /// A source the learner does not compute.
    #[error("the load test needs a learner method (fitc, ssgpr, ...), not {0}")]
    NotALearnerMethod(Source),
    /// A setting out of range (the message names it).
    #[error("{0}")]
    Config(String),
    /// A microscope's surface could not be built.
    #[error(transparent)]
    Surface(#[from] SurfaceError),
}

/// Load-test parameters.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoadConfig {
    /// Concurrent microscopes.
    pub microscopes: usize,
    /// How long to run, s.
    pub duration_s: f64,
    /// Time between two lines of one microscope, s; the budget is half of it.
    pub line_period_s: f64,
    /// Pixels per line and lines per image.
    pub pixels: usize,
    /// Learner method.
    pub method: Source,
    /// Noise added to each line, V.
    pub noise_v: f64,
    /// Seeds the surfaces and noise.
    pub seed: u64,
    /// Fit budget per line, s; `None`: half the line period.
    pub budget_s: Option<f64>,
    /// CG evaluations per fit; 0: the server's default.
    pub max_evaluations: u32,
    /// The server's HTTP address, to read its CPU time from /metrics before and after.
    pub metrics_addr: Option<SocketAddr>,
    /// Lines at the start of each image sent every `min(budget, 1 s)` and not counted, so the
    /// counted lines see a full active set (FITC's 5 lines) within a short run.
    pub warmup_lines: usize,
    /// How many microscopes (the first ones) stream their counted lines as pixel chunks; the
    /// first line of each image and the warm-up lines still go as lines.
    pub pixel_microscopes: usize,
    /// Pixels per chunk of a pixel-streaming microscope.
    pub pixel_chunk: usize,
    /// Microscope 0 drops its stream (mid-line when it streams pixels) at its first line this
    /// long after the start, and resumes `disconnect_for_s` later; `None`: never.
    pub disconnect_at_s: Option<f64>,
    /// How long the dropped stream stays away, s.
    pub disconnect_for_s: f64,
    /// One JSON record per counted line, error and resume is appended here; `None`: none.
    pub events_path: Option<PathBuf>,
}

impl Default for LoadConfig {
    fn default() -> Self {
        Self {
            microscopes: 4,
            duration_s: 10.0,
            line_period_s: 1.0,
            pixels: 32,
            method: Source::FITC,
            noise_v: 2e-4,
            seed: 1,
            budget_s: None,
            max_evaluations: 0,
            metrics_addr: None,
            warmup_lines: 0,
            pixel_microscopes: 0,
            pixel_chunk: 20,
            disconnect_at_s: None,
            disconnect_for_s: 5.0,
            events_path: None,
        }
    }
}

/// Scan sizes and speeds of the paper's two settings, line periods from real scan times.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
pub enum Preset {
    /// R1: 63 x 63 pixels, a 5 min image: 4.76 s lines (budget 2.38 s); FITC on 5 lines is
    /// n = 315 training points.
    R1,
    /// R2: 200 x 200 pixels, a 45 min image: 13.5 s lines (budget 6.75 s); n = 1000.
    R2,
}

impl Preset {
    /// (pixels per line and lines, line period s).
    pub fn size_and_period(self) -> (usize, f64) {
        match self {
            Self::R1 => (63, 300.0 / 63.0),
            Self::R2 => (200, 2700.0 / 200.0),
        }
    }
}

impl LoadConfig {
    /// The fit budget of each line, s.
    pub fn budget(&self) -> f64 {
        self.budget_s.unwrap_or(self.line_period_s / 2.0)
    }
}

/// Load-test results.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LoadReport {
    /// The config.
    pub config: LoadConfig,
    /// Lines sent.
    pub lines: u64,
    /// Lines per second over all microscopes.
    pub lines_per_second: f64,
    /// Provisional latency p50/p99/max, ms.
    pub provisional_ms: [f64; 3],
    /// The server's own provisional latency over the measured lines (from its
    /// `sqdm_provisional_latency_seconds` histogram: line received -> prediction handed to the
    /// stream), p50 and p99 as the upper bounds of their buckets, ms; beside the client's figure
    /// it tells the server's time from transport and client scheduling. `None` without
    /// `metrics_addr` samples.
    pub server_provisional_ms: Option<[f64; 2]>,
    /// Refined latency p50/p99/max (lines whose refined answer came), ms.
    pub refined_ms: [f64; 3],
    /// Lines whose refined prediction did not arrive within the budget (late + missing).
    pub deadlines_missed: u64,
    /// Lines with a next line to predict (the denominator of the fractions).
    pub predicted_lines: u64,
    /// Refined predictions that arrived within the budget.
    pub refined_on_time: u64,
    /// Refined predictions that arrived after the budget.
    pub refined_late: u64,
    /// Lines whose refined prediction never came.
    pub refined_missing: u64,
    /// refined_on_time / predicted_lines.
    pub on_time_fraction: f64,
    /// Slack of the on-time ones (budget minus arrival) p50, min and max, ms.
    pub slack_ms: [f64; 3],
    /// On-time refined predictions of fits the deadline cut (not shared ones, which end at their
    /// share) that still arrived more than 5 % of the budget early (time wasted without reason:
    /// the target is 0).
    pub cut_early: u64,
    /// The first few of those: slack and the server's `FitSummary.reason` (how far before the
    /// deadline the fit stopped, and what the next evaluation would have cost).
    pub cut_early_samples: Vec<String>,
    /// CG evaluations per refined prediction, mean and p50.
    pub evaluations_per_fit: [f64; 2],
    /// Refined predictions whose fit was cut to a fair share (the server was loaded).
    pub shared_fits: u64,
    /// Fits the server reported skipped or late (the status in the next prediction).
    pub reported_skipped: u64,
    /// As above, late (withheld).
    pub reported_late: u64,
    /// Server CPU per line sent (warm-up lines included: their fits ran too), ms (from
    /// /metrics; 0 when no metrics address).
    pub server_cpu_ms_per_line: f64,
    /// Lines sent, warm-up lines included.
    pub lines_sent: u64,
    /// Failed calls (each also ends that microscope's current image) and rejected lines.
    pub errors: u64,
    /// The first few error messages.
    pub error_samples: Vec<String>,
    /// Wall time, s.
    pub elapsed_s: f64,
    /// Pixel chunks sent (by the pixel-streaming microscopes).
    pub pixel_chunks: u64,
    /// Pixel chunks answered with their `PixelPrediction` before the next chunk was due.
    pub pixel_answered: u64,
    /// Pixel chunk latency p50/p99/max (answered ones), ms.
    pub pixel_ms: [f64; 3],
    /// Stream resumes (after a transient failure or the deliberate disconnect).
    pub resumes: u64,
    /// Acknowledged lines the server no longer held when a stream resumed.
    pub lines_lost: u64,
    /// Acknowledged pixels of a line in progress the server no longer held when a stream resumed.
    pub pixels_lost: u64,
    /// Acknowledged lines the session did not hold when its image ended (each resume resends
    /// what the server lacks, so this is 0 unless the server lost some for good).
    pub lines_missing_at_close: u64,
}

#[derive(Default)]
struct Tally {
    provisional: Option<Histogram<u64>>,
    refined: Option<Histogram<u64>>,
    slack: Option<Histogram<u64>>,
    evals: Option<Histogram<u64>>,
    lines: u64,
    warmup: u64,
    predicted: u64,
    on_time: u64,
    late: u64,
    missing: u64,
    shared: u64,
    cut_early: u64,
    cut_early_samples: Vec<String>,
    reported_skipped: u64,
    reported_late: u64,
    errors: u64,
    samples: Vec<String>,
    pixel_latency: Option<Histogram<u64>>,
    pixel_chunks: u64,
    pixel_answered: u64,
    resumes: u64,
    lines_lost: u64,
    pixels_lost: u64,
    lines_missing_at_close: u64,
    events: Option<std::io::BufWriter<std::fs::File>>,
}

impl Tally {
    fn error(&mut self, e: String) {
        self.event(serde_json::json!({"kind": "error", "message": e}));
        self.errors += 1;
        if self.samples.len() < 5 {
            self.samples.push(e);
        }
    }

    /// Appends `record` with the Unix time to the events file, if any (flushed at once: a run
    /// cut short keeps what it saw).
    fn event(&mut self, mut record: serde_json::Value) {
        let Some(w) = self.events.as_mut() else {
            return;
        };
        let t = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        record["t"] = serde_json::json!(t);
        let ok = writeln!(w, "{record}").and_then(|_| w.flush());
        if ok.is_err() {
            // The run goes on; the file is incomplete, which the next write would not fix.
            self.events = None;
        }
    }
}

/// Refuses anything but loopback unless `allow_remote`.
pub fn check_loopback(url: &str, allow_remote: bool) -> Result<(), LoadError> {
    if allow_remote {
        return Ok(());
    }
    let rest = url.split("://").nth(1).unwrap_or(url);
    let host = rest.split('/').next().unwrap_or("");
    let host = if let Some(h) = host.strip_prefix('[') {
        h.split(']').next().unwrap_or("")
    } else {
        host.rsplit_once(':').map(|(h, _)| h).unwrap_or(host)
    };
    let ok = host == "localhost"
        || host
            .parse::<IpAddr>()
            .map(|a| a.is_loopback())
            .unwrap_or(false);
    if ok {
        Ok(())
    } else {
        Err(LoadError::NotLoopback(url.to_string()))
    }
}

impl LoadConfig {
    /// Refuses settings the test cannot run with, naming the field.
    pub fn check(&self) -> Result<(), LoadError> {
        // Named as the flags are (--microscopes, --duration, --line-period).
        if self.microscopes == 0 {
            return Err(LoadError::Config("microscopes must be >= 1, got 0".into()));
        }
        for (name, v) in [
            ("duration", self.duration_s),
            ("line period", self.line_period_s),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(LoadError::Config(format!("{name} must be > 0 s, got {v}")));
            }
        }
        let b = self.budget();
        if !(b > 0.0 && b <= self.line_period_s) {
            return Err(LoadError::Config(format!(
                "budget_s must be in (0, line_period_s], got {b}"
            )));
        }
        if self.method.method().is_none() {
            return Err(LoadError::NotALearnerMethod(self.method));
        }
        if self.pixel_microscopes > self.microscopes {
            return Err(LoadError::Config(format!(
                "pixel microscopes must be <= microscopes ({}), got {}",
                self.microscopes, self.pixel_microscopes
            )));
        }
        if self.pixel_chunk == 0 {
            return Err(LoadError::Config("pixel chunk must be >= 1, got 0".into()));
        }
        if let Some(at) = self.disconnect_at_s {
            if !(at >= 0.0 && at.is_finite()) {
                return Err(LoadError::Config(format!(
                    "disconnect at must be >= 0 s, got {at}"
                )));
            }
        }
        if !(self.disconnect_for_s >= 0.0 && self.disconnect_for_s.is_finite()) {
            return Err(LoadError::Config(format!(
                "disconnect for must be >= 0 s, got {}",
                self.disconnect_for_s
            )));
        }
        Ok(())
    }
}

/// Runs the load test against `client`.
pub async fn run(client: LearnerClient, cfg: LoadConfig) -> Result<LoadReport, LoadError> {
    cfg.check()?;
    let method = cfg
        .method
        .method()
        .ok_or(LoadError::NotALearnerMethod(cfg.method))?;
    let plant = PlantConfig::default();
    let histogram = || {
        Histogram::new_with_bounds(1, 600_000_000, 3)
            .map_err(|e| LoadError::Config(format!("latency histogram: {e}")))
    };
    let events = match &cfg.events_path {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(p)
                .map_err(|e| LoadError::Config(format!("events file {}: {e}", p.display())))?,
        )),
        None => None,
    };
    let tally = Arc::new(Mutex::new(Tally {
        events,
        pixel_latency: Some(histogram()?),
        provisional: Some(histogram()?),
        refined: Some(histogram()?),
        slack: Some(histogram()?),
        evals: Some(
            Histogram::new_with_bounds(1, 1_000_000, 3)
                .map_err(|e| LoadError::Config(format!("evaluations histogram: {e}")))?,
        ),
        ..Default::default()
    }));
    let cpu0 = match cfg.metrics_addr {
        Some(a) => server_cpu_seconds(a).await,
        None => None,
    };
    let start = Instant::now();
    // The server's provisional histogram once every microscope is past its warm-up lines (their
    // first conditionings are full ones), so its quantiles cover what the client's do.
    let warm_total = (cfg.microscopes * cfg.warmup_lines) as u64;
    let baseline = cfg.metrics_addr.map(|a| {
        let tally = tally.clone();
        tokio::spawn(async move {
            while tally.lock().await.warmup < warm_total {
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            scrape(a).await
        })
    });
    let end = start + Duration::from_secs_f64(cfg.duration_s.max(0.0));
    let mut tasks = Vec::new();
    for m in 0..cfg.microscopes {
        let surface = Surface::build(
            &SurfaceConfig {
                kind: SurfaceKind::Random,
                pixels_x: Some(cfg.pixels.max(2)),
                seed: cfg.seed.wrapping_add(m as u64),
                ..Default::default()
            },
            &plant,
        )?;
        let (client, tally, cfg) = (client.clone(), tally.clone(), cfg.clone());
        tasks.push(tokio::spawn(async move {
            microscope(client, surface, method, cfg, m as u64, start, end, tally).await
        }));
    }
    for t in tasks {
        let _ = t.await;
    }
    let elapsed = start.elapsed().as_secs_f64();
    let after = match cfg.metrics_addr {
        Some(a) => scrape(a).await,
        None => None,
    };
    let cpu1 = after.as_deref().and_then(cpu_seconds);
    let before = match baseline {
        // A run that ended inside the warm-up never took its baseline.
        Some(b) if b.is_finished() => b.await.ok().flatten(),
        Some(b) => {
            b.abort();
            None
        }
        None => None,
    };
    let server_provisional = before
        .zip(after)
        .and_then(|(b, a)| server_provisional_bounds(&b, &a));
    let t = tally.lock().await;
    let q = |h: &Option<Histogram<u64>>| {
        h.as_ref()
            .filter(|h| !h.is_empty())
            .map(|h| {
                [
                    h.value_at_quantile(0.5) as f64 / 1e3,
                    h.value_at_quantile(0.99) as f64 / 1e3,
                    h.max() as f64 / 1e3,
                ]
            })
            .unwrap_or([0.0; 3])
    };
    Ok(LoadReport {
        config: cfg,
        lines: t.lines,
        lines_per_second: t.lines as f64 / elapsed.max(1e-9),
        provisional_ms: q(&t.provisional),
        refined_ms: q(&t.refined),
        deadlines_missed: t.late + t.missing,
        predicted_lines: t.predicted,
        refined_on_time: t.on_time,
        refined_late: t.late,
        refined_missing: t.missing,
        on_time_fraction: t.on_time as f64 / t.predicted.max(1) as f64,
        slack_ms: t
            .slack
            .as_ref()
            .filter(|h| !h.is_empty())
            .map(|h| {
                [
                    h.value_at_quantile(0.5) as f64 / 1e3,
                    h.min() as f64 / 1e3,
                    h.max() as f64 / 1e3,
                ]
            })
            .unwrap_or([0.0; 3]),
        server_provisional_ms: server_provisional,
        cut_early: t.cut_early,
        cut_early_samples: t.cut_early_samples.clone(),
        evaluations_per_fit: t
            .evals
            .as_ref()
            .filter(|h| !h.is_empty())
            // Recorded + 1 (the histogram's floor is 1).
            .map(|h| [h.mean() - 1.0, h.value_at_quantile(0.5) as f64 - 1.0])
            .unwrap_or([0.0; 2]),
        shared_fits: t.shared,
        reported_skipped: t.reported_skipped,
        reported_late: t.reported_late,
        server_cpu_ms_per_line: match (cpu0, cpu1) {
            (Some(a), Some(b)) if t.lines + t.warmup > 0 => {
                (b - a) * 1e3 / (t.lines + t.warmup) as f64
            }
            _ => 0.0,
        },
        lines_sent: t.lines + t.warmup,
        errors: t.errors,
        error_samples: t.samples.clone(),
        elapsed_s: elapsed,
        pixel_chunks: t.pixel_chunks,
        pixel_answered: t.pixel_answered,
        pixel_ms: q(&t.pixel_latency),
        resumes: t.resumes,
        lines_lost: t.lines_lost,
        pixels_lost: t.pixels_lost,
        lines_missing_at_close: t.lines_missing_at_close,
    })
}

/// The session config of one microscope's image.
fn session_config(
    g: &Grid,
    method: proto::Method,
    max_evaluations: u32,
    id: u64,
    image: u64,
) -> SessionConfig {
    SessionConfig {
        grid: Some(GridGeometry {
            pixels_per_line: g.width as u32,
            lines: g.height as u32,
            pitch_x: g.pitch_x_nm,
            pitch_y: g.pitch_y_nm,
            origin_x: 0.0,
            origin_y: 0.0,
        }),
        dip: proto::Dip::VPlus as i32,
        method: method as i32,
        max_evaluations,
        seed: id,
        label: format!("load-{id}-{image}"),
        ..Default::default()
    }
}

/// One microscope: image after image until `end`.
#[allow(clippy::too_many_arguments)]
async fn microscope(
    client: LearnerClient,
    surface: Surface,
    method: proto::Method,
    cfg: LoadConfig,
    id: u64,
    start: Instant,
    end: Instant,
    tally: Arc<Mutex<Tally>>,
) {
    let mut rng = SimRng::seed_from_u64(cfg.seed ^ (id << 32));
    let noise = Normal::new(0.0, cfg.noise_v.max(0.0)).ok();
    let g = surface.grid;
    let reference = surface.reference(Dip::Plus);
    let mut image = 0u64;
    let mut disconnect_at = cfg
        .disconnect_at_s
        .filter(|_| id == 0)
        .map(|s| start + Duration::from_secs_f64(s));
    while Instant::now() < end {
        let config = session_config(&g, method, cfg.max_evaluations, id, image);
        let mut session = match LearnerSession::create(client.clone(), config).await {
            Ok(s) => s,
            Err(e) => {
                tally.lock().await.error(e.to_string());
                tokio::time::sleep(Duration::from_millis(200)).await;
                continue;
            }
        };
        let mut st = ImageState {
            id,
            image,
            pixels: (id as usize) < cfg.pixel_microscopes,
            sent: Vec::with_capacity(g.height),
            acked_lines: 0,
            disconnect_at,
        };
        image += 1;
        let mut noisy = |line: usize| -> Vec<f64> {
            reference[line * g.width..(line + 1) * g.width]
                .iter()
                .map(|v| v + noise.map(|n| n.sample(&mut rng)).unwrap_or(0.0))
                .collect()
        };
        if let Err(e) = scan_image(&session, &g, &cfg, end, &tally, &mut noisy, &mut st).await {
            tally.lock().await.error(e.to_string());
        }
        disconnect_at = st.disconnect_at;
        // Every acknowledged line should be held (each resume resent what the server lacked).
        // Lines sent but not acknowledged yet may still be in flight, so they are not judged.
        if let Ok(info) = session.info().await {
            let missing = st.acked_lines.saturating_sub(info.lines_received);
            let mut t = tally.lock().await;
            t.lines_missing_at_close += u64::from(missing);
            t.event(serde_json::json!({
                "kind": "image_end", "microscope": id, "image": st.image,
                "lines_sent": st.sent.len(), "acked_lines": st.acked_lines,
                "lines_held": info.lines_received,
            }));
        }
        // Closing is a courtesy (the server evicts idle sessions); a failure is not counted.
        let _ = session.close().await;
    }
}

/// What one image's scan knows of the server's copy, to tell lost data from resent data.
struct ImageState {
    id: u64,
    image: u64,
    /// Whether counted lines go out as pixel chunks.
    pixels: bool,
    /// Lines sent so far (a resume resends those past what the server holds).
    sent: Vec<proto::ScanLine>,
    /// Every line below this was acknowledged (a prediction of the next line came).
    acked_lines: u32,
    /// When this microscope drops its stream once; taken when done.
    disconnect_at: Option<Instant>,
}

impl ImageState {
    fn acked(&mut self, line: u32, answers: &LineAnswers) {
        if answers.provisional.is_some() || answers.refined.is_some() {
            self.acked_lines = self.acked_lines.max(line + 1);
        }
    }

    /// Whether the deliberate disconnect is due now (true once).
    fn disconnect_due(&mut self) -> bool {
        let due = self.disconnect_at.is_some_and(|t| Instant::now() >= t);
        if due {
            self.disconnect_at = None;
        }
        due
    }
}

/// Drops the session's stream (the server sees the client go) and waits `disconnect_for_s`.
async fn disconnect(
    stream: &mut ScanStream,
    cfg: &LoadConfig,
    st: &ImageState,
    line: u32,
    tally: &Mutex<Tally>,
) {
    stream.disconnect();
    tally.lock().await.event(serde_json::json!({
        "kind": "disconnect", "microscope": st.id, "image": st.image, "line": line,
        "for_s": cfg.disconnect_for_s,
    }));
    tokio::time::sleep(Duration::from_secs_f64(cfg.disconnect_for_s)).await;
}

/// Re-opens the stream with bounded backoff (until the run's end) and resends the lines the
/// server lacks; counts acknowledged lines it no longer held.
async fn resume(
    session: &mut ScanStream,
    st: &ImageState,
    end: Instant,
    tally: &Mutex<Tally>,
    why: &str,
) -> Result<proto::ScanOpened, ClientError> {
    let policy = ReconnectPolicy {
        deadline: end
            .saturating_duration_since(Instant::now())
            .max(Duration::from_secs(1)),
        max_attempts: u32::MAX,
        ..ReconnectPolicy::default()
    };
    let opened = session.resume(&policy, &st.sent).await?;
    let lost = st.acked_lines.saturating_sub(opened.lines_received);
    let mut t = tally.lock().await;
    t.resumes += 1;
    t.lines_lost += u64::from(lost);
    t.event(serde_json::json!({
        "kind": "resume", "microscope": st.id, "image": st.image, "why": why,
        "lines_received": opened.lines_received, "acked_lines": st.acked_lines,
        "lines_lost": lost, "lines_sent": st.sent.len(),
    }));
    Ok(opened)
}

/// Streams one image's lines, one every `line_period_s`, until the image or the time is up.
#[allow(clippy::too_many_arguments)]
async fn scan_image(
    session: &LearnerSession,
    g: &Grid,
    cfg: &LoadConfig,
    end: Instant,
    tally: &Mutex<Tally>,
    noisy: &mut impl FnMut(usize) -> Vec<f64>,
    st: &mut ImageState,
) -> Result<(), ClientError> {
    let budget = cfg.budget();
    // A refined prediction after the budget is late: wait for one until 80 % of the rest of the
    // period (the next line goes out on time regardless).
    let wait = budget + 0.8 * (cfg.line_period_s - budget);
    let session = &mut session.open().await?;
    let warm_budget = budget.min(1.0);
    for line in 0..g.height {
        let t_line = Instant::now();
        if t_line >= end {
            break;
        }
        let warm = line < cfg.warmup_lines && line + 1 < g.height;
        // The first line goes whole: no model yet to answer its chunks.
        let pixelwise = st.pixels && !warm && line > 0;
        let values = noisy(line);
        // The last line has no next line to predict.
        let last = line + 1 == g.height;
        let (answers, t_sent) = if pixelwise {
            pixel_line(
                session,
                st,
                line as u32,
                values,
                t_line,
                cfg,
                end,
                last,
                tally,
            )
            .await?
        } else {
            let l = scan_line(line as u32, values, if warm { warm_budget } else { budget });
            st.sent.push(l.clone());
            let until = t_line + Duration::from_secs_f64(if warm { warm_budget } else { wait });
            let answers = match line_step(session, l, last, t_line, until).await {
                Ok(a) => a,
                // A restart or a replica down: re-open and resend what the server lacks; this
                // line counts as missed.
                Err(e) if e.is_transient() => {
                    tally
                        .lock()
                        .await
                        .error(format!("line {line}: {e}; resuming"));
                    resume(session, st, end, tally, "transient").await?;
                    LineAnswers::default()
                }
                Err(e) => return Err(e),
            };
            if !st.pixels && !warm && st.disconnect_due() {
                disconnect(session, cfg, st, line as u32, tally).await;
                resume(session, st, end, tally, "disconnect").await?;
            }
            (answers, t_line)
        };
        st.acked(line as u32, &answers);
        if warm {
            tally.lock().await.warmup += 1;
            let until = t_line + Duration::from_secs_f64(warm_budget);
            tokio::time::sleep_until(tokio::time::Instant::from_std(until.min(end))).await;
            continue;
        }
        let mut t = tally.lock().await;
        t.lines += 1;
        if !last {
            t.predicted += 1;
            let us = |d: Duration| (d.as_micros() as u64).max(1);
            let budget_d = Duration::from_secs_f64(budget);
            let mut on_time = false;
            if let Some(p) = &answers.provisional {
                if let Some(h) = t.provisional.as_mut() {
                    let _ = h.record(us(p.after));
                }
                // The fit before this line, as the server reports it.
                match p.prediction.fit.as_ref().map(|f| f.status()) {
                    Some(proto::FitStatus::Skipped) => t.reported_skipped += 1,
                    Some(proto::FitStatus::Late) => t.reported_late += 1,
                    _ => {}
                }
            }
            match &answers.refined {
                Some(r) => {
                    if let Some(h) = t.refined.as_mut() {
                        let _ = h.record(us(r.after));
                    }
                    if r.after <= budget_d {
                        on_time = true;
                        t.on_time += 1;
                        let slack = budget_d - r.after;
                        if let Some(h) = t.slack.as_mut() {
                            let _ = h.record(us(slack));
                        }
                        // A shared fit ends early by design (its share); a cut one should not.
                        let cut = r
                            .prediction
                            .fit
                            .as_ref()
                            .is_some_and(|f| f.status() == proto::FitStatus::Cut);
                        if cut && slack > budget_d / 20 {
                            t.cut_early += 1;
                            if t.cut_early_samples.len() < 5 {
                                let why = r.prediction.fit.as_ref().map_or("", |f| &f.reason);
                                let ms = slack.as_secs_f64() * 1e3;
                                t.cut_early_samples.push(format!("slack {ms:.1} ms: {why}"));
                            }
                        }
                    } else {
                        t.late += 1;
                    }
                    if let Some(f) = &r.prediction.fit {
                        if let Some(h) = t.evals.as_mut() {
                            let _ = h.record(u64::from(f.evaluations) + 1);
                        }
                        if f.status() == proto::FitStatus::Shared {
                            t.shared += 1;
                        }
                    }
                }
                None => t.missing += 1,
            }
            if let Some(e) = &answers.rejected {
                t.error(format!("line {} rejected: {}", e.line_index, e.message));
            }
            let ms = |a: &Option<Timed>| a.as_ref().map(|p| p.after.as_secs_f64() * 1e3);
            t.event(serde_json::json!({
                "kind": "line", "microscope": st.id, "image": st.image, "line": line,
                "pixelwise": pixelwise, "provisional_ms": ms(&answers.provisional),
                "refined_ms": ms(&answers.refined), "on_time": on_time,
                "sent_after_ms": (t_sent - t_line).as_secs_f64() * 1e3,
            }));
        }
        drop(t);
        let next = t_line + Duration::from_secs_f64(cfg.line_period_s);
        tokio::time::sleep_until(tokio::time::Instant::from_std(next.min(end))).await;
    }
    Ok(())
}

/// The answer to one pixel chunk.
enum PixelAck {
    /// Its `PixelPrediction` came.
    Answered,
    /// A `ScanError` about its line came instead.
    Rejected(proto::ScanError),
    /// Neither before the deadline.
    TimedOut,
}

/// Waits for the `PixelPrediction` that says the server holds pixels `..end` of `line`.
async fn pixel_ack(
    session: &mut ScanStream,
    line: u32,
    end: u32,
    deadline: Instant,
) -> Result<PixelAck, ClientError> {
    while let Some(ev) = session.next_event(deadline).await? {
        match ev {
            ScanEvent::Pixels(p) if p.line_index == line && p.first_pixel == end => {
                return Ok(PixelAck::Answered);
            }
            ScanEvent::Error(e) if e.line_index == line => return Ok(PixelAck::Rejected(e)),
            _ => {}
        }
    }
    Ok(PixelAck::TimedOut)
}

/// Pixels of its line in progress the server says it holds, from the refusal of a chunk after
/// a resume (`None` if the refusal is about something else).
fn pixels_held(message: &str) -> Option<usize> {
    if message.contains("must be 0 to start line") {
        return Some(0);
    }
    let (_, rest) = message.split_once("out of order: expected ")?;
    rest.split(|c: char| !c.is_ascii_digit())
        .next()?
        .parse()
        .ok()
}

/// Streams `line` as chunks over the forward scan (the period minus the budget) from `t_line`,
/// each awaiting its answer until the next is due; the chunk that completes the line carries
/// the budget. Then waits for the next line's answers as a line does. After a resume mid-line,
/// the next chunk's answer says whether the server kept the line's pixels; if it did not, the
/// acknowledged ones are counted lost and the line is completed as one `ScanLine`. Returns the
/// answers and when the line was completed.
#[allow(clippy::too_many_arguments)]
async fn pixel_line(
    session: &mut ScanStream,
    st: &mut ImageState,
    line: u32,
    values: Vec<f64>,
    t_line: Instant,
    cfg: &LoadConfig,
    end: Instant,
    last_line: bool,
    tally: &Mutex<Tally>,
) -> Result<(LineAnswers, Instant), ClientError> {
    let budget = cfg.budget();
    let n = values.len();
    let size = cfg.pixel_chunk.clamp(1, n.max(1));
    let chunks = n.div_ceil(size).max(1);
    let dt = Duration::from_secs_f64((cfg.line_period_s - budget).max(0.0) / chunks as f64);
    let whole_line = scan_line(line, values.clone(), budget);
    let (mut first, mut acked, mut j) = (0usize, 0usize, 0u32);
    // Set after a resume mid-line: the next chunk's answer tells what the server kept.
    let mut probing = false;
    let mut whole = false;
    let mut t_sent = t_line;
    while first < n {
        let due = t_line + dt * j;
        tokio::time::sleep_until(tokio::time::Instant::from_std(due)).await;
        let stop = (first + size).min(n);
        let last = stop == n;
        if last {
            // Complete from here on: a resume resends it whole if the server lacks it.
            st.sent.push(whole_line.clone());
        }
        let chunk = proto::ScanPixels {
            line_index: line,
            first_pixel: first as u32,
            values: values[first..stop].to_vec(),
            budget_seconds: if last { budget } else { 0.0 },
            ..Default::default()
        };
        t_sent = Instant::now();
        tally.lock().await.pixel_chunks += 1;
        // Until the next chunk is due, and at least one chunk period after this one was sent
        // (after a resume the schedule is behind: an answer must still get its time, or the
        // refusal of a chunk would be read as the answer to a later one).
        let deadline = if last {
            t_sent + Duration::from_secs_f64(budget)
        } else {
            (due + dt).max(t_sent + dt)
        };
        let answer = match session.send_pixels(chunk).await {
            Ok(()) => pixel_ack(session, line, stop as u32, deadline).await,
            Err(e) => Err(e),
        };
        match answer {
            Ok(PixelAck::Answered) => {
                probing = false;
                acked = stop;
                let mut t = tally.lock().await;
                t.pixel_answered += 1;
                if let Some(h) = t.pixel_latency.as_mut() {
                    let _ = h.record((t_sent.elapsed().as_micros() as u64).max(1));
                }
            }
            Ok(PixelAck::Rejected(e)) => {
                let held = if probing {
                    pixels_held(&e.message)
                } else {
                    None
                };
                let mut t = tally.lock().await;
                if let Some(held) = held {
                    let lost = acked.saturating_sub(held);
                    t.pixels_lost += lost as u64;
                    t.event(serde_json::json!({
                        "kind": "pixels_after_resume", "microscope": st.id, "image": st.image,
                        "line": line, "acked": acked, "held": held, "lost": lost,
                    }));
                } else {
                    t.error(format!(
                        "line {line} pixels {first}..{stop} rejected: {}",
                        e.message
                    ));
                }
                drop(t);
                if probing || last {
                    // The server lacks the line's start: finish it as one line.
                    whole = !last;
                    probing = false;
                    if whole {
                        break;
                    }
                }
            }
            Ok(PixelAck::TimedOut) => {}
            Err(e) if e.is_transient() => {
                tally
                    .lock()
                    .await
                    .error(format!("line {line} pixels {first}..{stop}: {e}; resuming"));
                resume(session, st, end, tally, "transient").await?;
                probing = !last;
            }
            Err(e) => return Err(e),
        }
        if !last && j + 1 == chunks as u32 / 2 && st.disconnect_due() {
            disconnect(session, cfg, st, line, tally).await;
            resume(session, st, end, tally, "disconnect").await?;
            probing = true;
        }
        first = stop;
        j += 1;
    }
    if whole {
        let due = t_line + dt * (chunks as u32 - 1);
        tokio::time::sleep_until(tokio::time::Instant::from_std(due)).await;
        st.sent.push(whole_line.clone());
        t_sent = Instant::now();
        session.send_line(whole_line).await?;
    }
    // Wait as a line does: until 80 % of what is left of the period after the budget.
    let next = t_line + Duration::from_secs_f64(cfg.line_period_s);
    let after_budget = t_sent + Duration::from_secs_f64(budget);
    let until = after_budget + next.saturating_duration_since(after_budget).mul_f64(0.8);
    let answers = if last_line {
        LineAnswers::default()
    } else {
        match step::answers(session, line + 1, t_sent, until).await {
            Ok(a) => a,
            Err(e) if e.is_transient() => {
                tally
                    .lock()
                    .await
                    .error(format!("line {line}: {e}; resuming"));
                resume(session, st, end, tally, "transient").await?;
                LineAnswers::default()
            }
            Err(e) => return Err(e),
        }
    };
    Ok((answers, t_sent))
}

/// Sends one line and waits for the next line's answers until `until`.
async fn line_step(
    session: &mut ScanStream,
    l: proto::ScanLine,
    last: bool,
    t_line: Instant,
    until: Instant,
) -> Result<LineAnswers, ClientError> {
    let target = l.line_index + 1;
    session.send_line(l).await?;
    if last {
        return Ok(LineAnswers::default());
    }
    step::answers(session, target, t_line, until).await
}

/// The server's /metrics text (plain HTTP/1.0 on `addr`); `None` if it cannot be read.
async fn scrape(addr: SocketAddr) -> Option<String> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let read = async {
        let mut s = tokio::net::TcpStream::connect(addr).await.ok()?;
        s.write_all(b"GET /metrics HTTP/1.0\r\nHost: sqdm\r\n\r\n")
            .await
            .ok()?;
        let mut body = String::new();
        s.read_to_string(&mut body).await.ok()?;
        Some(body)
    };
    tokio::time::timeout(Duration::from_secs(5), read)
        .await
        .ok()
        .flatten()
}

/// The server's `process_cpu_seconds_total` from its /metrics; `None` if it cannot be read.
pub async fn server_cpu_seconds(addr: SocketAddr) -> Option<f64> {
    cpu_seconds(&scrape(addr).await?)
}

fn cpu_seconds(metrics: &str) -> Option<f64> {
    metrics
        .lines()
        .find_map(|l| l.strip_prefix("process_cpu_seconds_total "))
        .and_then(|v| v.trim().parse().ok())
}

/// `sqdm_provisional_latency_seconds`' cumulative buckets (upper bound s, count), in order.
fn provisional_buckets(metrics: &str) -> Vec<(f64, u64)> {
    metrics
        .lines()
        .filter_map(|l| l.strip_prefix("sqdm_provisional_latency_seconds_bucket{le=\""))
        .filter_map(|l| {
            let (le, rest) = l.split_once("\"}")?;
            let le = if le == "+Inf" {
                f64::INFINITY
            } else {
                le.parse().ok()?
            };
            Some((le, rest.trim().parse().ok()?))
        })
        .collect()
}

/// The server's own provisional latency (line received -> prediction handed to the stream)
/// between two scrapes, as the upper bounds of the buckets holding its p50 and p99, ms; `None`
/// without samples, or if the p99 lies past the last finite bucket.
fn server_provisional_bounds(before: &str, after: &str) -> Option<[f64; 2]> {
    let (b, a) = (provisional_buckets(before), provisional_buckets(after));
    let diff: Vec<(f64, u64)> = a
        .iter()
        .map(|&(le, n)| {
            let n0 = b.iter().find(|(l, _)| *l == le).map_or(0, |&(_, n)| n);
            (le, n.saturating_sub(n0))
        })
        .collect();
    let total = diff.last()?.1;
    if total == 0 {
        return None;
    }
    let bound = |q: f64| {
        diff.iter()
            .find(|&&(_, n)| n as f64 >= q * total as f64)
            .map(|&(le, _)| le * 1e3)
            .filter(|v| v.is_finite())
    };
    Some([bound(0.5)?, bound(0.99)?])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_servers_provisional_quantiles_come_from_the_histograms_difference() {
        let text = |c: [u64; 4]| {
            format!(
                "# HELP sqdm_provisional_latency_seconds x\n\
                 sqdm_provisional_latency_seconds_bucket{{le=\"0.001\"}} {}\n\
                 sqdm_provisional_latency_seconds_bucket{{le=\"0.005\"}} {}\n\
                 sqdm_provisional_latency_seconds_bucket{{le=\"0.01\"}} {}\n\
                 sqdm_provisional_latency_seconds_bucket{{le=\"+Inf\"}} {}\n\
                 process_cpu_seconds_total 12.5\n",
                c[0], c[1], c[2], c[3]
            )
        };
        // Before: 50 slow warm-up lines. Between: 100 lines, 60 <= 1 ms, 99 <= 5 ms, 100 <= 10 ms.
        let before = text([0, 0, 0, 50]);
        let after = text([60, 99, 100, 150]);
        assert_eq!(cpu_seconds(&after), Some(12.5));
        assert_eq!(server_provisional_bounds(&before, &after), Some([1.0, 5.0]));
        // The warm-up lines alone would have put the p99 past the last finite bucket.
        assert_eq!(server_provisional_bounds("", &after), None);
        assert_eq!(server_provisional_bounds(&after, &after), None);
    }

    #[test]
    fn a_setting_the_test_cannot_run_with_is_named() {
        assert!(LoadConfig::default().check().is_ok());
        let msg = |c: LoadConfig| c.check().unwrap_err().to_string();
        let e = msg(LoadConfig {
            microscopes: 0,
            ..LoadConfig::default()
        });
        assert!(e.contains("microscopes must be >= 1, got 0"), "{e}");
        let e = msg(LoadConfig {
            line_period_s: f64::NAN,
            ..LoadConfig::default()
        });
        assert!(e.contains("line period must be > 0 s, got NaN"), "{e}");
        let e = msg(LoadConfig {
            duration_s: -1.0,
            ..LoadConfig::default()
        });
        assert!(e.contains("duration must be > 0 s, got -1"), "{e}");
    }

    #[test]
    fn only_loopback_without_the_flag() {
        assert!(check_loopback("http://127.0.0.1:50051", false).is_ok());
        assert!(check_loopback("http://[::1]:50051", false).is_ok());
        assert!(check_loopback("http://localhost:1", false).is_ok());
        assert!(check_loopback("http://10.0.0.2:50051", false).is_err());
        assert!(check_loopback("http://example.org:50051", false).is_err());
        assert!(check_loopback("http://10.0.0.2:50051", true).is_ok());
    }

    #[test]
    fn a_source_without_a_learner_method_or_no_microscope_is_refused() {
        let no_learner = LoadConfig {
            method: Source::PREVIOUS,
            ..Default::default()
        };
        assert!(matches!(
            no_learner.check(),
            Err(LoadError::NotALearnerMethod(Source::PREVIOUS))
        ));
        let none = LoadConfig {
            microscopes: 0,
            ..Default::default()
        };
        let e = none.check().unwrap_err();
        assert!(e.to_string().contains("microscopes"), "{e}");
        assert!(LoadConfig::default().check().is_ok());
    }
}
