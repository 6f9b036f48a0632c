//! A session primed with another's map: who may prime from whom, a second dip that is an affine
//! map of the first predicted from line 0, and a wrong map detected and dropped. In-process
//! servers on 127.0.0.1 port 0.

use std::time::Duration;

mod common;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use sqdm_learner::auth::{Secret, SecurityConfig};
use sqdm_learner::proto::learner_client::LearnerClient;
use sqdm_learner::proto::{self, prior_report, scan_request, scan_response};
use sqdm_learner::server::{self, RunningServer, ServeConfig};
use tokio::sync::mpsc;
use tonic::transport::Channel;
use tonic::{Code, Request, Streaming};

const PPL: u32 = 32;
const LINES: u32 = 24;
const WAIT: Duration = Duration::from_secs(20);
/// Measurement noise of the primed dip, V.
const NOISE: f64 = 5e-4;

/// The first dip: smooth bumps of ~0.2 V over the image, changing by up to ~20 mV a line.
fn first_dip(i: u32, k: u32) -> f64 {
    let (x, y) = (f64::from(i), f64::from(k));
    -1.0 + 0.15 * (-((x - 10.0).powi(2) + (y - 9.0).powi(2)) / 30.0).exp()
        - 0.1 * (-((x - 24.0).powi(2) + (y - 16.0).powi(2)) / 20.0).exp()
        + 0.002 * x
}

/// Another place: bumps elsewhere.
fn unrelated(i: u32, k: u32) -> f64 {
    first_dip((i + 13) % PPL, (k * 7 + 5) % LINES) * 1.3 + 0.05 * (f64::from(i) / 2.0).sin()
}

fn config(grid_lines: u32) -> proto::SessionConfig {
    proto::SessionConfig {
        grid: common::grid(PPL, grid_lines),
        method: proto::Method::Fitc as i32,
        optimize: Some(false),
        ..Default::default()
    }
}

async fn start(security: SecurityConfig) -> RunningServer {
    server::start(ServeConfig {
        fit_threads: 1,
        security,
        default_budget: Duration::from_millis(200),
        default_max_evaluations: 5,
        drain: Duration::from_secs(1),
        unready_grace: Duration::ZERO,
        ..ServeConfig::loopback()
    })
    .await
    .expect("the server starts")
}

async fn client(srv: &RunningServer) -> LearnerClient<Channel> {
    LearnerClient::connect(format!("http://{}", srv.grpc_addr))
        .await
        .expect("connects")
}

fn with_key<T>(msg: T, key: Option<&str>) -> Request<T> {
    let mut r = Request::new(msg);
    if let Some(k) = key {
        r.metadata_mut()
            .insert("authorization", format!("Bearer {k}").parse().unwrap());
    }
    r
}

async fn create(
    c: &mut LearnerClient<Channel>,
    config: proto::SessionConfig,
    prior: Option<(&str, &str)>,
    key: Option<&str>,
) -> Result<proto::CreateSessionResponse, tonic::Status> {
    let req = proto::CreateSessionRequest {
        config: Some(config),
        prior_session: prior.map(|(id, token)| proto::PriorSession {
            session_id: id.into(),
            token: token.into(),
        }),
    };
    c.create_session(with_key(req, key))
        .await
        .map(|r| r.into_inner())
}

struct Stream {
    tx: mpsc::Sender<proto::ScanRequest>,
    rx: Streaming<proto::ScanResponse>,
}

impl Stream {
    async fn open(c: &mut LearnerClient<Channel>, s: &proto::CreateSessionResponse) -> Self {
        let (tx, rx, _) = common::open_scan(c, &s.session_id, &s.token, WAIT)
            .await
            .expect("opens");
        Self { tx, rx }
    }

    async fn next(&mut self) -> scan_response::Kind {
        tokio::time::timeout(WAIT, self.rx.message())
            .await
            .expect("an answer in time")
            .expect("no status")
            .expect("stream open")
            .kind
            .expect("a kind")
    }

    /// Sends line `k` and returns its provisional prediction (or the last-line ack as `None`).
    async fn line(&mut self, k: u32, values: Vec<f64>) -> Option<proto::LinePrediction> {
        let l = proto::ScanLine {
            line_index: k,
            values,
            budget_seconds: 0.2,
            ..Default::default()
        };
        self.tx
            .send(proto::ScanRequest {
                kind: Some(scan_request::Kind::Line(l)),
            })
            .await
            .unwrap();
        loop {
            match self.next().await {
                scan_response::Kind::Prediction(p)
                    if p.source_line == k
                        && p.kind == proto::PredictionKind::Provisional as i32 =>
                {
                    return Some(p);
                }
                scan_response::Kind::LastLine(_) => return None,
                scan_response::Kind::Error(e) => panic!("line {k}: {e:?}"),
                _ => {}
            }
        }
    }

