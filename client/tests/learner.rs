//! The 2DOF scan against a learner started inside the test process (loopback, port 0).
//! Reduced size (R1 at 24 x 24, same field of view) so it stays quick in debug builds.

use std::sync::Arc;

use sqdm_client::esc::EscConfig;
use sqdm_client::feedforward::FfKind;
use sqdm_client::learner::LearnerClient;
use sqdm_client::plant::{Dip, PlantConfig};
use sqdm_client::run::{Job, local_learner, run_job, write_outputs};
use sqdm_client::scan::ScanConfig;
use sqdm_client::source::Source;
use sqdm_client::surface::{Surface, SurfaceConfig, SurfaceKind};

fn small_r1() -> Surface {
    let cfg = SurfaceConfig {
        kind: SurfaceKind::R1,
        pixels_x: Some(24),
        pitch_nm: Some(0.135),
        ..Default::default()
    };
    Surface::build(&cfg, &PlantConfig::default())
        .expect("R1 builds from the bundled PTCDA geometry")
}

/// The full-size R1 surface (63 x 63).
fn full_r1() -> Surface {
    Surface::build(&SurfaceConfig::default(), &PlantConfig::default())
        .expect("R1 builds from the bundled PTCDA geometry")
}

/// A learner in this process and a client of it.
async fn learner() -> (sqdm_learner::server::RunningServer, LearnerClient) {
    local_learner().await.unwrap()
}

/// Scans `s` at total time `t` with previous-line and with FITC feedforward; both must complete
/// and FITC's MSE must be the lower. FITC's report and outcome.
async fn fitc_beats_previous_line(
    s: &Arc<Surface>,
    t: f64,
    client: LearnerClient,
) -> (sqdm_client::report::Report, sqdm_client::scan::ScanOutcome) {
    let (prev, _) = run_job(s.clone(), job(Source::PREVIOUS, t), None, |_, _| {})
        .await
        .unwrap();
    let (fitc, outcome) = run_job(s.clone(), job(Source::FITC, t), Some(client), |_, _| {})
        .await
        .unwrap();
    assert!(
        prev.completed && fitc.completed,
        "{:?} {:?}",
        prev.aborted,
        fitc.aborted
    );
    let (p, f) = (prev.mse_mv2.unwrap(), fitc.mse_mv2.unwrap());
    let (w, h) = (s.grid.width, s.grid.height);
    eprintln!("R1 {w}x{h} V+ T={t}s: previous {p:.4} mV^2, FITC {f:.4} mV^2");
    assert!(f < p, "FITC {f} vs previous {p}");
    (fitc, outcome)
}

