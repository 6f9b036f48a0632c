//! A typed async client of one learner session: create it, open its Scan stream, send lines and
//! wait for their predictions until a deadline.
//!
//! The simulation (`sqdm-client`'s learner feedforward), the load test and the tests all speak
//! this sequence; it is written here once, over the generated [`LearnerClient`]. Every call of a
//! session carries its id in [`AFFINITY_HEADER`] (a replica stamps the ids it creates `rN-...`,
//! so a deployment routes the id alone to the session's replica); CreateSession carries the API
//! key, when one is given, as `authorization: Bearer <key>`. A broken Scan stream is re-opened
//! with bounded backoff by [`LearnerSession::reopen`] / [`LearnerSession::resume`]; the session
//! keeps the pixel chunks of its line in progress ([`resend`]) so that a resume sends again the
//! pixels the server lacks.

mod resend;

use std::time::{Duration, Instant};

use thiserror::Error;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::MetadataValue;
use tonic::transport::{Channel, Endpoint};

use crate::proto::learner_client::LearnerClient;
use crate::proto::{self, PredictionKind, scan_request, scan_response};
use crate::service::AFFINITY_HEADER;
use resend::PixelBuffer;
pub use resend::Resend;

/// Largest gRPC message either way (an R2-size line with its variance is far below it).
const MAX_MESSAGE_BYTES: usize = 64 << 20;

/// Requests queued on a Scan stream before `send_line` waits (one line is in flight at a time
/// in the simulation; the tests send a few ahead).
const STREAM_QUEUE: usize = 16;

/// What a learner call or stream failed with.
#[derive(Debug, Error)]
pub enum ClientError {
    /// The address has no `http://` or `https://` (tonic would say only "scheme is missing").
    #[error(
        "the learner address {url:?} has no scheme: write http://{url} (or https://{url} if the \
         learner runs with --tls-cert)"
    )]
    NoScheme {
        /// The address given.
        url: String,
    },
    /// The URL is not a gRPC endpoint.
    #[error("learner URL {url:?}: {source}")]
    Url {
        /// The URL given.
        url: String,
        /// Why tonic refused it.
        source: tonic::transport::Error,
    },
    /// No connection could be made.
    #[error("cannot connect to the learner at {url}: {cause}")]
    Connect {
        /// The URL given.
        url: String,
        /// What failed, with what to try (from the transport error's chain).
        cause: String,
        /// The transport's error (not a `source`: `cause` already says what its chain does).
        transport: tonic::transport::Error,
    },
    /// The API key cannot be sent as gRPC metadata (it must be visible ASCII).
    #[error("the API key is not valid gRPC metadata (visible ASCII only)")]
    ApiKey,
    /// The affinity key cannot be sent as gRPC metadata.
    #[error("the affinity key {0:?} is not valid gRPC metadata")]
    AffinityKey(String),
    /// A call was refused or failed.
    #[error("{call}: {}", describe_status(status))]
    Status {
        /// The RPC (or stream step) that failed.
        call: &'static str,
        /// The server's or the transport's status (boxed: it is large).
        status: Box<tonic::Status>,
    },
    /// The stream's first response was not `opened`.
    #[error("expected ScanOpened as the first response of the stream, got {0}")]
    NotOpened(String),
    /// The server ended the Scan stream without a status.
    #[error("the server closed the scan stream")]
    StreamClosed,
    /// A stream call before `open` (or after `close`).
    #[error("the scan stream is not open: call `open` first")]
    NotOpen,
    /// Re-opening the Scan stream failed for as long as the reconnect policy allowed.
    #[error(
        "could not re-open the scan stream: {attempts} attempts in {elapsed:.1?}, last: {last}"
    )]
    ReconnectFailed {
        /// Open attempts made.
        attempts: u32,
        /// From the first attempt to giving up.
        elapsed: Duration,
        /// The last attempt's error.
        last: Box<ClientError>,
    },
    /// The server rejected the line (or built no model for it); the stream stays open.
    #[error("line {line_index} rejected (code {code}): {message}")]
    LineRejected {
        /// The offending line.
        line_index: u32,
        /// A google.rpc.Code value.
        code: u32,
        /// The server's message (it names the field).
        message: String,
    },
}

impl ClientError {
    fn status(call: &'static str) -> impl FnOnce(tonic::Status) -> ClientError {
        move |s| ClientError::Status {
            call,
            status: Box::new(s),
        }
    }

