//! Limits: `Predict` points, the memory budget at creation, growth and restart.

use super::*;

/// Predict: over `max_points` is RESOURCE_EXHAUSTED naming the flag, a point beyond any
/// grid INVALID_ARGUMENT naming it; a request larger than a chunk is answered in full.
#[test]
fn predict_limits_and_chunks() {
    let cfg = ServiceConfig {
        limits: Limits {
            max_points: 3000,
            ..Limits::default()
        },
        fit_threads: 1,
        ..ServiceConfig::default()
    };
    let svc = Service::new(cfg, Arc::new(MemoryStore::new()), Metrics::new().unwrap()).unwrap();
    let c = svc.create(Some(&exact_config(6, 8, false)), None).unwrap();
    let slot = svc.authorize(&c.session_id, &c.token).unwrap();
    svc.receive_line(&slot, smooth_line(0, 6), Instant::now())
        .unwrap();
    let e = svc
        .predict(&c.session_id, &c.token, &vec![(0.0, 0.0); 3001])
        .unwrap_err();
    assert!(
        matches!(&e, ServiceError::ResourceExhausted(m) if m.contains("--max-points")),
        "{e:?}"
    );
    let e = svc
        .predict(&c.session_id, &c.token, &[(0.0, 0.0), (2e12, 0.0)])
        .unwrap_err();
    assert!(
        matches!(&e, ServiceError::InvalidArgument(m) if m.starts_with("points[1]")),
        "{e:?}"
    );
    // 3000 points: three chunks, the values of one point at a time (to rounding), in order.
    let pts: Vec<(f64, f64)> = (0..3000).map(|k| (f64::from(k % 6), 0.0)).collect();
    let all = svc.predict(&c.session_id, &c.token, &pts).unwrap();
    assert_eq!((all.mean.len(), all.variance.len()), (3000, 3000));
    for k in [0, 1023, 1024, 1025, 2999] {
        let one = svc.predict(&c.session_id, &c.token, &[pts[k]]).unwrap();
        assert!((one.mean[0] - all.mean[k]).abs() < 1e-12, "point {k}");
        assert!(
            (one.variance[0] - all.variance[k]).abs() < 1e-12,
            "point {k}"
        );
    }
    assert_ne!(
        all.mean[1024], all.mean[1025],
        "different points, different means"
    );
}

/// A config beyond a limit is RESOURCE_EXHAUSTED naming its flag; a session that keeps
/// rescanning grows its store until its memory budget refuses the next line (not stored).
#[test]
fn the_memory_budget_is_checked_at_creation_and_as_the_session_grows() {
    let mut cfg = ServiceConfig {
        limits: Limits {
            max_points: 10,
            ..Limits::default()
        },
        fit_threads: 1,
        ..ServiceConfig::default()
    };
    let session = exact_config(6, 8, false);
    cfg.defaults.limits.max_points = 10;
    let bound = SessionSpec::new(Some(&session), &cfg.defaults)
        .unwrap()
        .footprint_bound(&cfg.defaults.limits)
        .total();
    // Room for 20 rescans of a 6-pixel line (17 bytes a pixel plus 256 a line) beyond the
    // whole grid.
    cfg.defaults.limits.memory_budget = bound + 20 * (6 * 17 + 256);
    let svc = Service::new(cfg, Arc::new(MemoryStore::new()), Metrics::new().unwrap()).unwrap();
    let e = svc
        .create(Some(&exact_config(6, 80, false)), None)
        .unwrap_err();
    assert!(
        matches!(&e, ServiceError::ResourceExhausted(m) if m.contains("--session-memory-mib")),
        "{e:?}"
    );
    let c = svc.create(Some(&session), None).unwrap();
    let slot = svc.authorize(&c.session_id, &c.token).unwrap();
    for k in 0..8 {
        svc.receive_line(&slot, smooth_line(k, 6), Instant::now())
            .unwrap();
    }
    let mut rescans = 0;
    let e = loop {
        match svc.receive_line(&slot, smooth_line(3, 6), Instant::now()) {
            Ok(_) => rescans += 1,
            Err(e) => break e,
        }
        assert!(rescans < 100, "the budget never refused a rescan");
    };
    assert!(
        matches!(&e, ServiceError::ResourceExhausted(m) if m.contains("--session-memory-mib") && m.contains("not stored")),
        "{e:?}"
    );
    assert_eq!(rescans, 20);
    assert_eq!(slot.lock().store_lines, 8 + 20);
}

/// Sessions stored under larger limits are not served by a server with smaller ones (and
/// stay in the store); the server starts anyway.
#[test]
fn a_stored_session_beyond_the_limits_is_left_out_at_start() {
    let store = Arc::new(MemoryStore::new());
    let big = Service::new(
        ServiceConfig {
            fit_threads: 1,
            ..ServiceConfig::default()
        },
        store.clone(),
        Metrics::new().unwrap(),
    )
    .unwrap();
    let kept = big.create(Some(&config(8, 8)), None).unwrap().session_id;
    let left = big.create(Some(&config(64, 8)), None).unwrap().session_id;
    big.stop();
    let mut cfg = ServiceConfig {
        fit_threads: 1,
        ..ServiceConfig::default()
    };
    cfg.defaults.limits.max_pixels_per_line = 32;
    let small = Service::new(cfg, store.clone(), Metrics::new().unwrap()).unwrap();
    assert!(small.get(&kept).is_some());
    assert!(small.get(&left).is_none());
    assert_eq!(store.load_all().unwrap().len(), 2);
}

