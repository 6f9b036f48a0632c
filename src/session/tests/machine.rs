//! The line path: the active set, predictions, conditioning that reuses the factorisation.

use super::*;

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
            Predictor::Prior => panic!("the session has no prior: {p:?}"),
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
