//! The gRPC face of the [`Service`]: request decoding (via [`crate::proto::convert`]), the
//! Scan stream driver, and the only place [`StreamEvent`]s become `ScanResponse`s and
//! [`ServiceError`]s become `Status`es. GP work runs on blocking threads (the service's
//! `spawn_blocking` for the provisional prediction, the fit pool for fits), never here.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

use crate::auth::{Guard, SecurityConfig};
use crate::proto::learner_server::Learner;
use crate::proto::wire::Wire;
use crate::proto::{self, scan_request, scan_response};
use crate::service::{AFFINITY_HEADER, Service, ServiceError, Slot, StreamEvent, Subscriber};
use crate::session::{LineInput, PixelsInput, SessionConfig, SessionError};

/// The gRPC status code of a service error.
pub fn code(e: &ServiceError) -> tonic::Code {
    match e {
        ServiceError::InvalidArgument(_) => tonic::Code::InvalidArgument,
        ServiceError::NotFound(_) => tonic::Code::NotFound,
        ServiceError::PermissionDenied(_) => tonic::Code::PermissionDenied,
        ServiceError::ResourceExhausted(_) => tonic::Code::ResourceExhausted,
        ServiceError::AlreadyExists(_) => tonic::Code::AlreadyExists,
        ServiceError::FailedPrecondition(_) => tonic::Code::FailedPrecondition,
        ServiceError::Unavailable(_) => tonic::Code::Unavailable,
        ServiceError::Internal(_) => tonic::Code::Internal,
    }
}

/// Longest status message sent. Messages quote client input (an id, a label); unbounded they
/// would make a `grpc-message` header larger than clients accept (h2 resets the stream).
pub const MAX_MESSAGE_CHARS: usize = 512;

impl From<ServiceError> for Status {
    fn from(e: ServiceError) -> Self {
        let mut m = e.to_string();
        if let Some((cut, _)) = m.char_indices().nth(MAX_MESSAGE_CHARS) {
            m.truncate(cut);
            m.push_str("...");
        }
        Status::new(code(&e), m)
    }
}

/// One stream event as the Scan stream's item: a response, or the status the stream ends with.
pub fn scan_item(event: StreamEvent) -> Result<proto::ScanResponse, Status> {
    let kind = match event {
        StreamEvent::Opened(o) => scan_response::Kind::Opened(proto::ScanOpened {
            session_id: o.session_id,
            lines_received: o.lines_received,
            last_line_index: o.last_line_index,
            line_in_progress: o.line_in_progress.map_or(-1, |(k, _)| k as i32),
            pixels_received: o.line_in_progress.map_or(0, |(_, n)| n),
            pixels_per_line: o.pixels_per_line,
        }),
        StreamEvent::Provisional(p) | StreamEvent::Refined(p) => {
            scan_response::Kind::Prediction(p.into())
        }
        StreamEvent::LastLine {
            line_index,
            lines_received,
            model_version,
        } => scan_response::Kind::LastLine(proto::LastLineStored {
            line_index,
            lines_received,
            model_version,
        }),
        StreamEvent::Pixels(p) => scan_response::Kind::PixelPrediction(p.into()),
        StreamEvent::LineError { line_index, error } => {
            scan_response::Kind::Error(proto::ScanError {
                code: code(&error) as u32,
                message: error.to_string(),
                line_index,
            })
        }
        StreamEvent::End(e) => return Err(e.into()),
    };
    Ok(proto::ScanResponse { kind: Some(kind) })
}

/// A client's config in domain types; an unknown enum value is INVALID_ARGUMENT, counted.
fn decode_config(
    svc: &Service,
    cfg: Option<&proto::SessionConfig>,
) -> Result<Option<SessionConfig>, ServiceError> {
    cfg.map(SessionConfig::try_from)
        .transpose()
        .map_err(|e: SessionError| svc.count(e.into()))
}

/// Responses buffered per stream. Provisional predictions wait for room (backpressure on the
/// client's own stream); refined ones are dropped when it is full.
const STREAM_BUFFER: usize = 16;

/// The `sqdm.learner.v1.Learner` implementation.
#[derive(Debug, Clone)]
pub struct LearnerService {
    svc: Service,
    shutdown: watch::Receiver<bool>,
    guard: Arc<Guard>,
}

impl LearnerService {
    /// Serves `svc`; open streams end when `shutdown` turns true. No API key, no rate limit.
    pub fn new(svc: Service, shutdown: watch::Receiver<bool>) -> Self {
        Self {
            svc,
            shutdown,
            guard: Arc::new(Guard::new(SecurityConfig::default())),
        }
    }