    /// A failure of the way to the server, not the server's verdict: no connection, UNAVAILABLE
    /// (a replica down: the router says so), a stream reset in transit (a killed server or
    /// proxy ends it with RST_STREAM, seen as INTERNAL or UNKNOWN), or a stream the server ended
    /// without a status (a draining server). Re-opening the session may cure it; NOT_FOUND,
    /// PERMISSION_DENIED and the like it will not.
    pub fn is_transient(&self) -> bool {
        match self {
            ClientError::Connect { .. } | ClientError::StreamClosed => true,
            ClientError::Status { status, .. } => status_is_transient(status),
            _ => false,
        }
    }
}

fn status_is_transient(s: &tonic::Status) -> bool {
    use tonic::Code;
    match s.code() {
        Code::Unavailable => true,
        Code::Internal | Code::Unknown | Code::Cancelled => {
            let m = s.message().to_ascii_lowercase();
            [
                "rst_stream",
                "stream removed",
                "h2 protocol error",
                "stream error",
                "connection reset",
                "broken pipe",
                "goaway",
                "transport error",
                "error reading a body",
                // hyper cancels a request whose connection died (seen re-opening the stream
                // right after a server was killed): CANCELLED "operation was canceled".
                "operation was canceled",
                "connection closed",
            ]
            .iter()
            .any(|k| m.contains(k))
        }
        _ => false,
    }
}

/// Bounded exponential backoff for re-opening a broken Scan stream: the n-th wait is
/// `min(max_delay, initial_delay * multiplier^(n-1))`; give up after `max_attempts` attempts or
/// once `deadline` has passed since the stream broke, whichever comes first. The same shape and
/// defaults as the Python package's `ReconnectPolicy`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReconnectPolicy {
    /// The first wait.
    pub initial_delay: Duration,
    /// Growth per attempt (>= 1).
    pub multiplier: f64,
    /// The longest wait.
    pub max_delay: Duration,
    /// Attempts at most (0 = never reconnect).
    pub max_attempts: u32,
    /// From the break to giving up.
    pub deadline: Duration,
}

impl Default for ReconnectPolicy {
    fn default() -> Self {
        Self {
            initial_delay: Duration::from_millis(100),
            multiplier: 2.0,
            max_delay: Duration::from_secs(2),
            max_attempts: 20,
            deadline: Duration::from_secs(30),
        }
    }
}

impl ReconnectPolicy {
    /// The wait before attempt `n` (1-based) after a failed one.
    pub fn delay(&self, n: u32) -> Duration {
        let f = self
            .multiplier
            .max(1.0)
            .powi(n.saturating_sub(1).min(64) as i32);
        let d = self.initial_delay.as_secs_f64() * f;
        Duration::from_secs_f64(d.min(self.max_delay.as_secs_f64()).max(0.0))
    }
}

/// Connects a gRPC client to `url` (e.g. `http://127.0.0.1:50051`), with message limits large
/// enough for any grid the server accepts.
pub async fn connect(url: &str) -> Result<LearnerClient<Channel>, ClientError> {
    if !url.contains("://") {
        return Err(ClientError::NoScheme {
            url: url.to_string(),
        });
    }
    let endpoint = Endpoint::from_shared(url.to_string()).map_err(|source| ClientError::Url {
        url: url.to_string(),
        source,
    })?;
    let channel = endpoint
        .connect()
        .await
        .map_err(|transport| ClientError::Connect {
            url: url.to_string(),
            cause: describe_connect(url, &transport),
            transport,
        })?;
    Ok(LearnerClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES))
}

