//! Issue 12: the oracle source is the limit of line-wise feedforward; the robust default never
//! loses the dip where the previous line keeps it. Small seeded surfaces so debug builds stay quick.

use sqdm_client::esc::EscConfig;
use sqdm_client::feedforward::{Feedforward, FfKind, PreviousLine};
use sqdm_client::oracle::Oracle;
use sqdm_client::plant::{Dip, PlantConfig};
use sqdm_client::report::Report;
use sqdm_client::scan::{ScanConfig, run_scan};
use sqdm_client::surface::{Surface, SurfaceConfig, SurfaceKind};

fn random(seed: u64, pixels: usize) -> Surface {
    let cfg = SurfaceConfig {
        kind: SurfaceKind::Random,
        pixels_x: Some(pixels),
        seed,
        ..Default::default()
    };
    Surface::build(&cfg, &PlantConfig::default()).unwrap()
}

fn scan(s: &Surface, dip: Dip, ff: &mut dyn Feedforward, t: f64, seed: u64) -> Report {
    let (p, e) = (PlantConfig::default(), EscConfig::default());
    let cfg = ScanConfig {
        scan_time_s: t,
        seed,
        ..Default::default()
    };
    let o = run_scan(s, dip, &p, &e, &cfg, ff, &mut |_, _| {}).unwrap();
    Report::new(s, dip, &ff.name(), &o, &p, &e, &cfg)
}

#[test]
fn the_oracle_completes_wherever_the_previous_line_does() {
    let mut prev_completed = 0;
    let mut prev_aborted = 0;
    for seed in [3u64, 11, 29] {
        let s = random(seed, 24);
        for dip in [Dip::Plus, Dip::Minus] {
            for t in [15.0, 30.0, 60.0, 120.0] {
                let prev = scan(&s, dip, &mut PreviousLine, t, seed);
                let oracle = scan(&s, dip, &mut Oracle::new(&s, dip), t, seed);
                assert!(
                    oracle
                        .lines
                        .iter()
                        .skip(1)
                        .all(|l| l.ff_kind == FfKind::Oracle)
                );
                // Its feedforward error is zero: it is the reference.
                assert!(oracle.lines.iter().skip(1).all(|l| l.ff_rms_error_v == 0.0));
                if prev.completed {
                    prev_completed += 1;
                    assert!(
                        oracle.completed,
                        "seed {seed} {dip:?} {t} s: previous completes, oracle aborts {:?}",
                        oracle.aborted
                    );
                    assert!(
                        oracle.mse_mv2.unwrap() <= prev.mse_mv2.unwrap(),
                        "seed {seed} {dip:?} {t} s: oracle {:?} previous {:?}",
                        oracle.mse_mv2,
                        prev.mse_mv2
                    );
                } else {
                    prev_aborted += 1;
                }
            }
        }
    }
    // The ladder reaches both regimes, so the claim was tested where it matters.
    assert!(
        prev_completed > 0 && prev_aborted > 0,
        "{prev_completed} {prev_aborted}"
    );
}

#[test]
fn an_oracle_built_for_another_grid_is_refused() {
    let (a, b) = (random(1, 24), random(1, 12));
    let mut o = Oracle::new(&a, Dip::Plus);
    assert!(o.start(&b.grid, Dip::Plus, 1.0).is_err());
    assert!(o.start(&a.grid, Dip::Plus, 1.0).is_ok());
}

/// The case (random seed 79, 48 x 48, V+, 120 s): the paper's GP-only FITC extrapolates
/// the ESC's lag and loses the dip (its feedforward error grows past the previous line's from
/// line 16 on); the default policy (`robust`) completes where the previous line does.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn where_the_gp_overshoots_the_default_policy_still_completes_like_the_previous_line() {
    use std::sync::Arc;

    use sqdm_client::run::{Job, local_learner, run_job};
    use sqdm_client::source::Source;

    let (server, client) = local_learner().await.unwrap();
    let s = Arc::new(random(79, 48));
    let job = |source| Job {
        dip: Dip::Plus,
        source,
        plant: PlantConfig::default(),
        esc: EscConfig::default(),
        scan: ScanConfig {
            scan_time_s: 120.0,
            seed: 79,
            ..Default::default()
        },
        learner: Default::default(),
    };
    let mut out = Vec::new();
    for src in [Source::PREVIOUS, Source::FITC, Source::ROBUST] {
        let c = src.method().map(|_| client.clone());
        let (r, _) = run_job(s.clone(), job(src), c, |_, _| {}).await.unwrap();
        out.push(r);
    }
    let (prev, gp, robust) = (&out[0], &out[1], &out[2]);
    assert!(prev.completed, "{:?}", prev.aborted);
    assert!(
        !gp.completed,
        "the GP-only feedforward was expected to lose the dip here"
    );
    assert!(robust.completed, "{:?}", robust.aborted);
    // Every line says which predictor the server used, and the GP served some of them.
    let preds: Vec<_> = robust
        .lines
        .iter()
        .skip(1)
        .filter_map(|l| l.learner.as_ref().and_then(|s| s.predictor.clone()))
        .collect();
    assert_eq!(preds.len(), robust.lines.len() - 1);
    assert!(preds.iter().any(|p| p == "gp"), "{preds:?}");
    assert!(robust.mse_mv2.unwrap() < prev.mse_mv2.unwrap());
    server.shutdown().await;
}