    async fn pixels(&mut self, k: u32, first: u32, values: Vec<f64>) -> proto::PixelPrediction {
        let c = proto::ScanPixels {
            line_index: k,
            first_pixel: first,
            values,
            ..Default::default()
        };
        self.tx
            .send(proto::ScanRequest {
                kind: Some(scan_request::Kind::Pixels(c)),
            })
            .await
            .unwrap();
        loop {
            match self.next().await {
                scan_response::Kind::PixelPrediction(p) => return p,
                scan_response::Kind::Error(e) => panic!("chunk of line {k}: {e:?}"),
                _ => {}
            }
        }
    }
}

fn line_of(f: impl Fn(u32, u32) -> f64, k: u32) -> Vec<f64> {
    (0..PPL).map(|i| f(i, k)).collect()
}

/// A first session that scanned the whole of `f`.
async fn scanned(
    c: &mut LearnerClient<Channel>,
    f: impl Fn(u32, u32) -> f64,
    key: Option<&str>,
) -> proto::CreateSessionResponse {
    let s = create(c, config(LINES), None, key).await.unwrap();
    let mut st = Stream::open(c, &s).await;
    for k in 0..LINES {
        st.line(k, line_of(&f, k)).await;
    }
    s
}

fn rms(a: &[f64], b: &[f64]) -> f64 {
    (a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / a.len() as f64).sqrt()
}

#[tokio::test]
async fn a_prior_from_another_grid_or_without_its_token_is_refused_by_name() {
    let srv = start(SecurityConfig::default()).await;
    let mut c = client(&srv).await;
    let first = scanned(&mut c, first_dip, None).await;
    // Another grid.
    let e = create(
        &mut c,
        config(LINES + 1),
        Some((&first.session_id, &first.token)),
        None,
    )
    .await
    .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e}");
    assert!(e.message().contains("prior_session.session_id"), "{e}");
    assert!(e.message().contains("another grid"), "{e}");
    // Without its token, or with another session's.
    let other = create(&mut c, config(LINES), None, None).await.unwrap();
    for token in ["", other.token.as_str(), "0123"] {
        let e = create(
            &mut c,
            config(LINES),
            Some((&first.session_id, token)),
            None,
        )
        .await
        .unwrap_err();
        assert_eq!(e.code(), Code::PermissionDenied, "{e}");
        assert!(e.message().contains("prior_session.token"), "{e}");
        assert!(
            !e.message().contains(&first.token),
            "the token is never echoed"
        );
    }
    // Not a live session; and a session with no line yet.
    let e = create(&mut c, config(LINES), Some(("nope", "x")), None)
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{e}");
    assert!(e.message().contains("prior_session.session_id"), "{e}");
    let e = create(
        &mut c,
        config(LINES),
        Some((&other.session_id, &other.token)),
        None,
    )
    .await
    .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e}");
    assert!(e.message().contains("no valid pixel"), "{e}");
    // With the token: created, and the echo names the source, not the values.
    let ok = create(
        &mut c,
        config(LINES),
        Some((&first.session_id, &first.token)),
        None,
    )
    .await
    .unwrap();
    let p = ok.config.unwrap().prior.expect("the prior is echoed");
    assert_eq!(p.source_session_id, first.session_id);
    assert_eq!(p.valid_pixels, PPL * LINES);
    assert!(p.values.is_empty());
    srv.shutdown().await;
}

#[tokio::test]
async fn a_key_that_owns_both_sessions_needs_no_token_and_another_key_does() {
    let keys = SecurityConfig {
        api_keys: vec![Secret::new("key-a"), Secret::new("key-b")],
        ..Default::default()
    };
    let srv = start(keys).await;
    let mut c = client(&srv).await;
    let first = scanned(&mut c, first_dip, Some("key-a")).await;
    create(
        &mut c,
        config(LINES),
        Some((&first.session_id, "")),
        Some("key-a"),
    )
    .await
    .expect("the key that created the first session primes from it");
    let e = create(
        &mut c,
        config(LINES),
        Some((&first.session_id, "")),
        Some("key-b"),
    )
    .await
    .unwrap_err();
    assert_eq!(e.code(), Code::PermissionDenied, "{e}");
    assert!(e.message().contains("prior_session.token"), "{e}");
    // Another key with the token may.
    create(
        &mut c,
        config(LINES),
        Some((&first.session_id, &first.token)),
        Some("key-b"),
    )
    .await
    .expect("the token is the capability");
    srv.shutdown().await;
}

