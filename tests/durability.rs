//! Crash safety of the real binary with `--data-dir`: SIGKILL in the middle of a scan, restart
//! on the same directory, finish the scan. No acknowledged line may be lost, and the restored
//! session must predict what a session that never crashed predicts (optimize = false and fixed
//! initial hyperparameters make both deterministic), for FITC and for the evolving GP (whose
//! scan-long active set is rebuilt by replaying the stored lines). A corrupt or foreign store is
//! refused at start with a message naming the file.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

mod common;

use sqdm_learner::proto::learner_client::LearnerClient;
use sqdm_learner::proto::{self, scan_request, scan_response};
use sqdm_learner::server::{self, ServeConfig};
use tokio::io::AsyncBufReadExt;
use tokio::sync::mpsc;
use tonic::transport::Channel;

const PPL: u32 = 24;
const LINES: u32 = 14;
/// Lines acknowledged before the crash.
const BEFORE_CRASH: u32 = 8;
const WAIT: Duration = Duration::from_secs(30);

fn surface(x: f64, y: f64) -> f64 {
    -1.0 + 0.003 * y + 0.3 * (-((x - 8.0).powi(2) + (y - 5.0).powi(2)) / 50.0).exp()
        - 0.2 * (-((x - 17.0).powi(2) + (y - 10.0).powi(2)) / 40.0).exp()
}

fn line(k: u32) -> proto::ScanLine {
    proto::ScanLine {
        line_index: k,
        values: (0..PPL)
            .map(|i| surface(f64::from(i), f64::from(k)))
            .collect(),
        valid: Vec::new(),
        budget_seconds: 1.0,
        feedforward: Vec::new(),
        pixel_dwell_s: 0.0,
    }
}

fn config() -> proto::SessionConfig {
    proto::SessionConfig {
        grid: common::grid(PPL, LINES),
        dip: proto::Dip::VMinus as i32,
        method: proto::Method::Fitc as i32,
        initial: Some(proto::Hyperparameters {
            length_scales: vec![4.0],
            signal_std: 0.3,
            noise_std: 0.01,
            mean: -1.0,
        }),
        optimize: Some(false),
        seed: 7,
        label: "durability".into(),
        ..Default::default()
    }
}

/// Where the model is compared: on, between and beyond the grid lines.
fn probe() -> Vec<proto::Point> {
    (0..12)
        .map(|i| proto::Point {
            x: 0.5 + 2.0 * f64::from(i),
            y: 0.3 + 1.25 * f64::from(i),
        })
        .collect()
}

fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sqdm-durability-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// The real binary, its gRPC address taken from its JSON startup log line.
struct Binary {
    child: tokio::process::Child,
    grpc: SocketAddr,
    /// Everything it logged so far.
    log: std::sync::Arc<std::sync::Mutex<String>>,
}

/// The API key the crash run uses; it must never reach a log.
const API_KEY: &str = "durability-api-key-6f1c";

