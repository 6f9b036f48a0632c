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
