//! Setup shared by the integration tests that drive a server's Scan stream over gRPC.
// Each test crate includes this module and uses its own subset of it.
#![allow(dead_code)]

use std::time::Duration;

use sqdm_learner::proto::learner_client::LearnerClient;
use sqdm_learner::proto::{self, scan_request, scan_response};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Streaming;
use tonic::transport::Channel;

/// A `ppl` x `lines` grid at unit pitch from the origin.
pub fn grid(ppl: u32, lines: u32) -> Option<proto::GridGeometry> {
    Some(proto::GridGeometry {
        pixels_per_line: ppl,
        lines,
        pitch_x: 1.0,
        pitch_y: 1.0,
        origin_x: 0.0,
        origin_y: 0.0,
    })
}

/// The `open` message of a Scan stream.
pub fn open_request(id: impl Into<String>, token: impl Into<String>) -> proto::ScanRequest {
    proto::ScanRequest {
        kind: Some(scan_request::Kind::Open(proto::OpenScan {
            session_id: id.into(),
            token: token.into(),
        })),
    }
}

/// Starts a Scan stream with `open` queued: its sender and the response stream (first response
/// unread), or the status the call was refused with.
pub async fn start_scan(
    c: &mut LearnerClient<Channel>,
    id: &str,
    token: &str,
) -> (
    mpsc::Sender<proto::ScanRequest>,
    Result<Streaming<proto::ScanResponse>, tonic::Status>,
) {
    let (tx, rx) = mpsc::channel(16);
    tx.send(open_request(id, token)).await.unwrap();
    let resp = c
        .scan(ReceiverStream::new(rx))
        .await
        .map(|r| r.into_inner());
    (tx, resp)
}

/// [`start_scan`], then its first response within `wait`, which must be `opened` (a status
/// the stream ends with instead is returned; any other message panics).
pub async fn open_scan(
    c: &mut LearnerClient<Channel>,
    id: &str,
    token: &str,
    wait: Duration,
) -> Result<
    (
        mpsc::Sender<proto::ScanRequest>,
        Streaming<proto::ScanResponse>,
        proto::ScanOpened,
    ),
    tonic::Status,
> {
    let (tx, rx) = start_scan(c, id, token).await;
    let mut rx = rx?;
    match tokio::time::timeout(wait, rx.message())
        .await
        .expect("answer in time")?
    {
        Some(proto::ScanResponse {
            kind: Some(scan_response::Kind::Opened(o)),
        }) => Ok((tx, rx, o)),
        other => panic!("expected `opened`, got {other:?}"),
    }
}

/// GetSession.
pub async fn get_session(
    c: &mut LearnerClient<Channel>,
    id: impl Into<String>,
    token: impl Into<String>,
) -> Result<proto::SessionInfo, tonic::Status> {
    c.get_session(proto::GetSessionRequest {
        session_id: id.into(),
        token: token.into(),
    })
    .await
    .map(tonic::Response::into_inner)
}

/// The real `sqdm-learner serve` binary on `data_dir`, with `extra` arguments: on `addr` again
/// after a restart, else on a port of its choosing, read from its JSON "serving" log line (a
/// port picked and released by the test could be taken before the server binds it).
pub async fn start_binary(
    addr: Option<std::net::SocketAddr>,
    data_dir: &std::path::Path,
    extra: &[&str],
) -> (tokio::process::Child, std::net::SocketAddr) {
    use tokio::io::AsyncBufReadExt;
    let grpc = addr.map_or_else(|| "127.0.0.1:0".to_owned(), |a| a.to_string());
    let mut child = tokio::process::Command::new(env!("CARGO_BIN_EXE_sqdm-learner"))
        .args(["serve", "--grpc-addr", &grpc])
        .args(["--http-addr", "127.0.0.1:0", "--log-format", "json"])
        .args(["--fit-threads", "1"])
        .args(extra)
        .arg("--data-dir")
        .arg(data_dir)
        .stdout(std::process::Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .expect("the binary starts");
    let mut lines = tokio::io::BufReader::new(child.stdout.take().unwrap()).lines();
    let grpc = loop {
        let l = tokio::time::timeout(Duration::from_secs(30), lines.next_line())
            .await
            .expect("a log line in time")
            .unwrap()
            .expect("the binary logs that it serves");
        let v: serde_json::Value = serde_json::from_str(&l).expect("JSON logs");
        if v["fields"]["message"] == "sqdm-learner serving" {
            break v["fields"]["grpc_addr"].as_str().unwrap().parse().unwrap();
        }
    };
    tokio::spawn(async move { while let Ok(Some(_)) = lines.next_line().await {} });
    (child, grpc)
}
