//! The memory budget: the paper's settings fit, each limit named with its flag.

use super::*;
use crate::session::config::MIB;

fn spec(method: Method, ppl: u32, lines: u32) -> Result<SessionSpec, SessionError> {
    let cfg = SessionConfig {
        grid: Some(Grid {
            pixels_per_line: ppl,
            lines,
            pitch_x: 1.0,
            pitch_y: 1.0,
            origin_x: 0.0,
            origin_y: 0.0,
        }),
        method: Some(method),
        ..Default::default()
    };
    SessionSpec::new(Some(&cfg), &SessionDefaults::default())
}

fn limit_message(r: Result<SessionSpec, SessionError>) -> String {
    match r {
        Err(SessionError::Limit(m)) => m,
        other => panic!("expected a limit, got {other:?}"),
    }
}

#[test]
fn the_paper_settings_fit_well_within_the_default_budget() {
    let l = SessionLimits::default();
    for method in [Method::Fitc, Method::Ssgpr, Method::SodSlidingWindow] {
        let s = spec(method, 200, 200).unwrap();
        let need = s.footprint_bound(&l).total();
        assert!(need < l.memory_budget, "{method:?}: {need}");
    }
}

#[test]
fn each_limit_is_named_with_its_flag() {
    let m = limit_message(spec(Method::Fitc, 4097, 4));
    assert!(m.contains("--max-pixels-per-line"), "{m}");
    let m = limit_message(spec(Method::Fitc, 1024, 8192));
    assert!(m.contains("--max-grid-pixels"), "{m}");
    // FITC at 4096 pixels per line: m is capped at 1024, n = 5 x 4096: over the budget.
    let m = limit_message(spec(Method::Fitc, 4096, 16));
    assert!(m.contains("--session-memory-mib"), "{m}");
    let m = limit_message(spec(Method::Exact, 2048, 4));
    assert!(m.contains("--session-memory-mib"), "{m}");
}

#[test]
fn the_inducing_set_stops_growing_at_its_cap() {
    let s = spec(Method::Fitc, 200, 200).unwrap();
    assert_eq!(s.inducing_for(1000), 333);
    assert_eq!(s.inducing_for(100_000), 1024);
    assert_eq!(s.model_spec().max_inducing, 1024);
}

/// What a new user meets: a default FITC session on a 512 x 512 grid is admitted by the
/// default limits, priced above its measured peak (463 MiB on the release binary, pixel path
/// included) and within the default budget; a budget below its price refuses it naming the
/// flag, with the price by part.
#[test]
fn a_default_512_square_session_is_admitted_by_default_and_priced_above_its_measured_peak() {
    let s = spec(Method::Fitc, 512, 512).unwrap();
    let l = SessionLimits::default();
    let need = s.footprint_bound(&l).total();
    assert!(need > 463 * MIB && need <= l.memory_budget, "{need}");
    let small = SessionDefaults {
        limits: SessionLimits {
            memory_budget: 256 * MIB,
            ..l
        },
        ..SessionDefaults::default()
    };
    let cfg = SessionConfig {
        grid: Some(Grid {
            pixels_per_line: 512,
            lines: 512,
            pitch_x: 1.0,
            pitch_y: 1.0,
            origin_x: 0.0,
            origin_y: 0.0,
        }),
        ..Default::default()
    };
    let m = limit_message(SessionSpec::new(Some(&cfg), &small));
    assert!(
        m.contains("--session-memory-mib") && m.contains("256.0 MiB") && m.contains("model"),
        "{m}"
    );
}
