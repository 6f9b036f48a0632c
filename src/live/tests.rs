//! The feed against the real service: watchers that never read do not slow a session's lines.

use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::{broadcast, mpsc};

use super::feed::{FRAMES_PER_SESSION, LiveEvent};
use crate::gp::types::Method;
use crate::metrics::Metrics;
use crate::service::{Service, ServiceConfig, StreamEvent};
use crate::session::{Grid, LineInput, SessionConfig};
use crate::store::MemoryStore;

const PIXELS: u32 = 16;
const LINES: u32 = 400;

fn config() -> SessionConfig {
    SessionConfig {
        grid: Some(Grid {
            pixels_per_line: PIXELS,
            lines: LINES,
            pitch_x: 1.0,
            pitch_y: 1.0,
            origin_x: 0.0,
            origin_y: 0.0,
        }),
        method: Some(Method::Exact),
        // No fits: the line path alone, so the two sessions do the same work per line.
        optimize: Some(false),
        active_lines: 3,
        ..Default::default()
    }
}

fn line(k: u32) -> LineInput {
    LineInput {
        index: k,
        values: (0..PIXELS)
            .map(|i| (0.4 * f64::from(i)).sin() + 0.3 * (0.5 * f64::from(k)).cos())
            .collect(),
        budget_seconds: 1.0,
        ..Default::default()
    }
}

fn median(mut v: Vec<Duration>) -> Duration {
    v.sort();
    v[v.len() / 2]
}

/// Twenty watchers that never read share one ring of `FRAMES_PER_SESSION` frames; they lose the
/// oldest frames and learn how many; the session's lines take as long as an unwatched
/// session's (lines of the two alternate, so the machine's load falls on both alike), and a
/// resynchronising snapshot holds every line.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stalled_watchers_drop_frames_and_the_lines_do_not_wait() {
    let cfg = ServiceConfig {
        fit_threads: 1,
        ..ServiceConfig::default()
    };
    let svc = Service::new(cfg, Arc::new(MemoryStore::new()), Metrics::new().unwrap()).unwrap();
    let watched = svc.create(Some(&config()), None).unwrap();
    let alone = svc.create(Some(&config()), None).unwrap();
    let a = svc.authorize(&watched.session_id, &watched.token).unwrap();
    let b = svc.authorize(&alone.session_id, &alone.token).unwrap();
    let mut stalled: Vec<broadcast::Receiver<_>> = (0..20).map(|_| a.watch().unwrap().0).collect();
    assert_eq!(a.feed().watchers(), 20);
    let (tx, mut rx) = mpsc::channel(16);
    svc.attach(&a, tx.clone()).unwrap();
    let (tx_b, mut rx_b) = mpsc::channel(16);
    svc.attach(&b, tx_b.clone()).unwrap();
    let (mut with, mut without) = (Vec::new(), Vec::new());
    for k in 0..LINES {
        for (slot, tx, rx, took) in [
            (&a, &tx, &mut rx, &mut with),
            (&b, &tx_b, &mut rx_b, &mut without),
        ] {
            let t0 = Instant::now();
            assert!(svc.stream_line(slot, line(k), t0, tx).await);
            took.push(t0.elapsed());
            // The gRPC side's event for the line is there (read, so its channel never fills).
            match rx.recv().await.unwrap() {
                StreamEvent::Provisional(p) => assert_eq!(p.source_line, k),
                StreamEvent::LastLine { line_index, .. } => assert_eq!(line_index, LINES - 1),
                other => panic!("line {k}: {other:?}"),
            }
        }
    }
    // Every line a frame, every prediction one: far more than the ring holds.
    let published = u64::from(LINES) + u64::from(LINES - 1);
    let ring = FRAMES_PER_SESSION as u64;
    for w in &mut stalled[1..] {
        match w.try_recv() {
            Err(broadcast::error::TryRecvError::Lagged(n)) => assert_eq!(n, published - ring),
            other => panic!("a stalled watcher lags, got {other:?}"),
        }
        // What is left for it is the ring: the newest frames, nothing more.
        let kept: Vec<u64> = std::iter::from_fn(|| w.try_recv().ok().map(|f| f.seq)).collect();
        assert_eq!(kept, (published - ring + 1..=published).collect::<Vec<_>>());
    }
    let snap = a.live_snapshot(1).unwrap();
    assert_eq!((snap.lines.len(), snap.seq), (LINES as usize, published));
    assert_eq!(snap.predictions.len(), LINES as usize - 1);
    let (m_with, m_without) = (median(with), median(without));
    eprintln!("line latency median: {m_with:?} with 20 stalled watchers, {m_without:?} without");
    // A generous bound: publishing is a push into the ring, microseconds against a line's
    // conditioning; a sender that waited on a stalled watcher would never finish at all.
    assert!(
        m_with <= m_without * 2 + Duration::from_micros(300),
        "median line latency {m_with:?} with stalled watchers, {m_without:?} without"
    );
    // Closing the session tells the watchers and refuses new ones.
    svc.close(&watched.session_id, &watched.token).unwrap();
    let w = &mut stalled[0];
    let last = loop {
        match w.try_recv() {
            Ok(f) => {
                if f.event == LiveEvent::Closed {
                    break f;
                }
            }
            Err(broadcast::error::TryRecvError::Lagged(_)) => {}
            Err(e) => panic!("{e:?}"),
        }
    };
    assert_eq!(last.seq, published + 1);
    assert!(a.watch().is_none());
}
