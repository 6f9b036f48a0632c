//! Provisional-prediction latency at R2 size (200-pixel lines, 5-line active set, FITC, m = n/3)
//! and the service's overhead around the GP compute, measured side by side in one run:
//!
//! - `gp fresh`: `condition` + `predict` of the next line called directly, from scratch
//!   (O(n m^2));
//! - `gp reused`: what the session does once the window is full: the previous line's posterior
//!   `reconditioned` on the slid window (its factorisation moved with the window, O(n m)) +
//!   `predict` (the GP's own cost of the provisional path, with the session's hyperparameters);
//! - `session`: the same line through `Session::validate_line` + `accept_line` (the state machine,
//!   no transport);
//! - `grpc`: the same line sent on a Scan stream over loopback, until its provisional prediction
//!   is received (client-side round trip: an upper bound on "line received -> prediction sent");
//! - `server`: the server's own received -> sent time of each line on that stream (the growth of
//!   its latency histogram's sum, read after every line), without the client and the transport.
//!
//! Sessions run with `optimize = false` so no background fit competes for the CPU: the overhead
//! measured is the service's, not the fit's. Each line is measured every way before the next, so
//! all see the same machine load.
//!
//! Run: `cargo bench --bench serve` (env `SQDM_BENCH_LINES`, default 120 measured lines).

#[path = "common/mod.rs"]
mod common;

use common::{PPL, config, quantile, surface};

use std::time::{Duration, Instant};

use sqdm_learner::gp::model;
use sqdm_learner::gp::types::Posterior;
use sqdm_learner::proto::{self, scan_request, scan_response};
use sqdm_learner::server::{self, ServeConfig};
use sqdm_learner::session::{
    LineInput, LineOutcome, Session, SessionConfig, SessionDefaults, SessionSpec,
};

const LINES: u32 = 200;
const WARMUP: u32 = 5;

