//! The pixel path at R2 size (200-pixel lines, 5-line window: n = 1000, FITC m = 333), one-pixel
//! chunks, measured side by side in one run:
//!
//! - `session`: `Session::accept_pixels` of one pixel (the server's whole compute between a
//!   chunk received and its prediction sent: checks, the rank-one update and downdate, the
//!   tracked rest-of-line + next-line prediction; the transport's decode/encode excluded);
//! - `grpc`: the same pixel sent on a Scan stream over loopback until its `PixelPrediction` is
//!   received (client-side round trip: an upper bound of received -> sent).
//!
//! Sessions run with `optimize = false` (no background fit competes for the CPU). Each pixel is
//! measured both ways before the next. Lines 0..5 go as `line` messages (the window fills), then
//! `SQDM_BENCH_PIXEL_LINES` lines (default 5) pixel by pixel. A completed line's line-path work
//! (the provisional prediction, the pixel model's refactor at the slid inducing inputs) is
//! timed apart.
//!
//! Run: `cargo bench --bench pixels`.

#[path = "common/mod.rs"]
mod common;

use common::{PPL, config, quantile, surface};

use std::time::Instant;

use sqdm_learner::proto::{self, scan_request, scan_response};
use sqdm_learner::server::{self, ServeConfig};
use sqdm_learner::session::{
    LineInput, PixelsInput, Session, SessionConfig, SessionDefaults, SessionSpec,
};

const LINES: u32 = 60;
const WARM_LINES: u32 = 5;

fn values(k: u32) -> Vec<f64> {
    (0..PPL)
        .map(|i| surface(f64::from(i), f64::from(k)))
        .collect()
}

fn main() {
    let lines: u32 = std::env::var("SQDM_BENCH_PIXEL_LINES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5)
        .clamp(1, LINES - WARM_LINES - 1);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let srv = rt
        .block_on(server::start(ServeConfig {
            fit_threads: 1,
            max_chunks_per_second: 0.0,
            ..ServeConfig::loopback()
        }))
        .unwrap();
    let addr = srv.grpc_addr;
    let (tx, mut rx) = rt.block_on(common::open_scan(addr, config(LINES)));
    let send = |req: scan_request::Kind| {
        let tx = tx.clone();
        async move {
            tx.send(proto::ScanRequest { kind: Some(req) })
                .await
                .unwrap();
        }
    };

    let defaults = SessionDefaults {
        max_chunks_per_second: 0.0,
        ..SessionDefaults::default()
    };
    let cfg = SessionConfig::try_from(&config(LINES)).unwrap();
    let spec = SessionSpec::new(Some(&cfg), &defaults).unwrap();
    let mut session = Session::new(spec).unwrap();

    for k in 0..WARM_LINES {
        let l = LineInput {
            index: k,
            values: values(k),
            valid: Vec::new(),
            budget_seconds: 1.0,
            feedforward: Vec::new(),
            pixel_dwell_s: 0.0,
        };
        let checked = session.validate_line(l.clone(), &defaults).unwrap();
        session.accept_line(checked, Instant::now());
        rt.block_on(async {
            send(scan_request::Kind::Line((&l).into())).await;
            loop {
                let m = rx.message().await.unwrap().unwrap();
                if matches!(m.kind, Some(scan_response::Kind::Prediction(_))) {
                    break;
                }
            }
        });
    }

    let (mut t_session, mut t_grpc, mut t_line) = (Vec::new(), Vec::new(), Vec::new());
    let mut per_line_session = Vec::new();
    let mut max_diff: f64 = 0.0;
    for k in WARM_LINES..WARM_LINES + lines {
        let v = values(k);
        let mut line_sum = 0.0;
        for i in 0..PPL {
            let chunk = PixelsInput {
                line_index: k,
                first_pixel: i,
                values: vec![v[i as usize]],
                ..Default::default()
            };
            let t0 = Instant::now();
            let out = session
                .accept_pixels(chunk.clone(), Instant::now(), &defaults)
                .unwrap();
            let d_session = t0.elapsed().as_secs_f64() * 1e6;
            let p_session = out.prediction.unwrap().unwrap();
            let (d_grpc, p_grpc) = rt.block_on(async {
                let t0 = Instant::now();
                send(scan_request::Kind::Pixels((&chunk).into())).await;
                loop {
                    let m = rx.message().await.unwrap().unwrap();
                    if let Some(scan_response::Kind::PixelPrediction(p)) = m.kind {
                        return (t0.elapsed().as_secs_f64() * 1e6, p);
                    }
                }
            });
            for (a, b) in p_session.next_mean.iter().zip(&p_grpc.next_mean) {
                max_diff = max_diff.max((a - b).abs());
            }
            t_session.push(d_session);
            t_grpc.push(d_grpc);
            line_sum += d_session;
            if let Some(l) = out.completed {
                let t0 = Instant::now();
                let checked = session.validate_line(l, &defaults).unwrap();
                session.accept_line(checked, Instant::now());
                t_line.push(t0.elapsed().as_secs_f64() * 1e3);
                // The line's provisional prediction on the stream.
                rt.block_on(async {
                    loop {
                        let m = rx.message().await.unwrap().unwrap();
                        if matches!(m.kind, Some(scan_response::Kind::Prediction(_))) {
                            break;
                        }
                    }
                });
            }
        }
        per_line_session.push(line_sum / 1e3);
    }
    let n = t_session.len();
    let (s50, s99) = (
        quantile(&mut t_session, 0.5),
        quantile(&mut t_session, 0.99),
    );
    let (g50, g99) = (quantile(&mut t_grpc, 0.5), quantile(&mut t_grpc, 0.99));
    let l50 = quantile(&mut t_line, 0.5);
    let pl50 = quantile(&mut per_line_session, 0.5);
    println!("R2 pixel path, one-pixel chunks, {n} pixels over {lines} lines:");
    println!("  session accept_pixels (server compute): p50 {s50:.1} us  p99 {s99:.1} us");
    println!("  gRPC loopback round trip:               p50 {g50:.1} us  p99 {g99:.1} us");
    println!("  ratio gRPC / session (p50): {:.2}", g50 / s50);
    println!(
        "  one 200-pixel line streamed pixel by pixel: {pl50:.1} ms of server compute (median line)"
    );
    println!("  a completed line's line path (provisional + pixel refactor): p50 {l50:.2} ms");
    println!(
        "  pixel path memory: {} KiB (window {} points)",
        session.pixel_memory_bytes() / 1024,
        session.pixel_window_points()
    );
    println!("  max |session - gRPC| of the next-line mean: {max_diff:e}");
    rt.block_on(srv.shutdown());
}
