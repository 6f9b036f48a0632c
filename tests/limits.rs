//! The operator's limits hold on the real binary: a session at the largest grid a config
//! accepts, driven through every view (GSF, PNG, JSON, metrics), the largest `Predict`, its
//! pixel path and a fit, keeps the server's peak RSS (VmHWM of the `sqdm-learner` process)
//! within the per-session memory budget above its RSS before the session; one step beyond each
//! limit is RESOURCE_EXHAUSTED (gRPC) or 413 (HTTP), the message naming the limit's flag.

use std::net::SocketAddr;
use std::time::Duration;

mod common;

use sqdm_learner::proto::learner_client::LearnerClient;
use sqdm_learner::proto::{self, scan_request, scan_response};
use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt};
use tonic::Code;
use tonic::transport::Channel;

const WAIT: Duration = Duration::from_secs(120);
const BUDGET_MIB: u64 = 48;
const MAX_POINTS: usize = 100_000;

/// The real binary with `args`, once it logs that it serves: the child, its gRPC and HTTP
/// addresses (ports of its choosing).
async fn start(args: &[&str]) -> (tokio::process::Child, SocketAddr, SocketAddr) {
    let mut child = tokio::process::Command::new(env!("CARGO_BIN_EXE_sqdm-learner"))
        .args(["serve", "--grpc-addr", "127.0.0.1:0"])
        .args(["--http-addr", "127.0.0.1:0", "--log-format", "json"])
        .args(["--fit-threads", "1"])
        .args(args)
        .stdout(std::process::Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .expect("the binary starts");
    let mut lines = tokio::io::BufReader::new(child.stdout.take().unwrap()).lines();
    let (grpc, http) = loop {
        let l = tokio::time::timeout(WAIT, lines.next_line())
            .await
            .expect("a log line in time")
            .unwrap()
            .expect("the binary logs that it serves");
        let v: serde_json::Value = serde_json::from_str(&l).expect("JSON logs");
        if v["fields"]["message"] == "sqdm-learner serving" {
            let addr = |k: &str| v["fields"][k].as_str().unwrap().parse().unwrap();
            break (addr("grpc_addr"), addr("http_addr"));
        }
    };
    tokio::spawn(async move { while let Ok(Some(_)) = lines.next_line().await {} });
    (child, grpc, http)
}

/// `VmRSS` and `VmHWM` of `pid`, bytes.
fn memory(pid: u32) -> (u64, u64) {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kib = |key: &str| {
        s.lines()
            .find(|l| l.starts_with(key))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse::<u64>().ok())
            .unwrap_or_else(|| panic!("{key} in /proc/{pid}/status"))
    };
    (kib("VmRSS:") << 10, kib("VmHWM:") << 10)
}

/// Resets the process's peak RSS to its current RSS (Linux: writing 5 to clear_refs).
fn reset_peak(pid: u32) {
    std::fs::write(format!("/proc/{pid}/clear_refs"), "5").unwrap();
}

async fn client(addr: SocketAddr) -> LearnerClient<Channel> {
    LearnerClient::connect(format!("http://{addr}"))
        .await
        .unwrap()
        .max_decoding_message_size(64 << 20)
}

fn session(method: proto::Method, ppl: u32, lines: u32) -> proto::SessionConfig {
    proto::SessionConfig {
        grid: common::grid(ppl, lines),
        method: method as i32,
        max_evaluations: 2,
        ..Default::default()
    }
}

fn fitc(ppl: u32, lines: u32) -> proto::SessionConfig {
    session(proto::Method::Fitc, ppl, lines)
}

async fn create(
    c: &mut LearnerClient<Channel>,
    cfg: proto::SessionConfig,
) -> Result<proto::CreateSessionResponse, tonic::Status> {
    c.create_session(proto::CreateSessionRequest {
        config: Some(cfg),
        ..Default::default()
    })
    .await
    .map(|r| r.into_inner())
}

async fn close(c: &mut LearnerClient<Channel>, s: &proto::CreateSessionResponse) {
    c.close_session(proto::CloseSessionRequest {
        session_id: s.session_id.clone(),
        token: s.token.clone(),
    })
    .await
    .unwrap();
}

