//! The session's rules, without a network.

use std::time::Instant;

use super::*;
use crate::gp::GpError;
use crate::gp::model;
use crate::gp::prior::Prior;
use crate::gp::types::{KernelForm, Method};

pub(crate) fn config(ppl: u32, lines: u32) -> SessionConfig {
    SessionConfig {
        grid: Some(Grid {
            pixels_per_line: ppl,
            lines,
            pitch_x: 1.0,
            pitch_y: 2.0,
            origin_x: 10.0,
            origin_y: -5.0,
        }),
        ..Default::default()
    }
}

/// Bounds wide enough that the guard on served values never replaces a prediction: for the
/// tests of the model's own arithmetic (the guard has tests of its own).
pub(crate) fn unguarded(c: &mut SessionConfig) {
    c.bias_min_v = -100.0;
    c.bias_max_v = 100.0;
    c.max_step_v = 200.0;
}

fn spec(cfg: &SessionConfig) -> Result<SessionSpec, SessionError> {
    SessionSpec::new(Some(cfg), &SessionDefaults::default())
}

fn err_msg(r: Result<SessionSpec, SessionError>) -> String {
    match r {
        Err(SessionError::Invalid(m)) => m,
        other => panic!("expected INVALID_ARGUMENT, got {other:?}"),
    }
}

#[test]
fn defaults_follow_the_method() {
    let s = spec(&config(8, 6)).unwrap();
    assert_eq!(s.method, Method::Fitc);
    assert_eq!(s.kernel, KernelForm::Isotropic);
    assert_eq!(s.active_lines, 5);
    assert!((s.inducing_ratio - 1.0 / 3.0).abs() < 1e-15);
    assert!(s.optimize);
    assert_eq!(
        s.max_evaluations,
        SessionDefaults::default().max_evaluations
    );

    let mut c = config(8, 6);
    c.method = Some(Method::Exact);
    let s = spec(&c).unwrap();
    assert_eq!(s.kernel, KernelForm::Ard);
    assert_eq!(s.active_lines, 2);

    let mut c = config(8, 3);
    c.method = Some(Method::Ssgpr);
    c.optimize = Some(false);
    c.max_evaluations = 7;
    let s = spec(&c).unwrap();
    assert_eq!(s.kernel, KernelForm::Isotropic);
    // The default of 5 is capped by a 3-line grid.
    assert_eq!(s.active_lines, 3);
    assert!(!s.optimize);
    assert_eq!(s.max_evaluations, 7);
}

#[test]
fn filled_config_round_trips() {
    let mut c = config(8, 6);
    c.priors = vec![PriorConfig {
        parameter: "log_sn".into(),
        prior: Some(Prior::Gaussian {
            mean: -3.0,
            std: 1.0,
        }),
    }];
    c.label = "V- of molecule A".into();
    let s = spec(&c).unwrap();
    let back = s.to_config();
    assert_eq!(back.method, Some(Method::Fitc));
    assert_eq!(back.active_lines, 5);
    assert_eq!(back.optimize, Some(true));
    let again = spec(&back).unwrap();
    assert_eq!(again, s);
    assert_eq!(again.to_config(), back);
}

#[test]
fn bad_configs_name_the_field() {
    assert_eq!(
        err_msg(SessionSpec::new(None, &SessionDefaults::default())),
        "config is required"
    );
    let mut c = config(8, 6);
    c.grid.as_mut().unwrap().pitch_x = -1.0;
    assert_eq!(
        err_msg(spec(&c)),
        "config.grid.pitch_x must be > 0 and finite, got -1"
    );
    let mut c = config(8, 6);
    c.grid.as_mut().unwrap().pitch_y = f64::NAN;
    assert!(err_msg(spec(&c)).starts_with("config.grid.pitch_y"));
    let mut c = config(1, 6);
    c.grid.as_mut().unwrap().pixels_per_line = 1;
    assert!(err_msg(spec(&c)).starts_with("config.grid.pixels_per_line"));
    let mut c = config(8, 6);
    c.grid = None;
    assert_eq!(err_msg(spec(&c)), "config.grid is required");
    let mut c = config(8, 6);
    c.inducing_ratio = 1.5;
    assert!(err_msg(spec(&c)).starts_with("config.inducing_ratio"));
    let mut c = config(8, 6);
    c.active_lines = 7;
    assert!(err_msg(spec(&c)).starts_with("config.active_lines"));
    let mut c = config(8, 6);
    c.initial = Some(InitialHyperparameters {
        length_scales: vec![1.0, 2.0],
        signal_std: 1.0,
        noise_std: 0.1,
        mean: 0.0,
    });
    assert!(err_msg(spec(&c)).starts_with("config.initial.length_scales has 2 entries"));
    let mut c = config(8, 6);
    c.initial = Some(InitialHyperparameters {
        length_scales: vec![1.0],
        signal_std: 0.0,
        noise_std: 0.1,
        mean: 0.0,
    });
    assert!(err_msg(spec(&c)).starts_with("config.initial.signal_std"));
    let mut c = config(8, 6);
    c.priors = vec![PriorConfig {
        parameter: "log_ell_x".into(),
        prior: Some(Prior::Clamped(1.0)),
    }];
    assert!(err_msg(spec(&c)).starts_with("config.priors[0].parameter"));
    let mut c = config(8, 6);
    c.priors = vec![PriorConfig {
        parameter: "log_sf".into(),
        prior: Some(Prior::Gaussian {
            mean: 0.0,
            std: -1.0,
        }),
    }];
    assert!(err_msg(spec(&c)).starts_with("config.priors[0].gaussian.std"));
    let mut c = config(8, 6);
    c.method = Some(Method::Exact);
    c.inducing_inputs = vec![(0.0, 0.0)];
    assert!(err_msg(spec(&c)).starts_with("config.inducing_inputs"));
    let mut c = config(8, 6);
    c.label = "x".repeat(MAX_LABEL_BYTES + 1);
    assert!(err_msg(spec(&c)).starts_with("config.label"));
}

fn session(ppl: u32, lines: u32) -> Session {
    Session::new(spec(&config(ppl, lines)).unwrap()).unwrap()
}

fn line(index: u32, values: Vec<f64>) -> LineInput {
    LineInput {
        index,
        values,
        valid: Vec::new(),
        budget_seconds: 0.0,
        feedforward: Vec::new(),
    }
}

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

fn accept(s: &mut Session, index: u32, values: Vec<f64>, valid: Vec<bool>) -> LineOutcome {
    let mut l = line(index, values);
    l.valid = valid;
    let l = s.validate_line(l, &SessionDefaults::default()).unwrap();
    s.accept_line(l, Instant::now())
}

#[test]
fn active_set_is_the_last_lines_by_index_without_invalid_pixels() {
    let mut s = session(4, 10);
    for k in [0, 1, 2, 3, 4, 5, 6] {
        accept(&mut s, k, vec![k as f64; 4], Vec::new());
    }
    assert_eq!(s.active_lines(), vec![2, 3, 4, 5, 6]);
    // A rescan of line 3 replaces it and makes it the newest: the active set ends there.
    accept(&mut s, 3, vec![30.0; 4], vec![true, false, true, false]);
    assert_eq!(s.lines().len(), 7);
    assert_eq!(s.active_lines(), vec![0, 1, 2, 3]);
    let d = s.active_dataset().unwrap();
    assert_eq!(d.len(), 3 * 4 + 2);
    // Positions follow the grid: pixel 2 of line 3 at (10 + 2*1, -5 + 3*2).
    let row = (0..d.len())
        .find(|&r| d.y[r] == 30.0 && d.x[(r, 0)] == 12.0)
        .unwrap();
    assert_eq!(d.x[(row, 1)], 1.0);
    assert!(!(0..d.len()).any(|r| d.y[r] == 30.0 && d.x[(r, 0)] == 11.0));
}

#[test]
fn last_line_of_the_grid_predicts_nothing() {
    let mut s = session(4, 3);
    let out = accept(&mut s, 2, vec![1.0; 4], Vec::new());
    assert_eq!(
        out,
        LineOutcome::EndOfGrid {
            lines_received: 1,
            model_version: 1
        }
    );
    assert_eq!(s.phase(), Phase::Active);
}

#[test]
fn all_invalid_line_gives_no_model_and_keeps_the_session() {
    let mut s = session(4, 3);
    match accept(&mut s, 0, vec![1.0; 4], vec![false; 4]) {
        LineOutcome::NoData(why) => assert!(why.contains("no valid pixel"), "{why}"),
        other => panic!("{other:?}"),
    }
    assert_eq!(s.model_version(), 0);
    assert!(s.fit_job().is_none());
    assert!(matches!(
        s.predict_points(&[(0.0, 0.0)]),
        Err(SessionError::NoModel)
    ));
}

