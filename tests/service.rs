//! The server end to end: a tonic client against `server::start` on 127.0.0.1 port 0.

use std::time::Duration;

mod common;

use sqdm_learner::proto::learner_client::LearnerClient;
use sqdm_learner::proto::{self, scan_request, scan_response};
use sqdm_learner::server::{self, RunningServer, ServeConfig};
use sqdm_learner::service::Limits;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::{Code, Streaming};

const PPL: u32 = 32;
const LINES: u32 = 24;
/// No single response may take longer than this (a debug build on a shared 2-core machine).
const WAIT: Duration = Duration::from_secs(20);

/// A smooth test surface: a background slope and sums of Gaussian bumps, volts.
#[derive(Clone, Copy)]
struct Surface {
    bumps: [(f64, f64, f64, f64); 3],
    slope: f64,
}

impl Surface {
    fn a() -> Self {
        Self {
            bumps: [
                (8.0, 6.0, 0.30, 5.0),
                (22.0, 14.0, -0.25, 6.0),
                (14.0, 20.0, 0.20, 4.5),
            ],
            slope: 0.004,
        }
    }
    fn b() -> Self {
        Self {
            bumps: [
                (25.0, 4.0, -0.20, 4.0),
                (6.0, 16.0, 0.35, 5.5),
                (18.0, 10.0, 0.15, 6.0),
            ],
            slope: -0.003,
        }
    }
    fn at(&self, x: f64, y: f64) -> f64 {
        -1.0 + self.slope * y
            + self
                .bumps
                .iter()
                .map(|&(cx, cy, a, w)| {
                    a * (-((x - cx).powi(2) + (y - cy).powi(2)) / (2.0 * w * w)).exp()
                })
                .sum::<f64>()
    }
    fn line(&self, k: u32) -> Vec<f64> {
        (0..PPL)
            .map(|i| self.at(f64::from(i), f64::from(k)))
            .collect()
    }
}

fn rms(a: &[f64], b: &[f64]) -> f64 {
    (a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / a.len() as f64).sqrt()
}

/// The root mean square of the first and of the second of the pairs.
fn pooled(pairs: &[(f64, f64)]) -> (f64, f64) {
    let n = pairs.len().max(1) as f64;
    let (a, b) = pairs
        .iter()
        .fold((0.0, 0.0), |(a, b), (x, y)| (a + x * x, b + y * y));
    ((a / n).sqrt(), (b / n).sqrt())
}

/// The rest-of-line error of the best constant predictor a client could use without a model:
/// the last measured pixel, or the mean of the pixels measured so far (whichever is closer).
fn constant_rms(measured: &[f64], rest: &[f64]) -> f64 {
    let last = measured[measured.len() - 1];
    let mean = measured.iter().sum::<f64>() / measured.len() as f64;
    let err = |c: f64| rms(&vec![c; rest.len()], rest);
    err(last).min(err(mean))
}

fn grid_config(ppl: u32, lines: u32) -> proto::SessionConfig {
    proto::SessionConfig {
        grid: common::grid(ppl, lines),
        dip: proto::Dip::VMinus as i32,
        max_evaluations: 20,
        label: "test scan".into(),
        ..Default::default()
    }
}

async fn start(limits: Limits) -> RunningServer {
    server::start(ServeConfig {
        limits,
        fit_threads: 2,
        drain: Duration::from_secs(2),
        unready_grace: Duration::from_millis(300),
        ..ServeConfig::loopback()
    })
    .await
    .expect("server starts")
}

async fn channel(srv: &RunningServer) -> Channel {
    Channel::from_shared(format!("http://{}", srv.grpc_addr))
        .unwrap()
        .connect()
        .await
        .expect("connects")
}

async fn create(
    client: &mut LearnerClient<Channel>,
    cfg: proto::SessionConfig,
) -> (String, String) {
    let r = client
        .create_session(proto::CreateSessionRequest {
            config: Some(cfg),
            ..Default::default()
        })
        .await
        .expect("session created")
        .into_inner();
    (r.session_id, r.token)
}

/// An open Scan stream.
struct Scan {
    tx: mpsc::Sender<proto::ScanRequest>,
    rx: Streaming<proto::ScanResponse>,
}

impl Scan {
    async fn open(
        client: &mut LearnerClient<Channel>,
        id: &str,
        token: &str,
    ) -> Result<(Self, proto::ScanOpened), tonic::Status> {
        let (tx, rx, opened) = common::open_scan(client, id, token, WAIT).await?;
        Ok((Self { tx, rx }, opened))
    }

    async fn send(&self, line_index: u32, values: Vec<f64>) {
        self.send_line(proto::ScanLine {
            line_index,
            values,
            valid: Vec::new(),
            budget_seconds: 5.0,
            feedforward: Vec::new(),
            pixel_dwell_s: 0.0,
        })
        .await
    }

    async fn send_line(&self, line: proto::ScanLine) {
        self.tx
            .send(proto::ScanRequest {
                kind: Some(scan_request::Kind::Line(line)),
            })
            .await
            .unwrap();
    }

    async fn next(&mut self) -> Result<Option<scan_response::Kind>, tonic::Status> {
        let m = tokio::time::timeout(WAIT, self.rx.message())
            .await
            .expect("a response in time")?;
        Ok(m.map(|r| r.kind.expect("response has a kind")))
    }

    async fn prediction(&mut self) -> proto::LinePrediction {
        match self.next().await {
            Ok(Some(scan_response::Kind::Prediction(p))) => p,
            other => panic!("expected a prediction, got {other:?}"),
        }
    }

    /// The provisional prediction triggered by `source`, skipping refined ones of earlier lines.
    async fn provisional(&mut self, source: u32) -> proto::LinePrediction {
        loop {
            let p = self.prediction().await;
            if p.kind == proto::PredictionKind::Refined as i32 && p.source_line < source {
                continue;
            }
            assert_eq!(p.kind, proto::PredictionKind::Provisional as i32);
            assert_eq!((p.source_line, p.target_line), (source, source + 1));
            return p;
        }
    }

