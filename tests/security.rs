//! Who gets in: tokens, API keys, limits, TLS, and a seeded fuzz run that must leave the server
//! serving and every other session intact. In-process servers on 127.0.0.1 port 0.

use std::net::SocketAddr;
use std::time::Duration;

mod common;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sqdm_learner::auth::{RateLimit, Secret, SecurityConfig};
use sqdm_learner::proto::learner_client::LearnerClient;
use sqdm_learner::proto::{self, scan_request, scan_response};
use sqdm_learner::server::{self, RunningServer, ServeConfig};
use sqdm_learner::service::Limits;
use sqdm_learner::tls::TlsIdentity;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::{Code, Request};

const PPL: u32 = 16;
const LINES: u32 = 8;
const WAIT: Duration = Duration::from_secs(20);

fn config() -> proto::SessionConfig {
    proto::SessionConfig {
        grid: common::grid(PPL, LINES),
        method: proto::Method::Fitc as i32,
        initial: Some(proto::Hyperparameters {
            length_scales: vec![3.0],
            signal_std: 0.3,
            noise_std: 0.01,
            mean: -1.0,
        }),
        optimize: Some(false),
        ..Default::default()
    }
}

fn line(k: u32) -> proto::ScanLine {
    proto::ScanLine {
        line_index: k,
        values: (0..PPL)
            .map(|i| -1.0 + 0.2 * (f64::from(i) / 3.0 + f64::from(k) / 2.0).sin())
            .collect(),
        ..Default::default()
    }
}