/// The refined prediction a fit gave.
fn refined(out: FitOutcome) -> LinePrediction {
    match out {
        FitOutcome::Fitted(Some(p)) => p,
        other => panic!("expected a refined prediction, got {other:?}"),
    }
}

#[test]
fn feedforward_options_default_to_select_and_bad_values_name_the_field() {
    let s = spec(&config(8, 6)).unwrap();
    assert_eq!(
        s.feedforward,
        Policy::Select {
            lines: forecast::DEFAULT_SELECTION_LINES,
            margin: forecast::DEFAULT_SELECTION_MARGIN,
        }
    );
    let echoed = s.to_config();
    assert_eq!(echoed.feedforward, Some(FeedforwardPolicy::Select));
    assert_eq!(echoed.selection_lines, forecast::DEFAULT_SELECTION_LINES);
    assert_eq!(echoed.selection_margin, forecast::DEFAULT_SELECTION_MARGIN);
    assert_eq!(spec(&echoed).unwrap(), s);
    let mut c = config(8, 6);
    c.feedforward = Some(FeedforwardPolicy::Gp);
    let gp = spec(&c).unwrap();
    assert_eq!(gp.feedforward, Policy::Gp);
    assert_eq!(spec(&gp.to_config()).unwrap(), gp);
    c.feedforward = Some(FeedforwardPolicy::Select);
    c.selection_lines = 5;
    c.selection_margin = 1.0;
    assert_eq!(
        spec(&c).unwrap().feedforward,
        Policy::Select {
            lines: 5,
            margin: 1.0
        }
    );
    let mut c = config(8, 6);
    c.selection_lines = forecast::MAX_SELECTION_LINES + 1;
    assert_eq!(
        err_msg(spec(&c)),
        "config.selection_lines must be <= 64, got 65"
    );
    for m in [1.5, -0.5, f64::NAN, f64::INFINITY] {
        let mut c = config(8, 6);
        c.selection_margin = m;
        assert!(
            err_msg(spec(&c)).starts_with("config.selection_margin must be in (0, 1]"),
            "{m}"
        );
    }
}

/// The transport margin: 5 ms by default, echoed back, checked with the field named.
#[test]
fn the_transport_margin_defaults_round_trips_and_is_checked() {
    let s = spec(&config(8, 6)).unwrap();
    assert_eq!(s.transport_margin, std::time::Duration::from_millis(5));
    assert_eq!(s.to_config().transport_margin_seconds, Some(0.005));
    assert_eq!(spec(&s.to_config()).unwrap(), s);
    let mut c = config(8, 6);
    c.transport_margin_seconds = Some(0.0);
    assert_eq!(
        spec(&c).unwrap().transport_margin,
        std::time::Duration::ZERO
    );
    c.transport_margin_seconds = Some(0.25);
    assert_eq!(
        spec(&c).unwrap().transport_margin,
        std::time::Duration::from_millis(250)
    );
    for m in [-0.001, 10.5, f64::NAN, f64::INFINITY] {
        c.transport_margin_seconds = Some(m);
        assert!(
            err_msg(spec(&c)).starts_with("config.transport_margin_seconds must be in [0, 10]"),
            "{m}"
        );
    }
}

#[test]
fn the_escs_lag_is_optional_both_or_neither_and_bad_values_name_the_field() {
    assert_eq!(spec(&config(8, 6)).unwrap().esc_lag, None);
    let mut c = config(8, 6);
    c.pixel_dwell_s = 0.013;
    c.esc_tau_s = 0.04;
    let s = spec(&c).unwrap();
    assert_eq!(
        s.esc_lag,
        Some(forecast::EscLag {
            pixel_dwell_s: 0.013,
            tau_s: 0.04
        })
    );
    let echoed = s.to_config();
    assert_eq!((echoed.pixel_dwell_s, echoed.esc_tau_s), (0.013, 0.04));
    assert_eq!(spec(&echoed).unwrap(), s);
    for v in [-0.01, f64::NAN, f64::INFINITY, 3601.0] {
        let mut c = config(8, 6);
        c.pixel_dwell_s = v;
        c.esc_tau_s = 0.04;
        assert!(
            err_msg(spec(&c))
                .starts_with("config.pixel_dwell_s must be 0 (unknown) or in (0, 3600]"),
            "{v}"
        );
        let mut c = config(8, 6);
        c.pixel_dwell_s = 0.013;
        c.esc_tau_s = v;
        assert!(
            err_msg(spec(&c)).starts_with("config.esc_tau_s must be 0 (unknown) or in (0, 3600]"),
            "{v}"
        );
    }
    let mut c = config(8, 6);
    c.pixel_dwell_s = 0.013;
    assert_eq!(
        err_msg(spec(&c)),
        "config.esc_tau_s must be > 0 when config.pixel_dwell_s is set"
    );
    let mut c = config(8, 6);
    c.esc_tau_s = 0.04;
    assert_eq!(
        err_msg(spec(&c)),
        "config.pixel_dwell_s must be > 0 when config.esc_tau_s is set"
    );
}

/// A surface that rises steeply for six lines and then stays flat: the GP extrapolates the
/// rise past its end. Under the paper's policy every prediction is the GP's; under the
/// default one, once the GP has mispredicted the measured lines more than the previous line,
/// the previous line is served, and the served mean is exactly that predictor's line.
#[test]
fn select_serves_the_previous_line_once_the_gp_overshoots_and_says_so() {
    let (ppl, n) = (8u32, 16u32);
    let surface = |k: u32| -> Vec<f64> {
        let level = 0.05 * f64::from(k.min(6));
        (0..ppl).map(|i| level + 0.001 * f64::from(i)).collect()
    };
    let run = |policy: FeedforwardPolicy| {
        let mut c = config(ppl, n);
        unguarded(&mut c);
        c.feedforward = Some(policy);
        c.max_evaluations = 10;
        let mut s = Session::new(spec(&c).unwrap()).unwrap();
        let mut out = Vec::new();
        for k in 0..n - 1 {
            if let LineOutcome::Predicted(p) = accept(&mut s, k, surface(k), Vec::new()) {
                out.push(p);
            }
        }
        (s, out)
    };
    let (gp_session, gp) = run(FeedforwardPolicy::Gp);
    assert!(gp.iter().all(|p| p.predictor == Predictor::Gp));
    let (sel_session, sel) = run(FeedforwardPolicy::Select);
    // No score before line 1 is measured: the previous line.
    assert_eq!(sel[0].predictor, Predictor::PreviousLine);
    assert_eq!(sel[0].mean, surface(0));
    for (p, g) in sel.iter().zip(&gp) {
        // The variance is the GP's whichever predictor made the mean.
        assert_eq!(p.variance, g.variance);
        match p.predictor {
            Predictor::Gp => assert_eq!(p.mean, g.mean),
            Predictor::PreviousLine => assert_eq!(p.mean, surface(p.source_line)),
            Predictor::Linear => {}
            Predictor::MeasuredLine => panic!("no lag known and no guard replacement: {p:?}"),
        }
    }
    // Well after the rise ended the flat surface is predicted exactly by the previous line.
    let last = sel.last().unwrap();
    assert_ne!(last.predictor, Predictor::Gp, "{sel:?}");
    let err = |p: &LinePrediction| {
        let t = surface(p.target_line);
        p.mean
            .iter()
            .zip(&t)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max)
    };
    // Over the lines after the rise, the served error is no worse than the GP's.
    let tail = |v: &[LinePrediction]| v[7..].iter().map(err).sum::<f64>();
    assert!(
        tail(&sel) <= tail(&gp) + 1e-12,
        "{} {}",
        tail(&sel),
        tail(&gp)
    );
    // The view reports the counts, the recent errors and the last predictor.
    let info = sel_session.info("x", false);
    assert!(
        info.predictor_lines
            .iter()
            .any(|(p, _)| *p == Predictor::PreviousLine)
    );
    assert!(!info.predictor_rms_error.is_empty());
    assert_eq!(info.last_predictor, Some(last.predictor));
    assert_eq!(
        gp_session.info("x", false).predictor_lines,
        vec![(Predictor::Gp, gp.len() as u64)]
    );
}

fn wave(k: u32, n: u32) -> Vec<f64> {
    (0..n)
        .map(|i| (0.5 * f64::from(i)).sin() + 0.2 * f64::from(k))
        .collect()
}