    /// The next error reply, skipping refined predictions of earlier lines.
    async fn error(&mut self) -> proto::ScanError {
        loop {
            match self.next().await {
                Ok(Some(scan_response::Kind::Error(e))) => return e,
                Ok(Some(scan_response::Kind::Prediction(p)))
                    if p.kind == proto::PredictionKind::Refined as i32 => {}
                other => panic!("expected an error reply, got {other:?}"),
            }
        }
    }
}

/// Sends every line of `surface`, waiting for the provisional and the refined prediction of
/// each; returns `(provisional, refined)` per source line 0..LINES-1.
async fn scan_surface(
    scan: &mut Scan,
    surface: Surface,
) -> Vec<(proto::LinePrediction, proto::LinePrediction)> {
    let mut out: Vec<(proto::LinePrediction, proto::LinePrediction)> = Vec::new();
    for k in 0..LINES {
        scan.send(k, surface.line(k)).await;
        if k + 1 == LINES {
            // Nothing is predicted beyond the grid: the last line gets an acknowledgement.
            match scan.next().await {
                Ok(Some(scan_response::Kind::LastLine(a))) => {
                    assert_eq!((a.line_index, a.lines_received), (k, LINES));
                    let (_, last_refined) = out.last().expect("earlier lines");
                    assert!(a.model_version > last_refined.model_version);
                }
                other => panic!("expected the last line's acknowledgement, got {other:?}"),
            }
            break;
        }
        let prov = scan.prediction().await;
        assert_eq!(prov.kind, proto::PredictionKind::Provisional as i32);
        assert_eq!((prov.source_line, prov.target_line), (k, k + 1));
        let refined = scan.prediction().await;
        assert_eq!(
            refined.kind,
            proto::PredictionKind::Refined as i32,
            "line {k}"
        );
        assert_eq!((refined.source_line, refined.target_line), (k, k + 1));
        for p in [&prov, &refined] {
            assert_eq!(p.mean.len(), PPL as usize);
            assert!(p.mean.iter().chain(&p.variance).all(|v| v.is_finite()));
            assert!(p.variance.iter().all(|&v| v >= 0.0));
        }
        out.push((prov, refined));
    }
    out
}

#[tokio::test]
async fn a_whole_scan_predicts_the_next_line_close_to_the_truth() {
    let srv = start(Limits::default()).await;
    let mut client = LearnerClient::new(channel(&srv).await);
    let (id, token) = create(&mut client, grid_config(PPL, LINES)).await;
    let (mut scan, opened) = Scan::open(&mut client, &id, &token).await.unwrap();
    assert_eq!((opened.lines_received, opened.last_line_index), (0, -1));
    let s = Surface::a();
    let preds = scan_surface(&mut scan, s).await;

    // After the active set has filled (5 lines), the refined prediction of line k+1 must be far
    // closer to the truth than simply repeating line k.
    let (mut err, mut change) = (0.0, 0.0);
    for (k, (_, refined)) in preds.iter().enumerate().skip(5) {
        let truth = s.line(k as u32 + 1);
        err += rms(&refined.mean, &truth).powi(2);
        change += rms(&s.line(k as u32), &truth).powi(2);
    }
    let n = (preds.len() - 5) as f64;
    let (err, change) = ((err / n).sqrt(), (change / n).sqrt());
    eprintln!("refined RMS error {err:.3e} V, line-to-line change {change:.3e} V");
    assert!(
        err < 0.2 * change,
        "RMS error {err:.2e} V vs line-to-line change {change:.2e} V"
    );

    // The refined prediction comes from a newer model whose hyperparameters moved.
    let mut moved = 0;
    for (prov, refined) in &preds {
        assert!(refined.model_version > prov.model_version);
        let hp = |p: &proto::LinePrediction| p.fit.as_ref().unwrap().hyperparameters.clone();
        if hp(prov) != hp(refined) && rms(&prov.mean, &refined.mean) > 0.0 {
            moved += 1;
        }
    }
    assert!(
        moved >= preds.len() / 2,
        "refined differed from provisional on {moved} lines"
    );

    // The session and the Predict RPC agree with the stream (the last line was acknowledged, so
    // the session holds it).
    let info = common::get_session(&mut client, id.clone(), token.clone())
        .await
        .unwrap();
    assert_eq!(info.lines_received, LINES);
    assert_eq!(info.state, proto::SessionState::Complete as i32);
    // Each refit's factorisation served the next line's provisional prediction: after the
    // window filled (line 4), every line was conditioned on by reusing it.
    let (_, _, text) = http_get(srv.http_addr, "/metrics").await.unwrap();
    let text = String::from_utf8(text).unwrap();
    let reused = metric(&text, "sqdm_conditionings_total{path=\"reused\"} ");
    let fresh = metric(&text, "sqdm_conditionings_total{path=\"fresh\"} ");
    assert_eq!((fresh, reused), (5.0, f64::from(LINES - 5)), "{text}");
    assert_eq!(info.last_line_index, LINES as i32 - 1);
    assert!(!info.inducing_inputs.is_empty());
    let pts: Vec<proto::Point> = (0..PPL)
        .map(|i| proto::Point {
            x: f64::from(i),
            y: f64::from(LINES - 2),
        })
        .collect();
    let p = client
        .predict(proto::PredictRequest {
            session_id: id.clone(),
            token: token.clone(),
            points: pts,
        })
        .await
        .unwrap()
        .into_inner();
    // Line LINES-2 is in the training data: the model reproduces it.
    assert!(rms(&p.mean, &s.line(LINES - 2)) < 0.1 * change);
    assert!(p.model_version >= info.model_version);
    srv.shutdown().await;
}

fn bad_config_message(f: impl FnOnce(&mut proto::SessionConfig)) -> proto::SessionConfig {
    let mut c = grid_config(8, 6);
    f(&mut c);
    c
}

