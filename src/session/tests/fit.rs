//! Fits: refined predictions, stale fits, the warm start's point set, failures, the budget cap.

use super::*;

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
