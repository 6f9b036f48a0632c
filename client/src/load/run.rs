//! Running the test: the surfaces, the microscopes started on them until the end time, and the
//! report assembled from their tally and the server's metrics.

use std::sync::Arc;
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use tokio::sync::Mutex;

use super::config::{LoadConfig, LoadError};
use super::metrics::{cpu_seconds, scrape, server_cpu_seconds, server_provisional_bounds};
use super::microscope::microscope;
use super::report::{LoadReport, Tally};
use crate::learner::LearnerClient;
use crate::plant::PlantConfig;
use crate::surface::{Surface, SurfaceConfig, SurfaceKind};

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
        images_completed: t.images_completed,
    })
}
