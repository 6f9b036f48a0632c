//! Fit scheduling: coalescing, panics, a stream's order of events.

use super::*;

#[test]
fn lines_during_a_fit_coalesce_into_one_fit_of_the_newest_data() {
    let svc = service(2, Duration::from_secs(60));
    let (slot, mut rx) = open(&svc, &exact_config(6, 8, true));
    // Occupy the only fit worker so the session's fit waits in the queue.
    let (release, blocked) = std::sync::mpsc::channel::<()>();
    svc.inner.pool.submit(None, move |_| {
        let _ = blocked.recv();
    });
    let t0 = Instant::now();
    while svc.inner.pool.queued() > 0 {
        assert!(t0.elapsed() < Duration::from_secs(5));
        std::thread::sleep(Duration::from_millis(1));
    }
    for k in 0..3 {
        let out = svc
            .receive_line(&slot, smooth_line(k, 6), Instant::now())
            .unwrap();
        assert!(matches!(out, LineOutcome::Predicted(_)), "{out:?}");
        // As `stream_line` does once the provisional prediction is on the stream.
        svc.delivered(&slot);
        svc.schedule_fit(&slot);
        let st = slot.lock();
        assert!(st.fit_running);
        assert_eq!(st.fit_pending, k > 0);
    }
    // One job of the session at most is queued, whatever the number of lines.
    assert_eq!(svc.inner.pool.queued(), 1);
    let v0 = slot.lock().session.model_version();
    release.send(()).unwrap();
    wait_idle(&slot);
    // The fit of line 0's data came back stale: no refined prediction for lines 0 and 1;
    // the coalesced fit of the newest data refined line 2's prediction.
    assert_eq!(refined(&mut rx), vec![2]);
    assert_eq!(slot.lock().session.model_version(), v0 + 1);
    let text = svc.metrics().render();
    assert!(
        text.contains("sqdm_fits_total{outcome=\"stale\"} 1"),
        "{text}"
    );
    assert!(text.contains("sqdm_fits_total{outcome=\"ok\"} 1"), "{text}");
    assert!(text.contains("sqdm_pending_fits 0"), "{text}");
    assert!(text.contains("sqdm_lines_received_total 3"), "{text}");
}

/// A fit that panics (the first one here, injected in the fit function) leaves its session
/// with its provisional model, counted, its `last_fit` saying so and no fit marked running;
/// the next line's fit runs and refines as usual.
#[test]
fn a_fit_that_panics_clears_its_state_and_the_next_line_fits_again() {
    let calls = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let seen = calls.clone();
    let fit: Arc<FitFn> = Arc::new(move |job| {
        if seen.fetch_add(1, std::sync::atomic::Ordering::SeqCst) == 0 {
            panic!("injected fault");
        }
        job.run()
    });
    let cfg = ServiceConfig {
        fit_threads: 1,
        ..ServiceConfig::default()
    };
    let svc = Service::build(
        cfg,
        Arc::new(MemoryStore::new()),
        Metrics::new().unwrap(),
        Arc::new(SystemClock),
        fit,
    )
    .unwrap();
    let (slot, mut rx) = open(&svc, &exact_config(6, 8, true));
    svc.receive_line(&slot, smooth_line(0, 6), Instant::now())
        .unwrap();
    svc.delivered(&slot);
    let v0 = slot.lock().session.model_version();
    svc.schedule_fit(&slot);
    wait_idle(&slot);
    assert_eq!(calls.load(std::sync::atomic::Ordering::SeqCst), 1);
    assert!(refined(&mut rx).is_empty());
    {
        let st = slot.lock();
        assert!(!st.fit_pending);
        assert_eq!(
            st.session.model_version(),
            v0,
            "the provisional model stands"
        );
        assert!(
            st.session
                .last_fit()
                .failure
                .contains("the fit panicked: injected fault"),
            "{:?}",
            st.session.last_fit()
        );
    }
    assert!(!slot.info().unwrap().fitting);
    let text = svc.metrics().render();
    assert!(text.contains("sqdm_fit_panics_total 1"), "{text}");
    assert!(text.contains("# HELP sqdm_fit_panics_total"), "{text}");
    assert!(text.contains("sqdm_pending_fits 0"), "{text}");
    // The next line fits again, and its refined prediction comes.
    let out = svc
        .receive_line(&slot, smooth_line(1, 6), Instant::now())
        .unwrap();
    assert!(matches!(out, LineOutcome::Predicted(_)), "{out:?}");
    svc.delivered(&slot);
    svc.schedule_fit(&slot);
    assert!(slot.lock().fit_running);
    wait_idle(&slot);
    assert_eq!(calls.load(std::sync::atomic::Ordering::SeqCst), 2);
    assert_eq!(refined(&mut rx), vec![1]);
    assert_eq!(slot.lock().session.model_version(), v0 + 2);
    let text = svc.metrics().render();
    assert!(text.contains("sqdm_fits_total{outcome=\"ok\"} 1"), "{text}");
    assert!(text.contains("sqdm_fit_panics_total 1"), "{text}");
}