/// The innermost cause of a failed connection, said for a person at the microscope PC, with what
/// to try. tonic's own message is only "transport error"; the reason is in its source chain.
fn describe_connect(url: &str, e: &tonic::transport::Error) -> String {
    use std::error::Error as _;
    let mut io_kind = None;
    let mut innermost = e.to_string();
    let mut cur: Option<&(dyn std::error::Error + 'static)> = e.source();
    while let Some(c) = cur {
        if let Some(io) = c.downcast_ref::<std::io::Error>() {
            io_kind = Some(io.kind());
        }
        innermost = c.to_string();
        cur = c.source();
    }
    let tls = url.starts_with("https://");
    use std::io::ErrorKind as K;
    match io_kind {
        Some(K::ConnectionRefused) => format!(
            "connection refused ({innermost}): no learner listens there; start one \
             (`sqdm-learner serve`, default 127.0.0.1:50051) or check the host and port"
        ),
        Some(K::TimedOut) => {
            format!("timed out ({innermost}): check the address, the network and any firewall")
        }
        Some(K::ConnectionReset | K::ConnectionAborted | K::UnexpectedEof) => format!(
            "the server closed the connection ({innermost}): {}",
            if tls {
                "it may not speak TLS: try http:// instead of https://"
            } else {
                "if it uses TLS (--tls-cert), use https://"
            }
        ),
        _ if innermost.contains("dns") || innermost.contains("lookup") => {
            format!("cannot resolve the host ({innermost}): check its name")
        }
        _ if tls && (innermost.contains("certificate") || innermost.contains("tls")) => format!(
            "TLS failed ({innermost}): check the server's certificate and that it runs with \
             --tls-cert"
        ),
        _ => innermost,
    }
}

/// A status with a hint for the codes a user can act on.
fn describe_status(s: &tonic::Status) -> String {
    use tonic::Code;
    let hint = match s.code() {
        Code::Unauthenticated => {
            " (the server requires an API key: send `authorization: Bearer <key>`)"
        }
        Code::PermissionDenied => " (the API key or the session token is wrong)",
        Code::Unavailable => {
            " (the learner is not reachable: is it running, and is the address right? If it \
             uses TLS, use https://; if not, http://)"
        }
        Code::DeadlineExceeded => " (the learner did not answer in time)",
        _ => "",
    };
    format!("{}: {}{hint}", code_name(s.code()), s.message())
}

fn code_name(c: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match c {
        Ok => "OK",
        Cancelled => "CANCELLED",
        Unknown => "UNKNOWN",
        InvalidArgument => "INVALID_ARGUMENT",
        DeadlineExceeded => "DEADLINE_EXCEEDED",
        NotFound => "NOT_FOUND",
        AlreadyExists => "ALREADY_EXISTS",
        PermissionDenied => "PERMISSION_DENIED",
        ResourceExhausted => "RESOURCE_EXHAUSTED",
        FailedPrecondition => "FAILED_PRECONDITION",
        Aborted => "ABORTED",
        OutOfRange => "OUT_OF_RANGE",
        Unimplemented => "UNIMPLEMENTED",
        Internal => "INTERNAL",
        Unavailable => "UNAVAILABLE",
        DataLoss => "DATA_LOSS",
        Unauthenticated => "UNAUTHENTICATED",
    }
}

/// A fresh random affinity key (128-bit hex: valid as a session id and as metadata).
pub fn affinity_key() -> String {
    format!("{:032x}", rand::random::<u128>())
}

/// How a session is created besides its config.
#[derive(Clone, Debug, Default)]
pub struct CreateOptions {
    /// Sent as `authorization: Bearer <key>` on CreateSession (servers started with API keys
    /// need it; session calls do not, the token is the capability).
    pub api_key: Option<String>,
    /// The affinity key (and so the session id); `None` = a fresh random one.
    pub affinity_key: Option<String>,
}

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

/// A prediction and when it arrived, measured from the moment its line was sent.
#[derive(Clone, Debug, PartialEq)]
pub struct Timed {
    /// From sending the line to receiving this.
    pub after: Duration,
    /// The prediction.
    pub prediction: proto::LinePrediction,
}

/// What the server answered about one line before the deadline.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LineAnswers {
    /// The provisional prediction of the next line, if it came in time.
    pub provisional: Option<Timed>,
    /// The refined prediction, if it came in time (waiting stops at it).
    pub refined: Option<Timed>,
    /// The line was rejected (waiting stops at it: no prediction will follow).
    pub rejected: Option<proto::ScanError>,
}

impl LineAnswers {
    /// The best prediction: the refined one, else the provisional one.
    pub fn best(&self) -> Option<&Timed> {
        self.refined.as_ref().or(self.provisional.as_ref())
    }
}

struct ScanStream {
    tx: mpsc::Sender<proto::ScanRequest>,
    rx: tonic::Streaming<proto::ScanResponse>,
}

/// One session on a learner: created (or attached to), then its Scan stream opened, lines sent,
/// predictions awaited with a deadline, and closed.
pub struct LearnerSession {
    client: LearnerClient<Channel>,
    affinity: String,
    session_id: String,
    token: String,
    stream: Option<ScanStream>,
    opened: Option<proto::ScanOpened>,
    /// The chunks of the line in progress (and a line they completed, until acknowledged).
    pixels: PixelBuffer,
}