#[test]
fn a_fit_refines_the_next_line_with_a_higher_version() {
    let mut c = config(8, 6);
    c.max_evaluations = 15;
    let mut s = Session::new(spec(&c).unwrap()).unwrap();
    let LineOutcome::Predicted(p0) = accept(&mut s, 0, wave(0, 8), Vec::new()) else {
        panic!()
    };
    assert_eq!(
        (p0.source_line, p0.target_line, p0.model_version),
        (0, 1, 1)
    );
    let LineOutcome::Predicted(p1) = accept(&mut s, 1, wave(1, 8), Vec::new()) else {
        panic!()
    };
    assert_eq!(p1.model_version, 2);
    let job = s.fit_job().unwrap();
    assert_eq!(job.data.len(), 16);
    let r = job.run();
    let refined = refined(s.apply_fit(&job, r));
    assert_eq!(refined.kind, PredictionKind::Refined);
    assert_eq!((refined.source_line, refined.target_line), (1, 2));
    assert_eq!(refined.model_version, 3);
    assert!(refined.fit.evaluations > 0);
    assert_ne!(refined.fit.hyperparameters, p1.fit.hyperparameters);
    assert!(s.last_fit().failure.is_empty());
}

/// The provisional path reuses the previous factorisation once the window is full, and its
/// predictions are those of conditioning the active set afresh; a lost pixel, a fit that
/// moved the hyperparameters or a rescan falls back to conditioning afresh.
#[test]
fn a_full_sliding_window_reuses_the_factorisation_and_predicts_the_same() {
    let (ppl, lines) = (12, 30);
    // The GP's own mean is compared: the paper's policy serves it unchanged.
    let mut c = config(ppl, lines);
    unguarded(&mut c);
    c.feedforward = Some(FeedforwardPolicy::Gp);
    let mut s = Session::new(spec(&c).unwrap()).unwrap();
    let fresh_prediction = |s: &Session, target: u32| {
        let data = s.active_dataset().unwrap();
        let post = model::condition(&s.checked, &data, s.hyperparameters().unwrap()).unwrap();
        post.predict(s.spec.grid.line_inputs(target).as_ref())
            .unwrap()
    };
    let mut reused = Vec::new();
    for k in 0..9 {
        let LineOutcome::Predicted(p) = accept(&mut s, k, wave(k, ppl), Vec::new()) else {
            panic!("line {k}")
        };
        reused.push(s.last_conditioning_reused().unwrap());
        let want = fresh_prediction(&s, k + 1);
        for (i, (a, b)) in p.mean.iter().zip(&want.mean).enumerate() {
            assert!((a - b).abs() < 1e-9, "line {k} pixel {i}: mean {a} vs {b}");
        }
        for (a, b) in p.variance.iter().zip(&want.var) {
            assert!((a - b).abs() < 1e-9, "line {k}: var {a} vs {b}");
        }
    }
    // Lines 0-4 fill the 5-line window (n changes, the inducing inputs are re-placed).
    assert_eq!(
        reused,
        [false, false, false, false, false, true, true, true, true]
    );
    // A lost pixel changes the geometry.
    let mut valid = vec![true; ppl as usize];
    valid[3] = false;
    accept(&mut s, 9, wave(9, ppl), valid);
    assert_eq!(s.last_conditioning_reused(), Some(false));
    accept(&mut s, 10, wave(10, ppl), Vec::new());
    assert_eq!(
        s.last_conditioning_reused(),
        Some(false),
        "line 9 is still active"
    );
    // A fit that moves the hyperparameters.
    for k in 11..16 {
        accept(&mut s, k, wave(k, ppl), Vec::new());
    }
    assert_eq!(s.last_conditioning_reused(), Some(true));
    let job = s.fit_job().unwrap();
    let r = job.run();
    refined(s.apply_fit(&job, r));
    accept(&mut s, 16, wave(16, ppl), Vec::new());
    assert_eq!(
        s.last_conditioning_reused(),
        Some(true),
        "the fitted model's factorisation moves with the window"
    );
    let mut h = s.hyperparameters().unwrap().clone();
    h.log_ell[0] += 0.1;
    s.hyp = Some(h);
    accept(&mut s, 17, wave(17, ppl), Vec::new());
    assert_eq!(s.last_conditioning_reused(), Some(false));
    // A rescan of an older line.
    accept(&mut s, 17, wave(17, ppl), Vec::new());
    assert_eq!(
        s.last_conditioning_reused(),
        Some(true),
        "same window, same geometry"
    );
    accept(&mut s, 12, wave(12, ppl), Vec::new());
    assert_eq!(s.last_conditioning_reused(), Some(false));
}

#[test]
fn a_stale_fit_only_moves_the_warm_start() {
    let mut s = session(8, 6);
    accept(&mut s, 0, wave(0, 8), Vec::new());
    accept(&mut s, 1, wave(1, 8), Vec::new());
    let job = s.fit_job().unwrap();
    accept(&mut s, 2, wave(2, 8), Vec::new());
    assert!(s.is_stale(&job));
    let v = s.model_version();
    let r = job.run().unwrap();
    let fitted = r.1.hyperparameters.log_ell.clone();
    assert_eq!(s.apply_fit(&job, Ok(r)), FitOutcome::Stale);
    assert_eq!(s.model_version(), v);
    assert_eq!(s.hyperparameters().unwrap().log_ell, fitted);
    // The next fit starts from there on the newest data.
    let next = s.fit_job().unwrap();
    assert_eq!(next.init.log_ell, fitted);
    assert_eq!(next.data.len(), 24);
}

#[test]
fn fitc_inducing_inputs_slide_with_the_active_window() {
    let mut c = config(9, 8);
    c.active_lines = 2;
    let mut s = Session::new(spec(&c).unwrap()).unwrap();
    accept(&mut s, 0, wave(0, 9), Vec::new());
    accept(&mut s, 1, wave(1, 9), Vec::new());
    let z1 = s.hyperparameters().unwrap().points.clone().unwrap();
    accept(&mut s, 2, wave(2, 9), Vec::new());
    let z2 = s.hyperparameters().unwrap().points.clone().unwrap();
    assert_eq!(z1.nrows(), z2.nrows());
    for i in 0..z1.nrows() {
        assert_eq!(z2[(i, 0)], z1[(i, 0)]);
        // One line further, pitch_y = 2 nm.
        assert!((z2[(i, 1)] - z1[(i, 1)] - 2.0).abs() < 1e-12);
    }
}

#[test]
fn a_failed_fit_keeps_the_model() {
    let mut s = session(8, 6);
    accept(&mut s, 0, wave(0, 8), Vec::new());
    let job = s.fit_job().unwrap();
    let v = s.model_version();
    let h = s.hyperparameters().cloned();
    let out = s.apply_fit(&job, Err(GpError::FitFailed("no step".into())));
    assert!(matches!(out, FitOutcome::Failed(_)), "{out:?}");
    assert_eq!(s.model_version(), v);
    assert_eq!(s.hyperparameters().cloned(), h);
    assert!(s.last_fit().failure.contains("no step"));
    assert!(s.posterior().is_some());
}

/// An evolving-GP session on a `ppl x lines` grid (pitch 1 nm x 2 nm) with fixed starting
/// hyperparameters, so which points carry information is known.
fn evolving(ppl: u32, lines: u32, threshold: f64, optimize: bool) -> Session {
    let mut c = config(ppl, lines);
    c.method = Some(Method::SodEvolving);
    c.optimize = Some(optimize);
    c.max_evaluations = 10;
    c.initial = Some(InitialHyperparameters {
        length_scales: vec![2.0, 200.0],
        signal_std: 1.0,
        noise_std: 1e-3,
        mean: 0.0,
    });
    c.sod = Some(SodConfig {
        error_threshold: threshold,
        std_threshold: threshold,
        ..Default::default()
    });
    Session::new(spec(&c).unwrap()).unwrap()
}

/// A surface constant in y over lines `< 10`, another one from line 10 on.
fn shifted(k: u32, n: u32) -> Vec<f64> {
    (0..n)
        .map(|i| {
            let x = f64::from(i);
            if k < 10 {
                (0.5 * x).sin()
            } else {
                (0.5 * x).cos() + 1.0
            }
        })
        .collect()
}

fn predicted(out: LineOutcome) -> LinePrediction {
    match out {
        LineOutcome::Predicted(p) => p,
        other => panic!("expected a prediction, got {other:?}"),
    }
}