async fn start(security: SecurityConfig, limits: Limits) -> RunningServer {
    server::start(ServeConfig {
        fit_threads: 1,
        limits,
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

async fn client(addr: SocketAddr) -> LearnerClient<Channel> {
    LearnerClient::connect(format!("http://{addr}"))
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
    key: Option<&str>,
) -> Result<(String, String), tonic::Status> {
    let r = c
        .create_session(with_key(
            proto::CreateSessionRequest {
                config: Some(config()),
                ..Default::default()
            },
            key,
        ))
        .await?
        .into_inner();
    Ok((r.session_id, r.token))
}

async fn next(
    rx: &mut tonic::Streaming<proto::ScanResponse>,
) -> Result<scan_response::Kind, tonic::Status> {
    let m = tokio::time::timeout(WAIT, rx.message())
        .await
        .expect("a response in time")?;
    Ok(m.expect("stream not ended").kind.expect("a kind"))
}

/// The status a Scan stream ends with when `open` is refused.
async fn scan_refusal(c: &mut LearnerClient<Channel>, id: &str, token: &str) -> Code {
    let (_tx, resp) = common::start_scan(c, id, token).await;
    match resp {
        Err(s) => s.code(),
        Ok(mut rx) => next(&mut rx)
            .await
            .expect_err("open must be refused")
            .code(),
    }
}

/// Sends lines 0..n, waiting for each acknowledgement.
async fn feed(c: &mut LearnerClient<Channel>, id: &str, token: &str, n: u32) {
    let (tx, resp) = common::start_scan(c, id, token).await;
    let mut rx = resp.unwrap();
    assert!(matches!(
        next(&mut rx).await.unwrap(),
        scan_response::Kind::Opened(_)
    ));
    for k in 0..n {
        tx.send(proto::ScanRequest {
            kind: Some(scan_request::Kind::Line(line(k))),
        })
        .await
        .unwrap();
        let m = next(&mut rx).await.unwrap();
        assert!(matches!(m, scan_response::Kind::Prediction(_)), "{m:?}");
    }
}

fn probe() -> Vec<proto::Point> {
    (0..10)
        .map(|i| proto::Point {
            x: 1.5 * f64::from(i),
            y: 0.4 + 0.7 * f64::from(i),
        })
        .collect()
}

async fn predict(
    c: &mut LearnerClient<Channel>,
    id: &str,
    token: &str,
) -> Result<proto::PredictResponse, tonic::Status> {
    c.predict(proto::PredictRequest {
        session_id: id.into(),
        token: token.into(),
        points: probe(),
    })
    .await
    .map(|r| r.into_inner())
}

async fn http_get(addr: SocketAddr, path: &str, auth: Option<&str>) -> u16 {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let auth = auth.map_or(String::new(), |k| format!("Authorization: Bearer {k}\r\n"));
    s.write_all(
        format!("GET {path} HTTP/1.1\r\nHost: test\r\n{auth}Connection: close\r\n\r\n").as_bytes(),
    )
    .await
    .unwrap();
    let mut buf = Vec::new();
    tokio::time::timeout(WAIT, s.read_to_end(&mut buf))
        .await
        .expect("HTTP answer in time")
        .unwrap();
    let head = String::from_utf8_lossy(&buf);
    head.split_whitespace().nth(1).unwrap().parse().unwrap()
}

async fn health_serving(addr: SocketAddr) -> bool {
    use tonic_health::pb::health_client::HealthClient;
    use tonic_health::pb::{HealthCheckRequest, health_check_response::ServingStatus};
    let Ok(ch) = Channel::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
    else {
        return false;
    };
    HealthClient::new(ch)
        .check(HealthCheckRequest {
            service: String::new(),
        })
        .await
        .is_ok_and(|r| r.into_inner().status == ServingStatus::Serving as i32)
}

#[tokio::test]
async fn session_calls_need_the_sessions_own_token() {
    let srv = start(SecurityConfig::default(), Limits::default()).await;
    let mut c = client(srv.grpc_addr).await;
    let (a, ta) = create(&mut c, None).await.unwrap();
    let (_b, tb) = create(&mut c, None).await.unwrap();
    feed(&mut c, &a, &ta, 2).await;
    let wrong = "f".repeat(64);
    for (what, token) in [
        ("no token", ""),
        ("wrong token", wrong.as_str()),
        ("another session's token", tb.as_str()),
    ] {
        let e = predict(&mut c, &a, token).await.unwrap_err();
        assert_eq!(e.code(), Code::PermissionDenied, "Predict, {what}: {e:?}");
        let e = common::get_session(&mut c, a.clone(), token)
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::PermissionDenied, "GetSession, {what}");
        let e = c
            .close_session(proto::CloseSessionRequest {
                session_id: a.clone(),
                token: token.into(),
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::PermissionDenied, "CloseSession, {what}");
        assert_eq!(
            scan_refusal(&mut c, &a, token).await,
            Code::PermissionDenied,
            "Scan, {what}"
        );
        // The message never echoes a token.
        assert!(!e.message().contains(&ta) && (token.is_empty() || !e.message().contains(token)));
    }
    // The session is untouched and its own token still works.
    predict(&mut c, &a, &ta).await.unwrap();
    srv.shutdown().await;
}

#[tokio::test]
async fn an_api_key_guards_creation_listing_and_views_but_not_probes() {
    let srv = start(
        SecurityConfig {
            api_keys: vec![Secret::new("key-one"), Secret::new("key-two")],
            ..Default::default()
        },
        Limits::default(),
    )
    .await;
    let mut c = client(srv.grpc_addr).await;
    let e = create(&mut c, None).await.unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    assert!(e.message().contains("authorization: Bearer"), "{e:?}");
    let e = create(&mut c, Some("key-three")).await.unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    let mut raw = Request::new(proto::CreateSessionRequest {
        config: Some(config()),
        ..Default::default()
    });
    raw.metadata_mut()
        .insert("authorization", "key-one".parse().unwrap());
    assert_eq!(
        c.create_session(raw).await.unwrap_err().code(),
        Code::Unauthenticated
    );
    let (id, token) = create(&mut c, Some("key-two")).await.unwrap();

    let e = c
        .list_sessions(with_key(proto::ListSessionsRequest {}, None))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    let e = c
        .list_sessions(with_key(proto::ListSessionsRequest {}, Some("nope")))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    let l = c
        .list_sessions(with_key(proto::ListSessionsRequest {}, Some("key-one")))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(l.sessions.len(), 1);
    // Session calls need the token, not the key.
    feed(&mut c, &id, &token, 2).await;
    predict(&mut c, &id, &token).await.unwrap();

    // Probes stay open; the views need the key.
    assert!(health_serving(srv.grpc_addr).await);
    assert_eq!(http_get(srv.http_addr, "/healthz", None).await, 200);
    assert_eq!(http_get(srv.http_addr, "/readyz", None).await, 200);
    assert_eq!(http_get(srv.http_addr, "/metrics", None).await, 200);
    assert_eq!(http_get(srv.http_addr, "/v1/sessions", None).await, 401);
    assert_eq!(
        http_get(srv.http_addr, "/v1/sessions", Some("bad")).await,
        401
    );
    let one = format!("/v1/sessions/{id}");
    assert_eq!(http_get(srv.http_addr, &one, None).await, 401);
    assert_eq!(
        http_get(srv.http_addr, "/v1/sessions", Some("key-one")).await,
        200
    );
    assert_eq!(http_get(srv.http_addr, &one, Some("key-two")).await, 200);
    srv.shutdown().await;
}

#[tokio::test]
async fn limits_refuse_with_resource_exhausted_or_out_of_range() {
    let srv = start(
        SecurityConfig {
            api_keys: vec![Secret::new("k1"), Secret::new("k2")],
            max_sessions_per_key: 2,
            // Slow refill: the test's own pace cannot refill a bucket in time to matter.
            session_rate: Some(RateLimit {
                per_second: 0.01,
                burst: 6,
            }),
            key_rate: Some(RateLimit {
                per_second: 0.01,
                burst: 6,
            }),
        },
        Limits {
            max_message_bytes: 16 << 10,
            ..Limits::default()
        },
    )
    .await;
    let mut c = client(srv.grpc_addr).await;
    // Sessions per key.
    let (a, ta) = create(&mut c, Some("k1")).await.unwrap();
    let (b, tb) = create(&mut c, Some("k1")).await.unwrap();
    let e = create(&mut c, Some("k1")).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted);
    assert!(e.message().contains("maximum of 2 sessions"), "{e:?}");
    let (_c2, _) = create(&mut c, Some("k2")).await.unwrap();
    c.close_session(proto::CloseSessionRequest {
        session_id: b.clone(),
        token: tb.clone(),
    })
    .await
    .unwrap();
    create(&mut c, Some("k1")).await.unwrap();

    // Oversized message: refused before it is decoded; the session is untouched.
    let big = proto::PredictRequest {
        session_id: a.clone(),
        token: ta.clone(),
        points: vec![proto::Point { x: 1.0, y: 2.0 }; 4000],
    };
    let e = c.predict(big).await.unwrap_err();
    assert_eq!(e.code(), Code::OutOfRange, "{e:?}");
    assert!(e.message().contains("too large"), "{e:?}");

    // Session rate: burst 6. `a` has spent 1 (close of b spent b's). Scan open = 1, then lines.
    let (tx, resp) = common::start_scan(&mut c, &a, &ta).await;
    let mut rx = resp.unwrap();
    assert!(matches!(
        next(&mut rx).await.unwrap(),
        scan_response::Kind::Opened(_)
    ));
    let mut refused = None;
    for k in 0..6 {
        tx.send(proto::ScanRequest {
            kind: Some(scan_request::Kind::Line(line(k))),
        })
        .await
        .unwrap();
        match next(&mut rx).await.unwrap() {
            scan_response::Kind::Prediction(_) => {}
            scan_response::Kind::Error(e) => {
                refused = Some((k, e));
                break;
            }
            other => panic!("{other:?}"),
        }
    }
    let (k, e) = refused.expect("the rate limit refuses a line");
    assert_eq!(k, 5, "burst 6 = open + 5 lines");
    assert_eq!(e.code, Code::ResourceExhausted as u32);
    assert!(e.message.contains("rate limit exceeded"), "{e:?}");
    assert!(e.message.contains("per session"), "{e:?}");
    let e = predict(&mut c, &a, &ta).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted);
    drop(tx);

    // Key rate: k2 has spent 1 of 6 (one create); list 5 times, then refused.
    for _ in 0..5 {
        c.list_sessions(with_key(proto::ListSessionsRequest {}, Some("k2")))
            .await
            .unwrap();
    }
    let e = c
        .list_sessions(with_key(proto::ListSessionsRequest {}, Some("k2")))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted);
    assert!(e.message().contains("per API key"), "{e:?}");
    // A stranger with a wrong token cannot spend the session's budget: refused as
    // PERMISSION_DENIED, not counted.
    let e = predict(&mut c, &b, "x").await.unwrap_err();
    assert!(matches!(e.code(), Code::NotFound | Code::PermissionDenied));
    let text = srv.service().metrics().render();
    assert!(text.contains("rate_limited"), "{text}");
    srv.shutdown().await;
}

