//! Running scans end to end: starting a learner in this process, running a scan off the async
//! runtime, writing its images and report.

use std::path::Path;
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use sqdm_learner::server::{RunningServer, ServeConfig};

use sqdm_learner::gsf::GsfField;

use crate::error::{RunError, create_dir, read_json};
use crate::esc::EscConfig;
use crate::feedforward::FfKind;
use crate::image::{ColourMap, save_map};
use crate::learner::{LearnerClient, LearnerOptions};
use crate::plant::{Dip, PlantConfig};
use crate::report::Report;
use crate::scan::{ScanConfig, ScanOutcome, run_scan};
use crate::source::Source;
use crate::surface::{Surface, SurfaceConfig, SurfaceKind};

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

/// Every setting of a scan besides the surface's kind, the dip, the source and the scan time:
/// what a `--config` JSON file of `scan` and `sweep` overrides (missing fields keep their
/// defaults; unknown ones and bad values are errors naming the field).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Settings {
    /// Plant.
    pub plant: PlantConfig,
    /// ESC.
    pub esc: EscConfig,
    /// Scan.
    pub scan: ScanConfig,
    /// Surface (its `kind` is chosen per scan).
    pub surface: SurfaceConfig,
    /// Learner session options.
    pub learner: LearnerOptions,
}

impl Settings {
    /// Reads a JSON file of settings.
    pub fn read(path: &Path) -> Result<Self, RunError> {
        read_json(path)
    }

    /// The surface of `kind` with these settings.
    pub fn surface(&self, kind: SurfaceKind) -> Result<Surface, RunError> {
        let cfg = SurfaceConfig {
            kind,
            ..self.surface.clone()
        };
        Ok(Surface::build(&cfg, &self.plant)?)
    }
}

/// Starts a learner inside this process on loopback port 0 (gRPC and HTTP).
///
/// It runs on runtime threads of its own, as a server process would: on the caller's runtime
/// its line handling would occupy the workers the client's own tasks (a load test's
/// microscopes, their timers and streams) wake on, and that wait would count in the client's
/// latencies but not in the server's.
pub async fn start_local_learner() -> Result<RunningServer, RunError> {
    let cfg = ServeConfig {
        grpc_addr: ([127, 0, 0, 1], 0).into(),
        http_addr: ([127, 0, 0, 1], 0).into(),
        ..Default::default()
    };
    let rt = learner_runtime()?;
    Ok(rt.spawn(sqdm_learner::server::start(cfg)).await??)
}

/// The in-process learners' runtime (as many workers as cores, like the server binary's),
/// made once and kept for the life of the process.
fn learner_runtime() -> Result<&'static tokio::runtime::Runtime, RunError> {
    static RT: std::sync::OnceLock<tokio::runtime::Runtime> = std::sync::OnceLock::new();
    if let Some(rt) = RT.get() {
        return Ok(rt);
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .thread_name("sqdm-learner")
        .enable_all()
        .build()
        .map_err(|e| RunError::Config(format!("the in-process learner's runtime: {e}")))?;
    if let Err(extra) = RT.set(rt) {
        // Another caller made it first; dropping a runtime inside an async context would panic.
        std::mem::forget(extra);
    }
    Ok(RT.get().expect("set above"))
}

/// A learner started in this process and a client of it.
pub async fn local_learner() -> Result<(RunningServer, LearnerClient), RunError> {
    let server = start_local_learner().await?;
    let client = sqdm_learner_client::connect(&format!("http://{}", server.grpc_addr)).await?;
    Ok((server, client))
}

/// The feedforward source of `job` on `surface`. A learner source is told the ESC's time
/// constant as `job.esc` states it ([`EscConfig::stated_tau_s`]); the scan runs `job.esc` as it
/// is.
pub fn feedforward(
    surface: &Surface,
    job: &Job,
    learner: Option<(LearnerClient, tokio::runtime::Handle)>,
) -> Result<Box<dyn crate::feedforward::Feedforward>, RunError> {
    let label = format!("{} {} {}", surface.name, job.dip.tag(), job.source);
    let mut options = job.learner.clone();
    if job.scan.adaptive && options.dwell_limits_s.is_none() {
        let g = surface.grid;
        let pixel_s = job.scan.scan_time_s / g.height as f64 / (2.0 * g.width as f64);
        options.dwell_limits_s = Some(job.scan.dwell_limits(pixel_s));
    }
    Ok(match job.source {
        Source::ORACLE => Box::new(crate::oracle::Oracle::new(surface, job.dip)),
        _ => job.source.build(
            learner,
            &options,
            &job.plant,
            job.esc.stated_tau_s(),
            job.scan.seed,
            label,
        )?,
    })
}

/// Runs `job` on `surface` on a blocking thread; `progress(done, total)` per line.
pub async fn run_job(
    surface: Arc<Surface>,
    job: Job,
    learner: Option<LearnerClient>,
    mut progress: impl FnMut(usize, usize) + Send + 'static,
) -> Result<(Report, ScanOutcome), RunError> {
    let handle = tokio::runtime::Handle::current();
    tokio::task::spawn_blocking(move || {
        let mut ff = feedforward(&surface, &job, learner.map(|c| (c, handle)))?;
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
            &job.source.to_string(),
            &outcome,
            &job.plant,
            &job.esc,
            &job.scan,
        );
        Ok((report, outcome))
    })
    .await?
}

/// Where [`save_maps`] writes the reference, the measured map and its error.
pub struct MapFiles<'a> {
    /// The reference V(r).
    pub reference: &'a Path,
    /// What the scan measured (grey where it did not get to).
    pub measured: &'a Path,
    /// Measured minus reference, mV.
    pub error: &'a Path,
}

