//! Set-up shared by the serving benches (`serve`, `pixels`): the R2-size surface and session
//! config, a session created and its Scan stream opened on a real server over loopback, and the
//! quantile both report.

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
            ..Default::default()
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

/// Pixels per line at R2 size.
pub const PPL: u32 = 200;

/// A smooth R2-like surface (a slope and four Gaussian bumps), V at pixel `x` of line `y`.
pub fn surface(x: f64, y: f64) -> f64 {
    let bumps = [
        (40.0, 50.0, 0.3, 18.0),
        (120.0, 90.0, -0.25, 25.0),
        (160.0, 150.0, 0.2, 15.0),
        (70.0, 170.0, 0.15, 20.0),
    ];
    -1.0 + 0.001 * y
        + bumps
            .iter()
            .map(|&(cx, cy, a, w): &(f64, f64, f64, f64)| {
                a * (-((x - cx).powi(2) + (y - cy).powi(2)) / (2.0 * w * w)).exp()
            })
            .sum::<f64>()
}

/// A FITC session of `lines` lines of [`PPL`] pixels at unit pitch, without fits (nothing
/// competes with what the bench measures).
pub fn config(lines: u32) -> proto::SessionConfig {
    proto::SessionConfig {
        grid: Some(proto::GridGeometry {
            pixels_per_line: PPL,
            lines,
            pitch_x: 1.0,
            pitch_y: 1.0,
            origin_x: 0.0,
            origin_y: 0.0,
        }),
        method: proto::Method::Fitc as i32,
        optimize: Some(false),
        ..Default::default()
    }
}

/// The `q` quantile of `v` (sorted in place), nearest rank.
pub fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let i = ((v.len() - 1) as f64 * q).round() as usize;
    v[i]
}