#[tokio::test]
async fn tls_serves_a_client_that_trusts_the_self_signed_certificate() {
    use tonic::transport::{Certificate, ClientTlsConfig};
    let ck = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let cert = ck.cert.pem();
    let srv = server::start(ServeConfig {
        fit_threads: 1,
        tls: Some(TlsIdentity::from_pem(
            cert.clone(),
            ck.signing_key.serialize_pem(),
        )),
        ..ServeConfig::loopback()
    })
    .await
    .unwrap();
    let ch = Channel::from_shared(format!("https://localhost:{}", srv.grpc_addr.port()))
        .unwrap()
        .tls_config(
            ClientTlsConfig::new()
                .ca_certificate(Certificate::from_pem(&cert))
                .domain_name("localhost"),
        )
        .unwrap()
        .connect()
        .await
        .expect("a TLS connection to a trusted certificate");
    let mut c = LearnerClient::new(ch);
    let (id, token) = create(&mut c, None).await.unwrap();
    feed(&mut c, &id, &token, 2).await;
    predict(&mut c, &id, &token).await.unwrap();

    // A plaintext client gets nothing.
    let plain = Channel::from_shared(format!("http://{}", srv.grpc_addr))
        .unwrap()
        .connect_timeout(Duration::from_secs(2))
        .timeout(Duration::from_secs(2))
        .connect()
        .await;
    if let Ok(ch) = plain {
        let mut pc = LearnerClient::new(ch);
        assert!(create(&mut pc, None).await.is_err());
    }
    // A client that does not trust the certificate is refused.
    let other = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let untrusting = Channel::from_shared(format!("https://localhost:{}", srv.grpc_addr.port()))
        .unwrap()
        .tls_config(
            ClientTlsConfig::new()
                .ca_certificate(Certificate::from_pem(other.cert.pem()))
                .domain_name("localhost"),
        )
        .unwrap()
        .connect()
        .await;
    if let Ok(ch) = untrusting {
        assert!(create(&mut LearnerClient::new(ch), None).await.is_err());
    }
    srv.shutdown().await;

    // A key that is not a key: a clear start error, not a panic.
    let e = server::start(ServeConfig {
        tls: Some(TlsIdentity::from_pem(
            cert,
            "-----BEGIN PRIVATE KEY-----\nAAAA\n-----END PRIVATE KEY-----\n",
        )),
        ..ServeConfig::loopback()
    })
    .await
    .unwrap_err();
    assert!(e.to_string().starts_with("TLS"), "{e}");
}