/// Saves the reference, measured and error maps of a scan of `surface`; `what` ends the titles
/// of the last two (the method, and the scan time where it matters).
pub fn save_maps(
    files: &MapFiles<'_>,
    surface: &Surface,
    dip: Dip,
    outcome: &ScanOutcome,
    what: &str,
) -> Result<(), RunError> {
    let (w, h) = (surface.grid.width, surface.grid.height);
    let reference: Vec<Option<f64>> = surface.reference(dip).iter().map(|&v| Some(v)).collect();
    let mut measured = vec![None; w * h];
    for (y, line) in outcome.measured.iter().enumerate() {
        for (x, v) in line.iter().enumerate() {
            measured[y * w + x] = Some(*v);
        }
    }
    let error: Vec<Option<f64>> = measured
        .iter()
        .zip(&reference)
        .map(|(m, r)| m.zip(*r).map(|(m, r)| m - r))
        .collect();
    let d = dip.label();
    let maps = [
        (
            files.reference,
            format!("{} {d} reference", surface.name),
            &reference,
            ColourMap::Viridis,
            "V",
            1.0,
        ),
        (
            files.measured,
            format!("{d} measured, {what}"),
            &measured,
            ColourMap::Viridis,
            "V",
            1.0,
        ),
        (
            files.error,
            format!("{d} error, {what}"),
            &error,
            ColourMap::Diverging,
            "mV",
            1e3,
        ),
    ];
    for (path, title, values, cmap, unit, scale) in maps {
        save_map(path, &title, values, &surface.grid, cmap, unit, scale)
            .map_err(RunError::io(path))?;
    }
    Ok(())
}

/// Writes `reference.png`, `measured.png`, `error.png`, the `.gsf` maps ([`save_gsf`]),
/// `report.json` and `lines.csv` to `dir`.
pub fn write_outputs(
    dir: &Path,
    surface: &Surface,
    report: &Report,
    outcome: &ScanOutcome,
) -> Result<(), RunError> {
    create_dir(dir)?;
    let files = MapFiles {
        reference: &dir.join("reference.png"),
        measured: &dir.join("measured.png"),
        error: &dir.join("error.png"),
    };
    save_maps(&files, surface, report.dip, outcome, &report.method)?;
    save_gsf(dir, surface, report.dip, outcome, &report.method)?;
    report.write(dir).map_err(RunError::io(dir))
}

/// The scan as Gwyddion Simple Field files, for SPM software: `reference`, `measured`, `error`,
/// `feedforward` (the `V_FF` each line was scanned with) and, where a learner predicted lines,
/// `predicted-mean` and `predicted-std` (latent). Rows not scanned (an aborted scan), and rows
/// of the prediction maps no learner predicted, are NaN.
pub fn save_gsf(
    dir: &Path,
    surface: &Surface,
    dip: Dip,
    outcome: &ScanOutcome,
    what: &str,
) -> Result<(), RunError> {
    let g = &surface.grid;
    let (w, h) = (g.width, g.height);
    let rows = |lines: &mut dyn Iterator<Item = Option<&Vec<f64>>>| -> Vec<f64> {
        let mut v = vec![f64::NAN; w * h];
        for (y, line) in lines.take(h).enumerate() {
            if let Some(line) = line.filter(|l| l.len() == w) {
                v[y * w..(y + 1) * w].copy_from_slice(line);
            }
        }
        v
    };
    let reference = surface.reference(dip).to_vec();
    let measured = rows(&mut outcome.measured.iter().map(Some));
    let error = measured
        .iter()
        .zip(&reference)
        .map(|(m, r)| m - r)
        .collect();
    let learned = |k: usize| {
        outcome
            .lines
            .get(k)
            .is_some_and(|l| matches!(l.ff_kind, FfKind::Provisional | FfKind::Refined))
    };
    let mean =
        rows(&mut (outcome.feedforward.iter().enumerate()).map(|(k, l)| learned(k).then_some(l)));
    let std = rows(&mut outcome.predicted_std.iter().map(Option::as_ref));
    let d = dip.label();
    let mut maps = vec![
        (
            "reference",
            format!("{} {d} reference", surface.name),
            reference,
        ),
        ("measured", format!("{d} measured, {what}"), measured),
        (
            "error",
            format!("{d} error (measured - reference), {what}"),
            error,
        ),
        (
            "feedforward",
            format!("{d} feedforward, {what}"),
            rows(&mut outcome.feedforward.iter().map(Some)),
        ),
    ];
    if std.iter().any(|v| v.is_finite()) {
        maps.push(("predicted-mean", format!("{d} learner mean, {what}"), mean));
        maps.push((
            "predicted-std",
            format!("{d} learner std (latent), {what}"),
            std,
        ));
    }
    for (name, title, data) in maps {
        let path = dir.join(format!("{name}.gsf"));
        GsfField::volts(
            &title,
            w,
            data,
            (g.pitch_x_nm, g.pitch_y_nm),
            (
                g.origin_x_nm - g.pitch_x_nm / 2.0,
                g.origin_y_nm - g.pitch_y_nm / 2.0,
            ),
        )
        .write(&path)
        .map_err(RunError::io(&path))?;
    }
    Ok(())
}

/// `n`, or the number of cores when absent; at least 1.
pub fn jobs_or_cores(n: Option<usize>) -> usize {
    n.unwrap_or_else(cores).max(1)
}

/// Cores available to this process.
pub fn cores() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}
