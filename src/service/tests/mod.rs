//! The service's rules, without a network: one file per job.

mod deadlines;
mod fits;
mod limits;
mod sessions;

use std::time::Instant;

use tokio::sync::mpsc;

use super::*;
use crate::gp::types::Method;
use crate::session::{
    FitStatus, Grid, LineInput, LineOutcome, PredictionKind, SessionConfig, SessionSpec,
    SessionState,
};
use crate::store::MemoryStore;

pub(super) fn config(ppl: u32, lines: u32) -> SessionConfig {
    SessionConfig {
        grid: Some(Grid {
            pixels_per_line: ppl,
            lines,
            pitch_x: 1.0,
            pitch_y: 1.0,
            origin_x: 0.0,
            origin_y: 0.0,
        }),
        ..Default::default()
    }
}

pub(super) fn service(max_sessions: usize, ttl: Duration) -> Service {
    let cfg = ServiceConfig {
        limits: Limits {
            max_sessions,
            ..Limits::default()
        },
        fit_threads: 1,
        session_ttl: ttl,
        ..ServiceConfig::default()
    };
    Service::new(cfg, Arc::new(MemoryStore::new()), Metrics::new().unwrap()).unwrap()
}

pub(super) fn exact_config(ppl: u32, lines: u32, optimize: bool) -> SessionConfig {
    SessionConfig {
        method: Some(Method::Exact),
        optimize: Some(optimize),
        max_evaluations: 10,
        ..config(ppl, lines)
    }
}

pub(super) fn smooth_line(k: u32, ppl: u32) -> LineInput {
    LineInput {
        index: k,
        values: (0..ppl)
            .map(|i| (0.4 * f64::from(i)).sin() + 0.3 * (0.5 * f64::from(k)).cos())
            .collect(),
        valid: Vec::new(),
        budget_seconds: 10.0,
        feedforward: Vec::new(),
        pixel_dwell_s: 0.0,
    }
}

/// A session of `cfg` on `svc` with a stream bound to it: its slot and the stream's receiver.
pub(super) fn open(svc: &Service, cfg: &SessionConfig) -> (Arc<Slot>, mpsc::Receiver<StreamEvent>) {
    let c = svc.create(Some(cfg), None).unwrap();
    let slot = svc.authorize(&c.session_id, &c.token).unwrap();
    let (tx, rx) = mpsc::channel(16);
    svc.attach(&slot, tx).unwrap();
    (slot, rx)
}

pub(super) fn refined(rx: &mut mpsc::Receiver<StreamEvent>) -> Vec<u32> {
    let mut v = Vec::new();
    while let Ok(e) = rx.try_recv() {
        match e {
            StreamEvent::Refined(p) => {
                assert_eq!(p.kind, PredictionKind::Refined);
                v.push(p.source_line);
            }
            other => panic!("only refined predictions come from fits, got {other:?}"),
        }
    }
    v
}

pub(super) fn wait_idle(slot: &Slot) {
    let t0 = Instant::now();
    while slot.lock().fit_running {
        assert!(t0.elapsed() < Duration::from_secs(20), "fit never finished");
        std::thread::sleep(Duration::from_millis(2));
    }
}

pub(super) fn service_at(clock: Arc<dyn Clock>) -> Service {
    let cfg = ServiceConfig {
        fit_threads: 1,
        ..ServiceConfig::default()
    };
    Service::with_clock(
        cfg,
        Arc::new(MemoryStore::new()),
        Metrics::new().unwrap(),
        clock,
    )
    .unwrap()
}

pub(super) fn timed_line(k: u32, budget_seconds: f64) -> LineInput {
    LineInput {
        budget_seconds,
        ..smooth_line(k, 6)
    }
}
