//! An ESC that differs from what the learner is told: the stated time constant scaled, a
//! rate-limited integrator, a second pole. The mismatch changes what it should (the physics, or
//! only what the learner hears) and nothing else; the family benchmark takes it as a dimension.

use sqdm_client::esc::{EscConfig, EscMismatch, settle};
use sqdm_client::family::{ServedStats, rows_from_csv, stands_in, summarise};
use sqdm_client::feedforward::PreviousLine;
use sqdm_client::plant::{Dip, PlantConfig};
use sqdm_client::scan::{ScanConfig, ScanOutcome, run_scan};
use sqdm_client::source::Source;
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

fn m(s: &str) -> EscMismatch {
    s.parse().unwrap_or_else(|e| panic!("{s}: {e}"))
}

fn previous_scan(s: &Surface, esc: &EscConfig, t: f64) -> ScanOutcome {
    let cfg = ScanConfig {
        scan_time_s: t,
        seed: 5,
        ..Default::default()
    };
    let p = PlantConfig::default();
    run_scan(
        s,
        Dip::Plus,
        &p,
        esc,
        &cfg,
        &mut PreviousLine,
        &mut |_, _| {},
    )
    .unwrap()
}

#[test]
fn mismatches_are_spelt_one_way_and_nonsense_is_refused() {
    for s in [
        "true",
        "tau:0.25",
        "tau:4",
        "slew:0.5",
        "pole2:0.04",
        "tau:2+slew:0.5+pole2:0.02",
    ] {
        assert_eq!(m(s).to_string(), s);
    }
    assert_eq!(m("tau:1"), EscMismatch::default());
    assert_eq!(m(" tau:2 + slew:0.5 ").to_string(), "tau:2+slew:0.5");
    for bad in [
        "tau",
        "tau:0",
        "tau:-1",
        "tau:x",
        "tau:inf",
        "gain:2",
        "",
        "true+tau:2",
    ] {
        let e = bad.parse::<EscMismatch>().unwrap_err();
        assert!(
            e.contains("ESC mismatch") || e.contains("bad"),
            "{bad}: {e}"
        );
    }
    let e = EscConfig {
        stated_tau_factor: 0.0,
        ..Default::default()
    };
    assert!(e.check().unwrap_err().contains("esc.stated_tau_factor"));
    let e = EscConfig {
        slew_limit_v_per_s: -1.0,
        ..Default::default()
    };
    assert!(e.check().unwrap_err().contains("esc.slew_limit_v_per_s"));
    let e = EscConfig {
        demod_lowpass_s: f64::NAN,
        ..Default::default()
    };
    assert!(e.check().unwrap_err().contains("esc.demod_lowpass_s"));
}

#[test]
fn the_true_esc_is_todays_and_its_config_reads_and_writes_as_before() {
    let d = EscConfig::default();
    assert_eq!(EscMismatch::default().apply(&d), d);
    assert!(d.is_as_stated());
    assert_eq!(d.stated_tau_s(), d.tau_esc_s);
    // Reports of the true ESC carry no new fields; a mismatched one says what it was.
    let json = serde_json::to_value(&d).unwrap();
    for k in ["stated_tau_factor", "slew_limit_v_per_s", "demod_lowpass_s"] {
        assert!(json.get(k).is_none(), "{k} in {json}");
    }
    let odd = m("tau:2+pole2:0.04").apply(&d);
    let json = serde_json::to_value(&odd).unwrap();
    assert_eq!(json["stated_tau_factor"], 2.0);
    assert_eq!(json["demod_lowpass_s"], 0.04);
    let back: EscConfig = serde_json::from_value(json).unwrap();
    assert_eq!(back, odd);
    assert!((odd.stated_tau_s() - 0.08).abs() < 1e-15);
    assert_eq!(EscMismatch::of(&odd), m("tau:2+pole2:0.04"));
}

