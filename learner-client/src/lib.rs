//! A typed async client of the sqdm-learner gRPC API, over the generated `LearnerClient` of
//! [`sqdm_proto`]: create a session ([`LearnerSession`]), open its Scan stream ([`ScanStream`]),
//! send lines or pixel chunks and read their predictions until a deadline, and close it.
//!
//! ```no_run
//! # async fn scan() -> Result<(), sqdm_learner_client::ClientError> {
//! use std::time::{Duration, Instant};
//! use sqdm_learner_client::{LearnerSession, connect, proto, scan_line};
//!
//! let config = proto::SessionConfig {
//!     grid: Some(proto::GridGeometry { pixels_per_line: 64, lines: 64, pitch_x: 1.0,
//!         pitch_y: 1.0, ..Default::default() }),
//!     ..Default::default()
//! };
//! let session = LearnerSession::create(connect("http://127.0.0.1:50051").await?, config).await?;
//! let mut stream = session.open().await?;
//! stream.send_line(scan_line(0, vec![0.5; 64], 0.2)).await?;
//! let next = stream.next_prediction(1, Instant::now() + Duration::from_millis(200)).await?;
//! # let _ = next; Ok(()) }
//! ```
//!
//! Every call of a session carries its id in [`proto::AFFINITY_HEADER`] (a replica stamps the ids
//! it creates `rN-...`, so a deployment routes the id alone to the session's replica);
//! CreateSession carries the API key, when one is given, as `authorization: Bearer <key>`. A
//! broken stream is re-opened with bounded backoff by [`ScanStream::reopen`] /
//! [`ScanStream::resume`]; the stream keeps the pixel chunks of its line in progress
//! ([`Resend`]) so that a resume sends again the pixels the server lacks. A [`SessionHandle`]
//! (id, token, affinity key) serialises, to attach to the session again later.
#![warn(missing_docs)]

mod connect;
mod error;
mod resend;
mod session;
mod stream;

pub use connect::{ReconnectPolicy, connect};
pub use error::{ClientError, code_name};
pub use resend::Resend;
pub use session::{CreateOptions, LearnerSession, SessionHandle, affinity_key};
pub use sqdm_proto as proto;
pub use stream::{ScanEvent, ScanStream, scan_line};
