//! The guard on everything the session serves, on the line and the pixel path.

use super::*;

/// Smooth lines within +-0.7 V, as a microscope measures them when its ESC tracks the surface
/// (better than the client says).
fn smooth(k: u32, ppl: u32) -> Vec<f64> {
    (0..ppl)
        .map(|i| {
            let (x, y) = (f64::from(i) / f64::from(ppl), f64::from(k));
            0.4 * (6.0 * x + 0.3 * y).sin() + 0.2 * (2.0 * x - 0.5 * y).cos()
        })
        .collect()
}

/// Every mean served is finite, within the session's envelope, and within its step of the
/// line measured before; every variance finite and >= 0.
fn assert_guarded(s: &Session, mean: &[f64], var: &[f64], reference: &[f64], what: &str) {
    let b = s.guard_bounds().expect("bounds after a line");
    for (i, (m, r)) in mean.iter().zip(reference).enumerate() {
        assert!(m.is_finite(), "{what}: mean[{i}] = {m}");
        assert!(
            *m >= b.lo && *m <= b.hi,
            "{what}: mean[{i}] = {m} outside {b:?}"
        );
        assert!(
            (m - r).abs() <= b.max_step + 1e-12,
            "{what}: mean[{i}] = {m}, step from {r}"
        );
    }
    assert!(
        var.iter().all(|v| v.is_finite() && *v >= 0.0),
        "{what}: {var:?}"
    );
}

/// The two cases that served 8.8e6 V and 106 V before the guard: a default FITC session fed
/// smooth lines, each sent with the feedforward the server served for it, under a lag stated
/// ill-conditioned (1.0366e-8 s / 1 s) and under an ESC faster than stated (0.02 s / 0.04 s).
#[test]
fn a_mis_stated_lag_never_makes_the_session_serve_a_value_outside_its_envelope() {
    let ppl = 96;
    for (dwell, tau) in [(1.0366e-8, 1.0), (0.02, 0.04)] {
        let mut c = config(ppl, 16);
        c.optimize = Some(false);
        c.pixel_dwell_s = dwell;
        c.esc_tau_s = tau;
        let mut s = Session::new(spec(&c).unwrap()).unwrap();
        let mut served: Option<Vec<f64>> = None;
        for k in 0..15u32 {
            let mut l = line(k, smooth(k, ppl));
            l.feedforward = served.take().unwrap_or_default();
            let l = s.validate_line(l, &SessionDefaults::default()).unwrap();
            let p = predicted(s.accept_line(l, Instant::now()));
            let what = format!("{dwell}/{tau} line {k}");
            assert_guarded(&s, &p.mean, &p.variance, &smooth(k, ppl), &what);
            assert!(p.mean.iter().all(|m| m.abs() < 1.0), "{what}: {:?}", p.mean);
            if p.guard.is_some() {
                assert_eq!(p.predictor, Predictor::MeasuredLine, "{what}");
                assert_eq!(p.mean, smooth(k, ppl), "{what}: the measured line");
            }
            served = Some(p.mean);
        }
        let info = s.info("x", false);
        assert_eq!(info.guard_replacements.len(), GuardReason::ALL.len());
        assert!(info.guard_bounds.is_some());
        assert!(info.esc_lag_gain.unwrap() <= crate::session::forecast::MAX_LAG_GAIN);
    }
}

/// A GP mean beyond the config's bias limits is replaced by the measured line, clamped into
/// them, and the session says so.
#[test]
fn a_prediction_beyond_the_bias_limits_is_replaced_by_the_measured_line() {
    let ppl = 12;
    let mut c = config(ppl, 8);
    c.optimize = Some(false);
    c.feedforward = Some(FeedforwardPolicy::Gp);
    // The line rises to 0.55 V; the limits stop at 0.3 V, where the GP's mean passes them.
    c.bias_min_v = -0.5;
    c.bias_max_v = 0.3;
    c.max_step_v = 10.0;
    let mut s = Session::new(spec(&c).unwrap()).unwrap();
    let values: Vec<f64> = (0..ppl).map(|i| 0.05 * f64::from(i)).collect();
    let p = predicted(accept(&mut s, 0, values.clone(), Vec::new()));
    let limits = s.guard_bounds().unwrap();
    assert_eq!((limits.lo, limits.hi), (-0.5, 0.3));
    assert_eq!(p.guard, Some(GuardReason::Envelope));
    assert_eq!(p.predictor, Predictor::MeasuredLine);
    let want: Vec<f64> = values.iter().map(|v| v.clamp(-0.5, 0.3)).collect();
    assert_eq!(p.mean, want);
    assert!(p.variance.iter().all(|v| v.is_finite() && *v >= 0.0));
    let info = s.info("x", false);
    assert_eq!(info.guard_replacements[2], (GuardReason::Envelope, 1));
    assert_eq!(info.last_predictor, Some(Predictor::MeasuredLine));
    assert!(info.predictor_lines.contains(&(Predictor::MeasuredLine, 1)));
    // Within the limits the GP is served as made.
    let mut c = c.clone();
    c.bias_max_v = 2.0;
    let mut s = Session::new(spec(&c).unwrap()).unwrap();
    let p = predicted(accept(&mut s, 0, values, Vec::new()));
    assert_eq!((p.guard, p.predictor), (None, Predictor::Gp));
}