/// A line the GP cannot model (hyperparameters so small that the covariance underflows to
/// zero) is stored and answered FAILED_PRECONDITION, never INTERNAL: the client's data,
/// not a server fault.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_line_the_gp_cannot_model_is_failed_precondition() {
    let svc = service(2, Duration::from_secs(60));
    let cfg = SessionConfig {
        initial: Some(crate::session::InitialHyperparameters {
            length_scales: vec![1.0, 1.0],
            signal_std: 1e-300,
            noise_std: 1e-300,
            mean: 0.0,
        }),
        ..exact_config(6, 8, false)
    };
    let c = svc.create(Some(&cfg), None).unwrap();
    let slot = svc.authorize(&c.session_id, &c.token).unwrap();
    let (tx, mut rx) = mpsc::channel(16);
    svc.attach(&slot, tx.clone()).unwrap();
    assert!(
        svc.stream_line(&slot, smooth_line(0, 6), Instant::now(), &tx)
            .await
    );
    match rx.try_recv().unwrap() {
        StreamEvent::LineError { line_index, error } => {
            assert_eq!(line_index, 0);
            assert!(
                matches!(&error, ServiceError::FailedPrecondition(m) if m.starts_with("line stored; no model")),
                "{error:?}"
            );
        }
        other => panic!("expected a line error, got {other:?}"),
    }
    assert_eq!(slot.lock().session.lines().len(), 1, "the line is stored");
    // Predict on it: no model, FAILED_PRECONDITION too.
    let e = svc
        .predict(&c.session_id, &c.token, &[(0.0, 0.0)])
        .unwrap_err();
    assert!(matches!(e, ServiceError::FailedPrecondition(_)), "{e:?}");
}

#[test]
fn without_optimize_only_provisional_predictions_are_made() {
    let svc = service(2, Duration::from_secs(60));
    let Created {
        session_id: id,
        token: tok,
        ..
    } = svc.create(Some(&exact_config(6, 8, false)), None).unwrap();
    let slot = svc.authorize(&id, &tok).unwrap();
    let (tx, mut rx) = mpsc::channel(16);
    svc.attach(&slot, tx).unwrap();
    for k in 0..3 {
        let out = svc
            .receive_line(&slot, smooth_line(k, 6), Instant::now())
            .unwrap();
        let LineOutcome::Predicted(p) = out else {
            panic!("{out:?}")
        };
        assert_eq!(p.model_version, u64::from(k) + 1);
        svc.schedule_fit(&slot);
        assert!(!slot.lock().fit_running);
    }
    std::thread::sleep(Duration::from_millis(50));
    assert!(refined(&mut rx).is_empty());
    // Predict uses the current model, at most max_points points.
    let p = svc.predict(&id, &tok, &[(1.0, 2.0)]).unwrap();
    assert_eq!(p.model_version, 3);
    assert!((p.mean[0] - smooth_line(2, 6).values[1]).abs() < 0.2);
}