impl std::fmt::Debug for LearnerSession {
    // The token is the session's capability: never printed.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LearnerSession")
            .field("session_id", &self.session_id)
            .field("open", &self.stream.is_some())
            .finish_non_exhaustive()
    }
}

fn with_metadata<T>(
    msg: T,
    affinity: &str,
    api_key: Option<&str>,
) -> Result<tonic::Request<T>, ClientError> {
    let mut req = tonic::Request::new(msg);
    let v = MetadataValue::try_from(affinity)
        .map_err(|_| ClientError::AffinityKey(affinity.to_string()))?;
    req.metadata_mut().insert(AFFINITY_HEADER, v);
    if let Some(key) = api_key {
        let v =
            MetadataValue::try_from(format!("Bearer {key}")).map_err(|_| ClientError::ApiKey)?;
        req.metadata_mut().insert("authorization", v);
    }
    Ok(req)
}

impl LearnerSession {
    /// Creates a session with `config` under a fresh affinity key and no API key.
    pub async fn create(
        client: LearnerClient<Channel>,
        config: proto::SessionConfig,
    ) -> Result<Self, ClientError> {
        Self::create_with(client, config, &CreateOptions::default()).await
    }

    /// Creates a session with `config` and `options`.
    pub async fn create_with(
        mut client: LearnerClient<Channel>,
        config: proto::SessionConfig,
        options: &CreateOptions,
    ) -> Result<Self, ClientError> {
        let key = options.affinity_key.clone().unwrap_or_else(affinity_key);
        let req = with_metadata(
            proto::CreateSessionRequest {
                config: Some(config),
            },
            &key,
            options.api_key.as_deref(),
        )?;
        let created = client
            .create_session(req)
            .await
            .map_err(ClientError::status("CreateSession"))?
            .into_inner();
        // Later calls carry the id the server returned: a replica with a replica id prefixes it
        // (`r1-<key>`), and the router routes on that prefix (deploy/README.md).
        let id = created.session_id;
        Ok(Self::attach(client, id.clone(), created.token, id))
    }

    /// An existing session (e.g. to resume a scan after a reconnect); `affinity` is the key it
    /// was created with (its id, when the server adopted it).
    pub fn attach(
        client: LearnerClient<Channel>,
        session_id: String,
        token: String,
        affinity: String,
    ) -> Self {
        Self {
            client,
            affinity,
            session_id,
            token,
            stream: None,
            opened: None,
            pixels: PixelBuffer::default(),
        }
    }

    /// The session id.
    pub fn id(&self) -> &str {
        &self.session_id
    }

    /// The session's token (its capability: keep it out of logs).
    pub fn token(&self) -> &str {
        &self.token
    }

    /// What the last `open` reported (lines the session holds: where a resumed scan goes on).
    pub fn opened(&self) -> Option<&proto::ScanOpened> {
        self.opened.as_ref()
    }