#[tokio::test]
async fn bad_inputs_get_the_right_status_naming_the_field_and_the_session_survives() {
    let srv = start(Limits {
        max_sessions: 2,
        max_points: 10,
        ..Limits::default()
    })
    .await;
    let mut client = LearnerClient::new(channel(&srv).await);

    // Config errors.
    for (cfg, field) in [
        (
            bad_config_message(|c| c.grid.as_mut().unwrap().pitch_x = -1.0),
            "config.grid.pitch_x must be > 0 and finite, got -1",
        ),
        (
            bad_config_message(|c| c.grid.as_mut().unwrap().lines = 1),
            "config.grid.lines",
        ),
        (
            bad_config_message(|c| c.inducing_ratio = 2.0),
            "config.inducing_ratio",
        ),
        (
            bad_config_message(|c| c.grid = None),
            "config.grid is required",
        ),
    ] {
        let e = client
            .create_session(proto::CreateSessionRequest {
                config: Some(cfg),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument);
        assert!(e.message().starts_with(field), "{}", e.message());
    }

    let (id, token) = create(&mut client, grid_config(8, 6)).await;
    let surface = |k: u32| {
        (0..8)
            .map(|i| (f64::from(i) * 0.3 + f64::from(k) * 0.2).sin())
            .collect::<Vec<_>>()
    };

    // Stream-level errors end the stream with a status.
    let e = Scan::open(&mut client, &id, "wrong").await.err().unwrap();
    assert_eq!(e.code(), Code::PermissionDenied);
    assert!(e.message().contains("token"), "{}", e.message());
    let e = Scan::open(&mut client, "00ff", &token).await.err().unwrap();
    assert_eq!(e.code(), Code::NotFound);
    assert!(e.message().contains("session_id"), "{}", e.message());
    {
        let (tx, rx) = mpsc::channel(4);
        tx.send(proto::ScanRequest {
            kind: Some(scan_request::Kind::Line(proto::ScanLine::default())),
        })
        .await
        .unwrap();
        let mut rx = client
            .scan(ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        let e = rx.message().await.unwrap_err();
        assert_eq!(e.code(), Code::FailedPrecondition);
        assert!(e.message().contains("`open`"), "{}", e.message());
    }

    let (mut scan, _) = Scan::open(&mut client, &id, &token).await.unwrap();
    let bad = |index: u32, values: Vec<f64>, valid: Vec<bool>| proto::ScanLine {
        line_index: index,
        values,
        valid,
        budget_seconds: 5.0,
        feedforward: Vec::new(),
        pixel_dwell_s: 0.0,
    };
    let mut with_nan = surface(0);
    with_nan[5] = f64::NAN;
    let mut with_inf = surface(0);
    with_inf[2] = f64::NEG_INFINITY;
    // Finite, but far outside any bias voltage (and where the GP's squares overflow).
    let mut with_huge = surface(0);
    with_huge[3] = 1e154;
    for (line, msg) in [
        (
            bad(0, vec![0.0; 7], vec![]),
            "line.values has 7 entries, expected 8",
        ),
        (bad(0, with_nan, vec![]), "line.values[5] is NaN"),
        (bad(0, with_inf, vec![]), "line.values[2] is -inf"),
        (
            bad(0, with_huge, vec![]),
            "line.values[3] is 1e154 V, outside the physical range [-100, 100] V",
        ),
        (
            bad(0, vec![1e300; 8], vec![]),
            "line.values[0] is 1e300 V, outside the physical range",
        ),
        (
            bad(0, surface(0), vec![true; 3]),
            "line.valid has 3 entries",
        ),
        (
            bad(6, surface(6), vec![]),
            "line.line_index must be < config.grid.lines (6), got 6",
        ),
    ] {
        let idx = line.line_index;
        scan.send_line(line).await;
        let e = scan.error().await;
        assert_eq!(e.code, Code::InvalidArgument as u32);
        assert_eq!(e.line_index, idx);
        assert!(e.message.starts_with(msg), "{}", e.message);
    }
    // A line whose pixels are all invalid is stored but gives no model yet: FAILED_PRECONDITION.
    scan.send_line(bad(0, surface(0), vec![false; 8])).await;
    let e = scan.error().await;
    assert_eq!(e.code, Code::FailedPrecondition as u32);
    assert!(e.message.contains("no valid pixel"), "{}", e.message);
    // Nothing of the bad lines was kept; a good line now works on the same stream.
    scan.send(0, surface(0)).await;
    scan.provisional(0).await;
    let info = common::get_session(&mut client, id.clone(), token.clone())
        .await
        .unwrap();
    assert_eq!(info.lines_received, 1);

    // A second `open` ends the stream; the session survives and a new stream resumes.
    scan.tx
        .send(common::open_request(id.clone(), token.clone()))
        .await
        .unwrap();
    loop {
        match scan.next().await {
            // The refined prediction of line 0 may come first.
            Ok(Some(scan_response::Kind::Prediction(_))) => continue,
            Err(e) => {
                assert_eq!(e.code(), Code::FailedPrecondition);
                assert!(e.message().contains("once"), "{}", e.message());
                break;
            }
            other => panic!("expected FAILED_PRECONDITION, got {other:?}"),
        }
    }
    let (mut scan, opened) = Scan::open(&mut client, &id, &token).await.unwrap();
    assert_eq!((opened.lines_received, opened.last_line_index), (1, 0));
    scan.send(1, surface(1)).await;
    scan.provisional(1).await;

    // Unary errors.
    let e = client
        .predict(proto::PredictRequest {
            session_id: id.clone(),
            token: token.clone(),
            points: vec![proto::Point::default(); 11],
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted);
    assert!(
        e.message()
            .starts_with("points has 11 entries, above the server's limit of 10")
            && e.message().contains("--max-points"),
        "{}",
        e.message()
    );
    let e = common::get_session(&mut client, id.clone(), "nope")
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::PermissionDenied);
    create(&mut client, grid_config(8, 6)).await;
    let e = client
        .create_session(proto::CreateSessionRequest {
            config: Some(grid_config(8, 6)),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted);

    // Closing ends the session for good: the open stream's next line is NOT_FOUND.
    client
        .close_session(proto::CloseSessionRequest {
            session_id: id.clone(),
            token: token.clone(),
        })
        .await
        .unwrap();
    let e = common::get_session(&mut client, id.clone(), token.clone())
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    scan.send(2, surface(2)).await;
    loop {
        match scan.next().await {
            Ok(Some(scan_response::Kind::Prediction(_))) => continue,
            Err(e) => {
                assert_eq!(e.code(), Code::NotFound);
                break;
            }
            other => panic!("expected NOT_FOUND, got {other:?}"),
        }
    }
    srv.shutdown().await;
}

#[tokio::test]
async fn a_message_over_the_size_limit_is_refused() {
    let srv = start(Limits {
        max_message_bytes: 1024,
        ..Limits::default()
    })
    .await;
    let mut client = LearnerClient::new(channel(&srv).await);
    let (id, token) = create(&mut client, grid_config(PPL, LINES)).await;
    let e = client
        .predict(proto::PredictRequest {
            session_id: id,
            token,
            points: vec![proto::Point { x: 1.0, y: 1.0 }; 200],
        })
        .await
        .unwrap_err();
    // tonic's decoder refuses an oversized message with OUT_OF_RANGE before our handler runs.
    assert_eq!(e.code(), Code::OutOfRange, "{}", e.message());
    srv.shutdown().await;
}

/// A plain HTTP/1.1 GET on loopback: `(status, headers, body)`.
async fn http_get(
    addr: std::net::SocketAddr,
    path: &str,
) -> std::io::Result<(u16, String, Vec<u8>)> {
    let mut s = tokio::net::TcpStream::connect(addr).await?;
    s.write_all(
        format!("GET {path} HTTP/1.1\r\nHost: test\r\nConnection: close\r\n\r\n").as_bytes(),
    )
    .await?;
    let mut buf = Vec::new();
    tokio::time::timeout(WAIT, s.read_to_end(&mut buf))
        .await
        .expect("HTTP answer in time")?;
    let split = buf
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("HTTP header end");
    let head = String::from_utf8_lossy(&buf[..split]).to_string();
    let status: u16 = head.split_whitespace().nth(1).unwrap().parse().unwrap();
    let mut body = buf[split + 4..].to_vec();
    if head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked")
    {
        let mut out = Vec::new();
        let mut rest = &body[..];
        loop {
            let nl = rest.windows(2).position(|w| w == b"\r\n").unwrap();
            let n = usize::from_str_radix(std::str::from_utf8(&rest[..nl]).unwrap().trim(), 16)
                .unwrap();
            if n == 0 {
                break;
            }
            out.extend_from_slice(&rest[nl + 2..nl + 2 + n]);
            rest = &rest[nl + 2 + n + 2..];
        }
        body = out;
    }
    Ok((status, head, body))
}

fn metric(text: &str, line_start: &str) -> f64 {
    text.lines()
        .find_map(|l| {
            l.strip_prefix(line_start)
                .and_then(|v| v.trim().parse().ok())
        })
        .unwrap_or_else(|| panic!("no metric {line_start} in\n{text}"))
}

#[tokio::test]
async fn concurrent_sessions_do_not_interfere() {
    // Each surface scanned alone on its own server...
    let mut solo = Vec::new();
    for s in [Surface::a(), Surface::b()] {
        let srv = start(Limits::default()).await;
        let mut client = LearnerClient::new(channel(&srv).await);
        let (id, token) = create(&mut client, grid_config(PPL, LINES)).await;
        let (mut scan, _) = Scan::open(&mut client, &id, &token).await.unwrap();
        solo.push(scan_surface(&mut scan, s).await);
        srv.shutdown().await;
    }
    // ... and both interleaved on one server, line by line, fits running side by side.
    let srv = start(Limits::default()).await;
    let mut client = LearnerClient::new(channel(&srv).await);
    let mut scans = Vec::new();
    for _ in 0..2 {
        let (id, token) = create(&mut client, grid_config(PPL, LINES)).await;
        scans.push(Scan::open(&mut client, &id, &token).await.unwrap().0);
    }
    let surfaces = [Surface::a(), Surface::b()];
    for k in 0..LINES - 1 {
        for (scan, s) in scans.iter().zip(&surfaces) {
            scan.send(k, s.line(k)).await;
        }
        for (j, scan) in scans.iter_mut().enumerate() {
            let prov = scan.provisional(k).await;
            let refined = scan.prediction().await;
            assert_eq!(refined.source_line, k);
            let (sp, sr) = &solo[j][k as usize];
            // Same data, same warm starts: the same predictions as alone (to rounding).
            assert!(rms(&prov.mean, &sp.mean) < 1e-9, "session {j} line {k}");
            assert!(rms(&refined.mean, &sr.mean) < 1e-9, "session {j} line {k}");
            assert_eq!(prov.model_version, sp.model_version);
        }
    }
    // The two surfaces differ, so equality above is not vacuous.
    assert!(rms(&solo[0][10].1.mean, &solo[1][10].1.mean) > 1e-2);
    srv.shutdown().await;
}

#[tokio::test]
async fn health_reflection_metrics_and_views_reflect_what_happened() {
    use tonic_health::pb::health_client::HealthClient;
    use tonic_health::pb::{HealthCheckRequest, health_check_response::ServingStatus};
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;

    let srv = start(Limits::default()).await;
    let ch = channel(&srv).await;
    let mut health = HealthClient::new(ch.clone());
    for service in ["", "sqdm.learner.v1.Learner"] {
        let r = health
            .check(HealthCheckRequest {
                service: service.into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(r.status, ServingStatus::Serving as i32, "{service:?}");
    }

    let mut refl = ServerReflectionClient::new(ch.clone());
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut resp = refl
        .server_reflection_info(tokio_stream::iter([req]))
        .await
        .unwrap()
        .into_inner();
    let Some(MessageResponse::ListServicesResponse(list)) =
        resp.message().await.unwrap().unwrap().message_response
    else {
        panic!("expected a service list");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(
        names.contains(&"sqdm.learner.v1.Learner".to_string()),
        "{names:?}"
    );
    assert!(
        names.contains(&"grpc.health.v1.Health".to_string()),
        "{names:?}"
    );

    let (status, _, body) = http_get(srv.http_addr, "/healthz").await.unwrap();
    assert_eq!((status, body.as_slice()), (200, &b"ok\n"[..]));
    let (status, _, _) = http_get(srv.http_addr, "/readyz").await.unwrap();
    assert_eq!(status, 200);
    let (_, _, before) = http_get(srv.http_addr, "/metrics").await.unwrap();
    let before = String::from_utf8(before).unwrap();
    assert_eq!(metric(&before, "sqdm_lines_received_total "), 0.0);

    // Five lines, one of them bad.
    let mut client = LearnerClient::new(ch);
    let (id, token) = create(&mut client, grid_config(PPL, LINES)).await;
    let (mut scan, _) = Scan::open(&mut client, &id, &token).await.unwrap();
    let s = Surface::a();
    for k in 0..4 {
        scan.send(k, s.line(k)).await;
        scan.provisional(k).await;
    }
    scan.send(4, vec![0.0; 3]).await;
    assert_eq!(scan.error().await.code, Code::InvalidArgument as u32);

    let (status, head, text) = http_get(srv.http_addr, "/metrics").await.unwrap();
    let text = String::from_utf8(text).unwrap();
    assert_eq!(status, 200);
    assert!(head.contains("text/plain"), "{head}");
    assert_eq!(metric(&text, "sqdm_lines_received_total "), 4.0);
    assert_eq!(
        metric(&text, "sqdm_errors_total{kind=\"invalid_argument\"} "),
        1.0
    );
    assert_eq!(
        metric(&text, "sqdm_predictions_sent_total{kind=\"provisional\"} "),
        4.0
    );
    assert_eq!(
        metric(&text, "sqdm_provisional_latency_seconds_count "),
        4.0
    );
    assert_eq!(metric(&text, "sqdm_sessions "), 1.0);
    // The window (5 lines) never filled: every line was conditioned on afresh.
    assert_eq!(
        metric(&text, "sqdm_conditionings_total{path=\"fresh\"} "),
        4.0
    );
    assert!(!text.contains("path=\"reused\""), "{text}");
    assert!(
        text.contains("sqdm_provisional_latency_seconds_bucket{le=\"0.005\"}"),
        "{text}"
    );
    assert!(
        text.contains("sqdm_fit_duration_seconds_bucket{le=\"1\"}"),
        "{text}"
    );

    let (status, _, body) = http_get(srv.http_addr, "/v1/sessions").await.unwrap();
    assert_eq!(status, 200);
    let list: serde_json::Value = serde_json::from_slice(&body).unwrap();
    let list = list.as_array().unwrap();
    assert_eq!(list.len(), 1);
    assert_eq!(list[0]["session_id"], id.as_str());
    assert_eq!(list[0]["lines_received"], 4);
    assert_eq!(list[0]["method"], "METHOD_FITC");
    assert_eq!(list[0]["label"], "test scan");
    assert!(
        !String::from_utf8_lossy(&body).contains(&token),
        "a token leaked"
    );
    let (status, _, body) = http_get(srv.http_addr, &format!("/v1/sessions/{id}"))
        .await
        .unwrap();
    assert_eq!(status, 200);
    let one: serde_json::Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(one["last_line_index"], 3);
    assert_eq!(one["active_lines"], serde_json::json!([0, 1, 2, 3]));
    assert!(one["last_fit"]["hyperparameters"]["ell"].as_f64().unwrap() > 0.0);
    let (status, _, _) = http_get(srv.http_addr, "/v1/sessions/nope").await.unwrap();
    assert_eq!(status, 404);

    let (status, head, png_bytes) =
        http_get(srv.http_addr, &format!("/v1/sessions/{id}/image.png"))
            .await
            .unwrap();
    assert_eq!(status, 200);
    assert!(head.contains("image/png"), "{head}");
    let dec = png::Decoder::new(std::io::Cursor::new(png_bytes));
    let info = dec.read_info().unwrap().info().clone();
    let (w, h, _) = sqdm_learner::image::layout(PPL, LINES);
    assert_eq!((info.width, info.height), (w, h));

    // The scan so far as a Gwyddion Simple Field file: lines 0-3 as sent (float32), the rest NaN.
    let (status, head, gsf) = http_get(srv.http_addr, &format!("/v1/sessions/{id}/scan.gsf"))
        .await
        .unwrap();
    assert_eq!(status, 200);
    assert!(head.contains("scan.gsf"), "{head}");
    let f = sqdm_learner::gsf::GsfField::from_bytes(&gsf).unwrap();
    assert_eq!((f.width, f.height), (PPL as usize, LINES as usize));
    assert_eq!((f.z_units.as_str(), f.xy_units.as_str()), ("V", "m"));
    assert_eq!(f.title, "test scan");
    for k in 0..LINES as usize {
        let row = &f.data[k * PPL as usize..(k + 1) * PPL as usize];
        if k < 4 {
            for (a, b) in row.iter().zip(s.line(k as u32)) {
                assert_eq!(*a, b as f32 as f64, "line {k}");
            }
        } else {
            assert!(row.iter().all(|v| v.is_nan()), "line {k} was not scanned");
        }
    }
    srv.shutdown().await;
}

#[tokio::test]
async fn shutdown_withdraws_readiness_and_ends_streams_cleanly() {
    use tonic_health::pb::health_client::HealthClient;
    use tonic_health::pb::{HealthCheckRequest, health_check_response::ServingStatus};

    let srv = start(Limits::default()).await;
    let ch = channel(&srv).await;
    let mut client = LearnerClient::new(ch.clone());
    let (id, token) = create(&mut client, grid_config(PPL, LINES)).await;
    let (mut scan, _) = Scan::open(&mut client, &id, &token).await.unwrap();
    scan.send(0, Surface::a().line(0)).await;
    scan.provisional(0).await;
    let mut watch = HealthClient::new(ch)
        .watch(HealthCheckRequest {
            service: "sqdm.learner.v1.Learner".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        watch.message().await.unwrap().unwrap().status,
        ServingStatus::Serving as i32
    );

    let http = srv.http_addr;
    let stopping = tokio::spawn(srv.shutdown());
    // Readiness is withdrawn while the listeners still serve.
    let t0 = std::time::Instant::now();
    loop {
        let (status, _, _) = http_get(http, "/readyz").await.expect("still listening");
        if status == 503 {
            break;
        }
        assert_eq!(status, 200);
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "readyz never went 503"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert_eq!(
        watch.message().await.unwrap().unwrap().status,
        ServingStatus::NotServing as i32
    );
    // The scan stream ends with status OK (no error), the refined prediction possibly first.
    loop {
        match scan.next().await {
            Ok(Some(scan_response::Kind::Prediction(p))) => {
                assert_eq!(p.kind, proto::PredictionKind::Refined as i32)
            }
            Ok(None) => break,
            other => panic!("expected a clean end, got {other:?}"),
        }
    }
    drop(watch);
    tokio::time::timeout(Duration::from_secs(10), stopping)
        .await
        .expect("shutdown is bounded by the drain")
        .unwrap();
}

#[tokio::test]
async fn the_binary_serves_until_sigterm_and_exits_cleanly() {
    use tokio::io::AsyncBufReadExt;
    let mut child = tokio::process::Command::new(env!("CARGO_BIN_EXE_sqdm-learner"))
        .args([
            "serve",
            "--grpc-addr",
            "127.0.0.1:0",
            "--http-addr",
            "127.0.0.1:0",
            "--log-format",
            "json",
            "--drain-seconds",
            "2",
            "--unready-grace-seconds",
            "0",
            "--fit-threads",
            "1",
        ])
        .env("RUST_LOG", "info")
        .stdout(std::process::Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .expect("the binary starts");
    let mut lines = tokio::io::BufReader::new(child.stdout.take().unwrap()).lines();
    let http: std::net::SocketAddr = loop {
        let line = tokio::time::timeout(WAIT, lines.next_line())
            .await
            .expect("a log line in time")
            .unwrap()
            .expect("the binary logs that it serves");
        let v: serde_json::Value = serde_json::from_str(&line).expect("JSON logs");
        if v["fields"]["message"] == "sqdm-learner serving" {
            break v["fields"]["http_addr"].as_str().unwrap().parse().unwrap();
        }
    };
    let (status, _, _) = http_get(http, "/healthz").await.unwrap();
    assert_eq!(status, 200);
    let pid = child.id().unwrap().to_string();
    let killed = std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap();
    assert!(killed.success());
    let status = tokio::time::timeout(WAIT, child.wait())
        .await
        .expect("exits within the drain")
        .unwrap();
    assert!(status.success(), "{status:?}");
}

/// The affinity key a client sends on CreateSession (what the Envoy router hashes) becomes the
/// session id, so that the id alone reaches the session's replica; a taken or malformed key is
/// refused by name, and without the header the server picks the id.
#[tokio::test]
async fn create_session_adopts_the_affinity_key_as_the_session_id() {
    let srv = start(Limits::default()).await;
    let mut client = LearnerClient::new(channel(&srv).await);
    let create_with = |key: &'static str| {
        let mut req = tonic::Request::new(proto::CreateSessionRequest {
            config: Some(grid_config(PPL, LINES)),
            ..Default::default()
        });
        req.metadata_mut()
            .insert("x-sqdm-session-id", key.parse().unwrap());
        req
    };
    let key = "0123456789abcdef0123456789abcdef";
    let r = client
        .create_session(create_with(key))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.session_id, key);
    let info = common::get_session(&mut client, key, r.token.clone())
        .await
        .unwrap();
    assert_eq!(info.session_id, key);

    let e = client.create_session(create_with(key)).await.unwrap_err();
    assert_eq!(e.code(), Code::AlreadyExists, "{e:?}");
    assert!(e.message().contains("x-sqdm-session-id"), "{}", e.message());
    for bad in ["short", "has a space in it 0123", "semi;colon-0123456789"] {
        let e = client.create_session(create_with(bad)).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{bad}: {e:?}");
        assert!(
            e.message().starts_with("metadata x-sqdm-session-id"),
            "{}",
            e.message()
        );
    }
    // A UUID (the Python example's key) is accepted as is.
    let uuid = "3f2b9a4e-8c1d-4e5f-9a0b-1c2d3e4f5a6b";
    let r = client.create_session(create_with(uuid)).await.unwrap();
    assert_eq!(r.into_inner().session_id, uuid);
    // Without the header: a random 128-bit hex id.
    let (id, _) = create(&mut client, grid_config(PPL, LINES)).await;
    assert!(
        id.len() == 32 && id.chars().all(|c| c.is_ascii_hexdigit()),
        "{id}"
    );
}

// ---- Pixelwise streaming -------------------------------------------------------------------

impl Scan {
    async fn send_pixels(&self, line_index: u32, first_pixel: u32, values: Vec<f64>) {
        self.send_chunk(proto::ScanPixels {
            line_index,
            first_pixel,
            values,
            budget_seconds: 5.0,
            ..Default::default()
        })
        .await
    }

    async fn send_chunk(&self, chunk: proto::ScanPixels) {
        self.tx
            .send(proto::ScanRequest {
                kind: Some(scan_request::Kind::Pixels(chunk)),
            })
            .await
            .unwrap();
    }

    /// The next response that is not a refined prediction of a line before `source`.
    async fn next_skipping_refined(&mut self, source: u32) -> scan_response::Kind {
        loop {
            match self.next().await {
                Ok(Some(scan_response::Kind::Prediction(p)))
                    if p.kind == proto::PredictionKind::Refined as i32
                        && p.source_line < source => {}
                Ok(Some(k)) => return k,
                other => panic!("expected a response, got {other:?}"),
            }
        }
    }

    async fn pixel_prediction(&mut self, line: u32) -> proto::PixelPrediction {
        match self.next_skipping_refined(line).await {
            scan_response::Kind::PixelPrediction(p) => p,
            other => panic!("expected a pixel prediction, got {other:?}"),
        }
    }
}

fn pixelwise_config() -> proto::SessionConfig {
    proto::SessionConfig {
        max_evaluations: 5,
        active_lines: 3,
        ..grid_config(PPL, 6)
    }
}

#[tokio::test]
async fn pixel_chunks_are_answered_and_a_completed_line_goes_on_as_a_line() {
    let srv = start(Limits::default()).await;
    let mut client = LearnerClient::new(channel(&srv).await);
    let (id, token) = create(&mut client, pixelwise_config()).await;
    let (mut scan, _) = Scan::open(&mut client, &id, &token).await.unwrap();
    let s = Surface::a();
    // Before any line: stored, but no model to predict with.
    scan.send_pixels(0, 0, s.line(0)[..4].to_vec()).await;
    let e = scan.error().await;
    assert_eq!((e.code, e.line_index), (Code::FailedPrecondition as u32, 0));
    // The rest of line 0 as a `line` (mixed use): replaces the partial line, as today.
    scan.send(0, s.line(0)).await;
    scan.provisional(0).await;
    // Line 1 pixel by pixel in chunks of 1, 2, 3, ...: one pixel prediction each.
    let line = s.line(1);
    let (mut first, mut size) = (0usize, 1usize);
    let mut last_version = 0;
    let mut errors = Vec::new();
    while first < PPL as usize {
        let end = (first + size).min(PPL as usize);
        scan.send_pixels(1, first as u32, line[first..end].to_vec())
            .await;
        let p = scan.pixel_prediction(1).await;
        assert_eq!((p.line_index, p.first_pixel), (1, end as u32));
        assert_eq!(p.current_mean.len(), PPL as usize - end);
        assert_eq!(p.current_variance.len(), p.current_mean.len());
        assert!(p.has_next_line);
        assert_eq!((p.next_line, p.next_mean.len()), (2, PPL as usize));
        assert!(
            p.current_mean
                .iter()
                .chain(&p.next_mean)
                .all(|v| v.is_finite())
        );
        assert!(
            p.current_variance
                .iter()
                .chain(&p.next_variance)
                .all(|&v| v >= 0.0)
        );
        assert!(p.model_version >= last_version);
        last_version = p.model_version;
        // The rest of the line is predicted well from what was measured so far.
        if end >= 8 && end < PPL as usize {
            let e = rms(&p.current_mean, &line[end..]);
            assert!(e < 0.1, "pixel {end}");
            errors.push((e, constant_rms(&line[..end], &line[end..])));
        }
        first = end;
        size += 1;
    }
    // Far better than a constant predictor: 0.1 V alone a constant also meets on this surface.
    // Measured 0.12 of the constant's error.
    let (e, c) = pooled(&errors);
    assert!(
        e < 0.35 * c,
        "rest-of-line rms {e} vs constant {c}: {errors:?}"
    );
    // The completing chunk's pixel prediction came first; then the line's provisional
    // prediction (and later its refined one), as for a `line`.
    let prov = scan.provisional(1).await;
    assert_eq!(prov.mean.len(), PPL as usize);
    let refined = loop {
        let p = scan.prediction().await;
        if p.source_line == 1 && p.kind == proto::PredictionKind::Refined as i32 {
            break p;
        }
    };
    assert!(refined.model_version > prov.model_version);
    let info = common::get_session(&mut client, &id, &token).await.unwrap();
    assert_eq!(info.lines_received, 2);
    // A pixel chunk for line 2 after the fit: the model moved (a refactor), still answered.
    scan.send_pixels(2, 0, s.line(2)[..1].to_vec()).await;
    let p = scan.pixel_prediction(2).await;
    assert!(p.model_version >= refined.model_version);
    assert_eq!(p.points_used as usize, 2 * PPL as usize + 1);
    // Every chunk counted (line 0's too), and each pixel prediction's latency recorded.
    let (_, _, text) = http_get(srv.http_addr, "/metrics").await.unwrap();
    let text = String::from_utf8(text).unwrap();
    let answered = (1..).scan(0usize, |f, k| {
        *f += k;
        Some(*f)
    });
    let chunks_line1 = answered.take_while(|&f| f < PPL as usize).count() + 1;
    assert_eq!(
        metric(&text, "sqdm_pixel_chunks_total "),
        (chunks_line1 + 2) as f64,
        "{text}"
    );
    assert_eq!(
        metric(&text, "sqdm_pixel_latency_seconds_count "),
        (chunks_line1 + 1) as f64,
        "{text}"
    );
    srv.shutdown().await;
}

/// SSGPR and the sliding-window SoD answer chunks over the wire as FITC does; a method without
/// a pixel path answers one with INVALID_ARGUMENT naming `config.method`, and the stream goes on.
#[tokio::test]
async fn ssgpr_and_sod_sessions_answer_pixel_chunks_and_kronecker_refuses_them() {
    let srv = start(Limits::default()).await;
    let mut client = LearnerClient::new(channel(&srv).await);
    let s = Surface::a();
    for method in [proto::Method::Ssgpr, proto::Method::SodSlidingWindow] {
        let config = proto::SessionConfig {
            method: method as i32,
            ..pixelwise_config()
        };
        let (id, token) = create(&mut client, config).await;
        let (mut scan, _) = Scan::open(&mut client, &id, &token).await.unwrap();
        scan.send(0, s.line(0)).await;
        scan.provisional(0).await;
        let line = s.line(1);
        let mut errors = Vec::new();
        for k in 0..PPL as usize {
            scan.send_pixels(1, k as u32, vec![line[k]]).await;
            let p = scan.pixel_prediction(1).await;
            assert_eq!(
                (p.line_index, p.first_pixel),
                (1, k as u32 + 1),
                "{method:?}"
            );
            assert_eq!(p.current_mean.len(), PPL as usize - k - 1, "{method:?}");
            assert_eq!((p.next_line, p.next_mean.len()), (2, PPL as usize));
            assert!(
                p.current_mean
                    .iter()
                    .chain(&p.next_mean)
                    .all(|v| v.is_finite())
                    && p.current_variance
                        .iter()
                        .chain(&p.next_variance)
                        .all(|&v| v >= 0.0),
                "{method:?} pixel {k}: {p:?}"
            );
            // Measured 1e-3 to 2e-2 V (SSGPR) and 1e-3 to 2e-3 V (SoD) on this surface.
            if k + 1 >= 8 && k + 1 < PPL as usize {
                let e = rms(&p.current_mean, &line[k + 1..]);
                assert!(e < 0.05, "{method:?} pixel {k}: rest-of-line rms {e}");
                errors.push((e, constant_rms(&line[..=k], &line[k + 1..])));
            }
        }
        // Far better than a constant predictor (which also meets 0.05 V on this surface):
        // measured 0.18 of its error (SSGPR).
        let (e, c) = pooled(&errors);
        assert!(
            e < 0.35 * c,
            "{method:?}: rest-of-line rms {e} vs constant {c}: {errors:?}"
        );
        // The completing pixel's line goes on as a line.
        assert_eq!(scan.provisional(1).await.mean.len(), PPL as usize);
        let info = common::get_session(&mut client, &id, &token).await.unwrap();
        assert_eq!(info.lines_received, 2, "{method:?}");
    }
    let config = proto::SessionConfig {
        method: proto::Method::Kronecker as i32,
        ..pixelwise_config()
    };
    let (id, token) = create(&mut client, config).await;
    let (mut scan, _) = Scan::open(&mut client, &id, &token).await.unwrap();
    scan.send(0, s.line(0)).await;
    scan.provisional(0).await;
    scan.send_pixels(1, 0, s.line(1)[..1].to_vec()).await;
    let e = scan.error().await;
    assert_eq!(e.code, Code::InvalidArgument as u32);
    assert!(
        e.message.contains("config.method") && e.message.contains("METHOD_KRONECKER"),
        "{}",
        e.message
    );
    // The stream goes on: the next line is still taken.
    scan.send(1, s.line(1)).await;
    scan.provisional(1).await;
    srv.shutdown().await;
}

#[tokio::test]
async fn bad_chunks_get_an_error_naming_the_field_and_the_stream_goes_on() {
    let srv = start(Limits::default()).await;
    let mut client = LearnerClient::new(channel(&srv).await);
    let (id, token) = create(&mut client, pixelwise_config()).await;
    let (mut scan, _) = Scan::open(&mut client, &id, &token).await.unwrap();
    let s = Surface::b();
    scan.send(0, s.line(0)).await;
    scan.provisional(0).await;
    scan.send_pixels(1, 0, s.line(1)[..4].to_vec()).await;
    scan.pixel_prediction(1).await;
    let invalid = Code::InvalidArgument as u32;
    for (chunk, field) in [
        ((1, 2, vec![0.0]), "pixels.first_pixel 2 overlaps"),
        ((1, 6, vec![0.0]), "pixels.first_pixel 6 is out of order"),
        (
            (2, 0, vec![0.0]),
            "pixels.line_index is 2, but line 1 is in progress",
        ),
        (
            (1, 4, vec![0.0; PPL as usize]),
            "pixels.values: pixels 4..36 go beyond",
        ),
        ((1, 4, vec![f64::NAN]), "pixels.values[0] is NaN"),
    ] {
        scan.send_pixels(chunk.0, chunk.1, chunk.2).await;
        let e = scan.error().await;
        assert_eq!(e.code, invalid, "{}", e.message);
        assert!(e.message.starts_with(field), "{}", e.message);
    }
    scan.send_chunk(proto::ScanPixels {
        line_index: 1,
        first_pixel: 4,
        values: vec![0.0, 0.0],
        valid: vec![true],
        ..Default::default()
    })
    .await;
    assert!(
        scan.error()
            .await
            .message
            .starts_with("pixels.valid has 1 entries")
    );
    // Nothing was stored: the line goes on at pixel 4; opting out gets no answer, so the next
    // thing on the stream is the answer to the chunk after it.
    scan.send_chunk(proto::ScanPixels {
        line_index: 1,
        first_pixel: 4,
        values: s.line(1)[4..6].to_vec(),
        no_prediction: true,
        ..Default::default()
    })
    .await;
    scan.send_pixels(1, 6, s.line(1)[6..7].to_vec()).await;
    let p = scan.pixel_prediction(1).await;
    assert_eq!(p.first_pixel, 7);
    assert_eq!(p.points_used as usize, PPL as usize + 7);
    srv.shutdown().await;
}

#[tokio::test]
async fn a_chunk_rate_above_the_session_limit_is_resource_exhausted() {
    let srv = server::start(ServeConfig {
        max_chunks_per_second: 1.0,
        ..ServeConfig::loopback()
    })
    .await
    .expect("server starts");
    let mut client = LearnerClient::new(channel(&srv).await);
    let mut cfg = pixelwise_config();
    cfg.optimize = Some(false);
    let (id, token) = create(&mut client, cfg).await;
    let (mut scan, _) = Scan::open(&mut client, &id, &token).await.unwrap();
    scan.send(0, Surface::a().line(0)).await;
    scan.provisional(0).await;
    let (mut codes, mut next) = (Vec::new(), 0);
    for _ in 0..6 {
        scan.send_pixels(1, next, vec![0.0]).await;
        match scan.next().await.unwrap().unwrap() {
            scan_response::Kind::PixelPrediction(p) => {
                assert_eq!(p.first_pixel, next + 1);
                next += 1;
                codes.push(0)
            }
            scan_response::Kind::Error(e) => {
                assert!(e.message.contains("chunks per second"), "{}", e.message);
                codes.push(e.code)
            }
            other => panic!("unexpected {other:?}"),
        }
    }
    // A burst of one, then one a second: of six chunks sent back to back (on loopback, far
    // quicker than the five seconds that would refill the bucket five times) some are refused,
    // and a refused chunk is not stored (the next one starts at the same pixel).
    assert_eq!(codes[0], 0);
    assert!(
        codes.contains(&(Code::ResourceExhausted as u32)),
        "{codes:?}"
    );
    srv.shutdown().await;
}
