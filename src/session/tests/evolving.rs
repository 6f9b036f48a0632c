//! The evolving GP's scan-long active set.

use super::*;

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

/// Points of the evolving set from line `k`.
fn points_from(s: &Session, k: u32) -> usize {
    s.evolving().unwrap().points_from(k)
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
    let ev = s.evolving().unwrap();
    assert_eq!(ev.hyperparameters(), &fitted);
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
