//! Recover instead of abort: a line too steep for the fast speed is abandoned when the
//! instrument's observed dip depth says the dip is being lost, scanned again slower, and the
//! image completes; without rescans the same scan loses the image.

use sqdm_client::esc::EscConfig;
use sqdm_client::feedforward::{Feedforward, PreviousLine};
use sqdm_client::plant::{Dip, PlantConfig};
use sqdm_client::scan::{ScanConfig, ScanOutcome, run_scan};
use sqdm_client::surface::{Grid, Surface, SurfaceConfig};

const W: usize = 24;
const H: usize = 8;
/// The line where a terrace starts: from it on, a ramp of 1.5 dip widths per pixel over 8
/// pixels (the ESC, fed the flat line before it, must follow the ramp alone).
const STEP_LINE: usize = 4;

fn terrace(plant: &PlantConfig) -> Surface {
    let w = plant.dip_width_v;
    let mut plus = Vec::with_capacity(W * H);
    for y in 0..H {
        for x in 0..W {
            let ramp = if y >= STEP_LINE {
                1.5 * w * (x.saturating_sub(8).min(8)) as f64
            } else {
                0.0
            };
            plus.push(1.2 + ramp);
        }
    }
    let minus = vec![-1.0; W * H];
    let grid = Grid {
        width: W,
        height: H,
        pitch_x_nm: 0.1,
        pitch_y_nm: 0.1,
        origin_x_nm: 0.0,
        origin_y_nm: 0.0,
    };
    Surface::from_centres(
        "terrace".into(),
        grid,
        SurfaceConfig::default(),
        1.0,
        (minus, plus),
        plant,
    )
}

fn scan(max_rescans: u32) -> ScanOutcome {
    let plant = PlantConfig::default();
    let s = terrace(&plant);
    // 5 ms a pixel: an eighth of the ESC's time constant.
    let pixel_s = 0.005;
    let cfg = ScanConfig {
        scan_time_s: pixel_s * 2.0 * (W * H) as f64,
        max_rescans,
        seed: 3,
        ..Default::default()
    };
    let mut ff = PreviousLine;
    run_scan(
        &s,
        Dip::Plus,
        &plant,
        &EscConfig::default(),
        &cfg,
        &mut ff as &mut dyn Feedforward,
        &mut |_, _| {},
    )
    .unwrap()
}

#[test]
fn a_line_too_steep_for_the_fast_speed_is_rescanned_slower_and_the_image_completes() {
    let lost = scan(0);
    let a = lost
        .aborted
        .as_ref()
        .expect("at the fast speed the dip is lost");
    assert_eq!(a.line, STEP_LINE, "{a:?}");
    assert!(lost.rescans.is_empty());

    let saved = scan(5);
    assert!(saved.aborted.is_none(), "{:?}", saved.aborted);
    assert_eq!(saved.measured.len(), H);
    assert!(!saved.rescans.is_empty());
    // Every rescan is of the steep line, each slower than the one before.
    assert!(
        saved.rescans.iter().all(|r| r.line == STEP_LINE),
        "{:?}",
        saved.rescans
    );
    for w in saved.rescans.windows(2) {
        assert!(w[1].pixel_dwell_s > w[0].pixel_dwell_s);
    }
    let base = saved.timing.pixel_s;
    let rec = &saved.lines[STEP_LINE];
    assert_eq!(rec.rescans as usize, saved.rescans.len());
    assert!(rec.pixel_dwell_s > base, "{} vs {base}", rec.pixel_dwell_s);
    // The other lines keep the fixed speed; the scan took longer than the fixed time by the
    // abandoned attempts and the slower line.
    assert!(
        saved
            .lines
            .iter()
            .filter(|l| l.line != STEP_LINE)
            .all(|l| l.pixel_dwell_s == base && l.rescans == 0)
    );
    let fixed = base * 2.0 * (W * H) as f64;
    assert!(saved.elapsed_s > fixed, "{} vs {fixed}", saved.elapsed_s);
    // The rescanned line was measured well: within a dip width of the truth.
    assert!(
        rec.rms_error_v < PlantConfig::default().dip_width_v,
        "{rec:?}"
    );
}

#[test]
fn a_scan_the_instrument_keeps_is_the_same_with_or_without_rescans() {
    // At a slow speed nothing is lost: rescans change nothing, bit for bit.
    let plant = PlantConfig::default();
    let s = terrace(&plant);
    let run = |max_rescans| {
        let cfg = ScanConfig {
            scan_time_s: 0.32 * 2.0 * (W * H) as f64,
            max_rescans,
            seed: 3,
            ..Default::default()
        };
        run_scan(
            &s,
            Dip::Plus,
            &plant,
            &EscConfig::default(),
            &cfg,
            &mut PreviousLine,
            &mut |_, _| {},
        )
        .unwrap()
    };
    let (a, b) = (run(0), run(3));
    assert!(
        a.aborted.is_none() && b.rescans.is_empty(),
        "{:?} {:?}",
        a.aborted,
        b.rescans
    );
    assert_eq!(a.measured, b.measured);
}
