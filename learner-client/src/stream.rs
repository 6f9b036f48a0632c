//! A session's Scan stream: lines and pixel chunks sent, the server's answers read until a
//! deadline, and re-opened and resumed after a break ([`ScanStream::reopen`],
//! [`ScanStream::resume`]) with the pixels of the line in progress sent again ([`crate::resend`]).

use std::time::Instant;

use sqdm_proto::learner_client::LearnerClient;
use sqdm_proto::{self as proto, PredictionKind, scan_request, scan_response};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;

use crate::error::scan_error_code;
use crate::resend::{PixelBuffer, Resend};
use crate::session::with_metadata;
use crate::{ClientError, ReconnectPolicy, SessionHandle};

/// Requests queued on a Scan stream before a send waits (one line is in flight at a time in the
/// simulation; the tests send a few ahead).
const STREAM_QUEUE: usize = 16;

/// One response of a Scan stream after `opened`.
#[derive(Clone, Debug, PartialEq)]
pub enum ScanEvent {
    /// A provisional or refined prediction.
    Prediction(proto::LinePrediction),
    /// A rejected line (or no model for it).
    Error(proto::ScanError),
    /// The grid's last line was stored.
    LastLine(proto::LastLineStored),
    /// The answer to a pixel chunk (pixelwise streaming).
    Pixels(proto::PixelPrediction),
}

/// The open Scan stream of a session, from [`LearnerSession::open`](crate::LearnerSession::open).
/// It keeps the pixel chunks of its line in progress until the line is acknowledged, so that a
/// [`resume`](Self::resume) after a break sends again what the server lacks.
pub struct ScanStream {
    client: LearnerClient<Channel>,
    handle: SessionHandle,
    /// The stream's two halves; `None` after [`ScanStream::disconnect`] until a re-open.
    live: Option<Halves>,
    opened: proto::ScanOpened,
    /// The chunks of the line in progress (and a line they completed, until acknowledged).
    pixels: PixelBuffer,
}

impl std::fmt::Debug for ScanStream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ScanStream")
            .field("handle", &self.handle)
            .field("opened", &self.opened)
            .finish_non_exhaustive()
    }
}

/// What a Scan stream sends on and reads from.
struct Halves {
    tx: mpsc::Sender<proto::ScanRequest>,
    rx: tonic::Streaming<proto::ScanResponse>,
}

/// The halves of a freshly opened stream and its `opened`.
type Opened = (Halves, proto::ScanOpened);

/// Opens the Scan stream of `handle`'s session and waits for `opened`.
async fn open_once(
    client: &mut LearnerClient<Channel>,
    handle: &SessionHandle,
) -> Result<Opened, ClientError> {
    let (tx, rx) = mpsc::channel(STREAM_QUEUE);
    let open = proto::ScanRequest {
        kind: Some(scan_request::Kind::Open(proto::OpenScan {
            session_id: handle.session_id.clone(),
            token: handle.token.clone(),
        })),
    };
    // The receiver is alive (it is ours until `scan` takes it): this cannot fail.
    tx.send(open).await.map_err(|_| ClientError::StreamClosed)?;
    let req = with_metadata(ReceiverStream::new(rx), &handle.affinity, None)?;
    let mut rx = client
        .scan(req)
        .await
        .map_err(ClientError::status("Scan"))?
        .into_inner();
    let first = rx
        .message()
        .await
        .map_err(ClientError::status("Scan open"))?;
    match first {
        Some(proto::ScanResponse {
            kind: Some(scan_response::Kind::Opened(o)),
        }) => Ok((Halves { tx, rx }, o)),
        None => Err(ClientError::StreamClosed),
        Some(other) => Err(ClientError::NotOpened(format!("{other:?}"))),
    }
}

/// [`open_once`] after transient failures, waiting `policy`'s backoff between attempts, each
/// attempt bounded by what is left of the policy's deadline.
async fn open_retrying(
    client: &mut LearnerClient<Channel>,
    handle: &SessionHandle,
    policy: &ReconnectPolicy,
) -> Result<Opened, ClientError> {
    let start = Instant::now();
    let mut attempts = 0;
    loop {
        attempts += 1;
        let left = policy.deadline.saturating_sub(start.elapsed());
        let err = match tokio::time::timeout(left, open_once(client, handle)).await {
            Ok(Ok(o)) => return Ok(o),
            Ok(Err(e)) if !e.is_transient() => return Err(e),
            Ok(Err(e)) => e,
            Err(_) => ClientError::Status {
                call: "Scan open",
                status: Box::new(tonic::Status::deadline_exceeded(
                    "no ScanOpened before the reconnect deadline",
                )),
            },
        };
        let wait = policy.delay(attempts);
        if attempts >= policy.max_attempts || start.elapsed() + wait >= policy.deadline {
            return Err(ClientError::ReconnectFailed {
                attempts,
                elapsed: start.elapsed(),
                last: Box::new(err),
            });
        }
        tokio::time::sleep(wait).await;
    }
}