#[test]
fn a_stated_time_constant_changes_what_the_learner_hears_not_the_physics() {
    let s = random(7, 16);
    let d = EscConfig {
        samples_per_period: 20,
        ..Default::default()
    };
    let truth = previous_scan(&s, &d, 240.0);
    assert!(truth.measured.len() > 4, "{:?}", truth.aborted);
    for f in ["tau:0.25", "tau:4"] {
        let o = previous_scan(&s, &m(f).apply(&d), 240.0);
        assert_eq!(o.measured, truth.measured, "{f}");
        assert_eq!(o.aborted, truth.aborted, "{f}");
    }
    // A physically different ESC scans differently.
    for f in ["slew:0.1", "pole2:0.04"] {
        let o = previous_scan(&s, &m(f).apply(&d), 240.0);
        let same = o.measured.len() == truth.measured.len()
            && o.measured.iter().zip(&truth.measured).all(|(a, b)| a == b);
        assert!(!same, "{f} scanned exactly as the first-order ESC");
    }
}

/// The step response from 1.5 dip widths off the dip: the first-order ESC approaches without
/// overshoot, the rate-limited one no faster than its limit and later, the two-pole one
/// overshoots; all three settle.
#[test]
fn a_slew_limited_esc_is_slower_and_a_second_pole_overshoots() {
    let p = PlantConfig {
        noise_std_hz: 0.0,
        ..Default::default()
    };
    let truth = p.true_minimum(Dip::Minus, -1.0, 1.5);
    let start = truth - 1.5 * p.dip_width_v;
    let d = EscConfig::default();
    let run = |e: &EscConfig| settle(&p, e, -1.0, 1.5, start, 1.0, 3);
    let first = run(&d);
    let slew = 0.25;
    let limited = run(&m(&format!("slew:{slew}")).apply(&d));
    let two_pole = run(&m("pole2:0.04").apply(&d));
    let dt = d.dt();
    let max_step = |u: &[f64]| {
        u.windows(2)
            .map(|w| (w[1] - w[0]).abs())
            .fold(0.0, f64::max)
    };
    // The limit binds: the first-order ESC moves faster than it at first.
    assert!(
        max_step(&first) > 1.5 * slew * dt,
        "{}",
        max_step(&first) / dt
    );
    assert!(max_step(&limited) <= slew * dt * (1.0 + 1e-12));
    // Time to halve the error.
    let half = |u: &[f64]| {
        u.iter()
            .position(|x| (x - truth).abs() < 0.75 * p.dip_width_v)
            .expect("halves the error")
    };
    assert!(
        half(&limited) as f64 > 1.2 * half(&first) as f64,
        "{} vs {}",
        half(&limited),
        half(&first)
    );
    // Overshoot past the minimum (the start is below it).
    let over = |u: &[f64]| u.iter().map(|x| x - truth).fold(0.0, f64::max);
    assert!(
        over(&first) < 0.5e-3,
        "first-order overshoot {}",
        over(&first)
    );
    assert!(
        over(&two_pole) > 2e-3,
        "two-pole overshoot {}",
        over(&two_pole)
    );
    for (name, u) in [("first", &first), ("slew", &limited), ("pole2", &two_pole)] {
        let e = (u.last().unwrap() - truth).abs();
        assert!(e < 1e-3, "{name}: final error {e}");
    }
}

