//! Running scans end to end: connecting to (or starting) a learner, running a scan off the async
//! runtime, writing images and reports.

use std::path::Path;
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use sqdm_learner::proto::learner_client::LearnerClient;
use sqdm_learner::server::{RunningServer, ServeConfig};
use tonic::transport::Channel;

use crate::esc::EscConfig;
use crate::image::{ColourMap, save_map};
use crate::learner::{LearnerOptions, Source};
use crate::plant::{Dip, PlantConfig};
use crate::report::Report;
use crate::scan::{ScanConfig, ScanOutcome, run_scan};
use crate::surface::Surface;

/// Everything one scan needs besides the surface.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Job {
    /// Dip to scan.
    pub dip: Dip,
    /// Feedforward source.
    pub source: Source,
    /// Plant.
    pub plant: PlantConfig,
    /// ESC.
    pub esc: EscConfig,
    /// Scan.
    pub scan: ScanConfig,
    /// Learner session options (learner sources only).
    pub learner: LearnerOptions,
}

/// Starts a learner inside this process on loopback port 0 (gRPC and HTTP).
pub async fn start_local_learner() -> anyhow::Result<RunningServer> {
    let cfg = ServeConfig {
        grpc_addr: ([127, 0, 0, 1], 0).into(),
        http_addr: ([127, 0, 0, 1], 0).into(),
        ..Default::default()
    };
    Ok(sqdm_learner::server::start(cfg).await?)
}

/// Connects a gRPC client to `url` (e.g. `http://127.0.0.1:50051`).
pub async fn connect(url: &str) -> anyhow::Result<LearnerClient<Channel>> {
    let ch = tonic::transport::Endpoint::from_shared(url.to_string())?
        .connect()
        .await?;
    Ok(LearnerClient::new(ch)
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20))
}

/// Runs `job` on `surface` on a blocking thread; `progress(done, total)` per line.
pub async fn run_job(
    surface: Arc<Surface>,
    job: Job,
    learner: Option<LearnerClient<Channel>>,
    mut progress: impl FnMut(usize, usize) + Send + 'static,
) -> anyhow::Result<(Report, ScanOutcome)> {
    let handle = tokio::runtime::Handle::current();
    tokio::task::spawn_blocking(move || {
        let label = format!("{} {} {}", surface.name, job.dip.tag(), job.source);
        let mut ff = job.source.build(
            learner.map(|c| (c, handle)),
            &job.learner,
            &job.plant,
            job.scan.seed,
            label,
        )?;
        let outcome = run_scan(
            &surface,
            job.dip,
            &job.plant,
            &job.esc,
            &job.scan,
            ff.as_mut(),
            &mut progress,
        )?;
        let report = Report::new(
            &surface,
            job.dip,
            job.source.name(),
            &outcome,
            &job.plant,
            &job.esc,
            &job.scan,
        );
        Ok((report, outcome))
    })
    .await?
}

/// Writes `reference.png`, `measured.png`, `error.png`, `report.json` and `lines.csv` to `dir`.
pub fn write_outputs(
    dir: &Path,
    surface: &Surface,
    report: &Report,
    outcome: &ScanOutcome,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir)?;
    let (w, h) = (surface.grid.width, surface.grid.height);
    let reference = surface.reference(report.dip);
    let mut measured = vec![None; w * h];
    for (y, line) in outcome.measured.iter().enumerate() {
        for (x, v) in line.iter().enumerate() {
            measured[y * w + x] = Some(*v);
        }
    }
    let dip = match report.dip {
        Dip::Minus => "V-",
        Dip::Plus => "V+",
    };
    let refv: Vec<Option<f64>> = reference.iter().map(|&v| Some(v)).collect();
    save_map(
        &dir.join("reference.png"),
        &format!("{} {dip} reference", surface.name),
        &refv,
        w,
        h,
        ColourMap::Viridis,
        "V",
        1.0,
    )?;
    save_map(
        &dir.join("measured.png"),
        &format!("{dip} measured, {}", report.method),
        &measured,
        w,
        h,
        ColourMap::Viridis,
        "V",
        1.0,
    )?;
    let err: Vec<Option<f64>> = measured
        .iter()
        .zip(reference)
        .map(|(m, r)| m.map(|m| m - r))
        .collect();
    save_map(
        &dir.join("error.png"),
        &format!("{dip} error, {}", report.method),
        &err,
        w,
        h,
        ColourMap::Diverging,
        "mV",
        1e3,
    )?;
    report.write(dir)?;
    Ok(())
}

/// Metadata key a Kubernetes/Envoy deployment hashes to keep all calls of a session on one
/// replica (deploy/README.md). The session id is not known before CreateSession, so the client
/// picks a random key per session and sends it on every call of that session; the server adopts
/// it as the session id.
pub const AFFINITY_HEADER: &str = "x-sqdm-session-id";

/// A fresh random affinity key (128-bit hex).
pub fn affinity_key() -> String {
    format!("{:032x}", rand::random::<u128>())
}

/// Wraps `msg` in a request carrying the session's affinity key.
pub fn with_affinity<T>(msg: T, key: &str) -> tonic::Request<T> {
    let mut req = tonic::Request::new(msg);
    // A hex string is always valid ASCII metadata.
    if let Ok(v) = tonic::metadata::MetadataValue::try_from(key) {
        req.metadata_mut().insert(AFFINITY_HEADER, v);
    }
    req
}