impl ScanStream {
    pub(crate) async fn open(
        mut client: LearnerClient<Channel>,
        handle: SessionHandle,
    ) -> Result<Self, ClientError> {
        let (halves, opened) = open_once(&mut client, &handle).await?;
        Ok(Self::from_parts(client, handle, halves, opened))
    }

    pub(crate) async fn open_with(
        mut client: LearnerClient<Channel>,
        handle: SessionHandle,
        policy: &ReconnectPolicy,
    ) -> Result<Self, ClientError> {
        let (halves, opened) = open_retrying(&mut client, &handle, policy).await?;
        Ok(Self::from_parts(client, handle, halves, opened))
    }

    fn from_parts(
        client: LearnerClient<Channel>,
        handle: SessionHandle,
        halves: Halves,
        opened: proto::ScanOpened,
    ) -> Self {
        Self {
            client,
            handle,
            live: Some(halves),
            opened,
            pixels: PixelBuffer::default(),
        }
    }

    /// What the server held when the stream (last) opened: lines the session holds, the line
    /// in progress: where a resumed scan goes on.
    pub fn opened(&self) -> &proto::ScanOpened {
        &self.opened
    }

    /// The session the stream is on.
    pub fn handle(&self) -> &SessionHandle {
        &self.handle
    }

    /// Re-opens the stream after a transient failure ([`ClientError::is_transient`]), waiting
    /// `policy`'s backoff between attempts, each attempt bounded by what is left of the
    /// policy's deadline. The new `ScanOpened.lines_received` says how many lines the session
    /// holds: resend the lines from there (see [`Self::resume`]). An error that is not transient
    /// (the session is gone, the token is wrong) is returned at once. The pixels kept stay kept.
    pub async fn reopen(
        &mut self,
        policy: &ReconnectPolicy,
    ) -> Result<proto::ScanOpened, ClientError> {
        self.live = None;
        let (halves, opened) = open_retrying(&mut self.client, &self.handle, policy).await?;
        (self.live, self.opened) = (Some(halves), opened.clone());
        Ok(opened)
    }

    /// [`reopen`](Self::reopen), then sends again every line of `sent` (the lines sent so far,
    /// in any order) at or past `ScanOpened.lines_received`, in index order, then the pixels
    /// sent by [`send_pixels`](Self::send_pixels) that the server lacks ([`Self::resend_pixels`]):
    /// the session then holds every line and every pixel of the line in progress, as if the
    /// stream had never broken. Their predictions arrive on the stream like any others
    /// (`next_prediction` skips those of other lines; the resent pixels get one
    /// `PixelPrediction`, unless their last chunk asked for none).
    pub async fn resume(
        &mut self,
        policy: &ReconnectPolicy,
        sent: &[proto::ScanLine],
    ) -> Result<proto::ScanOpened, ClientError> {
        let opened = self.reopen(policy).await?;
        let mut again: Vec<&proto::ScanLine> = sent
            .iter()
            .filter(|l| l.line_index >= opened.lines_received)
            .collect();
        again.sort_by_key(|l| l.line_index);
        for l in again {
            self.send_line(l.clone()).await?;
        }
        self.resend_pixels(&opened).await?;
        Ok(opened)
    }

    /// Sends again what the server that answered `opened` lacks of the chunks sent: a line they
    /// completed that is not acknowledged yet (as a `line`, unless `opened.lines_received` is
    /// past it), then the pixels of the line in progress from `opened.pixels_received` (from
    /// pixel 0 when the server holds none of it, e.g. after a restart), as one chunk. Returns
    /// what it sent. [`Self::resume`] calls it; call it yourself after [`Self::reopen`].
    pub async fn resend_pixels(
        &mut self,
        opened: &proto::ScanOpened,
    ) -> Result<Resend, ClientError> {
        let r = self.pixels.resend(opened);
        if let Some(l) = &r.line
            && l.line_index >= opened.lines_received
        {
            self.send_request(scan_request::Kind::Line(l.clone()))
                .await?;
        }
        if let Some(c) = &r.chunk {
            self.send_request(scan_request::Kind::Pixels(c.clone()))
                .await?;
        }
        Ok(r)
    }