#[tokio::test]
async fn an_affine_second_dip_is_predicted_from_line_0_within_noise() {
    let srv = start(SecurityConfig::default()).await;
    let mut c = client(&srv).await;
    let first = scanned(&mut c, first_dip, None).await;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let noise = Normal::new(0.0, NOISE).unwrap();
    let second = |i, k| 1.5 * first_dip(i, k) + 3.2;
    let measured: Vec<Vec<f64>> = (0..LINES)
        .map(|k| {
            line_of(second, k)
                .into_iter()
                .map(|v| v + noise.sample(&mut rng))
                .collect()
        })
        .collect();
    let primed = create(
        &mut c,
        config(LINES),
        Some((&first.session_id, &first.token)),
        None,
    )
    .await
    .unwrap();
    let alone = create(&mut c, config(LINES), None, None).await.unwrap();
    let (mut sp, mut sa) = (
        Stream::open(&mut c, &primed).await,
        Stream::open(&mut c, &alone).await,
    );

    // The pixel path before any line: the rest of line 0 from its first 8 pixels and the map.
    let p = sp.pixels(0, 0, measured[0][..8].to_vec()).await;
    assert_eq!(p.predictor(), proto::Predictor::Prior);
    assert_eq!(p.current_mean.len(), PPL as usize - 8);
    let err = rms(&p.current_mean, &line_of(second, 0)[8..]);
    assert!(
        err < 4.0 * NOISE,
        "rest of line 0 from the prior: RMS {err}"
    );
    assert!(p.next_mean.iter().all(|v| v.is_finite()));

    // The line path: line 1 predicted on line 0's arrival, and every line after.
    let mut errs = (Vec::new(), Vec::new());
    let mut prior_errs = Vec::new();
    for k in 0..LINES - 1 {
        let pp = sp.line(k, measured[k as usize].clone()).await.unwrap();
        let pa = sa.line(k, measured[k as usize].clone()).await.unwrap();
        let truth = line_of(second, k + 1);
        if k == 0 {
            assert_eq!(
                pp.predictor(),
                proto::Predictor::Prior,
                "line 1 from the prior"
            );
            let r = pp.prior.as_ref().expect("a report");
            assert_eq!(r.status(), prior_report::Status::InUse);
        }
        errs.0.push(rms(&pp.mean, &truth));
        errs.1.push(rms(&pa.mean, &truth));
        if pp.predictor() == proto::Predictor::Prior {
            prior_errs.push(errs.0[k as usize]);
        }
    }
    // Within noise from line 0 on: the line measured last carries one noise sample, the map's
    // change none. (Where the surface hardly changes the previous line is as good, and may be
    // kept.)
    assert!(
        prior_errs.len() >= LINES as usize - 6,
        "{} lines from the prior",
        prior_errs.len()
    );
    let worst = prior_errs.iter().copied().fold(0.0, f64::max);
    assert!(
        worst < 3.0 * NOISE,
        "primed: worst line RMS {worst} ({:?})",
        errs.0
    );
    let (mp, ma) = (
        errs.0.iter().sum::<f64>() / errs.0.len() as f64,
        errs.1.iter().sum::<f64>() / errs.1.len() as f64,
    );
    assert!(mp < 0.5 * ma, "primed {mp} vs alone {ma}");
    let info = c
        .get_session(proto::GetSessionRequest {
            session_id: primed.session_id.clone(),
            token: primed.token.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    let r = info.prior.expect("a report");
    assert_eq!(r.status(), prior_report::Status::InUse, "{}", r.reason);
    assert!((r.scale - 1.5).abs() < 0.05, "scale {}", r.scale);
    assert!(r.explained > 0.95, "{}", r.explained);
    assert_eq!(
        r.lines_served as usize,
        prior_errs.len() + 1,
        "the pixel answer and the lines"
    );
    srv.shutdown().await;
}

#[tokio::test]
async fn a_wrong_prior_is_detected_and_the_session_learns_alone() {
    let srv = start(SecurityConfig::default()).await;
    let mut c = client(&srv).await;
    let wrong = scanned(&mut c, unrelated, None).await;
    let primed = create(
        &mut c,
        config(LINES),
        Some((&wrong.session_id, &wrong.token)),
        None,
    )
    .await
    .unwrap();
    let alone = create(&mut c, config(LINES), None, None).await.unwrap();
    let (mut sp, mut sa) = (
        Stream::open(&mut c, &primed).await,
        Stream::open(&mut c, &alone).await,
    );
    let mut rejected_at = None;
    for k in 0..LINES - 1 {
        let v = line_of(first_dip, k);
        let pp = sp.line(k, v.clone()).await.unwrap();
        let pa = sa.line(k, v).await.unwrap();
        let r = pp.prior.clone().expect("a report");
        if r.status() == prior_report::Status::Rejected && rejected_at.is_none() {
            assert!(!r.reason.is_empty());
            rejected_at = Some(k);
        }
        if let Some(at) = rejected_at {
            // Fallen back: no prior served, and (the line before the rejection excepted, whose
            // scores still held the prior's) what an unprimed session serves.
            assert_ne!(pp.predictor(), proto::Predictor::Prior, "line {k}");
            if k > at + 1 {
                assert_eq!(pp.predictor, pa.predictor, "line {k}");
                assert_eq!(pp.mean, pa.mean, "line {k}");
            }
        }
    }
    let at = rejected_at.expect("the wrong prior is rejected");
    assert!(at <= 3, "rejected only after line {at}");
    let info = c
        .get_session(proto::GetSessionRequest {
            session_id: primed.session_id.clone(),
            token: primed.token.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    let r = info.prior.unwrap();
    assert_eq!(r.status(), prior_report::Status::Rejected);
    assert!(r.lines_served <= 2, "served {} lines", r.lines_served);
    srv.shutdown().await;
}