    /// Enforces `guard` (API keys, sessions per key, rate limits).
    pub fn with_guard(mut self, guard: Arc<Guard>) -> Self {
        self.guard = guard;
        self
    }

    /// The token first (a stranger cannot spend a session's rate budget), then the rate.
    fn session_call(&self, id: &str, token: &str) -> Result<(), Status> {
        self.svc.authorize(id, token)?;
        self.guard.session_request(id).map_err(|s| self.limited(s))
    }

    fn limited(&self, s: Status) -> Status {
        if s.code() == tonic::Code::ResourceExhausted {
            self.svc.metrics().error("rate_limited");
        }
        s
    }
}

async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, ServiceError> + Send + 'static,
) -> Result<T, Status> {
    match tokio::task::spawn_blocking(f).await {
        Ok(r) => r.map_err(Status::from),
        Err(e) => Err(Status::internal(format!("worker failed: {e}"))),
    }
}

type ScanStream = Pin<Box<dyn Stream<Item = Result<proto::ScanResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Learner for LearnerService {
    async fn create_session(
        &self,
        request: Request<proto::CreateSessionRequest>,
    ) -> Result<Response<proto::CreateSessionResponse>, Status> {
        let who = self.guard.check_metadata(request.metadata())?;
        self.guard.key_request(who).map_err(|s| self.limited(s))?;
        let requested = match request.metadata().get(AFFINITY_HEADER) {
            None => None,
            Some(v) => Some(v.to_str().map(str::to_owned).map_err(|_| {
                let e = ServiceError::InvalidArgument(format!(
                    "metadata {AFFINITY_HEADER} must be ASCII"
                ));
                Status::from(self.svc.count(e))
            })?),
        };
        let req = request.into_inner();
        let svc = &self.svc;
        let owned = req
            .prior_session
            .as_ref()
            .is_some_and(|p| self.guard.owns(who, &p.session_id));
        let (session_id, created) = self
            .guard
            .create_within_quota(
                who,
                |id| svc.get(id).is_some(),
                || {
                    let mut cfg = decode_config(svc, req.config.as_ref())?;
                    if let Some(p) = &req.prior_session {
                        let from = crate::service::PriorSessionRef {
                            session_id: &p.session_id,
                            token: &p.token,
                            owned_by_caller: owned,
                        };
                        cfg = svc.primed_config(cfg, from)?;
                    }
                    svc.create(cfg.as_ref(), requested.as_deref())
                        .map(|c| (c.session_id.clone(), c))
                },
            )
            .map_err(|s| self.limited(s))??;
        Ok(Response::new(proto::CreateSessionResponse {
            session_id,
            token: created.token,
            config: Some((&created.spec).into()),
        }))
    }

    type ScanStream = ScanStream;

    async fn scan(
        &self,
        request: Request<Streaming<proto::ScanRequest>>,
    ) -> Result<Response<Self::ScanStream>, Status> {
        let inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(STREAM_BUFFER);
        let driver = ScanDriver {
            guard: self.guard.clone(),
            svc: self.svc.clone(),
            shutdown: self.shutdown.clone(),
            tx,
        };
        tokio::spawn(driver.run(inbound));
        Ok(Response::new(Box::pin(
            ReceiverStream::new(rx).map(scan_item),
        )))
    }

    async fn predict(
        &self,
        request: Request<proto::PredictRequest>,
    ) -> Result<Response<proto::PredictResponse>, Status> {
        let req = request.into_inner();
        self.session_call(&req.session_id, &req.token)?;
        let svc = self.svc.clone();
        let p = blocking(move || {
            let points: Vec<(f64, f64)> = req.points.iter().map(|p| (p.x, p.y)).collect();
            svc.predict(&req.session_id, &req.token, &points)
        })
        .await?;
        Ok(Response::new(proto::PredictResponse {
            mean: p.mean,
            variance: p.variance,
            noise_variance: p.noise_variance,
            model_version: p.model_version,
            guard: p.guard.iter().map(|&g| Wire::wire_or_absent(g)).collect(),
        }))
    }

    async fn get_session(
        &self,
        request: Request<proto::GetSessionRequest>,
    ) -> Result<Response<proto::SessionInfo>, Status> {
        let req = request.into_inner();
        self.session_call(&req.session_id, &req.token)?;
        let info = self.svc.info(&req.session_id, &req.token)?;
        Ok(Response::new((&info).into()))
    }

    async fn list_sessions(
        &self,
        request: Request<proto::ListSessionsRequest>,
    ) -> Result<Response<proto::ListSessionsResponse>, Status> {
        let who = self.guard.check_metadata(request.metadata())?;
        self.guard.key_request(who).map_err(|s| self.limited(s))?;
        Ok(Response::new(proto::ListSessionsResponse {
            sessions: self.svc.infos().iter().map(Into::into).collect(),
        }))
    }

    async fn close_session(
        &self,
        request: Request<proto::CloseSessionRequest>,
    ) -> Result<Response<proto::CloseSessionResponse>, Status> {
        let req = request.into_inner();
        self.session_call(&req.session_id, &req.token)?;
        self.svc.close(&req.session_id, &req.token)?;
        Ok(Response::new(proto::CloseSessionResponse {}))
    }
}