fn line(k: u32) -> proto::ScanLine {
    proto::ScanLine {
        line_index: k,
        values: (0..PPL)
            .map(|i| surface(f64::from(i), f64::from(k)))
            .collect(),
        valid: Vec::new(),
        budget_seconds: 27.0,
        feedforward: Vec::new(),
        pixel_dwell_s: 0.0,
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// `(sum seconds, count)` of the server's provisional-latency histogram.
fn server_latency(srv: &server::RunningServer) -> (f64, f64) {
    let text = srv.service().metrics().render();
    let get = |name: &str| {
        text.lines()
            .find_map(|l| {
                l.strip_prefix(name)
                    .and_then(|v| v.trim().parse::<f64>().ok())
            })
            .unwrap_or(f64::NAN)
    };
    (
        get("sqdm_provisional_latency_seconds_sum "),
        get("sqdm_provisional_latency_seconds_count "),
    )
}

fn main() {
    // `cargo bench` passes `--bench`; `cargo test --benches` passes nothing else: run either way.
    let measured: u32 = std::env::var("SQDM_BENCH_LINES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(120)
        .clamp(1, LINES - WARMUP - 1);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let srv = rt
        .block_on(server::start(ServeConfig {
            fit_threads: 1,
            ..ServeConfig::loopback()
        }))
        .unwrap();
    let addr = srv.grpc_addr;
    let (tx, mut rx) = rt.block_on(common::open_scan(addr, config(LINES)));

    let defaults = SessionDefaults::default();
    let cfg = SessionConfig::try_from(&config(LINES)).unwrap();
    let spec = SessionSpec::new(Some(&cfg), &defaults).unwrap();
    let mut session = Session::new(spec.clone()).unwrap();
    let checked = spec.model_spec().check().unwrap();

    let (mut t_gp, mut t_session, mut t_grpc) = (Vec::new(), Vec::new(), Vec::new());
    let mut t_fresh = Vec::new();
    let mut reused_lines = 0;
    let mut prev: Option<Box<dyn Posterior>> = None;
    let mut server_sum = 0.0;
    let mut t_server = Vec::new();
    let mut max_diff: f64 = 0.0;
    for k in 0..WARMUP + measured {
        let l = line(k);

        // Through the state machine (also gives the hyperparameters the session used).
        let t0 = Instant::now();
        let checked_line = session
            .validate_line(LineInput::from(l.clone()), &defaults)
            .unwrap();
        let out = session.accept_line(checked_line, Instant::now());
        let d_session = t0.elapsed();
        let LineOutcome::Predicted(p_session) = out else {
            panic!("line {k}: {out:?}")
        };

        // The GP alone: same data, same hyperparameters; afresh, then reusing the previous
        // line's posterior as the session does.
        let data = session.active_dataset().unwrap();
        let hyp = session.hyperparameters().unwrap().clone();
        let xs = spec.grid.line_inputs(k + 1);
        let t0 = Instant::now();
        let post = model::condition(&checked, &data, &hyp).unwrap();
        let p_fresh = post.predict(xs.as_ref()).unwrap();
        let d_fresh = t0.elapsed();
        let t0 = Instant::now();
        let (post, reused) =
            model::condition_reusing(prev.as_deref(), &checked, &data, &hyp).unwrap();
        let p_gp = post.predict(xs.as_ref()).unwrap();
        let d_gp = t0.elapsed();
        prev = Some(post);
        for (a, b) in p_fresh.mean.iter().zip(&p_gp.mean) {
            max_diff = max_diff.max((a - b).abs());
        }

        // Through gRPC on loopback.
        let (d_grpc, p_grpc) = rt.block_on(async {
            let t0 = Instant::now();
            tx.send(proto::ScanRequest {
                kind: Some(scan_request::Kind::Line(l)),
            })
            .await
            .unwrap();
            loop {
                let m = rx.message().await.unwrap().unwrap();
                if let Some(scan_response::Kind::Prediction(p)) = m.kind
                    && p.source_line == k
                {
                    return (t0.elapsed(), p);
                }
            }
        });
        // The server's own received -> sent time of this line: the growth of its histogram's
        // sum (recorded just after the send, so wait for the count to catch up).
        let before_sum = server_sum;
        let t_wait = Instant::now();
        let d_server = loop {
            let (sum, count) = server_latency(&srv);
            if count >= f64::from(k + 1) || t_wait.elapsed() > Duration::from_secs(1) {
                server_sum = sum;
                break sum - before_sum;
            }
            std::thread::yield_now();
        };
        for (a, b) in p_grpc.mean.iter().zip(&p_gp.mean) {
            max_diff = max_diff.max((a - b).abs());
        }
        for (a, b) in p_session.mean.iter().zip(&p_gp.mean) {
            max_diff = max_diff.max((a - b).abs());
        }
        if k >= WARMUP {
            reused_lines += usize::from(reused && session.last_conditioning_reused() == Some(true));
            t_fresh.push(ms(d_fresh));
            t_gp.push(ms(d_gp));
            t_session.push(ms(d_session));
            t_grpc.push(ms(d_grpc));
            t_server.push(1e3 * d_server);
        }
    }
    let n = t_gp.len();
    let (f50, f99) = (quantile(&mut t_fresh, 0.5), quantile(&mut t_fresh, 0.99));
    let (gp50, gp99) = (quantile(&mut t_gp, 0.5), quantile(&mut t_gp, 0.99));
    let (s50, s99) = (
        quantile(&mut t_session, 0.5),
        quantile(&mut t_session, 0.99),
    );
    let (g50, g99) = (quantile(&mut t_grpc, 0.5), quantile(&mut t_grpc, 0.99));
    println!(
        "R2 size: {PPL} px/line, 5-line active set (n = {} points), FITC m = n/3, {n} lines measured",
        5 * PPL
    );
    println!("                         p50 ms    p99 ms");
    println!("gp fresh               {f50:8.3}  {f99:8.3}   (condition afresh + predict)");
    println!(
        "gp reused              {gp50:8.3}  {gp99:8.3}   (slid factorisation + predict; {reused_lines}/{n} lines reused in both)"
    );
    println!(
        "session accept_line    {s50:8.3}  {s99:8.3}   overhead p50 {:+.1} %",
        100.0 * (s50 / gp50 - 1.0)
    );
    println!(
        "gRPC loopback round    {g50:8.3}  {g99:8.3}   overhead p50 {:+.1} %",
        100.0 * (g50 / gp50 - 1.0)
    );
    println!("max |prediction difference| between the four paths: {max_diff:.2e} V");
    let (v50, v99) = (quantile(&mut t_server, 0.5), quantile(&mut t_server, 0.99));
    println!(
        "server received->sent  {v50:8.3}  {v99:8.3}   overhead p50 {:+.1} %   (the server's own histogram, per line)",
        100.0 * (v50 / gp50 - 1.0)
    );
    rt.block_on(srv.shutdown());
}
