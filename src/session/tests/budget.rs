//! The memory budget: the paper's settings fit, each limit named with its flag.

use super::*;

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