/// The service schedules the fits of a stream itself, and each line's event comes before any
/// refined prediction of it: a bad line, a provisional prediction per good line, refined
/// ones after their provisional one, the last line's acknowledgement.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_gets_one_event_per_line_and_refined_after_provisional() {
    let svc = service(2, Duration::from_secs(60));
    let Created {
        session_id: id,
        token: tok,
        ..
    } = svc.create(Some(&exact_config(6, 4, true)), None).unwrap();
    let slot = svc.authorize(&id, &tok).unwrap();
    let (tx, mut rx) = mpsc::channel(16);
    svc.attach(&slot, tx.clone()).unwrap();
    let bad = LineInput {
        index: 1,
        values: vec![0.0; 5],
        ..Default::default()
    };
    assert!(svc.stream_line(&slot, bad, Instant::now(), &tx).await);
    let mut events = Vec::new();
    for k in 0..4 {
        assert!(
            svc.stream_line(&slot, smooth_line(k, 6), Instant::now(), &tx)
                .await
        );
        // Let the fit of line k finish before the next line, so it is not stale.
        let t0 = Instant::now();
        while slot.lock().fit_running {
            assert!(t0.elapsed() < Duration::from_secs(20), "fit never finished");
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
        while let Ok(e) = rx.try_recv() {
            events.push(e);
        }
    }
    let names: Vec<String> = events
        .iter()
        .map(|e| match e {
            StreamEvent::LineError { line_index, error } => {
                assert!(matches!(error, ServiceError::InvalidArgument(_)), "{error}");
                format!("error {line_index}")
            }
            StreamEvent::Provisional(p) => format!("provisional {}", p.source_line),
            StreamEvent::Refined(p) => format!("refined {}", p.source_line),
            StreamEvent::LastLine { line_index, .. } => format!("last {line_index}"),
            other => panic!("unexpected {other:?}"),
        })
        .collect();
    assert_eq!(
        names,
        [
            "error 1",
            "provisional 0",
            "refined 0",
            "provisional 1",
            "refined 1",
            "provisional 2",
            "refined 2",
            "last 3"
        ]
    );
    let text = svc.metrics().render();
    assert!(text.contains("sqdm_fits_total{outcome=\"ok\"} 3"), "{text}");
    assert!(
        text.contains("sqdm_predictions_sent_total{kind=\"refined\"} 3"),
        "{text}"
    );
    // Every prediction sent, provisional and refined, is counted under the predictor that
    // made its mean.
    let predictors: Vec<_> = events
        .iter()
        .filter_map(|e| match e {
            StreamEvent::Provisional(p) | StreamEvent::Refined(p) => Some(p.predictor),
            _ => None,
        })
        .collect();
    assert_eq!(predictors.len(), 6);
    let counted: f64 = text
        .lines()
        .filter(|l| l.starts_with("sqdm_feedforward_predictions_total{"))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum();
    assert_eq!(counted, 6.0, "{text}");
    for p in predictors {
        let label = format!(
            "sqdm_feedforward_predictions_total{{predictor=\"{}\"}}",
            p.name()
        );
        assert!(text.contains(&label), "{label} in {text}");
    }
}

/// A coalesced fit that finishes before the newest line's event is on the stream holds its
/// refined prediction until that event is: it never overtakes the provisional one.
#[test]
fn a_refined_prediction_waits_for_its_lines_event() {
    let svc = service(2, Duration::from_secs(60));
    let (slot, mut rx) = open(&svc, &exact_config(6, 8, true));
    svc.receive_line(&slot, smooth_line(0, 6), Instant::now())
        .unwrap();
    svc.delivered(&slot);
    // Line 1 is taken, but its event is not on the stream yet when the fit of it ends.
    svc.receive_line(&slot, smooth_line(1, 6), Instant::now())
        .unwrap();
    svc.schedule_fit(&slot);
    wait_idle(&slot);
    assert!(refined(&mut rx).is_empty(), "held back");
    assert!(slot.lock().held_refined.is_some());
    svc.delivered(&slot);
    assert_eq!(refined(&mut rx), vec![1]);
    // Held, then made stale by a newer line: dropped.
    svc.receive_line(&slot, smooth_line(2, 6), Instant::now())
        .unwrap();
    svc.schedule_fit(&slot);
    wait_idle(&slot);
    assert!(slot.lock().held_refined.is_some());
    svc.receive_line(&slot, smooth_line(3, 6), Instant::now())
        .unwrap();
    svc.delivered(&slot);
    assert!(refined(&mut rx).is_empty());
    assert!(slot.lock().held_refined.is_none());
}