async fn start_binary(data_dir: &Path) -> Binary {
    let mut child = tokio::process::Command::new(env!("CARGO_BIN_EXE_sqdm-learner"))
        .args([
            "serve",
            "--grpc-addr",
            "127.0.0.1:0",
            "--http-addr",
            "127.0.0.1:0",
        ])
        .args(["--log-format", "json", "--fit-threads", "1"])
        .arg("--data-dir")
        .arg(data_dir)
        .env("SQDM_API_KEY", API_KEY)
        .env("RUST_LOG", "debug")
        .stdout(std::process::Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .expect("the binary starts");
    let mut lines = tokio::io::BufReader::new(child.stdout.take().unwrap()).lines();
    let log = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
    let grpc = loop {
        let l = tokio::time::timeout(WAIT, lines.next_line())
            .await
            .expect("a log line in time")
            .unwrap()
            .expect("the binary logs that it serves");
        log.lock().unwrap().push_str(&l);
        let v: serde_json::Value = serde_json::from_str(&l).expect("JSON logs");
        if v["fields"]["message"] == "sqdm-learner serving" {
            break v["fields"]["grpc_addr"].as_str().unwrap().parse().unwrap();
        }
    };
    // Keep draining the log so the child never blocks on a full pipe.
    let sink = log.clone();
    tokio::spawn(async move {
        while let Ok(Some(l)) = lines.next_line().await {
            sink.lock().unwrap().push_str(&l);
        }
    });
    Binary { child, grpc, log }
}

async fn client(addr: SocketAddr) -> LearnerClient<Channel> {
    LearnerClient::connect(format!("http://{addr}"))
        .await
        .expect("connects")
}

/// An open Scan stream.
struct Scan {
    tx: mpsc::Sender<proto::ScanRequest>,
    rx: tonic::Streaming<proto::ScanResponse>,
    opened: proto::ScanOpened,
}

async fn open(c: &mut LearnerClient<Channel>, id: &str, token: &str) -> Scan {
    let (tx, rx, opened) = common::open_scan(c, id, token, WAIT)
        .await
        .expect("scan opens");
    Scan { tx, rx, opened }
}

impl Scan {
    async fn send(&self, k: u32) {
        self.tx
            .send(proto::ScanRequest {
                kind: Some(scan_request::Kind::Line(line(k))),
            })
            .await
            .unwrap();
    }

    /// Sends line `k` and waits for its acknowledgement (the provisional prediction).
    async fn line(&mut self, k: u32) -> proto::LinePrediction {
        self.send(k).await;
        let m = tokio::time::timeout(WAIT, self.rx.message())
            .await
            .expect("acknowledged in time")
            .unwrap()
            .unwrap();
        match m.kind {
            Some(scan_response::Kind::Prediction(p)) => {
                assert_eq!(p.source_line, k);
                assert_eq!(p.kind, proto::PredictionKind::Provisional as i32);
                p
            }
            other => panic!("line {k}: expected a prediction, got {other:?}"),
        }
    }
}

async fn predict(c: &mut LearnerClient<Channel>, id: &str, token: &str) -> proto::PredictResponse {
    c.predict(proto::PredictRequest {
        session_id: id.into(),
        token: token.into(),
        points: probe(),
    })
    .await
    .expect("predicts")
    .into_inner()
}

async fn info(c: &mut LearnerClient<Channel>, id: &str, token: &str) -> proto::SessionInfo {
    common::get_session(c, id, token)
        .await
        .expect("session info")
}

/// Sends the last line (which gets no response: nothing beyond the grid) and waits until the
/// session holds every line.
async fn finish(c: &mut LearnerClient<Channel>, scan: &Scan, id: &str, token: &str) {
    scan.send(LINES - 1).await;
    let t0 = std::time::Instant::now();
    while info(c, id, token).await.lines_received < LINES {
        assert!(t0.elapsed() < WAIT, "the last line never arrived");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

fn assert_close(what: &str, a: &proto::PredictResponse, b: &proto::PredictResponse) {
    assert_eq!(a.mean.len(), b.mean.len());
    for (i, (x, y)) in a.mean.iter().zip(&b.mean).enumerate() {
        assert!((x - y).abs() <= 1e-9, "{what}: mean[{i}] {x} vs {y}");
    }
    for (i, (x, y)) in a.variance.iter().zip(&b.variance).enumerate() {
        assert!((x - y).abs() <= 1e-9, "{what}: variance[{i}] {x} vs {y}");
    }
    assert!(
        (a.noise_variance - b.noise_variance).abs() <= 1e-12,
        "{what}"
    );
}

#[tokio::test]
async fn sigkill_mid_scan_loses_no_acknowledged_line_and_predicts_as_if_uninterrupted() {
    sigkill_mid_scan(config(), "sigkill").await;
}

#[tokio::test]
async fn evolving_gp_after_sigkill_predicts_as_if_uninterrupted() {
    let mut cfg = config();
    cfg.method = proto::Method::SodEvolving as i32;
    cfg.initial = Some(proto::Hyperparameters {
        length_scales: vec![4.0, 40.0],
        ..cfg.initial.unwrap()
    });
    cfg.sod = Some(proto::SodOptions {
        error_threshold: 0.01,
        std_threshold: 0.01,
        ..Default::default()
    });
    let restarted = sigkill_mid_scan(cfg, "sigkill-evolving").await;
    // The rebuilt set reaches below the last two lines: it is not the sliding window.
    assert!(restarted.active_points > 0);
    assert!(
        restarted.active_first_line < restarted.last_line_index - 1,
        "{restarted:?}"
    );
}

/// Runs a scan of `cfg` in process and on the binary with a SIGKILL and restart midway, and
/// checks both predict the same; returns the restored session's info right after the restart.
async fn sigkill_mid_scan(cfg: proto::SessionConfig, name: &str) -> proto::SessionInfo {
    let config = || cfg.clone();
    // The reference: a session that never crashes, in process. Predictions after each line.
    let reference = server::start(ServeConfig {
        fit_threads: 1,
        ..ServeConfig::loopback()
    })
    .await
    .unwrap();
    let mut rc = client(reference.grpc_addr).await;
    let r = rc
        .create_session(proto::CreateSessionRequest {
            config: Some(config()),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let mut rscan = open(&mut rc, &r.session_id, &r.token).await;
    let mut after = Vec::new(); // after[n] = predictions after n + 1 lines
    for k in 0..LINES - 1 {
        rscan.line(k).await;
        after.push(predict(&mut rc, &r.session_id, &r.token).await);
    }
    finish(&mut rc, &rscan, &r.session_id, &r.token).await;
    after.push(predict(&mut rc, &r.session_id, &r.token).await);

    // The crash run.
    let dir = tmp_dir(name);
    let mut bin = start_binary(&dir).await;
    let mut c = client(bin.grpc).await;
    let unauthenticated = c
        .create_session(proto::CreateSessionRequest {
            config: Some(config()),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(unauthenticated.code(), tonic::Code::Unauthenticated);
    let mut req = tonic::Request::new(proto::CreateSessionRequest {
        config: Some(config()),
        ..Default::default()
    });
    req.metadata_mut().insert(
        "authorization",
        format!("Bearer {API_KEY}").parse().unwrap(),
    );
    let s = c.create_session(req).await.unwrap().into_inner();
    let mut scan = open(&mut c, &s.session_id, &s.token).await;
    assert_eq!(scan.opened.lines_received, 0);
    let mut last_version = 0;
    for k in 0..BEFORE_CRASH {
        let p = scan.line(k).await;
        assert!(p.model_version > last_version);
        last_version = p.model_version;
    }
    // One more line in flight, unacknowledged, and SIGKILL at once.
    scan.send(BEFORE_CRASH).await;
    bin.child.start_kill().unwrap();
    let status = tokio::time::timeout(WAIT, bin.child.wait())
        .await
        .unwrap()
        .unwrap();
    assert!(!status.success());
    let first_log = bin.log.lock().unwrap().clone();
    drop(scan);
    drop(c);

    let bin = start_binary(&dir).await;
    let mut c = client(bin.grpc).await;
    let i = info(&mut c, &s.session_id, &s.token).await;
    let held = i.lines_received;
    assert!(
        held == BEFORE_CRASH || held == BEFORE_CRASH + 1,
        "{BEFORE_CRASH} lines were acknowledged, {held} restored"
    );
    assert_eq!(i.last_line_index, held as i32 - 1);
    assert_eq!(
        i.config.as_ref().map(|c| c.label.as_str()),
        Some("durability")
    );
    // Predictions at once, before any new line, equal the uninterrupted session's at that point.
    let restored = predict(&mut c, &s.session_id, &s.token).await;
    assert!(
        restored.model_version > last_version,
        "model version went back: {} after {last_version}",
        restored.model_version
    );
    assert_close(
        "right after the restart",
        &restored,
        &after[held as usize - 1],
    );

    // The client reconnects and resumes after the last line the server holds.
    let mut scan = open(&mut c, &s.session_id, &s.token).await;
    assert_eq!(scan.opened.lines_received, held);
    assert_eq!(scan.opened.last_line_index, held as i32 - 1);
    for k in scan.opened.lines_received..LINES - 1 {
        let p = scan.line(k).await;
        assert!(p.model_version > last_version);
        last_version = p.model_version;
    }
    finish(&mut c, &scan, &s.session_id, &s.token).await;
    let end = predict(&mut c, &s.session_id, &s.token).await;
    assert_close("after the whole scan", &end, &after[LINES as usize - 1]);
    // The token is not lost either: a wrong one is still refused after the restart.
    let wrong = common::get_session(&mut c, s.session_id.clone(), "0".repeat(64))
        .await
        .unwrap_err();
    assert_eq!(wrong.code(), tonic::Code::PermissionDenied);
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(dir.join("sessions.redb"))
            .unwrap()
            .permissions()
            .mode();
        assert_eq!(mode & 0o777, 0o600, "the store holds tokens");
    }
    // Neither the token nor the API key reached a log line (debug level, both runs).
    let logs = first_log + &bin.log.lock().unwrap();
    assert!(logs.contains(&s.session_id), "the logs name the session");
    assert!(!logs.contains(&s.token), "a token leaked into the logs");
    assert!(!logs.contains(API_KEY), "the API key leaked into the logs");
    drop(bin);
    reference.shutdown().await;
    let _ = std::fs::remove_dir_all(&dir);
    i
}

/// Runs the binary on `dir` and expects it to exit non-zero at once; returns its stderr.
async fn refused(dir: &Path) -> String {
    refused_with(&["--data-dir".as_ref(), dir.as_os_str()]).await
}

/// Runs `serve` with `args` and expects it to exit non-zero at once with one `error:` paragraph
/// (no panic, no backtrace although RUST_BACKTRACE is set); returns its stderr.
async fn refused_with(args: &[&std::ffi::OsStr]) -> String {
    let out = tokio::time::timeout(
        WAIT,
        tokio::process::Command::new(env!("CARGO_BIN_EXE_sqdm-learner"))
            .args([
                "serve",
                "--grpc-addr",
                "127.0.0.1:0",
                "--http-addr",
                "127.0.0.1:0",
            ])
            .args(args)
            .env("RUST_BACKTRACE", "1")
            .kill_on_drop(true)
            .output(),
    )
    .await
    .expect("exits in time")
    .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!out.status.success(), "started with {args:?}: {stderr}");
    assert!(
        !stderr.contains("panicked"),
        "a panic, not an error: {stderr}"
    );
    assert!(stderr.starts_with("error: "), "{stderr}");
    assert!(!stderr.contains("backtrace"), "{stderr}");
    stderr
}

#[tokio::test]
async fn a_corrupt_or_foreign_store_file_is_refused_naming_the_file() {
    let dir = tmp_dir("corrupt");
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("sessions.redb");
    let name = file.to_str().unwrap().to_string();

    // Garbage.
    let garbage: Vec<u8> = (0..16_384u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 11) as u8)
        .collect();
    std::fs::write(&file, &garbage).unwrap();
    let e = refused(&dir).await;
    assert!(e.contains(&name) && e.contains("corrupt"), "{e}");

    // Another format (text).
    std::fs::write(&file, b"{\"sessions\": []}\n").unwrap();
    let e = refused(&dir).await;
    assert!(e.contains(&name), "{e}");

    // Another program's redb database.
    std::fs::remove_file(&file).unwrap();
    {
        let db = redb::Database::create(&file).unwrap();
        let w = db.begin_write().unwrap();
        w.open_table(redb::TableDefinition::<&str, u64>::new("counters"))
            .unwrap()
            .insert("x", 1)
            .unwrap();
        w.commit().unwrap();
    }
    let e = refused(&dir).await;
    assert!(e.contains(&name) && e.contains("another program"), "{e}");

    // A valid store whose redb pages were damaged after the header.
    std::fs::remove_file(&file).unwrap();
    {
        let store = sqdm_learner::store::DiskStore::open(&dir).unwrap();
        use sqdm_learner::store::Store;
        let cfg = sqdm_learner::session::SessionConfig::try_from(&config()).unwrap();
        store.create("s", "t", &cfg).unwrap();
    }
    let mut bytes = std::fs::read(&file).unwrap();
    let n = bytes.len();
    for b in &mut bytes[4096.min(n)..] {
        *b ^= 0x5a;
    }
    std::fs::write(&file, &bytes).unwrap();
    let e = refused(&dir).await;
    assert!(e.contains(&name) && e.contains("corrupt"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Flags a server cannot run with are refused at start, naming the flag.
#[tokio::test]
async fn zero_limits_and_a_data_dir_that_is_a_file_are_refused_naming_the_flag() {
    for flag in [
        "--max-sessions",
        "--max-points",
        "--default-max-evaluations",
    ] {
        let e = refused_with(&[flag.as_ref(), "0".as_ref()]).await;
        assert!(e.contains(&format!("{flag} must be >= 1, got 0")), "{e}");
    }
    let file = tmp_dir("data-dir-is-a-file");
    std::fs::write(&file, b"not a directory").unwrap();
    let e = refused(&file).await;
    assert!(e.contains("is a file, not a directory"), "{e}");
    let _ = std::fs::remove_file(&file);
}
