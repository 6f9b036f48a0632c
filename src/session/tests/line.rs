//! Line checks: every bad field named.

use super::*;

fn line_err(s: &Session, l: LineInput) -> String {
    match s.validate_line(l, &SessionDefaults::default()) {
        Err(SessionError::Invalid(m)) => m,
        other => panic!("expected INVALID_ARGUMENT, got {other:?}"),
    }
}

#[test]
fn bad_lines_name_the_field() {
    let s = session(4, 3);
    assert_eq!(
        line_err(&s, line(0, vec![0.0; 3])),
        "line.values has 3 entries, expected 4"
    );
    assert_eq!(
        line_err(&s, line(0, vec![0.0, 1.0, f64::NAN, 0.0])),
        "line.values[2] is NaN, values must be finite"
    );
    assert!(
        line_err(&s, line(0, vec![0.0, f64::INFINITY, 0.0, 0.0])).starts_with("line.values[1]")
    );
    assert!(line_err(&s, line(3, vec![0.0; 4])).starts_with("line.line_index must be < "));
    let mut l = line(0, vec![0.0; 4]);
    l.valid = vec![true; 2];
    assert_eq!(
        line_err(&s, l),
        "line.valid has 2 entries, expected 0 (all valid) or 4"
    );
    let mut l = line(0, vec![0.0; 4]);
    l.budget_seconds = -1.0;
    assert!(line_err(&s, l).starts_with("line.budget_seconds"));
    let ok = s
        .validate_line(line(2, vec![1.0; 4]), &SessionDefaults::default())
        .unwrap();
    assert_eq!(ok.valid, vec![true; 4]);
    assert_eq!(ok.budget, SessionDefaults::default().budget);
}

/// A line's `feedforward` must be empty or one finite value per pixel; errors name the field.
#[test]
fn a_lines_feedforward_is_optional_and_bad_values_name_the_field() {
    let s = session(4, 6);
    let mut l = line(0, vec![0.1; 4]);
    l.feedforward = vec![0.1; 4];
    assert_eq!(
        s.validate_line(l, &SessionDefaults::default())
            .unwrap()
            .feedforward,
        vec![0.1; 4]
    );
    let mut l = line(0, vec![0.1; 4]);
    l.feedforward = vec![0.1; 3];
    assert_eq!(
        line_err(&s, l),
        "line.feedforward has 3 entries, expected 0 (the served mean) or 4 (one per value)"
    );
    for v in [f64::NAN, f64::INFINITY, 1e3] {
        let mut l = line(0, vec![0.1; 4]);
        l.feedforward = vec![0.1, 0.1, v, 0.1];
        assert!(line_err(&s, l).starts_with("line.feedforward[2] is"), "{v}");
    }
}

/// A line of its own dwell is accepted (a bad dwell named), counted, and a session asked for
/// dwell advice recommends one within its limits with each prediction.
#[test]
fn a_line_of_another_dwell_is_accepted_and_the_next_dwell_recommended() {
    let mut c = config(8, 4);
    c.pixel_dwell_s = 0.01;
    c.esc_tau_s = 0.04;
    c.min_pixel_dwell_s = 0.002;
    c.max_pixel_dwell_s = 0.08;
    let mut s = Session::new(spec(&c).unwrap()).unwrap();
    let mut bad = line(0, vec![0.5; 8]);
    bad.pixel_dwell_s = -1.0;
    assert!(line_err(&s, bad).starts_with("line.pixel_dwell_s must be 0"));
    let defaults = SessionDefaults::default();
    for (k, dwell) in [(0u32, 0.0), (1, 0.04), (2, 0.0)] {
        let mut l = line(k, (0..8).map(|i| 0.5 + 0.001 * f64::from(i + k)).collect());
        l.pixel_dwell_s = dwell;
        let l = s.validate_line(l, &defaults).unwrap();
        assert_eq!(l.pixel_dwell_s, (dwell > 0.0).then_some(dwell));
        match s.accept_line(l, Instant::now()) {
            LineOutcome::Predicted(p) => {
                let d = p.dwell.expect("advice");
                assert!(d.pixel_dwell_s.is_finite());
                assert!((0.002..=0.08).contains(&d.pixel_dwell_s), "{d:?}");
            }
            other => panic!("line {k}: {other:?}"),
        }
    }
    assert_eq!(s.info("x", false).lines_other_dwell, 1);
    // Limits without the ESC's time constant, or out of order, are refused naming the field.
    let mut c2 = config(8, 4);
    c2.min_pixel_dwell_s = 0.002;
    c2.max_pixel_dwell_s = 0.08;
    assert!(err_msg(spec(&c2)).contains("config.esc_tau_s"));
    c.max_pixel_dwell_s = 0.001;
    assert!(err_msg(spec(&c)).contains("config.min_pixel_dwell_s"));
}