    /// Ends the stream's connection now, as a client that goes away does (the session and the
    /// pixels kept stay): every later call is [`ClientError::StreamClosed`], a transient error,
    /// until [`reopen`](Self::reopen) or [`resume`](Self::resume).
    pub fn disconnect(&mut self) {
        self.live = None;
    }

    async fn send_request(&mut self, kind: scan_request::Kind) -> Result<(), ClientError> {
        let live = self.live.as_mut().ok_or(ClientError::StreamClosed)?;
        live.tx
            .send(proto::ScanRequest { kind: Some(kind) })
            .await
            .map_err(|_| ClientError::StreamClosed)
    }

    /// Sends one line (it replaces any pixels kept for its index).
    pub async fn send_line(&mut self, line: proto::ScanLine) -> Result<(), ClientError> {
        self.pixels.line_sent(line.line_index);
        self.send_request(scan_request::Kind::Line(line)).await
    }

    /// Sends one pixel chunk (pixelwise streaming). The chunk is kept until its line is
    /// acknowledged, so that [`Self::resume`] can send it again.
    pub async fn send_pixels(&mut self, chunk: proto::ScanPixels) -> Result<(), ClientError> {
        self.pixels.sent(&chunk, self.opened.pixels_per_line);
        self.send_request(scan_request::Kind::Pixels(chunk)).await
    }

    /// The next response of the stream, or `None` once `deadline` has passed. A stream that
    /// ends is [`ClientError::StreamClosed`], or the status it ended with.
    pub async fn next_event(
        &mut self,
        deadline: Instant,
    ) -> Result<Option<ScanEvent>, ClientError> {
        let deadline = tokio::time::Instant::from_std(deadline);
        loop {
            let live = self.live.as_mut().ok_or(ClientError::StreamClosed)?;
            let msg = match tokio::time::timeout_at(deadline, live.rx.message()).await {
                Err(_) => return Ok(None),
                Ok(m) => m.map_err(ClientError::status("Scan"))?,
            };
            let kind = msg.ok_or(ClientError::StreamClosed)?.kind;
            // A line's acknowledgement: the chunks that completed it are stored. (A ScanError
            // naming the line may be a chunk's, sent before the line's commit: it is not one.)
            match &kind {
                Some(scan_response::Kind::Prediction(p))
                    if p.kind() == PredictionKind::Provisional =>
                {
                    self.pixels.acknowledged(p.source_line);
                }
                Some(scan_response::Kind::LastLine(l)) => self.pixels.acknowledged(l.line_index),
                _ => {}
            }
            return Ok(Some(match kind {
                Some(scan_response::Kind::Prediction(p)) => ScanEvent::Prediction(p),
                Some(scan_response::Kind::Error(e)) => ScanEvent::Error(e),
                Some(scan_response::Kind::LastLine(l)) => ScanEvent::LastLine(l),
                Some(scan_response::Kind::PixelPrediction(p)) => ScanEvent::Pixels(p),
                // A second `opened` or an empty response carries nothing for us.
                Some(scan_response::Kind::Opened(_)) | None => continue,
            }));
        }
    }

    /// The next prediction of line `target_line` (provisional or refined), or `None` once
    /// `deadline` has passed. Late answers about other lines are skipped; a rejection of the
    /// line that predicts `target_line` is [`ClientError::LineRejected`].
    pub async fn next_prediction(
        &mut self,
        target_line: u32,
        deadline: Instant,
    ) -> Result<Option<proto::LinePrediction>, ClientError> {
        while let Some(event) = self.next_event(deadline).await? {
            match event {
                ScanEvent::Prediction(p) if p.target_line == target_line => return Ok(Some(p)),
                ScanEvent::Error(e) if target_line.checked_sub(1) == Some(e.line_index) => {
                    return Err(ClientError::LineRejected {
                        line_index: e.line_index,
                        code: scan_error_code(e.code),
                        message: e.message,
                    });
                }
                _ => {}
            }
        }
        Ok(None)
    }
}

/// `line_index` with `values` and a budget, every pixel valid.
pub fn scan_line(line_index: u32, values: Vec<f64>, budget_seconds: f64) -> proto::ScanLine {
    proto::ScanLine {
        line_index,
        values,
        valid: vec![],
        budget_seconds,
        feedforward: vec![],
        pixel_dwell_s: 0.0,
    }
}