/// One Scan stream: reads requests in order, answers on `tx`.
struct ScanDriver {
    guard: Arc<Guard>,
    svc: Service,
    shutdown: watch::Receiver<bool>,
    tx: Subscriber,
}

impl ScanDriver {
    /// The next request, or `None` at the end of the stream or at shutdown.
    async fn next(
        &mut self,
        inbound: &mut Streaming<proto::ScanRequest>,
    ) -> Option<proto::ScanRequest> {
        if *self.shutdown.borrow() {
            return None;
        }
        tokio::select! {
            _ = self.shutdown.changed() => None,
            m = inbound.message() => m.ok().flatten(),
        }
    }

    async fn fail(&self, e: ServiceError) {
        let _ = self.tx.send(StreamEvent::End(e)).await;
    }

    /// Over the rate a request is refused with RESOURCE_EXHAUSTED, as the guard said.
    fn rate_limited(&self, s: &Status) -> ServiceError {
        self.svc.metrics().error("rate_limited");
        ServiceError::ResourceExhausted(s.message().to_string())
    }

    async fn run(mut self, mut inbound: Streaming<proto::ScanRequest>) {
        let Some(first) = self.next(&mut inbound).await else {
            return;
        };
        let open = match first.kind {
            Some(scan_request::Kind::Open(o)) => o,
            _ => {
                let e = self.svc.count(ServiceError::FailedPrecondition(
                    "the first message of a Scan stream must be `open`".into(),
                ));
                return self.fail(e).await;
            }
        };
        let slot = match self.svc.authorize(&open.session_id, &open.token) {
            Ok(s) => s,
            Err(e) => return self.fail(e).await,
        };
        if let Err(s) = self.guard.session_request(slot.id()) {
            let e = self.rate_limited(&s);
            return self.fail(e).await;
        }
        let span = tracing::info_span!("scan", session = %slot.id());
        async move {
            let opened = match self.svc.attach(&slot, self.tx.clone()) {
                Ok(o) => o,
                Err(e) => return self.fail(e).await,
            };
            tracing::debug!("stream opened");
            if self.tx.send(StreamEvent::Opened(opened)).await.is_err() {
                return;
            }
            while let Some(req) = self.next(&mut inbound).await {
                let line = match req.kind {
                    Some(scan_request::Kind::Line(line)) => line,
                    Some(scan_request::Kind::Pixels(chunk)) => {
                        let arrived = Instant::now();
                        if !self
                            .svc
                            .stream_pixels(&slot, PixelsInput::from(chunk), arrived, &self.tx)
                            .await
                        {
                            break;
                        }
                        continue;
                    }
                    Some(scan_request::Kind::Open(_)) => {
                        let e = self.svc.count(ServiceError::FailedPrecondition(
                            "`open` may be sent only once, as the first message of the stream"
                                .into(),
                        ));
                        self.fail(e).await;
                        break;
                    }
                    None => {
                        let error = self.svc.count(ServiceError::InvalidArgument(
                            "request.kind is empty: send `line` or `pixels`".into(),
                        ));
                        let event = StreamEvent::LineError {
                            line_index: 0,
                            error,
                        };
                        if self.tx.send(event).await.is_err() {
                            break;
                        }
                        continue;
                    }
                };
                if !self.line(&slot, line).await {
                    break;
                }
            }
            self.svc.detach(&slot, &self.tx);
            tracing::debug!("stream ended");
        }
        .instrument(span)
        .await
    }

    /// Handles one line; `false` ends the stream.
    async fn line(&mut self, slot: &Arc<Slot>, line: proto::ScanLine) -> bool {
        let arrived = Instant::now();
        // Over the rate a line is refused like a bad line: not stored, the stream carries on.
        if let Err(s) = self.guard.session_request(slot.id()) {
            let event = StreamEvent::LineError {
                line_index: line.line_index,
                error: self.rate_limited(&s),
            };
            return self.tx.send(event).await.is_ok();
        }
        self.svc
            .stream_line(slot, LineInput::from(line), arrived, &self.tx)
            .await
    }
}