/// The pixel path under an ill-conditioned lag (1e-6 s / 10 s) and hostile chunks (values up
/// to the input range, invalid flags): every pixel prediction that is served passes the guard.
#[test]
fn the_pixel_path_serves_nothing_outside_the_envelope_under_hostile_chunks() {
    use rand::{Rng, SeedableRng};
    let ppl = 16u32;
    for method in [Method::Ssgpr, Method::Fitc] {
        let mut c = config(ppl, 12);
        c.method = Some(method);
        c.optimize = Some(false);
        c.pixel_dwell_s = 1e-6;
        c.esc_tau_s = 10.0;
        for policy in [FeedforwardPolicy::Select, FeedforwardPolicy::Gp] {
            c.feedforward = Some(policy);
            let mut s = Session::new(spec(&c).unwrap()).unwrap();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
            accept(&mut s, 0, smooth(0, ppl), Vec::new());
            let mut served = 0;
            for k in 1..10u32 {
                let truth = smooth(k, ppl);
                let mut i = 0u32;
                while i < ppl {
                    let n = rng.random_range(1..=3).min(ppl - i);
                    let hostile = rng.random_bool(0.3);
                    let values: Vec<f64> = (i..i + n)
                        .map(|q| {
                            if hostile {
                                rng.random_range(-100.0..100.0)
                            } else {
                                truth[q as usize]
                            }
                        })
                        .collect();
                    let mut ch = chunk(k, i, values);
                    ch.feedforward = (i..i + n).map(|q| truth[q as usize] + 0.01).collect();
                    if rng.random_bool(0.2) {
                        ch.valid = (0..n).map(|_| rng.random_bool(0.5)).collect();
                    }
                    let out = pixels(&mut s, ch).unwrap();
                    if let Some(Ok(p)) = out.prediction {
                        served += 1;
                        let before = s.measured_reference(k - 1).unwrap();
                        let what = format!("{method:?} {policy:?} line {k} pixel {i}");
                        assert_guarded(
                            &s,
                            &p.current_mean,
                            &p.current_variance,
                            &before[p.first_pixel as usize..],
                            &what,
                        );
                        let b = s.guard_bounds().unwrap();
                        assert!(
                            p.next_mean
                                .iter()
                                .all(|m| m.is_finite() && *m >= b.lo && *m <= b.hi),
                            "{what}"
                        );
                        assert!(
                            p.next_variance.iter().all(|v| v.is_finite() && *v >= 0.0),
                            "{what}"
                        );
                    }
                    if let Some(l) = out.completed {
                        let l = s.validate_line(l, &SessionDefaults::default()).unwrap();
                        if let LineOutcome::Predicted(p) = s.accept_line(l, Instant::now()) {
                            let reference = s.measured_reference(k).unwrap();
                            assert_guarded(&s, &p.mean, &p.variance, &reference, "line");
                        }
                    }
                    i += n;
                }
            }
            assert!(
                served > 20,
                "{method:?} {policy:?}: {served} predictions served"
            );
        }
    }
}

#[test]
fn bias_limits_and_the_step_bound_are_checked_by_name() {
    let c = |lo: f64, hi: f64, step: f64| {
        let mut c = config(4, 4);
        c.bias_min_v = lo;
        c.bias_max_v = hi;
        c.max_step_v = step;
        c
    };
    assert!(spec(&c(0.0, 0.0, 0.0)).unwrap().guard.bias.is_none());
    assert_eq!(
        spec(&c(-1.0, 2.0, 0.5)).unwrap().guard.bias,
        Some((-1.0, 2.0))
    );
    assert_eq!(spec(&c(-1.0, 2.0, 0.5)).unwrap().guard.max_step, Some(0.5));
    assert!(err_msg(spec(&c(1.0, 1.0, 0.0))).contains("config.bias_min_v"));
    assert!(err_msg(spec(&c(2.0, 1.0, 0.0))).contains("config.bias_min_v"));
    assert!(err_msg(spec(&c(-101.0, 1.0, 0.0))).contains("config.bias_min_v"));
    assert!(err_msg(spec(&c(0.0, f64::NAN, 0.0))).contains("config.bias_max_v"));
    assert!(err_msg(spec(&c(0.0, 0.0, -0.1))).contains("config.max_step_v"));
    assert!(err_msg(spec(&c(0.0, 0.0, 201.0))).contains("config.max_step_v"));
    assert!(err_msg(spec(&c(0.0, 0.0, f64::INFINITY))).contains("config.max_step_v"));
    // Echoed back as set.
    let back = spec(&c(-1.0, 2.0, 0.5)).unwrap().to_config();
    assert_eq!(
        (back.bias_min_v, back.bias_max_v, back.max_step_v),
        (-1.0, 2.0, 0.5)
    );
}