fn service_with_memory(memory_budget: u64, store: Arc<MemoryStore>) -> Service {
    let cfg = ServiceConfig {
        limits: Limits {
            memory_budget,
            ..Limits::default()
        },
        fit_threads: 1,
        ..ServiceConfig::default()
    };
    Service::new(cfg, store, Metrics::new().unwrap()).unwrap()
}

/// The server-wide budget holds the sum of the sessions' footprints: a create or a line that
/// would pass it is RESOURCE_EXHAUSTED naming `--server-memory-mib` (the line not stored), and
/// closing a session gives its share back. The per-session budget is far from binding here.
#[test]
fn the_server_memory_budget_bounds_the_sum_of_the_sessions() {
    let session = exact_config(6, 8, false);
    // What one fresh session and one with its 8 lines are charged.
    let probe = service_with_memory(u64::MAX, Arc::new(MemoryStore::new()));
    let c = probe.create(Some(&session), None).unwrap();
    let fresh = probe.sessions_memory();
    assert!(fresh > 0);
    let slot = probe.authorize(&c.session_id, &c.token).unwrap();
    for k in 0..8 {
        probe
            .receive_line(&slot, smooth_line(k, 6), Instant::now())
            .unwrap();
    }
    let full = probe.sessions_memory();
    assert!(full > fresh, "{full} {fresh}");
    assert_eq!(full, slot.lock().footprint);
    probe.close(&c.session_id, &c.token).unwrap();
    assert_eq!(probe.sessions_memory(), 0);
    probe.stop();

    // Room for one full session and one fresh one, and 5 rescans (a stored line each).
    let rescan = 6 * 17 + 256;
    let svc = service_with_memory(full + fresh + 5 * rescan, Arc::new(MemoryStore::new()));
    let a = svc.create(Some(&session), None).unwrap();
    let b = svc.create(Some(&session), None).unwrap();
    let e = svc.create(Some(&session), None).unwrap_err();
    assert!(
        matches!(&e, ServiceError::ResourceExhausted(m) if m.contains("--server-memory-mib") && m.contains("close a session")),
        "{e:?}"
    );
    assert_eq!(svc.sessions_memory(), 2 * fresh);
    let slot = svc.authorize(&a.session_id, &a.token).unwrap();
    for k in 0..8 {
        svc.receive_line(&slot, smooth_line(k, 6), Instant::now())
            .unwrap();
    }
    assert_eq!(svc.sessions_memory(), full + fresh);
    let mut rescans = 0;
    let e = loop {
        match svc.receive_line(&slot, smooth_line(3, 6), Instant::now()) {
            Ok(_) => rescans += 1,
            Err(e) => break e,
        }
        assert!(rescans < 100, "the server's budget never refused a rescan");
    };
    assert!(
        matches!(&e, ServiceError::ResourceExhausted(m) if m.contains("--server-memory-mib") && m.contains("not stored")),
        "{e:?}"
    );
    assert_eq!(rescans, 5);
    assert_eq!(slot.lock().store_lines, 8 + 5);
    let text = svc.metrics().render();
    let gauge = format!("sqdm_sessions_memory_bytes {}", full + fresh + 5 * rescan);
    assert!(text.contains(&gauge), "{gauge} not in\n{text}");
    assert!(text.contains("# HELP sqdm_sessions_memory_bytes"));
    // Closing the other session makes room again: for the line, then (once the grown
    // session is closed too) for a new session.
    svc.close(&b.session_id, &b.token).unwrap();
    svc.receive_line(&slot, smooth_line(3, 6), Instant::now())
        .unwrap();
    assert!(svc.create(Some(&session), None).is_err());
    svc.close(&a.session_id, &a.token).unwrap();
    assert_eq!(svc.sessions_memory(), 0);
    svc.create(Some(&session), None).unwrap();
    assert_eq!(svc.sessions_memory(), fresh);
}

/// A restart with a smaller server budget restores what fits and leaves the rest in the store.
#[test]
fn a_restart_restores_only_what_the_server_budget_holds() {
    let store = Arc::new(MemoryStore::new());
    let big = service_with_memory(u64::MAX, store.clone());
    let session = exact_config(6, 8, false);
    for _ in 0..2 {
        big.create(Some(&session), None).unwrap();
    }
    let one = big.sessions_memory() / 2;
    big.stop();
    let small = service_with_memory(one + one / 2, store.clone());
    assert_eq!(small.len(), 1);
    assert_eq!(small.sessions_memory(), one);
    assert_eq!(store.load_all().unwrap().len(), 2);
}