#[test]
fn what_was_fed_forward_is_held_against_the_range_measured_before_it() {
    let measured = vec![vec![0.1, 0.2], vec![0.15, 0.25], vec![0.1, 0.1]];
    // Line 0's feedforward is not counted (a constant every source shares).
    let ff = vec![vec![9.0, 9.0], vec![0.32, 0.12], vec![0.25, -0.5]];
    let s = ServedStats::of(&ff, &measured, 0.05);
    assert_eq!(s.max_abs_v, 0.5);
    // Line 1 against [0.1, 0.2]: 0.32 is 0.12 beyond, more than the range's width 0.1 (which
    // is more than the 0.05 floor): outside. Line 2 against [0.1, 0.25]: 0.25 is inside, -0.5
    // is 0.6 beyond.
    assert!((s.excess_v - 0.6).abs() < 1e-12);
    assert_eq!(s.outside, 2);
    // The floor widens a narrow range: 0.12 beyond is within a 0.15 floor.
    assert_eq!(ServedStats::of(&ff[..2], &measured, 0.15).outside, 0);
    let wide = ServedStats::of(&ff, &measured, 1.0);
    assert_eq!(wide.outside, 0);
    let nan = ServedStats::of(&[vec![0.0], vec![f64::NAN]], &measured, 1.0);
    assert_eq!(nan.outside, 1);
    assert!(nan.excess_v.is_infinite());
}

#[test]
fn a_source_that_tells_the_learner_nothing_reuses_the_scans_of_the_same_physical_esc() {
    let esc: Vec<EscMismatch> = ["true", "tau:4", "slew:0.5", "tau:2+slew:0.5", "tau:0.5"]
        .iter()
        .map(|s| m(s))
        .collect();
    assert_eq!(stands_in(&esc, 0, Source::PREVIOUS), None);
    assert_eq!(stands_in(&esc, 1, Source::PREVIOUS), Some(0));
    assert_eq!(stands_in(&esc, 2, Source::PREVIOUS), None);
    assert_eq!(stands_in(&esc, 3, Source::PREVIOUS), Some(2));
    assert_eq!(stands_in(&esc, 4, Source::ORACLE), Some(0));
    for k in 0..esc.len() {
        assert_eq!(stands_in(&esc, k, Source::ROBUST), None);
    }
}

const CSV: &str = "\
surface,seed,dip,source,scan_time_s,completed,abort_line,mse_mv2,nmse,mean_compute_s,max_compute_s,budget_s,predictors,esc,served_max_abs_v,served_excess_v,served_outside
random-1,1,vplus,previous,60,false,3,,,,,0.5,,true,1.5,0,0
random-1,1,vplus,previous,120,true,,4.0,4e-5,,,1,,true,1.5,0,0
random-1,1,vplus,robust,60,true,,2.0,2e-5,0.1,0.1,0.5,gp:40,true,1.52,0.01,0
random-1,1,vplus,robust,120,true,,1.0,1e-5,0.1,0.1,1,gp:40,true,1.52,0.01,0
random-1,1,vplus,previous,60,false,3,,,,,0.5,,tau:4,1.5,0,0
random-1,1,vplus,previous,120,true,,4.0,4e-5,,,1,,tau:4,1.5,0,0
random-1,1,vplus,robust,60,false,5,,,0.1,0.1,0.5,previous_line:4,tau:4,1.6,0.02,0
random-1,1,vplus,robust,120,true,,8.0,8e-5,0.1,0.1,1,previous_line:40,tau:4,106,104.5,37
";