/// Points of the evolving set from line `k`.
fn points_from(s: &Session, k: u32) -> usize {
    let ev = s.evolving.as_ref().unwrap();
    ev.origin.values().filter(|o| o.0 == k).count()
}

#[test]
fn evolving_set_keeps_old_informative_lines_and_skips_redundant_ones() {
    let mut s = evolving(8, 20, 0.02, false);
    for k in 0..10 {
        let p = predicted(accept(&mut s, k, shifted(k, 8), Vec::new()));
        // The provisional prediction is the GP on the evolving set.
        assert_eq!(p.points_used as usize, s.model_points());
        assert_eq!(s.training_dataset().unwrap().len(), s.model_points());
    }
    // 80 points offered, capacity 16 (two lines): the repeats of the surface stayed out, so
    // the whole first line, older than the last two (8, 9), is still in the set.
    let lines = s.model_lines();
    assert_eq!(points_from(&s, 0), 8, "{lines:?}");
    assert!(s.model_points() < 16, "{lines:?}");
    assert!((4..=8).all(|k| points_from(&s, k) == 0), "{lines:?}");

    // A new surface from line 10: its points carry information, enter and evict the oldest;
    // its own repeats stay out again.
    for k in 10..14 {
        let p = predicted(accept(&mut s, k, shifted(k, 8), Vec::new()));
        assert_eq!(p.points_used as usize, s.model_points());
    }
    let lines = s.model_lines();
    assert_eq!(s.model_points(), 16, "{lines:?}");
    assert!((0..10).all(|k| points_from(&s, k) == 0), "{lines:?}");
    assert_eq!(lines.first(), Some(&10), "{lines:?}");
    assert!(points_from(&s, 10) + points_from(&s, 11) >= 12, "{lines:?}");
    // A sliding window would hold 12 and 13 only.
    assert_eq!(s.active_lines(), vec![12, 13]);
    let info = s.info("id", false);
    assert_eq!(info.active_points, 16);
    assert_eq!(info.model_lines, lines);
}

#[test]
fn evolving_first_line_is_admitted_whole_then_judged() {
    // Thresholds no point exceeds: only the unjudged first line is in the set.
    let mut s = evolving(8, 6, 10.0, false);
    let info = s.info("id", false);
    assert_eq!(info.active_points, 0);
    assert!(info.model_lines.is_empty());
    let p = predicted(accept(
        &mut s,
        0,
        wave(0, 8),
        vec![false; 8]
            .into_iter()
            .enumerate()
            .map(|(i, _)| i != 3)
            .collect(),
    ));
    assert_eq!(p.points_used, 7);
    let p = predicted(accept(&mut s, 1, wave(1, 8), Vec::new()));
    assert_eq!(p.points_used, 7);
    assert_eq!(s.model_lines(), vec![0]);
}

#[test]
fn evolving_fit_runs_on_the_set_and_refines_with_it() {
    let mut s = evolving(8, 20, 0.02, true);
    for k in 0..8 {
        accept(&mut s, k, shifted(k, 8), Vec::new());
    }
    let job = s.fit_job().unwrap();
    assert!(job.preselected);
    assert_eq!(job.data.len(), s.model_points());
    assert!(s.model_lines().iter().any(|&l| l < 6));
    let refined = refined(s.apply_fit(&job, job.run()));
    assert_eq!(refined.points_used as usize, s.model_points());
    assert!(refined.fit.evaluations > 0);
    // The next line is judged under the fitted hyperparameters.
    let fitted = s.hyperparameters().cloned().unwrap();
    accept(&mut s, 8, shifted(8, 8), Vec::new());
    assert_eq!(s.hyperparameters(), Some(&fitted));
    let ev = s.evolving.as_ref().unwrap();
    assert_eq!(ev.set.hyperparameters(), &fitted);
}

#[test]
fn evolving_rescan_replaces_the_old_points_of_the_line() {
    let mut s = evolving(8, 20, 0.02, false);
    for k in 0..4 {
        accept(&mut s, k, shifted(k, 8), Vec::new());
    }
    assert!(s.model_lines().contains(&0));
    // Line 0 again, 5 V higher: its old points leave, the new ones are news and enter.
    let new: Vec<f64> = shifted(0, 8).iter().map(|v| v + 5.0).collect();
    accept(&mut s, 0, new.clone(), Vec::new());
    let d = s.training_dataset().unwrap();
    let y0 = s.spec().grid.position(0, 0).1;
    let on_line0: Vec<f64> = (0..d.len())
        .filter(|&r| d.x[(r, 1)] == y0)
        .map(|r| d.y[r])
        .collect();
    assert!(!on_line0.is_empty());
    assert!(on_line0.iter().all(|v| new.contains(v)), "{on_line0:?}");
    // The rescanned points are the newest: last in the set.
    assert_eq!(d.x[(d.len() - 1, 1)], y0);
    assert_eq!(s.model_points(), d.len());
}

#[test]
fn evolving_restore_replays_to_the_same_set_and_predictions() {
    let mut a = evolving(8, 20, 0.02, false);
    let mut stored = Vec::new();
    for (k, values) in (0..13)
        .map(|k| (k, shifted(k, 8)))
        .chain([(5, shifted(12, 8)), (13, shifted(13, 8))])
    {
        let mut l = line(k, values);
        l.valid = (0..8).map(|i| (i + k) % 5 != 0).collect();
        let l = a.validate_line(l, &SessionDefaults::default()).unwrap();
        stored.push(l.clone());
        a.accept_line(l, Instant::now());
    }
    let mut b = Session::restore(a.spec().clone(), stored, a.hyperparameters().cloned()).unwrap();
    b.resume(a.model_version(), a.points_anchor()).unwrap();
    assert!(b.model_version() > a.model_version());
    assert_eq!(b.model_lines(), a.model_lines());
    assert_eq!(b.model_points(), a.model_points());
    // Old lines survive, so the replay is more than the last two lines.
    assert!(b.model_lines().len() > 2, "{:?}", b.model_lines());
    let pts: Vec<(f64, f64)> = (0..8)
        .flat_map(|i| [14, 3].map(|k| a.spec().grid.position(i, k)))
        .collect();
    let (pa, pb) = (
        a.predict_points(&pts).unwrap(),
        b.predict_points(&pts).unwrap(),
    );
    for i in 0..pts.len() {
        assert!((pa.mean[i] - pb.mean[i]).abs() < 1e-9);
        assert!((pa.var[i] - pb.var[i]).abs() < 1e-9);
    }
}

#[test]
fn grid_positions() {
    let g = spec(&config(3, 4)).unwrap().grid;
    assert_eq!(g.position(2, 3), (12.0, 1.0));
    let m = g.line_inputs(1);
    assert_eq!((m.nrows(), m.ncols()), (3, 2));
    assert_eq!((m[(1, 0)], m[(1, 1)]), (11.0, -3.0));
}

// ---- Pixelwise streaming -------------------------------------------------------------------

fn chunk(line_index: u32, first_pixel: u32, values: Vec<f64>) -> PixelsInput {
    PixelsInput {
        line_index,
        first_pixel,
        values,
        ..Default::default()
    }
}

fn pixels(s: &mut Session, c: PixelsInput) -> Result<PixelsOutcome, SessionError> {
    s.accept_pixels(c, Instant::now(), &SessionDefaults::default())
}

fn pixel_err(s: &mut Session, c: PixelsInput) -> String {
    match pixels(s, c) {
        Err(SessionError::Invalid(m)) => m,
        other => panic!("expected INVALID_ARGUMENT, got {other:?}"),
    }
}

/// A session without fits (the hyperparameters stay put), `lines` lines of `ppl` pixels.
fn pixel_session(ppl: u32, lines: u32, active: u32) -> Session {
    let mut c = config(ppl, lines);
    unguarded(&mut c);
    c.optimize = Some(false);
    c.active_lines = active;
    Session::new(spec(&c).unwrap()).unwrap()
}

