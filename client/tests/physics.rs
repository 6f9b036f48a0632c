//! The plant and the ESC behave as the design note says; scans are deterministic. Small grids so
//! the suite stays fast in debug builds.

use sqdm_client::esc::{EscConfig, settle};
use sqdm_client::feedforward::{EscOnly, Feedforward, LinearExtrapolation, PreviousLine};
use sqdm_client::plant::{Dip, PlantConfig};
use sqdm_client::report::Report;
use sqdm_client::scan::{ScanConfig, run_scan};
use sqdm_client::surface::{Surface, SurfaceConfig, SurfaceKind};

/// R1 at 24 x 24 with the same field of view as 63 x 63 at 0.05 nm.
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

fn scan(s: &Surface, ff: &mut dyn Feedforward, t: f64, seed: u64) -> Report {
    let (p, e) = (PlantConfig::default(), EscConfig::default());
    let cfg = ScanConfig {
        scan_time_s: t,
        seed,
        ..Default::default()
    };
    let o = run_scan(s, Dip::Plus, &p, &e, &cfg, ff, &mut |_, _| {}).unwrap();
    Report::new(s, Dip::Plus, &ff.name(), &o, &p, &e, &cfg)
}

#[test]
fn esc_converges_within_its_capture_range_and_loses_the_dip_far_outside() {
    let (p, e) = (PlantConfig::default(), EscConfig::default());
    let truth = p.true_minimum(Dip::Minus, -1.0, 1.5);
    let w = p.dip_width_v;
    for offset in [-0.5 * w, 0.5 * w, -1.5 * w, 1.5 * w, 2.0 * w] {
        let u = settle(&p, &e, -1.0, 1.5, truth + offset, 0.6, 7);
        let err = (u.last().unwrap() - truth).abs();
        assert!(err < 1e-3, "offset {offset}: final error {err}");
        if offset.abs() < w {
            // Near the dip the loop is linear with time constant ~tau_esc (a little longer: the
            // sensor and the high-pass attenuate the dither): after 2 tau_esc the error halved.
            let k = (2.0 * e.tau_esc_s / e.dt()) as usize;
            assert!((u[k] - truth).abs() < 0.5 * offset.abs(), "offset {offset}");
        }
    }
    for offset in [-5.0 * w, 5.0 * w] {
        let u = settle(&p, &e, -1.0, 1.5, truth + offset, 0.6, 7);
        let err = (u.last().unwrap() - truth).abs();
        assert!(
            err > 3.0 * w,
            "offset {offset}: final error {err}, expected the dip lost"
        );
    }
}

#[test]
fn esc_alone_aborts_at_a_short_scan_time_and_completes_at_a_long_one() {
    let s = small_r1();
    let short = scan(&s, &mut EscOnly, 120.0, 1);
    let a = short
        .aborted
        .as_ref()
        .expect("ESC alone should lose the dip at 2 min");
    assert!(a.line < s.grid.height && a.pixel < s.grid.width);
    assert!(short.mse_mv2.is_none());
    let long = scan(&s, &mut EscOnly, 480.0, 1);
    assert!(long.completed, "{:?}", long.aborted);
    assert!(long.mse_mv2.unwrap() < 1.0, "{:?}", long.mse_mv2);
}

#[test]
fn previous_line_feedforward_beats_esc_alone() {
    let s = small_r1();
    for t in [240.0, 480.0] {
        let esc = scan(&s, &mut EscOnly, t, 2);
        let prev = scan(&s, &mut PreviousLine, t, 2);
        let (e, p) = (esc.mse_mv2.unwrap(), prev.mse_mv2.unwrap());
        assert!(p < 0.5 * e, "T = {t}: previous {p} vs ESC alone {e}");
    }
    // Where ESC alone aborts, previous-line feedforward still completes.
    assert!(scan(&s, &mut PreviousLine, 120.0, 2).completed);
}

#[test]
fn linear_extrapolation_beats_previous_line_on_a_smooth_surface() {
    let s = small_r1();
    let prev = scan(&s, &mut PreviousLine, 240.0, 3).mse_mv2.unwrap();
    let lin = scan(&s, &mut LinearExtrapolation, 240.0, 3)
        .mse_mv2
        .unwrap();
    assert!(lin < prev, "linear {lin} vs previous {prev}");
}

#[test]
fn same_seed_same_report_other_seed_other_report() {
    let cfg = SurfaceConfig {
        kind: SurfaceKind::Random,
        pixels_x: Some(16),
        seed: 5,
        ..Default::default()
    };
    let s = Surface::build(&cfg, &PlantConfig::default()).unwrap();
    let j = |r: &Report| serde_json::to_string(&r.deterministic_part()).unwrap();
    let a = scan(&s, &mut PreviousLine, 300.0, 11);
    let b = scan(&s, &mut PreviousLine, 300.0, 11);
    let c = scan(&s, &mut PreviousLine, 300.0, 12);
    assert!(a.completed);
    assert_eq!(j(&a), j(&b));
    assert_ne!(j(&a), j(&c));
}

#[test]
fn the_first_line_is_scanned_from_the_initial_spectrum() {
    let s = small_r1();
    let r = scan(&s, &mut PreviousLine, 480.0, 1);
    assert_eq!(
        r.lines[0].ff_kind,
        sqdm_client::feedforward::FfKind::Constant
    );
    assert!(
        r.lines[1..]
            .iter()
            .all(|l| l.ff_kind == sqdm_client::feedforward::FfKind::Previous)
    );
    assert_eq!(r.lines.len(), s.grid.height);
}

#[test]
fn surfaces_are_scaled_to_dip_widths_and_v_minus_differs_from_v_plus() {
    let plant = PlantConfig::default();
    let s = small_r1();
    for dip in [Dip::Minus, Dip::Plus] {
        let step = s.max_line_step(dip) / plant.dip_width_v;
        assert!((1.0..=3.0).contains(&step), "{dip:?}: {step} widths");
    }
    let m = &s.reference_minus;
    let p = &s.reference_plus;
    // Correlation of the two maps' deviations is below 1: the topography term moves them apart.
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (mm, mp) = (mean(m), mean(p));
    let cov: f64 = m.iter().zip(p).map(|(a, b)| (a - mm) * (b - mp)).sum();
    let vm: f64 = m.iter().map(|a| (a - mm).powi(2)).sum();
    let vp: f64 = p.iter().map(|b| (b - mp).powi(2)).sum();
    let corr = cov / (vm * vp).sqrt();
    assert!(corr < 0.999, "{corr}");
    assert!(m.iter().all(|v| *v < 0.0) && p.iter().all(|v| *v > 0.0));
}
