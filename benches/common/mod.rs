//! Set-up shared by the serving benches (`serve`, `pixels`): a session created and its Scan
//! stream opened on a real server over loopback.

use std::net::SocketAddr;

use sqdm_learner::proto::learner_client::LearnerClient;
use sqdm_learner::proto::{self, scan_request};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

/// Creates a session with `config` on the server at `addr` and opens its stream; returns the
/// request sender and the response stream, past the `opened` response.
pub async fn open_scan(
    addr: SocketAddr,
    config: proto::SessionConfig,
) -> (
    mpsc::Sender<proto::ScanRequest>,
    tonic::Streaming<proto::ScanResponse>,
) {
    let mut client = LearnerClient::connect(format!("http://{addr}"))
        .await
        .unwrap();
    let created = client
        .create_session(proto::CreateSessionRequest {
            config: Some(config),
        })
        .await
        .unwrap()
        .into_inner();
    let (tx, req_rx) = mpsc::channel(4);
    tx.send(proto::ScanRequest {
        kind: Some(scan_request::Kind::Open(proto::OpenScan {
            session_id: created.session_id,
            token: created.token,
        })),
    })
    .await
    .unwrap();
    let mut rx = client
        .scan(ReceiverStream::new(req_rx))
        .await
        .unwrap()
        .into_inner();
    rx.message().await.unwrap().expect("the opened response");
    (tx, rx)
}
