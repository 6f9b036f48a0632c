//! Configs: defaults, round trips, every bad field named.

use super::*;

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

#[test]
fn grid_positions() {
    let g = spec(&config(3, 4)).unwrap().grid;
    assert_eq!(g.position(2, 3), (12.0, 1.0));
    let m = g.line_inputs(1);
    assert_eq!((m.nrows(), m.ncols()), (3, 2));
    assert_eq!((m[(1, 0)], m[(1, 1)]), (11.0, -3.0));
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