/// A fresh conditioning of the session's method at its hyperparameters on the last `cap` valid
/// pixels of `measured` (position, value, valid; in measuring order), predicting at `xs`:
/// FITC's evaluator, SSGPR's posterior, or the exact GP's for the sliding-window SoD.
fn fresh_prediction(
    s: &Session,
    measured: &[((f64, f64), f64, bool)],
    cap: usize,
    xs: &[(f64, f64)],
) -> crate::gp::types::Predictive {
    let ok: Vec<_> = measured.iter().filter(|m| m.2).collect();
    let ok = &ok[ok.len().saturating_sub(cap)..];
    let x = faer::Mat::from_fn(
        ok.len(),
        2,
        |i, j| if j == 0 { ok[i].0.0 } else { ok[i].0.1 },
    );
    let y: Vec<f64> = ok.iter().map(|m| m.1).collect();
    let h = s.hyperparameters().unwrap();
    let priors = crate::gp::prior::Priors::default();
    let post: Box<dyn crate::gp::types::Posterior> = match s.spec().method {
        Method::Fitc => Box::new(
            crate::gp::fitc::FitcEvaluator::default()
                .posterior(x.as_ref(), &y, h.points.as_ref().unwrap().as_ref(), h, 0.0)
                .unwrap(),
        ),
        Method::Ssgpr => Box::new(
            crate::gp::ssgpr::SsgprPosterior::new(&crate::gp::types::Dataset { x, y }, h, &priors)
                .unwrap(),
        ),
        Method::SodSlidingWindow => {
            Box::new(crate::gp::exact::ExactPosterior::new(x.as_ref(), &y, h, &priors).unwrap())
        }
        m => panic!("no fresh conditioning for {m:?} here"),
    };
    predict_with(post.as_ref(), xs).unwrap()
}

#[test]
fn pixel_predictions_equal_a_fresh_conditioning_on_the_pixel_window() {
    let (ppl, active) = (12u32, 3u32);
    let mut s = pixel_session(ppl, 8, active);
    let g = s.spec().grid;
    let cap = (ppl * active) as usize;
    let mut measured = Vec::new();
    for k in 0..2 {
        let v = wave(k, ppl);
        for (i, &y) in v.iter().enumerate() {
            measured.push((g.position(i as u32, k), y, true));
        }
        accept(&mut s, k, v, Vec::new());
    }
    let mut worst = 0.0f64;
    for k in 2..6u32 {
        let v = wave(k, ppl);
        // Chunks of 1, 2 and 3 pixels, one pixel invalid per line.
        let mut i = 0usize;
        let mut size = 1;
        while i < ppl as usize {
            let end = (i + size).min(ppl as usize);
            let mut c = chunk(k, i as u32, v[i..end].to_vec());
            c.valid = (i..end).map(|p| p != 5).collect();
            for (p, &y) in v.iter().enumerate().take(end).skip(i) {
                measured.push((g.position(p as u32, k), y, p != 5));
            }
            let out = pixels(&mut s, c).unwrap();
            let p = out.prediction.unwrap().unwrap();
            assert_eq!((p.line_index, p.first_pixel), (k, end as u32));
            assert_eq!(p.current_mean.len(), ppl as usize - end);
            assert_eq!(p.next_line, Some(k + 1));
            assert_eq!(p.next_mean.len(), ppl as usize);
            assert_eq!(
                s.pixel_window_points(),
                measured.iter().filter(|m| m.2).count().min(cap)
            );
            let xs: Vec<(f64, f64)> = (end as u32..ppl)
                .map(|q| g.position(q, k))
                .chain((0..ppl).map(|q| g.position(q, k + 1)))
                .collect();
            let want = fresh_prediction(&s, &measured, cap, &xs);
            let got_mean: Vec<f64> = p.current_mean.iter().chain(&p.next_mean).copied().collect();
            let got_var: Vec<f64> = p
                .current_variance
                .iter()
                .chain(&p.next_variance)
                .copied()
                .collect();
            for (a, b) in got_mean
                .iter()
                .zip(&want.mean)
                .chain(got_var.iter().zip(&want.var))
            {
                worst = worst.max((a - b).abs());
            }
            if end == ppl as usize {
                // The completing chunk hands the line on; the line path goes on as for `line`.
                let l = out.completed.expect("line complete");
                assert_eq!((l.index, &l.values), (k, &v));
                let l = s.validate_line(l, &SessionDefaults::default()).unwrap();
                assert!(matches!(
                    s.accept_line(l, Instant::now()),
                    LineOutcome::Predicted(_)
                ));
                assert_eq!(s.line_in_progress(), None);
            } else {
                assert!(out.completed.is_none());
                assert_eq!(s.line_in_progress(), Some((k, end as u32)));
            }
            i = end;
            size = size % 3 + 1;
        }
    }
    assert!(worst < 1e-9, "pixel path vs fresh conditioning: {worst:e}");
    // The per-line slide of the inducing inputs refactored the pixel model each line.
    assert!(s.pixel_refactors().unwrap().requested >= 4);
}

#[test]
fn bad_chunks_name_the_field_and_store_nothing() {
    let mut s = pixel_session(6, 4, 2);
    accept(&mut s, 0, wave(0, 6), Vec::new());
    pixels(&mut s, chunk(1, 0, vec![0.1, 0.2])).unwrap();
    let before = (s.line_in_progress(), s.pixel_window_points());
    assert_eq!(
        pixel_err(&mut s, chunk(1, 1, vec![0.3])),
        "pixels.first_pixel 1 overlaps pixels already received (the line has 2)"
    );
    assert_eq!(
        pixel_err(&mut s, chunk(1, 3, vec![0.3])),
        "pixels.first_pixel 3 is out of order: expected 2"
    );
    assert!(
        pixel_err(&mut s, chunk(2, 0, vec![0.3]))
            .starts_with("pixels.line_index is 2, but line 1 is in progress")
    );
    assert_eq!(
        pixel_err(&mut s, chunk(1, 2, vec![0.0; 5])),
        "pixels.values: pixels 2..7 go beyond the line's end (6 pixels)"
    );
    assert_eq!(
        pixel_err(&mut s, chunk(1, 2, vec![0.3, f64::NAN])),
        "pixels.values[1] is NaN, values must be finite"
    );
    assert!(pixel_err(&mut s, chunk(1, 2, vec![f64::INFINITY])).starts_with("pixels.values[0]"));
    assert!(pixel_err(&mut s, chunk(1, 2, vec![1e3])).contains("outside the physical range"));
    let mut c = chunk(1, 2, vec![0.3, 0.4]);
    c.valid = vec![true];
    assert_eq!(
        pixel_err(&mut s, c),
        "pixels.valid has 1 entries, expected 0 (all valid) or 2 (one per value)"
    );
    assert!(pixel_err(&mut s, chunk(4, 0, vec![0.3])).starts_with("pixels.line_index must be <"));
    assert!(pixel_err(&mut s, chunk(1, 2, vec![])).starts_with("pixels.values is empty"));
    let mut c = chunk(1, 2, vec![0.3]);
    c.budget_seconds = -1.0;
    assert!(pixel_err(&mut s, c).starts_with("pixels.budget_seconds"));
    assert_eq!((s.line_in_progress(), s.pixel_window_points()), before);
    // The line goes on where it was.
    let out = pixels(&mut s, chunk(1, 2, vec![0.3])).unwrap();
    assert_eq!(out.prediction.unwrap().unwrap().first_pixel, 3);
    // A new line must start at pixel 0.
    let mut t = pixel_session(6, 4, 2);
    assert_eq!(
        pixel_err(&mut t, chunk(0, 2, vec![0.3])),
        "pixels.first_pixel must be 0 to start line 0, got 2"
    );
    // The exact GP on all points has no pixel path (see also
    // methods_without_a_pixel_path_refuse_chunks_naming_the_ones_that_work).
    let mut c = config(6, 4);
    c.method = Some(Method::Exact);
    let mut e = Session::new(spec(&c).unwrap()).unwrap();
    assert!(pixel_err(&mut e, chunk(0, 0, vec![0.3])).contains("METHOD_FITC"));
}

#[test]
fn chunks_before_the_first_line_are_stored_without_a_prediction() {
    let mut s = pixel_session(4, 4, 2);
    let out = pixels(&mut s, chunk(0, 0, vec![0.1, 0.2])).unwrap();
    assert!(matches!(out.prediction, Some(Err(SessionError::NoModel))));
    let mut c = chunk(0, 2, vec![0.3, 0.4]);
    c.no_prediction = true;
    let out = pixels(&mut s, c).unwrap();
    assert!(out.prediction.is_none(), "opted out");
    let l = out.completed.expect("line 0 complete");
    assert_eq!(l.values, vec![0.1, 0.2, 0.3, 0.4]);
    let l = s.validate_line(l, &SessionDefaults::default()).unwrap();
    assert!(matches!(
        s.accept_line(l, Instant::now()),
        LineOutcome::Predicted(_)
    ));
    // Now there is a model, built on line 0.
    let out = pixels(&mut s, chunk(1, 0, vec![0.5])).unwrap();
    assert_eq!(out.prediction.unwrap().unwrap().points_used, 5);
}