#[test]
fn the_summary_compares_each_mismatch_with_the_baseline_under_the_same_esc() {
    let rows = rows_from_csv(CSV).unwrap();
    let s = summarise(&rows, "previous", 1e-5);
    // Two cases: the true ESC keeps the old case name, the mismatch is part of the other's.
    let cases: Vec<&str> = s.cases.iter().map(|c| c.case.as_str()).collect();
    assert_eq!(cases, ["random-1 vplus", "random-1 vplus tau:4"]);
    let esc: Vec<(&str, &str)> = s
        .by_esc
        .iter()
        .map(|x| (x.esc.as_str(), x.source.as_str()))
        .collect();
    assert_eq!(
        esc,
        [
            ("true", "previous"),
            ("true", "robust"),
            ("tau:4", "previous"),
            ("tau:4", "robust")
        ]
    );
    let (t, f) = (&s.by_esc[1], &s.by_esc[3]);
    assert_eq!((t.cases, t.complete_no_later), (1, 1));
    assert!(t.complete_later.is_empty());
    assert_eq!((t.mse_pairs, t.mse_worse), (1, 0));
    assert_eq!((t.scans, t.served_outside), (2, 0));
    assert_eq!(t.served_max_abs_v, Some(1.52));
    // Under tau:4 robust completes only at 120 s, as previous does: no later; its MSE there is
    // twice the baseline's; 37 values left the envelope, 104.5 V beyond the measured range.
    assert_eq!((f.cases, f.complete_no_later), (1, 1));
    assert_eq!((f.mse_pairs, f.mse_worse), (1, 1));
    assert!((f.mse_ratio_max.unwrap() - 2.0).abs() < 1e-12);
    assert_eq!(f.served_outside, 37);
    assert_eq!(f.served_max_abs_v, Some(106.0));
    assert_eq!(f.served_excess_v, Some(104.5));
    // Overall, the pairs of both mismatches, never across them.
    let robust = s.sources.iter().find(|x| x.source == "robust").unwrap();
    assert_eq!((robust.mse_pairs, robust.mse_worse), (2, 1));
    let md = sqdm_client::family::esc_table(&s);
    assert!(md.contains("| tau:4 | robust | 1 of 1 |"), "{md}");
    assert!(md.contains("| 106.000 | 104500.0 | 37 (2) |"), "{md}");
    // A later shortest time is listed by case.
    let later = CSV
        .replace(
            "random-1,1,vplus,robust,120,true,,1.0,1e-5",
            "random-1,1,vplus,robust,120,false,9,,",
        )
        .replace(
            "random-1,1,vplus,robust,60,true,,2.0,2e-5",
            "random-1,1,vplus,robust,60,false,2,,",
        );
    let s = summarise(&rows_from_csv(&later).unwrap(), "previous", 1e-5);
    assert_eq!(
        s.by_esc[1].complete_later,
        ["random-1 vplus: - vs 120 s".to_string()]
    );
    // A CSV written before the mismatch columns reads as the true ESC.
    let old: String = CSV
        .lines()
        .take(5)
        .map(|l| l.split(',').take(13).collect::<Vec<_>>().join(",") + "\n")
        .collect();
    let rows = rows_from_csv(&old).unwrap();
    assert!(
        rows.iter()
            .all(|r| r.esc == "true" && r.served_outside.is_none())
    );
    assert_eq!(
        summarise(&rows, "previous", 1e-5).cases[0].case,
        "random-1 vplus"
    );
}

/// The learner source is told the stated time constant (which `esc_lag_fields` sends with the
/// pixel dwell, a test of `learner.rs`); the scan runs the true one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_learner_is_told_the_stated_time_constant() {
    use sqdm_client::run::{Job, feedforward, local_learner};

    let (server, client) = local_learner().await.unwrap();
    let s = random(3, 12);
    for (f, want) in [("true", 0.04), ("tau:4", 0.16), ("tau:0.25+slew:0.5", 0.01)] {
        for source in [Source::ROBUST, Source::PREVIOUS] {
            let job = Job {
                dip: Dip::Plus,
                source,
                plant: PlantConfig::default(),
                esc: m(f).apply(&EscConfig::default()),
                scan: ScanConfig::default(),
                learner: Default::default(),
            };
            let learner = source
                .method()
                .map(|_| (client.clone(), tokio::runtime::Handle::current()));
            let ff = feedforward(&s, &job, learner).unwrap();
            let told = ff.stated_esc_tau_s();
            match source {
                Source::PREVIOUS => assert_eq!(told, None),
                _ => assert!((told.unwrap() - want).abs() < 1e-15, "{f}: {told:?}"),
            }
            // The ESC the scan runs keeps the true time constant.
            assert_eq!(job.esc.tau_esc_s, 0.04);
        }
    }
    server.shutdown().await;
}
