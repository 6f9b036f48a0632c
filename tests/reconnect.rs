//! The Rust client (`sqdm_learner_client::LearnerSession`) rides out a server restart: the real
//! binary on its `--data-dir` is SIGKILLed by PID in the middle of a scan and started again on
//! the same address; the session re-opens its Scan stream with bounded backoff, resends the
//! lines after `ScanOpened.lines_received`, and the scan finishes with every line held.

use std::net::SocketAddr;
use std::path::Path;
use std::time::{Duration, Instant};

mod common;

use sqdm_learner::proto;
use sqdm_learner_client::{
    self as client, ClientError, LearnerSession, ReconnectPolicy, ScanStream, SessionHandle,
    scan_line,
};

const PPL: u32 = 16;
const LINES: u32 = 12;
const WAIT: Duration = Duration::from_secs(30);

fn line(k: u32) -> proto::ScanLine {
    let v = (0..PPL)
        .map(|i| -0.6 + 0.03 * (f64::from(i) / 6.0 + f64::from(k) / 3.0).sin())
        .collect();
    scan_line(k, v, 1.0)
}

fn config() -> proto::SessionConfig {
    proto::SessionConfig {
        grid: common::grid(PPL, LINES),
        dip: proto::Dip::VMinus as i32,
        method: proto::Method::Fitc as i32,
        optimize: Some(false),
        ..Default::default()
    }
}

/// The real binary as replica r0 on `data_dir` (on `addr` again after a restart).
async fn start(addr: Option<SocketAddr>, data_dir: &Path) -> (tokio::process::Child, SocketAddr) {
    common::start_binary(addr, data_dir, &["--replica-id", "r0"]).await
}

/// Waits for the provisional prediction of `target`.
async fn ack(s: &mut ScanStream, target: u32) -> Result<(), ClientError> {
    let p = s
        .next_prediction(target, Instant::now() + WAIT)
        .await?
        .expect("a prediction in time");
    assert_eq!(p.target_line, target);
    Ok(())
}

#[tokio::test]
async fn a_scan_resumes_after_the_server_is_killed_and_restarted_on_its_data_dir() {
    let dir = std::env::temp_dir().join(format!("sqdm-reconnect-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (mut server, addr) = start(None, &dir).await;
    let url = format!("http://{addr}");
    let mut session = LearnerSession::create(client::connect(&url).await.unwrap(), config())
        .await
        .unwrap();
    assert!(session.id().starts_with("r0-"), "{}", session.id());
    let mut s = session.open().await.unwrap();
    let mut sent = Vec::new();
    for k in 0..5 {
        s.send_line(line(k)).await.unwrap();
        sent.push(line(k));
        ack(&mut s, k + 1).await.unwrap();
    }

    // SIGKILL by PID; line 5 goes into the dead stream.
    let pid = server.id().expect("running") as libc::pid_t;
    // SAFETY: kill(2) on our own child's PID.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
    server.wait().await.unwrap();
    let _ = s.send_line(line(5)).await;
    sent.push(line(5));
    let broke = ack(&mut s, 6).await.unwrap_err();
    assert!(broke.is_transient(), "{broke}");

    // With the server away, the bounded backoff gives up.
    let short = ReconnectPolicy {
        deadline: Duration::from_millis(600),
        ..ReconnectPolicy::default()
    };
    let e = s.reopen(&short).await.unwrap_err();
    assert!(
        matches!(e, ClientError::ReconnectFailed { attempts, .. } if attempts >= 2),
        "{e}"
    );

    // Back on its data dir 0.5 s later, while the client is already retrying.
    let restart = {
        let dir = dir.clone();
        tokio::spawn(async move {
            tokio::time::sleep(Duration::from_millis(500)).await;
            start(Some(addr), &dir).await.0
        })
    };
    let opened = s.resume(&ReconnectPolicy::default(), &sent).await.unwrap();
    let mut server = restart.await.unwrap();
    assert_eq!(
        opened.lines_received, 5,
        "lines 0-4 were acknowledged before the kill"
    );
    ack(&mut s, 6).await.unwrap();
    for k in 6..LINES - 1 {
        s.send_line(line(k)).await.unwrap();
        ack(&mut s, k + 1).await.unwrap();
    }
    s.send_line(line(LINES - 1)).await.unwrap();
    let deadline = Instant::now() + WAIT;
    let info = loop {
        let info = session.info().await.unwrap();
        if info.lines_received == LINES || Instant::now() > deadline {
            break info;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert_eq!(info.lines_received, LINES, "every line is held");
    // A session that is gone is not transient: reopen says so at once.
    drop(s);
    session.close().await.unwrap();
    let gone = LearnerSession::attach(
        client::connect(&url).await.unwrap(),
        SessionHandle::new(info.session_id.clone(), "0".repeat(64)),
    );
    let e = gone
        .open_with(&ReconnectPolicy::default())
        .await
        .unwrap_err();
    assert!(!e.is_transient(), "{e}");
    server.start_kill().unwrap();
    let _ = server.wait().await;
    let _ = std::fs::remove_dir_all(&dir);
}
