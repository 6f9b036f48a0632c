//! The pixel path: chunks, the sliding window against a fresh conditioning, rebuilds, limits.

use super::*;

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
                crate::session::spec::method_name(m)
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
