//! The guard on served values, over gRPC: under lag configs the server accepts, whatever they
//! claim about the ESC, nothing served leaves the envelope the session reports, and `Predict`
//! answers are held to it point by point.

mod common;

use std::time::Duration;

use sqdm_learner::proto::learner_client::LearnerClient;
use sqdm_learner::proto::{self, scan_request, scan_response};
use sqdm_learner::server::{self, ServeConfig};
use tokio::sync::mpsc;
use tonic::Streaming;
use tonic::transport::Channel;

const WAIT: Duration = Duration::from_secs(60);
const PPL: u32 = 256;
const LINES: u32 = 12;

/// Smooth lines within +-0.7 V: what a microscope measures when its ESC tracks the surface
/// (here: better than the client says).
fn smooth(k: u32) -> Vec<f64> {
    (0..PPL)
        .map(|i| {
            let (x, y) = (f64::from(i) / f64::from(PPL), f64::from(k));
            0.4 * (6.0 * x + 0.3 * y).sin() + 0.2 * (2.0 * x - 0.5 * y).cos()
        })
        .collect()
}

async fn client() -> (server::RunningServer, LearnerClient<Channel>) {
    let srv = server::start(ServeConfig {
        fit_threads: 1,
        ..ServeConfig::loopback()
    })
    .await
    .expect("server starts");
    let ch = Channel::from_shared(format!("http://{}", srv.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    (srv, LearnerClient::new(ch))
}

async fn create(c: &mut LearnerClient<Channel>, cfg: proto::SessionConfig) -> (String, String) {
    let r = c
        .create_session(proto::CreateSessionRequest {
            config: Some(cfg),
            ..Default::default()
        })
        .await
        .expect("created")
        .into_inner();
    (r.session_id, r.token)
}

async fn next_prediction(rx: &mut Streaming<proto::ScanResponse>) -> proto::LinePrediction {
    loop {
        let m = tokio::time::timeout(WAIT, rx.message())
            .await
            .expect("a response in time")
            .expect("stream ok")
            .expect("stream open");
        match m.kind {
            Some(scan_response::Kind::Prediction(p))
                if p.kind == proto::PredictionKind::Provisional as i32 =>
            {
                return p;
            }
            Some(scan_response::Kind::Prediction(_)) => {}
            other => panic!("expected a prediction, got {other:?}"),
        }
    }
}

/// Two cases that once served 8.8e6 V and 106 V: a default (SELECT) FITC session with
/// `optimize = false`, smooth 256-pixel lines (512 are beyond the default per-session memory
/// budget), each sent with the feedforward the server served for it, under a lag stated
/// 1.0366e-8 s / 1 s and under 0.02 s / 0.04 s with an ESC that tracks better than stated.
#[tokio::test]
async fn a_mis_stated_lag_never_serves_a_value_outside_the_envelope() {
    let (_srv, mut c) = client().await;
    for (dwell, tau) in [(1.0366e-8, 1.0), (0.02, 0.04)] {
        let cfg = proto::SessionConfig {
            grid: common::grid(PPL, LINES),
            dip: proto::Dip::VPlus as i32,
            optimize: Some(false),
            pixel_dwell_s: dwell,
            esc_tau_s: tau,
            ..Default::default()
        };
        let (id, token) = create(&mut c, cfg).await;
        let (tx, mut rx, _) = common::open_scan(&mut c, &id, &token, WAIT).await.unwrap();
        let tx: mpsc::Sender<proto::ScanRequest> = tx;
        let mut served: Vec<f64> = Vec::new();
        let mut largest = 0.0f64;
        for k in 0..LINES - 1 {
            tx.send(proto::ScanRequest {
                kind: Some(scan_request::Kind::Line(proto::ScanLine {
                    line_index: k,
                    values: smooth(k),
                    valid: Vec::new(),
                    budget_seconds: 5.0,
                    feedforward: std::mem::take(&mut served),
                    ..Default::default()
                })),
            })
            .await
            .unwrap();
            let p = next_prediction(&mut rx).await;
            let info = common::get_session(&mut c, &id, &token).await.unwrap();
            let (lo, hi) = (info.envelope_min_v, info.envelope_max_v);
            assert!(lo < hi, "{dwell}/{tau} line {k}: envelope [{lo}, {hi}]");
            for (i, (m, v)) in p.mean.iter().zip(&p.variance).enumerate() {
                assert!(
                    m.is_finite() && *m >= lo && *m <= hi,
                    "{dwell}/{tau} line {k} pixel {i}: served {m} outside [{lo}, {hi}]"
                );
                assert!(v.is_finite() && *v >= 0.0, "variance {v}");
                assert!(
                    (m - smooth(k)[i]).abs() <= info.max_step_v + 1e-12,
                    "{dwell}/{tau} line {k}: a step of {} past {}",
                    m - smooth(k)[i],
                    info.max_step_v
                );
            }
            if p.guard != proto::GuardReason::None as i32 {
                assert_eq!(p.predictor, proto::Predictor::MeasuredLine as i32);
            }
            largest = p.mean.iter().fold(largest, |a, m| a.max(m.abs()));
            served = p.mean;
        }
        assert!(
            largest < 1.0,
            "{dwell}/{tau}: largest |mean| served {largest} V"
        );
        let info = common::get_session(&mut c, &id, &token).await.unwrap();
        assert_eq!(info.guard_replacements.len(), 4, "every reason is listed");
        assert!(info.esc_lag_gain >= 1.0 && info.esc_lag_gain <= 20.0);
        assert!(info.esc_tau_in_force_s > 0.0);
    }
}

/// `Predict` under bias limits the measured line passes: each point beyond them is replaced by
/// the nearest measured value (clamped) and says why; the metric counts it by path.
#[tokio::test]
async fn predict_is_held_to_the_bias_limits_point_by_point() {
    let (srv, mut c) = client().await;
    let cfg = proto::SessionConfig {
        grid: common::grid(16, 8),
        dip: proto::Dip::VPlus as i32,
        optimize: Some(false),
        bias_min_v: 0.0,
        bias_max_v: 0.3,
        ..Default::default()
    };
    let (id, token) = create(&mut c, cfg).await;
    let (tx, mut rx, _) = common::open_scan(&mut c, &id, &token, WAIT).await.unwrap();
    // 0.1 V rising to 0.4 V: the GP's mean near the end is above the 0.3 V limit.
    let ramp: Vec<f64> = (0..16).map(|i| 0.1 + 0.02 * f64::from(i)).collect();
    tx.send(proto::ScanRequest {
        kind: Some(scan_request::Kind::Line(proto::ScanLine {
            line_index: 0,
            values: ramp.clone(),
            budget_seconds: 5.0,
            ..Default::default()
        })),
    })
    .await
    .unwrap();
    let p = next_prediction(&mut rx).await;
    assert!(
        p.mean.iter().all(|m| (0.0..=0.3).contains(m)),
        "{:?}",
        p.mean
    );
    let g = common::grid(16, 8).unwrap();
    let at = |i: u32| proto::Point {
        x: g.origin_x + f64::from(i) * g.pitch_x,
        y: g.origin_y,
    };
    let r = c
        .predict(proto::PredictRequest {
            session_id: id.clone(),
            token: token.clone(),
            points: vec![at(2), at(15)],
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.guard.len(), 2);
    assert_eq!(r.guard[0], proto::GuardReason::None as i32, "{r:?}");
    assert!((r.mean[0] - ramp[2]).abs() < 0.05, "{r:?}");
    assert_eq!(r.guard[1], proto::GuardReason::Envelope as i32, "{r:?}");
    assert_eq!(r.mean[1], 0.3, "the measured 0.4 V clamped into the limits");
    assert!(r.variance.iter().all(|v| v.is_finite() && *v >= 0.0));
    let info = common::get_session(&mut c, &id, &token).await.unwrap();
    let envelope = info
        .guard_replacements
        .iter()
        .find(|g| g.name == "envelope")
        .unwrap();
    assert!(envelope.value >= 1.0, "{info:?}");
    let metrics = http_get(&srv.http_addr.to_string(), "/metrics").await;
    assert!(
        metrics.contains("# HELP sqdm_guard_replacements_total"),
        "{metrics}"
    );
    assert!(
        metrics.contains(r#"sqdm_guard_replacements_total{path="predict",reason="envelope"} 1"#),
        "{metrics}"
    );
}

/// A plain HTTP/1.1 GET over loopback (no client library for one request).
async fn http_get(addr: &str, path: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(format!("GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").as_bytes())
        .await
        .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    out
}
