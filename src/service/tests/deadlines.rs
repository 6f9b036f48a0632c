//! Deadlines: a fit past its deadline is skipped, a late refined prediction withheld.

use super::*;

/// A fit taken up after its line's deadline (the fake clock says 5 s after a 1 s budget) is
/// skipped: no refined prediction, the provisional model stands, and the next prediction,
/// the view and the metrics say so.
#[test]
fn a_fit_past_its_deadline_is_skipped_and_the_provisional_model_stands() {
    let t0 = Instant::now();
    let clock = deadline::fake::ScriptedClock::at(t0 + Duration::from_secs(5));
    let svc = service_at(Arc::new(clock));
    let (slot, mut rx) = open(&svc, &exact_config(6, 8, true));
    svc.receive_line(&slot, timed_line(0, 1.0), t0).unwrap();
    svc.delivered(&slot);
    let v0 = slot.lock().session.model_version();
    let h0 = slot.lock().session.hyperparameters().cloned();
    svc.schedule_fit(&slot);
    wait_idle(&slot);
    assert!(refined(&mut rx).is_empty());
    {
        let st = slot.lock();
        assert_eq!(st.session.model_version(), v0);
        assert_eq!(st.session.hyperparameters().cloned(), h0);
        let f = st.session.last_fit();
        assert_eq!(f.status, FitStatus::Skipped);
        assert!(
            f.reason.starts_with("no time before the deadline"),
            "{}",
            f.reason
        );
        assert_eq!(f.evaluations, 0);
    }
    assert_eq!(slot.info().unwrap().timeliness.skipped, 1);
    // GetSession carries the counters too, not only the HTTP view.
    let wire = crate::proto::SessionInfo::from(&slot.info().unwrap());
    assert_eq!((wire.refined_skipped, wire.refined_on_time), (1, 0));
    // The next line's provisional prediction carries why.
    let out = svc.receive_line(&slot, timed_line(1, 1.0), t0).unwrap();
    let LineOutcome::Predicted(p) = out else {
        panic!("{out:?}")
    };
    assert_eq!(p.fit.status, FitStatus::Skipped);
    let text = svc.metrics().render();
    assert!(
        text.contains("sqdm_refined_predictions_total{outcome=\"skipped\"} 1"),
        "{text}"
    );
    assert!(
        text.contains("sqdm_fits_total{outcome=\"skipped\"} 1"),
        "{text}"
    );
    assert!(!text.contains("outcome=\"on_time\""), "{text}");
}

/// A fit that runs but whose prediction is ready after the deadline (the fake clock jumps
/// 20 s between the plan and the send) is withheld: the model is taken up, nothing is sent
/// late, and it is counted late.
#[test]
fn a_refined_prediction_ready_after_its_deadline_is_withheld() {
    let t0 = Instant::now();
    // The clock is read when the fit is queued, when a worker takes it, when it is planned
    // and when its prediction would be sent.
    let late = t0 + Duration::from_secs(20);
    let clock = deadline::fake::ScriptedClock::new([t0, t0, t0, late]);
    let svc = service_at(Arc::new(clock));
    let (slot, mut rx) = open(&svc, &exact_config(6, 8, true));
    svc.receive_line(&slot, timed_line(0, 10.0), t0).unwrap();
    svc.delivered(&slot);
    let v0 = slot.lock().session.model_version();
    svc.schedule_fit(&slot);
    wait_idle(&slot);
    assert!(refined(&mut rx).is_empty(), "never sent late");
    let st = slot.lock();
    assert_eq!(
        st.session.model_version(),
        v0 + 1,
        "the fitted model is taken up"
    );
    assert_eq!(st.session.last_fit().status, FitStatus::Late);
    assert!(st.session.last_fit().reason.contains("withheld"));
    assert_eq!(st.timeliness.late, 1);
    drop(st);
    let text = svc.metrics().render();
    assert!(
        text.contains("sqdm_refined_predictions_total{outcome=\"late\"} 1"),
        "{text}"
    );
    assert!(
        text.contains("sqdm_refined_slack_seconds_count 0"),
        "{text}"
    );
}

/// In time: sent, counted on time, its slack (deadline minus the fake send time) recorded,
/// its evaluations counted, its status in the prediction.
#[test]
fn a_refined_prediction_in_time_is_sent_and_counted() {
    let t0 = Instant::now();
    let clock = deadline::fake::ScriptedClock::at(t0 + Duration::from_secs(1));
    let svc = service_at(Arc::new(clock));
    let (slot, mut rx) = open(&svc, &exact_config(6, 8, true));
    svc.receive_line(&slot, timed_line(0, 10.0), t0).unwrap();
    svc.delivered(&slot);
    svc.schedule_fit(&slot);
    wait_idle(&slot);
    let Ok(StreamEvent::Refined(p)) = rx.try_recv() else {
        panic!("a refined prediction")
    };
    assert!(
        matches!(p.fit.status, FitStatus::Complete | FitStatus::Cut),
        "{:?}",
        p.fit.status
    );
    assert!(p.fit.evaluations >= 1);
    assert_eq!(slot.info().unwrap().timeliness.on_time, 1);
    let wire = crate::proto::SessionInfo::from(&slot.info().unwrap());
    assert_eq!((wire.refined_on_time, wire.refined_late), (1, 0));
    let text = svc.metrics().render();
    assert!(
        text.contains("sqdm_refined_predictions_total{outcome=\"on_time\"} 1"),
        "{text}"
    );
    // 9 s of slack: in the (5, 10] bucket, not the (2.5, 5] one.
    assert!(
        text.contains("sqdm_refined_slack_seconds_bucket{le=\"5\"} 0"),
        "{text}"
    );
    assert!(
        text.contains("sqdm_refined_slack_seconds_bucket{le=\"10\"} 1"),
        "{text}"
    );
    assert!(text.contains("sqdm_fit_evaluations_count 1"), "{text}");
    assert!(
        text.contains("sqdm_fit_queue_wait_seconds_count 1"),
        "{text}"
    );
}