fn job(source: Source, t: f64) -> Job {
    Job {
        dip: Dip::Plus,
        source,
        plant: PlantConfig::default(),
        esc: EscConfig::default(),
        scan: ScanConfig {
            scan_time_s: t,
            seed: 4,
            ..Default::default()
        },
        learner: Default::default(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fitc_feedforward_beats_previous_line_on_r1() {
    let (server, client) = learner().await;
    let s = Arc::new(small_r1());
    // 2 min for 24 lines: 2.5 s a line, 1.25 s backward scan for the learner.
    let t = 120.0;
    let (fitc, outcome) = fitc_beats_previous_line(&s, t, client).await;
    let sum = fitc
        .learner_summary
        .as_ref()
        .expect("learner timing recorded");
    assert_eq!(sum.lines, s.grid.height - 1);
    assert!(sum.refined + sum.provisional >= sum.lines - 1, "{sum:?}");
    assert!(fitc.lines[1..].iter().all(|l| l.learner.is_some()));
    assert!(
        fitc.lines
            .iter()
            .skip(2)
            .any(|l| l.ff_kind == FfKind::Refined)
    );
    let dir = std::env::temp_dir().join(format!("sqdm-client-test-{}", std::process::id()));
    write_outputs(&dir, &s, &fitc, &outcome).unwrap();
    for f in [
        "reference.png",
        "measured.png",
        "error.png",
        "report.json",
        "lines.csv",
    ] {
        assert!(dir.join(f).is_file(), "{f}");
    }
    let _ = std::fs::remove_dir_all(&dir);
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn load_test_counts_lines_and_latencies() {
    let (server, client) = learner().await;
    let cfg = sqdm_client::load::LoadConfig {
        microscopes: 2,
        duration_s: 2.0,
        line_period_s: 0.25,
        pixels: 12,
        ..Default::default()
    };
    let r = sqdm_client::load::run(client, cfg).await.unwrap();
    assert_eq!(r.errors, 0, "{:?}", r.error_samples);
    assert!(r.lines >= 4, "{r:?}");
    assert!(r.provisional_ms[0] > 0.0 && r.provisional_ms[2] >= r.provisional_ms[1]);
    // Every predicted line's refined answer is on time, late or missing; the fraction matches.
    assert!(
        r.predicted_lines >= 2 && r.predicted_lines <= r.lines,
        "{r:?}"
    );
    assert_eq!(
        r.refined_on_time + r.refined_late + r.refined_missing,
        r.predicted_lines,
        "{r:?}"
    );
    assert_eq!(r.deadlines_missed, r.refined_late + r.refined_missing);
    let f = r.refined_on_time as f64 / r.predicted_lines as f64;
    assert!((r.on_time_fraction - f).abs() < 1e-12, "{r:?}");
    server.shutdown().await;
}

/// With `image_lines`, each image ends after that many lines and the next starts on a new
/// session: in 2 s of 0.1 s lines a 3-line image ends several times per microscope, where the
/// whole 12-line surface would end at most once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn load_test_with_short_images_closes_each_and_starts_the_next() {
    let (server, client) = learner().await;
    let cfg = sqdm_client::load::LoadConfig {
        microscopes: 2,
        duration_s: 2.0,
        line_period_s: 0.1,
        pixels: 12,
        image_lines: Some(3),
        ..Default::default()
    };
    let r = sqdm_client::load::run(client, cfg).await.unwrap();
    assert_eq!(r.errors, 0, "{:?}", r.error_samples);
    assert!(r.images_completed >= 4, "{r:?}");
    // Every line sent belongs to an image of 3 lines: at most one unfinished image each.
    assert!(r.lines_sent <= 3 * (r.images_completed + 2), "{r:?}");
    assert!(r.lines_sent >= 3 * r.images_completed, "{r:?}");
    assert_eq!(r.lines_missing_at_close, 0, "{r:?}");
    server.shutdown().await;
}

/// The default `scan` (R1 63 x 63, V+, 20 min, FITC) against previous-line feedforward. Ignored in
/// debug CI: the learner's fits take ~0.5 s a line in release, so this is ~35 s of wall time there
/// and several minutes in a debug build. Run with `cargo test --release -p sqdm-client --test
/// learner -- --ignored`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "full-size R1 scan: release-mode speed needed (~35 s)"]
async fn default_scan_fitc_beats_previous_line_on_full_r1() {
    let (server, client) = learner().await;
    let s = Arc::new(full_r1());
    assert_eq!((s.grid.width, s.grid.height), (63, 63));
    let t = ScanConfig::default().scan_time_s;
    fitc_beats_previous_line(&s, t, client).await;
    server.shutdown().await;
}

/// The noise prior the client sends by default (sigma_n near w / 20) keeps FITC on the dip at the
/// shortest R1 scan time; without it sigma_n collapses and the scan aborts (docs/results/paper/README.md,
/// "Why FITC and SSGPR lose the dip at 5 min"). Full-size R1, V+, 5 min: ~2 s of fits in release.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn noise_prior_keeps_fitc_on_the_dip_at_5_min_on_r1() {
    let (server, client) = learner().await;
    let s = Arc::new(full_r1());
    let sn_of = |r: &sqdm_client::report::Report| -> Vec<f64> {
        r.lines
            .iter()
            .filter_map(|l| l.learner.as_ref())
            .filter_map(|l| l.hyperparameters.iter().find(|(n, _)| n == "sn"))
            .map(|&(_, v)| v)
            .collect()
    };
    let mut with = job(Source::FITC, 300.0);
    with.scan.seed = 1;
    let mut without = with.clone();
    without.learner.noise_prior_dip_widths = None;
    let (fitc, _) = run_job(s.clone(), with, Some(client.clone()), |_, _| {})
        .await
        .unwrap();
    let (bare, _) = run_job(s.clone(), without, Some(client), |_, _| {})
        .await
        .unwrap();
    let w = PlantConfig::default().dip_width_v;
    let (sn, sn_bare) = (sn_of(&fitc), sn_of(&bare));
    eprintln!(
        "R1 V+ 5 min: FITC {:?} mV^2 (sn {:.2e}..{:.2e} V), without the prior aborted at {:?} \
         (last sn {:.2e} V)",
        fitc.mse_mv2,
        sn.iter().cloned().fold(f64::INFINITY, f64::min),
        sn.iter().cloned().fold(0.0, f64::max),
        bare.aborted.as_ref().map(|a| a.line),
        sn_bare.last().copied().unwrap_or(f64::NAN),
    );
    assert!(fitc.completed, "{:?}", fitc.aborted);
    // The prior is applied: every fitted sigma_n stays within a factor 2 of w / 20.
    assert!(!sn.is_empty());
    assert!(sn.iter().all(|&v| v > 0.025 * w && v < 0.1 * w), "{sn:?}");
    // Without it, sigma_n collapses far below the ESC's error and the ESC loses the dip.
    assert!(
        !bare.completed,
        "FITC without the noise prior completed at 5 min"
    );
    assert!(sn_bare.iter().any(|&v| v < 0.005 * w), "{sn_bare:?}");
    server.shutdown().await;
}