#[test]
fn a_line_message_replaces_the_line_in_progress_and_joins_the_window() {
    let mut s = pixel_session(4, 6, 2);
    accept(&mut s, 0, wave(0, 4), Vec::new());
    pixels(&mut s, chunk(1, 0, vec![0.1, 0.2])).unwrap();
    assert_eq!(s.pixel_window_points(), 6);
    // `line` for the line in progress: the partial line is dropped, the line is taken whole.
    accept(&mut s, 1, wave(1, 4), Vec::new());
    assert_eq!(s.line_in_progress(), None);
    assert_eq!(s.lines()[&1].values, wave(1, 4));
    // Its pixels joined the (8-pixel) window, which slid.
    assert_eq!(s.pixel_window_points(), 8);
    // Old-style lines keep the window current once the pixel path is in use.
    accept(&mut s, 2, wave(2, 4), Vec::new());
    let out = pixels(&mut s, chunk(3, 0, vec![0.7])).unwrap();
    let p = out.prediction.unwrap().unwrap();
    assert_eq!(p.points_used, 8);
    assert_eq!(p.current_mean.len(), 3);
}

#[test]
fn the_chunk_rate_is_limited_per_session() {
    let mut s = pixel_session(100, 4, 2);
    let d = SessionDefaults {
        max_chunks_per_second: 5.0,
        ..SessionDefaults::default()
    };
    let t0 = Instant::now();
    for i in 0..5 {
        s.accept_pixels(chunk(0, i, vec![0.1]), t0, &d).unwrap();
    }
    let e = s.accept_pixels(chunk(0, 5, vec![0.1]), t0, &d).unwrap_err();
    assert!(matches!(&e, SessionError::RateLimited(m) if m.contains("5 chunks per second")));
    assert_eq!(
        s.line_in_progress(),
        Some((0, 5)),
        "the refused chunk is not stored"
    );
    // A second later the bucket has refilled.
    let t1 = t0 + std::time::Duration::from_secs(1);
    s.accept_pixels(chunk(0, 5, vec![0.1]), t1, &d).unwrap();
}

#[test]
fn pixel_memory_is_bounded_by_the_window() {
    let ppl = 20u32;
    let mut s = pixel_session(ppl, 40, 3);
    accept(&mut s, 0, wave(0, ppl), Vec::new());
    let mut sizes = Vec::new();
    for k in 1..30u32 {
        let v = wave(k, ppl);
        for i in 0..ppl {
            let out = pixels(&mut s, chunk(k, i, vec![v[i as usize]])).unwrap();
            if let Some(l) = out.completed {
                let l = s.validate_line(l, &SessionDefaults::default()).unwrap();
                s.accept_line(l, Instant::now());
            }
        }
        sizes.push(s.pixel_memory_bytes());
        assert!(s.pixel_window_points() <= (3 * ppl) as usize);
    }
    // Once the window is full the footprint no longer grows with the scan.
    let full = &sizes[5..];
    assert!(full.iter().all(|&b| b == full[0]), "{sizes:?}");
}

/// `fit_budget_fraction`: a default cap only for SELECT with the evaluations left to the
/// server; the paper's GP policy and an explicit `max_evaluations` keep the whole budget; an
/// explicit fraction is kept; bad values name the field.
#[test]
fn the_fit_budget_fraction_defaults_by_policy_and_bad_values_name_the_field() {
    let s = spec(&config(8, 6)).unwrap();
    assert_eq!(s.fit_budget_fraction, DEFAULT_FIT_BUDGET_FRACTION);
    // The echo (max_evaluations filled in) keeps the cap.
    assert_eq!(spec(&s.to_config()).unwrap(), s);
    let mut c = config(8, 6);
    c.feedforward = Some(FeedforwardPolicy::Gp);
    assert_eq!(spec(&c).unwrap().fit_budget_fraction, 1.0);
    let mut c = config(8, 6);
    c.max_evaluations = 100;
    assert_eq!(spec(&c).unwrap().fit_budget_fraction, 1.0);
    c.fit_budget_fraction = 0.2;
    let s = spec(&c).unwrap();
    assert_eq!(s.fit_budget_fraction, 0.2);
    assert_eq!(s.to_config().fit_budget_fraction, 0.2);
    for v in [-0.1, 1.5, f64::NAN, f64::INFINITY] {
        let mut c = config(8, 6);
        c.fit_budget_fraction = v;
        assert!(
            err_msg(spec(&c))
                .starts_with("config.fit_budget_fraction must be 0 (default) or in (0, 1]"),
            "{v}"
        );
    }
}

