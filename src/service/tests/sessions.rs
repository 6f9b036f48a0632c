//! Ids, tokens, closing and idle eviction.

use super::*;

#[test]
fn a_replica_id_prefixes_every_new_session_id_and_a_bad_one_is_refused() {
    let cfg = ServiceConfig {
        fit_threads: 1,
        replica_id: Some("r2".into()),
        ..ServiceConfig::default()
    };
    let svc = Service::new(cfg, Arc::new(MemoryStore::new()), Metrics::new().unwrap()).unwrap();
    let random = svc.create(Some(&config(4, 4)), None).unwrap().session_id;
    assert!(
        random.starts_with("r2-") && random.len() == 3 + 32,
        "{random}"
    );
    let asked = svc
        .create(Some(&config(4, 4)), Some("0123456789abcdef"))
        .unwrap()
        .session_id;
    assert_eq!(asked, "r2-0123456789abcdef");
    assert!(svc.get(&asked).is_some());
    // A call that reached the wrong replica says where the session is.
    let e = svc.authorize("r1-0123456789abcdef", "t").unwrap_err();
    assert!(
        matches!(&e, ServiceError::NotFound(m) if m.contains("replica \"r1\"") && m.contains(AFFINITY_HEADER)),
        "{e}"
    );
    let e = svc.authorize("r2-ffffffffffffffff", "t").unwrap_err();
    assert!(
        matches!(&e, ServiceError::NotFound(m) if m.contains("not a live session")),
        "{e}"
    );
    for bad in ["", "R0", "r-1", "r0.x", "abcdefghijklmnopq"] {
        let e = check_replica_id(bad).unwrap_err();
        assert!(e.to_string().contains("replica id"), "{e}");
    }
    let cfg = ServiceConfig {
        fit_threads: 1,
        replica_id: Some("r-1".into()),
        ..ServiceConfig::default()
    };
    assert!(matches!(
        Service::new(cfg, Arc::new(MemoryStore::new()), Metrics::new().unwrap()),
        Err(ServiceError::InvalidArgument(_))
    ));
}

#[test]
fn ids_and_tokens_are_random_hex_of_the_right_length() {
    let svc = service(4, Duration::from_secs(60));
    let Created {
        session_id: id1,
        token: tok1,
        ..
    } = svc.create(Some(&config(4, 4)), None).unwrap();
    let Created {
        session_id: id2,
        token: tok2,
        ..
    } = svc.create(Some(&config(4, 4)), None).unwrap();
    assert_eq!(id1.len(), 32);
    assert_eq!(tok1.len(), 64);
    assert!(
        id1.chars()
            .chain(tok1.chars())
            .all(|c| c.is_ascii_hexdigit())
    );
    assert_ne!(id1, id2);
    assert_ne!(tok1, tok2);
}

#[test]
fn tokens_limits_and_close() {
    let svc = service(2, Duration::from_secs(60));
    let Created {
        session_id: id,
        token: tok,
        spec,
    } = svc.create(Some(&config(4, 4)), None).unwrap();
    assert_eq!(spec.active_lines, 4);
    svc.create(Some(&config(4, 4)), None).unwrap();
    assert!(matches!(
        svc.create(Some(&config(4, 4)), None),
        Err(ServiceError::ResourceExhausted(_))
    ));
    assert!(matches!(
        svc.authorize(&id, "00"),
        Err(ServiceError::PermissionDenied(_))
    ));
    assert!(matches!(
        svc.authorize("nope", &tok),
        Err(ServiceError::NotFound(_))
    ));
    let info = svc.info(&id, &tok).unwrap();
    assert_eq!(info.state, SessionState::Waiting);
    assert_eq!(info.last_line, None);
    assert_eq!(svc.infos().len(), 2);
    svc.close(&id, &tok).unwrap();
    assert!(matches!(
        svc.info(&id, &tok),
        Err(ServiceError::NotFound(_))
    ));
    assert_eq!(svc.infos().len(), 1);
    // The freed place can be taken again.
    svc.create(Some(&config(4, 4)), None).unwrap();
    let text = svc.metrics().render();
    assert!(
        text.contains("sqdm_errors_total{kind=\"resource_exhausted\"} 1"),
        "{text}"
    );
    assert!(
        text.contains("sqdm_errors_total{kind=\"permission_denied\"} 1"),
        "{text}"
    );
    assert!(text.contains("sqdm_sessions 2"), "{text}");
}

#[test]
fn a_bad_line_leaves_the_session_untouched() {
    let svc = service(2, Duration::from_secs(60));
    let Created {
        session_id: id,
        token: tok,
        ..
    } = svc.create(Some(&config(4, 4)), None).unwrap();
    let slot = svc.authorize(&id, &tok).unwrap();
    let bad = LineInput {
        index: 0,
        values: vec![0.0; 3],
        ..Default::default()
    };
    let e = svc.receive_line(&slot, bad, Instant::now()).unwrap_err();
    assert!(matches!(e, ServiceError::InvalidArgument(_)), "{e:?}");
    assert!(
        e.to_string().starts_with("line.values has 3 entries"),
        "{e}"
    );
    assert!(slot.lock().session.lines().is_empty());
}

#[test]
fn idle_sessions_are_evicted_after_the_ttl() {
    let ttl = Duration::from_secs(1);
    let svc = service(4, ttl);
    let idle = svc.create(Some(&config(4, 4)), None).unwrap().session_id;
    let Created {
        session_id: busy,
        token: busy_tok,
        ..
    } = svc.create(Some(&config(4, 4)), None).unwrap();
    // The eviction is judged against each slot's own last use, read back: no wall-clock
    // margin. `busy` is used once more after the clock has moved past `idle`'s last use.
    let t_idle = svc.get(&idle).unwrap().idle_since();
    while tokio::time::Instant::now() <= t_idle {
        std::thread::yield_now();
    }
    svc.authorize(&busy, &busy_tok).unwrap();
    let t_busy = svc.get(&busy).unwrap().idle_since();
    assert!(t_busy > t_idle);
    let tick = Duration::from_nanos(1);
    assert_eq!(svc.evict_idle(t_idle + ttl - tick), 0);
    assert!(svc.get(&idle).is_some());
    // At its TTL exactly `idle` goes; `busy`, used later, stays until its own.
    assert_eq!(svc.evict_idle(t_idle + ttl), 1);
    assert!(svc.get(&idle).is_none());
    assert!(matches!(
        svc.info(&idle, ""),
        Err(ServiceError::NotFound(_))
    ));
    assert!(svc.get(&busy).is_some());
    assert_eq!(svc.evict_idle(t_busy + ttl - tick), 0);
    assert_eq!(svc.evict_idle(t_busy + ttl), 1);
    assert!(svc.is_empty());
}

#[tokio::test]
async fn the_eviction_task_runs_until_shutdown() {
    let svc = service(4, Duration::from_millis(40));
    svc.create(Some(&config(4, 4)), None).unwrap();
    let (shutdown_tx, shutdown_rx) = tokio::sync::watch::channel(false);
    let task = tokio::spawn(evict_idle_sessions(svc.clone(), shutdown_rx));
    let t0 = std::time::Instant::now();
    while !svc.is_empty() && t0.elapsed() < Duration::from_secs(5) {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert!(svc.is_empty());
    shutdown_tx.send(true).unwrap();
    tokio::time::timeout(Duration::from_secs(5), task)
        .await
        .unwrap()
        .unwrap();
}