    /// Opens the Scan stream (a stream already open is dropped first, ending it) and waits for
    /// `opened`, which says how many lines the session holds already.
    pub async fn open(&mut self) -> Result<proto::ScanOpened, ClientError> {
        self.stream = None;
        let (tx, rx) = mpsc::channel(STREAM_QUEUE);
        let open = proto::ScanRequest {
            kind: Some(scan_request::Kind::Open(proto::OpenScan {
                session_id: self.session_id.clone(),
                token: self.token.clone(),
            })),
        };
        // The receiver is alive (it is ours until `scan` takes it): this cannot fail.
        tx.send(open).await.map_err(|_| ClientError::StreamClosed)?;
        let req = with_metadata(ReceiverStream::new(rx), &self.affinity, None)?;
        let mut rx = self
            .client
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
            }) => {
                self.stream = Some(ScanStream { tx, rx });
                self.opened = Some(o.clone());
                Ok(o)
            }
            None => Err(ClientError::StreamClosed),
            Some(other) => Err(ClientError::NotOpened(format!("{other:?}"))),
        }
    }

    /// Re-opens the Scan stream after a transient failure ([`ClientError::is_transient`]),
    /// waiting `policy`'s backoff between attempts, each attempt bounded by what is left of the
    /// policy's deadline. The new `ScanOpened.lines_received` says how many lines the session
    /// holds: resend the lines from there (see [`LearnerSession::resume`]). An error that is not
    /// transient (the session is gone, the token is wrong) is returned at once.
    pub async fn reopen(
        &mut self,
        policy: &ReconnectPolicy,
    ) -> Result<proto::ScanOpened, ClientError> {
        self.stream = None;
        let start = Instant::now();
        let mut attempts = 0;
        loop {
            attempts += 1;
            let left = policy.deadline.saturating_sub(start.elapsed());
            let err = match tokio::time::timeout(left, self.open()).await {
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

    async fn send_request(&mut self, kind: scan_request::Kind) -> Result<(), ClientError> {
        let s = self.stream.as_mut().ok_or(ClientError::NotOpen)?;
        s.tx.send(proto::ScanRequest { kind: Some(kind) })
            .await
            .map_err(|_| ClientError::StreamClosed)
    }

    /// Sends one line on the open stream (it replaces any pixels kept for its index).
    pub async fn send_line(&mut self, line: proto::ScanLine) -> Result<(), ClientError> {
        if self.stream.is_none() {
            return Err(ClientError::NotOpen);
        }
        self.pixels.line_sent(line.line_index);
        self.send_request(scan_request::Kind::Line(line)).await
    }

    /// Sends one pixel chunk on the open stream (pixelwise streaming). The chunk is kept until
    /// its line is acknowledged, so that [`Self::resume`] can send it again.
    pub async fn send_pixels(&mut self, chunk: proto::ScanPixels) -> Result<(), ClientError> {
        if self.stream.is_none() {
            return Err(ClientError::NotOpen);
        }
        let ppl = self.opened.as_ref().map_or(0, |o| o.pixels_per_line);
        self.pixels.sent(&chunk, ppl);
        self.send_request(scan_request::Kind::Pixels(chunk)).await
    }

    /// The next response of the stream, or `None` once `deadline` has passed. A stream that
    /// ends is [`ClientError::StreamClosed`], or the status it ended with.
    pub async fn next_event(
        &mut self,
        deadline: Instant,
    ) -> Result<Option<ScanEvent>, ClientError> {
        let s = self.stream.as_mut().ok_or(ClientError::NotOpen)?;
        let deadline = tokio::time::Instant::from_std(deadline);
        loop {
            let msg = match tokio::time::timeout_at(deadline, s.rx.message()).await {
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
                        code: e.code,
                        message: e.message,
                    });
                }
                _ => {}
            }
        }
        Ok(None)
    }

    /// Waits for the predictions of `target_line` until `deadline`: the provisional one, then
    /// the refined one (it ends the wait), each timed from `sent`. A rejection of the line ends
    /// the wait too and is reported in [`LineAnswers::rejected`], not as an error.
    pub async fn answers(
        &mut self,
        target_line: u32,
        sent: Instant,
        deadline: Instant,
    ) -> Result<LineAnswers, ClientError> {
        let mut a = LineAnswers::default();
        loop {
            let p = match self.next_prediction(target_line, deadline).await {
                Ok(Some(p)) => p,
                Ok(None) => break,
                Err(ClientError::LineRejected {
                    line_index,
                    code,
                    message,
                }) => {
                    a.rejected = Some(proto::ScanError {
                        code,
                        message,
                        line_index,
                    });
                    break;
                }
                Err(e) => return Err(e),
            };
            let timed = Timed {
                after: sent.elapsed(),
                prediction: p,
            };
            if timed.prediction.kind() == PredictionKind::Refined {
                a.refined = Some(timed);
                break;
            }
            a.provisional = Some(timed);
        }
        Ok(a)
    }

    /// Sends `line` with its budget and waits for the next line's predictions until the budget
    /// has passed (wall clock, from just before sending): the simulation's step.
    pub async fn line_with_deadline(
        &mut self,
        line: proto::ScanLine,
    ) -> Result<LineAnswers, ClientError> {
        let sent = Instant::now();
        let deadline = sent + Duration::from_secs_f64(line.budget_seconds.max(0.0));
        let target = line.line_index + 1;
        self.send_line(line).await?;
        self.answers(target, sent, deadline).await
    }

    /// GetSession.
    pub async fn info(&mut self) -> Result<proto::SessionInfo, ClientError> {
        let req = with_metadata(
            proto::GetSessionRequest {
                session_id: self.session_id.clone(),
                token: self.token.clone(),
            },
            &self.affinity,
            None,
        )?;
        Ok(self
            .client
            .get_session(req)
            .await
            .map_err(ClientError::status("GetSession"))?
            .into_inner())
    }

    /// Ends the stream (if open) and closes the session on the server.
    pub async fn close(mut self) -> Result<(), ClientError> {
        self.stream = None;
        let req = with_metadata(
            proto::CloseSessionRequest {
                session_id: std::mem::take(&mut self.session_id),
                token: std::mem::take(&mut self.token),
            },
            &self.affinity,
            None,
        )?;
        self.client
            .close_session(req)
            .await
            .map_err(ClientError::status("CloseSession"))?;
        Ok(())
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
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_refused_connection_says_so_and_what_to_try() {
        // Port 1 on loopback: nothing listens there, so the kernel refuses at once.
        let e = connect("http://127.0.0.1:1").await.unwrap_err().to_string();
        assert!(
            e.starts_with(
                "cannot connect to the learner at http://127.0.0.1:1: connection refused"
            ),
            "{e}"
        );
        assert!(e.contains("sqdm-learner serve"), "{e}");
    }

    #[tokio::test]
    async fn an_address_without_a_scheme_says_how_to_write_it() {
        let e = connect("127.0.0.1:50051").await.unwrap_err().to_string();
        assert!(e.contains("write http://127.0.0.1:50051"), "{e}");
    }

    #[test]
    fn transport_failures_are_transient_and_server_verdicts_are_not() {
        let st = |s: tonic::Status| ClientError::Status {
            call: "Scan",
            status: Box::new(s),
        };
        for t in [
            tonic::Status::unavailable("no healthy upstream"),
            tonic::Status::internal("h2 protocol error: stream error received: unspecific"),
            tonic::Status::unknown("Received RST_STREAM with error code 2"),
            tonic::Status::cancelled("operation was canceled"),
        ] {
            assert!(st(t.clone()).is_transient(), "{t:?}");
        }
        for t in [
            tonic::Status::not_found("session_id \"r1-x\" is not a live session"),
            tonic::Status::permission_denied("token"),
            tonic::Status::internal("the fit failed"),
            tonic::Status::invalid_argument("values"),
        ] {
            assert!(!st(t.clone()).is_transient(), "{t:?}");
        }
        assert!(ClientError::StreamClosed.is_transient());
        assert!(!ClientError::NotOpen.is_transient());
    }

    #[test]
    fn the_backoff_grows_to_its_cap() {
        let p = ReconnectPolicy::default();
        let ms = |n| p.delay(n).as_millis();
        assert_eq!(
            (ms(1), ms(2), ms(3), ms(5), ms(6), ms(60)),
            (100, 200, 400, 1600, 2000, 2000)
        );
    }

    #[test]
    fn a_status_names_its_code_and_a_hint_where_the_user_can_act() {
        let s = describe_status(&tonic::Status::unauthenticated("missing API key"));
        assert_eq!(
            s,
            "UNAUTHENTICATED: missing API key (the server requires an API key: send \
             `authorization: Bearer <key>`)"
        );
        let s = describe_status(&tonic::Status::invalid_argument(
            "line.values has 2 entries",
        ));
        assert_eq!(s, "INVALID_ARGUMENT: line.values has 2 entries");
    }

    #[test]
    fn requests_carry_the_affinity_key_and_the_api_key_as_bearer() {
        let r = with_metadata((), "0123456789abcdef0123", Some("k3y")).unwrap();
        assert_eq!(
            r.metadata().get(AFFINITY_HEADER).unwrap(),
            "0123456789abcdef0123"
        );
        assert_eq!(r.metadata().get("authorization").unwrap(), "Bearer k3y");
        let r = with_metadata((), &affinity_key(), None).unwrap();
        assert!(r.metadata().get("authorization").is_none());
        crate::service::check_requested_id(
            r.metadata().get(AFFINITY_HEADER).unwrap().to_str().unwrap(),
        )
        .expect("a random affinity key is a valid session id");
    }

    #[test]
    fn a_key_that_is_not_metadata_is_an_error_not_a_panic() {
        assert!(matches!(
            with_metadata((), "ok-key-0123456789", Some("bad\nkey")),
            Err(ClientError::ApiKey)
        ));
        assert!(matches!(
            with_metadata((), "bad\u{7f}", None),
            Err(ClientError::AffinityKey(_))
        ));
    }
}