fn random_string(rng: &mut ChaCha8Rng) -> String {
    match rng.random_range(0..4) {
        0 => String::new(),
        1 => (0..rng.random_range(1..80))
            .map(|_| char::from(rng.random_range(b'0'..=b'f')))
            .collect(),
        2 => {
            let bytes: Vec<u8> = (0..rng.random_range(1..300))
                .map(|_| rng.random())
                .collect();
            String::from_utf8_lossy(&bytes).into_owned()
        }
        _ => "\0\u{202e}".repeat(rng.random_range(1..2000)),
    }
}

fn wild(rng: &mut ChaCha8Rng) -> f64 {
    match rng.random_range(0..8) {
        0 => f64::NAN,
        1 => f64::INFINITY,
        2 => f64::NEG_INFINITY,
        3 => f64::MAX * if rng.random() { 1.0 } else { -1.0 },
        4 => 0.0,
        5 => -f64::MIN_POSITIVE,
        _ => rng.random_range(-1e3..1e3),
    }
}

fn random_config(rng: &mut ChaCha8Rng) -> proto::SessionConfig {
    if rng.random_bool(0.5) {
        // Plausible: small, mostly valid, random method and sizes.
        let mut c = config();
        let g = c.grid.as_mut().unwrap();
        g.pixels_per_line = rng.random_range(1..20);
        g.lines = rng.random_range(1..10);
        c.method = rng.random_range(0..8);
        c.active_lines = rng.random_range(0..4);
        c.optimize = Some(rng.random_bool(0.3));
        c.max_evaluations = rng.random_range(1..4);
        c.seed = rng.random();
        if rng.random_bool(0.3) {
            c.initial = None;
        }
        return c;
    }
    let small = rng.random_bool(0.6);
    proto::SessionConfig {
        grid: rng.random_bool(0.9).then(|| proto::GridGeometry {
            pixels_per_line: if small {
                rng.random_range(0..24)
            } else {
                rng.random()
            },
            lines: if small {
                rng.random_range(0..12)
            } else {
                rng.random()
            },
            pitch_x: if small {
                rng.random_range(0.1..3.0)
            } else {
                wild(rng)
            },
            pitch_y: if small {
                rng.random_range(0.1..3.0)
            } else {
                wild(rng)
            },
            origin_x: wild(rng),
            origin_y: if small { 0.0 } else { wild(rng) },
        }),
        dip: rng.random_range(-1..4),
        method: rng.random_range(-1..10),
        kernel: rng.random_range(-1..4),
        active_lines: rng.random_range(0..8),
        inducing_ratio: if small {
            rng.random_range(0.0..1.0)
        } else {
            wild(rng)
        },
        initial: rng.random_bool(0.5).then(|| proto::Hyperparameters {
            length_scales: (0..rng.random_range(0..4))
                .map(|_| {
                    if small {
                        rng.random_range(0.5..5.0)
                    } else {
                        wild(rng)
                    }
                })
                .collect(),
            signal_std: if small { 0.3 } else { wild(rng) },
            noise_std: if small { 0.02 } else { wild(rng) },
            mean: wild(rng),
        }),
        priors: (0..rng.random_range(0..3))
            .map(|_| proto::Prior {
                parameter: ["log_ell", "log_sf", "log_sn", "mean", "bogus", ""]
                    [rng.random_range(0..6)]
                .into(),
                kind: Some(if rng.random() {
                    proto::prior::Kind::Clamped(wild(rng))
                } else {
                    proto::prior::Kind::Gaussian(proto::GaussianPrior {
                        mean: wild(rng),
                        std: wild(rng),
                    })
                }),
            })
            .collect(),
        inducing_inputs: (0..rng.random_range(0..3))
            .map(|_| proto::Point {
                x: wild(rng),
                y: wild(rng),
            })
            .collect(),
        optimize: Some(rng.random_bool(0.3)),
        max_evaluations: rng.random_range(0..4),
        seed: rng.random(),
        sod: None,
        label: random_string(rng),
        feedforward: rng.random_range(-1..4),
        selection_lines: if small {
            rng.random_range(0..70)
        } else {
            rng.random()
        },
        selection_margin: if small {
            rng.random_range(-0.5..1.5)
        } else {
            wild(rng)
        },
        transport_margin_seconds: match rng.random_range(0..3) {
            0 => None,
            1 => Some(rng.random_range(-1.0..12.0)),
            _ => Some(wild(rng)),
        },
        pixel_dwell_s: if small {
            rng.random_range(-0.1..0.2)
        } else {
            wild(rng)
        },
        esc_tau_s: if small {
            rng.random_range(-0.1..0.2)
        } else {
            wild(rng)
        },
        esc_likelihood: rng.random_bool(0.3),
        fit_budget_fraction: if small {
            rng.random_range(-0.2..1.2)
        } else {
            wild(rng)
        },
        selection_linear_margin: if small {
            rng.random_range(-0.2..1.2)
        } else {
            wild(rng)
        },
        bias_min_v: if small {
            rng.random_range(-3.0..1.0)
        } else {
            wild(rng)
        },
        bias_max_v: if small {
            rng.random_range(-1.0..3.0)
        } else {
            wild(rng)
        },
        max_step_v: if small {
            rng.random_range(-0.1..0.5)
        } else {
            wild(rng)
        },
        // Drawn last, so the fields above are drawn as before.
        prior: rng.random_bool(0.1).then(|| proto::PriorMap {
            values: (0..rng.random_range(0..300))
                .map(|_| {
                    if small {
                        rng.random_range(-2.0..2.0)
                    } else {
                        wild(rng)
                    }
                })
                .collect(),
            valid: (0..rng.random_range(0..3) * 100)
                .map(|_| rng.random_bool(0.8))
                .collect(),
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn random_line(rng: &mut ChaCha8Rng, ppl: u32, lines: u32) -> proto::ScanLine {
    let n = if rng.random_bool(0.6) {
        ppl as usize
    } else {
        rng.random_range(0..64)
    };
    proto::ScanLine {
        line_index: if rng.random_bool(0.8) {
            rng.random_range(0..lines.max(1))
        } else {
            rng.random()
        },
        values: (0..n)
            .map(|i| {
                if rng.random_bool(0.9) {
                    -1.0 + 0.01 * i as f64
                } else {
                    wild(rng)
                }
            })
            .collect(),
        valid: if rng.random_bool(0.8) {
            Vec::new()
        } else {
            (0..rng.random_range(0..n + 2))
                .map(|_| rng.random())
                .collect()
        },
        budget_seconds: if rng.random_bool(0.8) { 0.0 } else { wild(rng) },
        feedforward: if rng.random_bool(0.8) {
            Vec::new()
        } else {
            (0..rng.random_range(0..n + 2)).map(|_| wild(rng)).collect()
        },
        ..Default::default()
    }
}

#[tokio::test]
async fn a_seeded_fuzz_run_leaves_the_server_serving_and_other_sessions_intact() {
    let srv = start(
        SecurityConfig::default(),
        Limits {
            max_sessions: 400,
            max_message_bytes: 256 << 10,
            max_points: 2000,
            ..Limits::default()
        },
    )
    .await;
    let mut c = client(srv.grpc_addr).await;
    // The bystander: created and fed before the fuzz.
    let (vid, vtok) = create(&mut c, None).await.unwrap();
    feed(&mut c, &vid, &vtok, 4).await;
    let before = predict(&mut c, &vid, &vtok).await.unwrap();
    let info_before = common::get_session(&mut c, vid.clone(), vtok.clone())
        .await
        .unwrap();

    let mut rng = ChaCha8Rng::seed_from_u64(0x5eed_f022);
    let mut live: Vec<(String, String, u32, u32)> = Vec::new();
    let mut codes = std::collections::BTreeMap::<String, u32>::new();
    let mut note = |r: Result<(), tonic::Status>| {
        let k = match r {
            Ok(()) => "ok".to_string(),
            Err(s) => {
                // INTERNAL would be a server fault (or an h2 reset: an oversized status).
                assert_ne!(s.code(), Code::Internal, "{s:?}");
                format!("{:?}", s.code())
            }
        };
        *codes.entry(k).or_default() += 1;
    };
    for _ in 0..300 {
        match rng.random_range(0..6) {
            0 | 1 => {
                let cfg = random_config(&mut rng);
                let g = cfg.grid.unwrap_or_default();
                let r = c
                    .create_session(proto::CreateSessionRequest {
                        config: Some(cfg),
                        ..Default::default()
                    })
                    .await;
                if let Ok(r) = &r {
                    let r = r.get_ref();
                    live.push((
                        r.session_id.clone(),
                        r.token.clone(),
                        g.pixels_per_line,
                        g.lines,
                    ));
                }
                note(r.map(|_| ()));
            }
            2 => {
                // Predict with random ids/tokens, or a live session with wild points.
                let (id, token) = match live.get(rng.random_range(0..live.len() + 1)) {
                    Some((i, t, _, _)) if rng.random_bool(0.7) => (i.clone(), t.clone()),
                    _ => (random_string(&mut rng), random_string(&mut rng)),
                };
                let points = (0..rng.random_range(0..50))
                    .map(|_| proto::Point {
                        x: wild(&mut rng),
                        y: wild(&mut rng),
                    })
                    .collect();
                let r = c
                    .predict(proto::PredictRequest {
                        session_id: id,
                        token,
                        points,
                    })
                    .await;
                if let Ok(p) = &r {
                    let p = p.get_ref();
                    assert!(
                        p.mean.iter().chain(&p.variance).all(|v| v.is_finite()),
                        "NaN out: {p:?}"
                    );
                }
                note(r.map(|_| ()));
            }
            3 => {
                // A stream: open (maybe wrongly), a few random lines, dropped mid-way.
                let (id, token, ppl, lines) = match live.get(rng.random_range(0..live.len() + 1)) {
                    Some(s) if rng.random_bool(0.8) => s.clone(),
                    _ => (random_string(&mut rng), random_string(&mut rng), 4, 4),
                };
                let (tx, rx) = mpsc::channel(16);
                if rng.random_bool(0.9) {
                    let _ = tx.send(common::open_request(id, token)).await;
                }
                let resp = tokio::time::timeout(WAIT, c.scan(ReceiverStream::new(rx)))
                    .await
                    .expect("scan answers");
                let mut rx = match resp {
                    Ok(r) => r.into_inner(),
                    Err(s) => {
                        note(Err(s));
                        continue;
                    }
                };
                for _ in 0..rng.random_range(0..5) {
                    let kind = match rng.random_range(0..10) {
                        0 => None,
                        1 => Some(scan_request::Kind::Open(proto::OpenScan::default())),
                        _ => Some(scan_request::Kind::Line(random_line(&mut rng, ppl, lines))),
                    };
                    if tx.send(proto::ScanRequest { kind }).await.is_err() {
                        break;
                    }
                }
                // Half the streams are dropped at once, unread (the server must notice); the
                // others half-close and read to the end, which must come (no hung stream).
                if rng.random_bool(0.5) {
                    continue;
                }
                drop(tx);
                loop {
                    match tokio::time::timeout(WAIT, rx.message())
                        .await
                        .expect("stream answers")
                    {
                        Ok(Some(m)) => {
                            if let Some(scan_response::Kind::Prediction(p)) = &m.kind {
                                assert!(p.mean.iter().chain(&p.variance).all(|v| v.is_finite()));
                            }
                            note(Ok(()));
                        }
                        Ok(None) => break,
                        Err(s) => {
                            note(Err(s));
                            break;
                        }
                    }
                }
            }
            4 => {
                let (id, token) = match live.get(rng.random_range(0..live.len() + 1)) {
                    Some((i, t, _, _)) if rng.random() => (i.clone(), t.clone()),
                    _ => (random_string(&mut rng), random_string(&mut rng)),
                };
                let r = common::get_session(&mut c, id, token).await;
                note(r.map(|_| ()));
            }
            _ => {
                // Close: a random session with its token, someone else's, or garbage.
                let r = if live.is_empty() || rng.random_bool(0.3) {
                    c.close_session(proto::CloseSessionRequest {
                        session_id: random_string(&mut rng),
                        token: random_string(&mut rng),
                    })
                    .await
                } else {
                    let i = rng.random_range(0..live.len());
                    let j = rng.random_range(0..live.len());
                    let r = c
                        .close_session(proto::CloseSessionRequest {
                            session_id: live[i].0.clone(),
                            token: live[j].1.clone(),
                        })
                        .await;
                    if r.is_ok() {
                        assert_eq!(i, j, "closed with another session's token");
                        live.swap_remove(i);
                    }
                    r
                };
                note(r.map(|_| ()));
            }
        }
    }
    // Both good and bad requests happened (the fuzz was not all refusals or all accepted).
    assert!(codes.get("ok").copied().unwrap_or(0) > 20, "{codes:?}");
    assert!(
        codes.get("InvalidArgument").copied().unwrap_or(0) > 10,
        "{codes:?}"
    );
    assert!(
        codes.get("PermissionDenied").copied().unwrap_or(0)
            + codes.get("NotFound").copied().unwrap_or(0)
            > 10,
        "{codes:?}"
    );

    assert!(health_serving(srv.grpc_addr).await, "health after the fuzz");
    let after = predict(&mut c, &vid, &vtok).await.unwrap();
    assert_eq!(after.mean, before.mean);
    assert_eq!(after.variance, before.variance);
    assert_eq!(after.model_version, before.model_version);
    let info_after = common::get_session(&mut c, vid.clone(), vtok.clone())
        .await
        .unwrap();
    assert_eq!(info_after.lines_received, info_before.lines_received);
    // And it still learns.
    feed(&mut c, &vid, &vtok, 5).await;
    srv.shutdown().await;
}