/// The largest `n` in `[lo, hi)` for which `accepts(n)`, given `accepts(lo)` (a bisection:
/// acceptance is monotone in the grid's size).
async fn largest<F, Fut>(mut lo: u32, mut hi: u32, mut accepts: F) -> u32
where
    F: FnMut(u32) -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    assert!(accepts(lo).await);
    while hi - lo > 1 {
        let mid = lo + (hi - lo) / 2;
        if accepts(mid).await {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}

/// A plain HTTP/1.1 GET: `(status, body)`.
async fn http_get(addr: SocketAddr, path: &str) -> (u16, Vec<u8>) {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(format!("GET {path} HTTP/1.1\r\nHost: t\r\nConnection: close\r\n\r\n").as_bytes())
        .await
        .unwrap();
    let mut buf = Vec::new();
    tokio::time::timeout(WAIT, s.read_to_end(&mut buf))
        .await
        .expect("HTTP answer in time")
        .unwrap();
    let split = buf.windows(4).position(|w| w == b"\r\n\r\n").unwrap();
    let head = String::from_utf8_lossy(&buf[..split]).to_string();
    let status = head.split_whitespace().nth(1).unwrap().parse().unwrap();
    (status, buf[split + 4..].to_vec())
}

fn line(k: u32, ppl: u32) -> Vec<f64> {
    (0..ppl)
        .map(|i| -0.6 + 0.05 * (f64::from(i) / 40.0 + f64::from(k) / 3.0).sin())
        .collect()
}

/// The next response that is not a refined prediction.
async fn answer(rx: &mut tonic::Streaming<proto::ScanResponse>) -> scan_response::Kind {
    loop {
        let m = tokio::time::timeout(WAIT, rx.message())
            .await
            .expect("an answer in time")
            .unwrap()
            .expect("the stream goes on");
        match m.kind.unwrap() {
            scan_response::Kind::Prediction(p)
                if p.kind == proto::PredictionKind::Refined as i32 => {}
            k => return k,
        }
    }
}

/// Each method with a pixel path (the most a session holds: line model, pixel window, views).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_view_at_the_largest_accepted_grid_stays_within_the_memory_budget() {
    for method in [
        proto::Method::Fitc,
        proto::Method::Ssgpr,
        proto::Method::SodSlidingWindow,
    ] {
        largest_grid_within_budget(method).await;
    }
}