/// A cap of 1e-6 of a 1 s budget: the optimiser stops at once (at most the warm start is
/// evaluated) and the summary says why; with the cap off (an explicit `max_evaluations`), the same fit runs
/// its evaluations and is not capped.
#[test]
fn a_fit_stopped_by_the_budget_fraction_says_why_and_an_explicit_budget_is_not_capped() {
    let run = |max_evaluations: u32, fraction: f64| {
        let mut c = config(8, 6);
        c.max_evaluations = max_evaluations;
        c.fit_budget_fraction = fraction;
        let mut s = Session::new(spec(&c).unwrap()).unwrap();
        for k in 0..3 {
            let mut l = line(k, wave(k, 8));
            l.budget_seconds = 1.0;
            let l = s.validate_line(l, &SessionDefaults::default()).unwrap();
            s.accept_line(l, Instant::now());
        }
        let job = s.fit_job().unwrap();
        let r = job.run();
        refined(s.apply_fit(&job, r));
        s.last_fit().clone()
    };
    let capped = run(8, 1e-6);
    assert!(capped.evaluations <= 1, "{capped:?}");
    assert!(!capped.deadline_hit);
    assert_eq!(capped.status, FitStatus::Complete);
    assert!(
        capped.reason.contains("fit_budget_fraction"),
        "{}",
        capped.reason
    );
    let explicit = run(8, 0.0);
    assert!(explicit.evaluations > 1, "{explicit:?}");
    assert!(
        !explicit.reason.contains("fit_budget_fraction"),
        "{}",
        explicit.reason
    );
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

#[test]
fn the_linear_margin_defaults_and_bad_values_name_the_field() {
    let s = spec(&config(8, 6)).unwrap();
    assert_eq!(s.selection_linear_margin, DEFAULT_LINEAR_MARGIN);
    let mut c = config(8, 6);
    c.selection_linear_margin = 1.0;
    let s = spec(&c).unwrap();
    assert_eq!(s.selection_linear_margin, 1.0);
    assert_eq!(spec(&s.to_config()).unwrap(), s);
    for v in [-0.1, 1.01, f64::NAN] {
        let mut c = config(8, 6);
        c.selection_linear_margin = v;
        assert!(
            err_msg(spec(&c))
                .starts_with("config.selection_linear_margin must be 0 (default) or in (0, 1]"),
            "{v}"
        );
    }
}

/// Streams line `k` of `v` pixel by pixel (with `ff` per pixel if given) and hands the
/// completed line to the line path; returns the last chunk's prediction.
fn stream_line(s: &mut Session, k: u32, v: &[f64], ff: Option<&[f64]>) -> Option<PixelPrediction> {
    let mut last = None;
    for i in 0..v.len() {
        let mut c = chunk(k, i as u32, vec![v[i]]);
        if let Some(ff) = ff {
            c.feedforward = vec![ff[i]];
        }
        let out = pixels(s, c).unwrap();
        last = out.prediction.and_then(Result::ok);
        if let Some(l) = out.completed {
            let l = s.validate_line(l, &SessionDefaults::default()).unwrap();
            s.accept_line(l, Instant::now());
        }
    }
    last
}

#[test]
fn pixel_feedforward_is_checked_and_names_the_field() {
    let mut s = pixel_session(6, 4, 2);
    accept(&mut s, 0, wave(0, 6), Vec::new());
    let mut c = chunk(1, 0, vec![0.1, 0.2]);
    c.feedforward = vec![0.1];
    assert_eq!(
        pixel_err(&mut s, c),
        "pixels.feedforward has 1 entries, expected 0 (not sent) or 2 (one per value)"
    );
    let mut c = chunk(1, 0, vec![0.1]);
    c.feedforward = vec![f64::NAN];
    assert!(pixel_err(&mut s, c).starts_with("pixels.feedforward[0] is NaN V"));
    let mut c = chunk(1, 0, vec![0.1]);
    c.feedforward = vec![500.0];
    assert!(pixel_err(&mut s, c).starts_with("pixels.feedforward[0] is 5e2 V"));
    assert_eq!(s.line_in_progress(), None, "nothing stored");
    let mut c = chunk(1, 0, vec![0.1]);
    c.feedforward = vec![0.1];
    pixels(&mut s, c).unwrap();
    // Every chunk of a line or none.
    assert_eq!(
        pixel_err(&mut s, chunk(1, 1, vec![0.2])),
        "pixels.feedforward: send it on every chunk of line 1 or on none (its earlier chunks had it)"
    );
    assert_eq!(s.line_in_progress(), Some((1, 1)));
}

#[test]
fn with_the_lag_known_the_pixel_path_trains_on_values_with_the_lag_undone() {
    let (ppl, active) = (10u32, 3u32);
    let mut c = config(ppl, 8);
    unguarded(&mut c);
    c.optimize = Some(false);
    c.active_lines = active;
    // The paper's GP policy: the correction on the pixel path does not depend on SELECT.
    c.feedforward = Some(FeedforwardPolicy::Gp);
    c.pixel_dwell_s = 0.013;
    c.esc_tau_s = 0.04;
    let mut s = Session::new(spec(&c).unwrap()).unwrap();
    let lag = s.spec().esc_lag.unwrap();
    let g = s.spec().grid;
    let cap = (ppl * active) as usize;
    let mut window = Vec::new();
    // Line 0 by chunks with a feedforward: no prediction was served before it, so it stays
    // as measured.
    let v0 = wave(0, ppl);
    stream_line(&mut s, 0, &v0, Some(&vec![v0[0]; ppl as usize]));
    for (i, &y) in v0.iter().enumerate() {
        window.push((g.position(i as u32, 0), y, true));
    }
    assert_eq!(s.training_dataset().unwrap().y, v0);
    // Lines 1 and 2 with a feedforward off the line: the window and the training data are the
    // measured values with the lag undone by that feedforward.
    let mut worst = 0.0f64;
    for k in 1..3u32 {
        let v = wave(k, ppl);
        let ff: Vec<f64> = v.iter().map(|x| x - 0.05 + 0.01 * x.sin()).collect();
        let undone = lag.undo(&v, &ff);
        assert!(undone.iter().zip(&v).any(|(a, b)| (a - b).abs() > 1e-3));
        for i in 0..ppl as usize {
            let mut ch = chunk(k, i as u32, vec![v[i]]);
            ch.feedforward = vec![ff[i]];
            let out = pixels(&mut s, ch).unwrap();
            window.push((g.position(i as u32, k), undone[i], true));
            let p = out.prediction.unwrap().unwrap();
            let xs: Vec<(f64, f64)> = (i as u32 + 1..ppl).map(|q| g.position(q, k)).collect();
            let want = fresh_prediction(&s, &window, cap, &xs);
            for (a, b) in p.current_mean.iter().zip(&want.mean) {
                worst = worst.max((a - b).abs());
            }
            if let Some(l) = out.completed {
                assert_eq!(l.values, v, "the line is stored as measured");
                let l = s.validate_line(l, &SessionDefaults::default()).unwrap();
                s.accept_line(l, Instant::now());
            }
        }
        assert_eq!(s.lines()[&k].values, v);
    }
    assert!(worst < 1e-9, "pixel path vs fresh conditioning: {worst:e}");
    // The line path trains on the corrected lines too.
    let y = s.training_dataset().unwrap().y;
    let n = ppl as usize;
    assert_eq!(&y[..n], v0.as_slice());
    for k in 1..3usize {
        let w = &window[k * n..(k + 1) * n];
        assert!(
            y[k * n..(k + 1) * n]
                .iter()
                .zip(w)
                .all(|(a, b)| (a - b.1).abs() < 1e-12)
        );
    }
    // A line without a feedforward trains as measured; a `line` message for a corrected line
    // replaces its correction.
    let v3 = wave(3, ppl);
    stream_line(&mut s, 3, &v3, None);
    accept(&mut s, 2, wave(2, ppl), Vec::new());
    let y = s.training_dataset().unwrap().y;
    assert_eq!(&y[y.len() - n..], wave(2, ppl).as_slice());
}

#[test]
fn a_rescanned_lines_old_pixels_leave_the_window() {
    let (ppl, active) = (8u32, 3u32);
    let mut s = pixel_session(ppl, 10, active);
    let g = s.spec().grid;
    let cap = (ppl * active) as usize;
    for k in 0..4u32 {
        stream_line(&mut s, k, &wave(k, ppl), None);
    }
    assert_eq!(s.pixel_window_points(), cap);
    // Line 3 again, by chunks, with other values: the window is lines 1, 2 and the new line 3
    // so far, never the old line 3.
    let v3: Vec<f64> = wave(3, ppl).iter().map(|x| x + 0.3).collect();
    let mut worst = 0.0f64;
    for i in 0..ppl as usize {
        let out = pixels(&mut s, chunk(3, i as u32, vec![v3[i]])).unwrap();
        let mut window = Vec::new();
        for k in 1..3u32 {
            for (q, &y) in wave(k, ppl).iter().enumerate() {
                window.push((g.position(q as u32, k), y, true));
            }
        }
        for (q, &y) in v3.iter().enumerate().take(i + 1) {
            window.push((g.position(q as u32, 3), y, true));
        }
        assert_eq!(s.pixel_window_points(), window.len());
        let p = out.prediction.unwrap().unwrap();
        let xs: Vec<(f64, f64)> = (0..ppl).map(|q| g.position(q, 4)).collect();
        let want = fresh_prediction(&s, &window, cap, &xs);
        for (a, b) in p.next_mean.iter().zip(&want.mean) {
            worst = worst.max((a - b).abs());
        }
        if let Some(l) = out.completed {
            let l = s.validate_line(l, &SessionDefaults::default()).unwrap();
            s.accept_line(l, Instant::now());
        }
    }
    assert!(worst < 1e-9, "{worst:e}");
    assert_eq!(s.pixel_window_points(), cap);
    // An older line rescanned with a `line` message: the window follows the line path's active
    // set (the lines up to it), each pixel once.
    accept(&mut s, 1, wave(1, ppl), Vec::new());
    assert_eq!(s.active_lines(), vec![0, 1]);
    assert_eq!(s.pixel_window_points(), 2 * ppl as usize);
}

#[test]
fn a_fits_pixel_model_is_rebuilt_off_the_pixel_path_and_swapped_in() {
    let (ppl, active) = (10u32, 3u32);
    let mut c = config(ppl, 10);
    c.active_lines = active;
    c.max_evaluations = 8;
    let mut s = Session::new(spec(&c).unwrap()).unwrap();
    let g = s.spec().grid;
    let cap = (ppl * active) as usize;
    let mut window = Vec::new();
    for k in 0..3u32 {
        let v = wave(k, ppl);
        stream_line(&mut s, k, &v, None);
        for (i, &y) in v.iter().enumerate() {
            window.push((g.position(i as u32, k), y, true));
        }
    }
    let job = s.fit_job().expect("a fit");
    let result = job.run();
    s.apply_fit(&job, result);
    let before = s.pixel_refactors().unwrap();
    let rebuild = s.pixel_rebuild_job().expect("new hyperparameters");
    assert!(
        s.pixel_rebuild_job().is_some(),
        "one per fit, while pending"
    );
    // Chunks while it is on its way: answered by the model they had, no refactor.
    let v = wave(3, ppl);
    for (i, &y) in v.iter().enumerate().take(4) {
        pixels(&mut s, chunk(3, i as u32, vec![y])).unwrap();
        window.push((g.position(i as u32, 3), y, true));
    }
    assert_eq!(s.pixel_refactors().unwrap(), before);
    assert!(s.install_pixel_rebuild(rebuild.run()));
    assert_eq!(s.pixel_refactors().unwrap().requested, before.requested + 1);
    // The swapped-in model is the fitted one on the window, the 4 chunks replayed on it.
    let out = pixels(&mut s, chunk(3, 4, vec![v[4]])).unwrap();
    window.push((g.position(4, 3), v[4], true));
    assert_eq!(s.pixel_refactors().unwrap().requested, before.requested + 1);
    let p = out.prediction.unwrap().unwrap();
    let xs: Vec<(f64, f64)> = (5..ppl).map(|q| g.position(q, 3)).collect();
    let want = fresh_prediction(&s, &window, cap, &xs);
    for (a, b) in p.current_mean.iter().zip(&want.mean) {
        assert!((a - b).abs() < 1e-9, "{a} vs {b}");
    }
    // A rebuild overtaken by the line path (a line completed: it refactored itself) is not
    // swapped in.
    let job = s.fit_job().expect("a fit");
    let mut h = s.hyperparameters().unwrap().clone();
    h.log_sf += 0.1;
    let report = crate::gp::types::FitReport {
        hyperparameters: h,
        ..job.run().unwrap().1
    };
    let post = job.run().unwrap().0;
    s.apply_fit(&job, Ok((post, report)));
    let stale = s.pixel_rebuild_job().expect("new hyperparameters");
    for (i, &y) in v.iter().enumerate().skip(5) {
        let out = pixels(&mut s, chunk(3, i as u32, vec![y])).unwrap();
        if let Some(l) = out.completed {
            let l = s.validate_line(l, &SessionDefaults::default()).unwrap();
            s.accept_line(l, Instant::now());
        }
    }
    assert!(!s.install_pixel_rebuild(stale.run()));
}

#[test]
fn with_fixed_inducing_inputs_the_stability_refactor_is_the_line_paths() {
    // 250-pixel lines: 500 rank-one changes a line, the bound (2000) within 4 lines.
    let ppl = 250u32;
    let mut c = config(ppl, 12);
    c.optimize = Some(false);
    c.active_lines = 2;
    c.inducing_inputs = (0..20)
        .map(|i| (10.0 + 12.5 * f64::from(i), -5.0 + 2.0 * f64::from(i % 3)))
        .collect();
    let mut s = Session::new(spec(&c).unwrap()).unwrap();
    accept(&mut s, 0, wave(0, ppl), Vec::new());
    for k in 1..10u32 {
        stream_line(&mut s, k, &wave(k, ppl), None);
    }
    let r = s.pixel_refactors().unwrap();
    assert_eq!(r.stability, 0, "{r:?}");
    assert!(r.requested >= 2, "{r:?}");
}

/// Streams lines 2..6 in chunks of 1-3 pixels (pixel 5 of each invalid) on a session of
/// `method` (lines 0-1 as `line`s; a fit and its off-path rebuild after line 3) and returns the
/// worst gap between the pixel predictions and a fresh conditioning on the window.
fn pixel_path_against_fresh(method: Method, sod_active_size: u32) -> (Session, f64) {
    let (ppl, active) = (12u32, 3u32);
    let mut c = config(ppl, 8);
    unguarded(&mut c);
    c.method = Some(method);
    c.active_lines = active;
    c.max_evaluations = 6;
    if sod_active_size > 0 {
        c.sod = Some(SodConfig {
            active_size: sod_active_size,
            ..Default::default()
        });
    }
    let mut s = Session::new(spec(&c).unwrap()).unwrap();
    let g = s.spec().grid;
    let cap = if sod_active_size > 0 {
        sod_active_size as usize
    } else {
        (ppl * active) as usize
    };
    let mut measured = Vec::new();
    for k in 0..2 {
        let v = wave(k, ppl);
        for (i, &y) in v.iter().enumerate() {
            measured.push((g.position(i as u32, k), y, true));
        }
        accept(&mut s, k, v, Vec::new());
    }
    let mut worst = 0.0f64;
    let mut rebuilt = false;
    for k in 2..6u32 {
        let v = wave(k, ppl);
        let (mut i, mut size) = (0usize, 1);
        while i < ppl as usize {
            let end = (i + size).min(ppl as usize);
            let mut ch = chunk(k, i as u32, v[i..end].to_vec());
            ch.valid = (i..end).map(|p| p != 5).collect();
            for (p, &y) in v.iter().enumerate().take(end).skip(i) {
                measured.push((g.position(p as u32, k), y, p != 5));
            }
            let out = pixels(&mut s, ch).unwrap();
            let p = out.prediction.unwrap().unwrap();
            assert_eq!((p.line_index, p.first_pixel), (k, end as u32));
            assert_eq!(p.next_mean.len(), ppl as usize);
            assert_eq!(
                s.pixel_window_points(),
                measured.iter().filter(|m| m.2).count().min(cap)
            );
            let xs: Vec<(f64, f64)> = (end as u32..ppl)
                .map(|q| g.position(q, k))
                .chain((0..ppl).map(|q| g.position(q, k + 1)))
                .collect();
            let want = fresh_prediction(&s, &measured, cap, &xs);
            let got_mean = p.current_mean.iter().chain(&p.next_mean);
            let got_var = p.current_variance.iter().chain(&p.next_variance);
            for (a, b) in got_mean.zip(&want.mean).chain(got_var.zip(&want.var)) {
                assert!(a.is_finite() && b.is_finite());
                worst = worst.max((a - b).abs());
            }
            if let Some(l) = out.completed {
                let l = s.validate_line(l, &SessionDefaults::default()).unwrap();
                assert!(matches!(
                    s.accept_line(l, Instant::now()),
                    LineOutcome::Predicted(_)
                ));
                if k == 3 {
                    // A fit, its pixel model rebuilt off the pixel path and swapped in.
                    let job = s.fit_job().expect("a fit");
                    let result = job.run();
                    s.apply_fit(&job, result);
                    let before = s.pixel_refactors().unwrap();
                    let rebuild = s.pixel_rebuild_job().expect("new hyperparameters");
                    assert!(s.install_pixel_rebuild(rebuild.run()));
                    assert_eq!(s.pixel_refactors().unwrap().requested, before.requested + 1);
                    rebuilt = true;
                }
            }
            i = end;
            size = size % 3 + 1;
        }
    }
    assert!(rebuilt);
    (s, worst)
}

#[test]
fn ssgpr_pixel_predictions_equal_a_fresh_conditioning_on_the_pixel_window() {
    let (s, worst) = pixel_path_against_fresh(Method::Ssgpr, 0);
    assert!(
        worst < 1e-9,
        "SSGPR pixel path vs fresh conditioning: {worst:e}"
    );
    assert!(s.pixel_memory_bytes() > 0);
}

#[test]
fn sod_pixel_predictions_equal_a_fresh_conditioning_on_the_pixel_window() {
    let (_, worst) = pixel_path_against_fresh(Method::SodSlidingWindow, 0);
    assert!(
        worst < 1e-9,
        "SoD pixel path vs fresh conditioning: {worst:e}"
    );
    // With `sod.active_size` the window is that many points.
    let (s, worst) = pixel_path_against_fresh(Method::SodSlidingWindow, 20);
    assert!(
        worst < 1e-9,
        "SoD (20 points) vs fresh conditioning: {worst:e}"
    );
    assert_eq!(s.pixel_window_points(), 20);
}

#[test]
fn methods_without_a_pixel_path_refuse_chunks_naming_the_ones_that_work() {
    for m in [
        Method::Exact,
        Method::SodEvolving,
        Method::SodClustered,
        Method::Kronecker,
    ] {
        let mut c = config(6, 4);
        c.method = Some(m);
        let mut e = Session::new(spec(&c).unwrap()).unwrap();
        accept(&mut e, 0, wave(0, 6), Vec::new());
        let msg = pixel_err(&mut e, chunk(1, 0, vec![0.3]));
        assert_eq!(
            msg,
            format!(
                "pixels: the pixel path needs config.method METHOD_FITC, METHOD_SSGPR or \
                 METHOD_SOD_SLIDING_WINDOW (an incremental posterior over a sliding window), \
                 this session uses {}",
                spec::method_name(m)
            )
        );
        assert_eq!(e.line_in_progress(), None);
    }
}

#[test]
fn ssgpr_and_sod_pixel_memory_is_bounded_by_the_window() {
    for method in [Method::Ssgpr, Method::SodSlidingWindow] {
        let ppl = 20u32;
        let mut c = config(ppl, 40);
        c.method = Some(method);
        c.optimize = Some(false);
        c.active_lines = 3;
        let mut s = Session::new(spec(&c).unwrap()).unwrap();
        accept(&mut s, 0, wave(0, ppl), Vec::new());
        let mut sizes = Vec::new();
        for k in 1..30u32 {
            let v = wave(k, ppl);
            for i in 0..ppl {
                let out = pixels(&mut s, chunk(k, i, vec![v[i as usize]])).unwrap();
                assert!(out.prediction.unwrap().is_ok());
                if let Some(l) = out.completed {
                    let l = s.validate_line(l, &SessionDefaults::default()).unwrap();
                    s.accept_line(l, Instant::now());
                }
            }
            sizes.push(s.pixel_memory_bytes());
            assert!(s.pixel_window_points() <= (3 * ppl) as usize);
        }
        let full = &sizes[5..];
        assert!(full.iter().all(|&b| b == full[0]), "{method:?}: {sizes:?}");
        assert!(full[0] > 0);
    }
}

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