async fn largest_grid_within_budget(method: proto::Method) {
    let fitc = |ppl, lines| session(method, ppl, lines);
    let budget = BUDGET_MIB.to_string();
    let points = MAX_POINTS.to_string();
    let (server, grpc, http) = start(&[
        "--session-memory-mib",
        &budget,
        "--max-points",
        &points,
        "--max-message-bytes",
        "8388608",
    ])
    .await;
    let pid = server.id().unwrap();
    let mut c = client(grpc).await;

    // The grid that took 3.8 GiB before the limits is refused at once, naming the flag.
    let e = create(&mut c, fitc(16384, 16384)).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("--max-pixels-per-line"), "{e:?}");

    // The largest square grid the budget accepts.
    let side = {
        let c = c.clone();
        largest(16, 4096, move |n| {
            let mut c = c.clone();
            async move {
                match create(&mut c, fitc(n, n)).await {
                    Ok(s) => {
                        close(&mut c, &s).await;
                        true
                    }
                    Err(e) => {
                        assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
                        assert!(
                            e.message().contains("--session-memory-mib")
                                || e.message().contains("--max-grid-pixels"),
                            "{e:?}"
                        );
                        false
                    }
                }
            }
        })
        .await
    };
    assert!(side >= 32, "a {side} x {side} grid is the largest accepted");

    let (rss0, _) = memory(pid);
    reset_peak(pid);
    let s = create(&mut c, fitc(side, side)).await.unwrap();
    let (tx, mut rx, _) = common::open_scan(&mut c, &s.session_id, &s.token, WAIT)
        .await
        .unwrap();
    // A full active set (5 lines) and more, each with a fit; the next line by pixel chunks.
    let lines = 7;
    for k in 0..lines {
        tx.send(proto::ScanRequest {
            kind: Some(scan_request::Kind::Line(proto::ScanLine {
                line_index: k,
                values: line(k, side),
                budget_seconds: 0.5,
                ..Default::default()
            })),
        })
        .await
        .unwrap();
        let a = answer(&mut rx).await;
        assert!(matches!(a, scan_response::Kind::Prediction(_)), "{a:?}");
    }
    eprintln!("after lines: {:?}", memory(pid));
    let values = line(lines, side);
    for (i, chunk) in values.chunks(64).enumerate() {
        tx.send(proto::ScanRequest {
            kind: Some(scan_request::Kind::Pixels(proto::ScanPixels {
                line_index: lines,
                first_pixel: (i * 64) as u32,
                values: chunk.to_vec(),
                budget_seconds: 0.5,
                ..Default::default()
            })),
        })
        .await
        .unwrap();
        let a = answer(&mut rx).await;
        assert!(
            matches!(a, scan_response::Kind::PixelPrediction(_)),
            "{a:?}"
        );
    }
    // The chunk that completed the line: its provisional prediction.
    let a = answer(&mut rx).await;
    assert!(matches!(a, scan_response::Kind::Prediction(_)), "{a:?}");

    eprintln!("after chunks: {:?}", memory(pid));
    // Every view of the whole grid.
    let id = &s.session_id;
    let (status, gsf) = http_get(http, &format!("/v1/sessions/{id}/scan.gsf")).await;
    assert_eq!(status, 200);
    assert!(gsf.len() >= 4 * (side * side) as usize);
    let (status, png) = http_get(http, &format!("/v1/sessions/{id}/image.png")).await;
    assert_eq!(status, 200);
    assert!(png.starts_with(b"\x89PNG"));
    for path in [
        format!("/v1/sessions/{id}"),
        "/v1/sessions".into(),
        "/metrics".into(),
    ] {
        assert_eq!(http_get(http, &path).await.0, 200, "{path}");
    }
    eprintln!("after views: {:?}", memory(pid));
    // The largest Predict, over the whole grid.
    let pts: Vec<proto::Point> = (0..MAX_POINTS)
        .map(|k| proto::Point {
            x: (k % side as usize) as f64,
            y: (k / side as usize % side as usize) as f64,
        })
        .collect();
    let p = c
        .predict(proto::PredictRequest {
            session_id: id.clone(),
            token: s.token.clone(),
            points: pts.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(p.mean.len(), MAX_POINTS);
    assert!(p.mean.iter().chain(&p.variance).all(|v| v.is_finite()));

    let (_, peak) = memory(pid);
    let grown = peak.saturating_sub(rss0);
    eprintln!(
        "{method:?} {side} x {side} grid: RSS before the session {:.1} MiB, peak {:.1} MiB, grown {:.1} \
         MiB of a {BUDGET_MIB} MiB budget",
        rss0 as f64 / 1048576.0,
        peak as f64 / 1048576.0,
        grown as f64 / 1048576.0
    );
    assert!(
        grown <= BUDGET_MIB << 20,
        "peak RSS grew {grown} bytes, above the {BUDGET_MIB} MiB budget"
    );

    // One point more than the limit: RESOURCE_EXHAUSTED naming the flag.
    let mut more = pts;
    more.push(proto::Point { x: 0.0, y: 0.0 });
    let e = c
        .predict(proto::PredictRequest {
            session_id: id.clone(),
            token: s.token.clone(),
            points: more,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("--max-points"), "{e:?}");
    // The next grid size is refused, naming the budget.
    let e = create(&mut c, fitc(side + 1, side + 1)).await.unwrap_err();
    eprintln!("{} x {}: {}", side + 1, side + 1, e.message());
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("--session-memory-mib"), "{e:?}");
    drop(tx);
    drop(server);
}

#[tokio::test]
async fn views_beyond_their_limits_are_413_naming_the_limit() {
    let (server, grpc, http) = start(&["--max-grid-pixels", "20000"]).await;
    let mut c = client(grpc).await;
    // Too many pixels for the grid limit.
    let e = create(&mut c, fitc(200, 101)).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("--max-grid-pixels"), "{e:?}");
    // Accepted, but too tall for the PNG view: 413, the GSF view serves it.
    let s = create(&mut c, fitc(2, 5000)).await.unwrap();
    let id = &s.session_id;
    let (status, body) = http_get(http, &format!("/v1/sessions/{id}/image.png")).await;
    assert_eq!(status, 413);
    let body = String::from_utf8_lossy(&body);
    assert!(body.contains("4096 pixels a side"), "{body}");
    let (status, gsf) = http_get(http, &format!("/v1/sessions/{id}/scan.gsf")).await;
    assert_eq!(status, 200);
    let field = sqdm_learner::gsf::GsfField::from_bytes(&gsf).unwrap();
    assert_eq!((field.width, field.height), (2, 5000));
    assert!(field.data.iter().all(|v| v.is_nan()), "nothing scanned yet");
    drop(server);
}

/// A field of the wrong wire type where `PredictRequest.session_id` (a string) is expected.
#[derive(Clone, PartialEq, prost::Message)]
struct NotARequest {
    #[prost(uint64, tag = "1")]
    session_id: u64,
}

#[tokio::test]
async fn bytes_that_are_not_a_valid_request_are_invalid_argument() {
    let (server, grpc, _) = start(&[]).await;
    let channel = Channel::from_shared(format!("http://{grpc}"))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut g = tonic::client::Grpc::new(channel);
    g.ready().await.unwrap();
    let e = g
        .unary(
            tonic::Request::new(NotARequest { session_id: 7 }),
            "/sqdm.learner.v1.Learner/Predict".parse().unwrap(),
            tonic_prost::ProstCodec::<NotARequest, proto::PredictResponse>::default(),
        )
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(e.message().contains("PredictRequest"), "{e:?}");
    drop(server);
}
