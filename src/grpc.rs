//! The gRPC face of the [`Service`]: request decoding, the Scan stream driver, status mapping.
//! GP work runs on blocking threads (`spawn_blocking` for the provisional prediction, the fit
//! pool for fits), never on the runtime's threads.

use std::pin::Pin;
use std::time::Instant;

use tokio::sync::{mpsc, watch};
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

use std::sync::Arc;

use crate::auth::{Guard, SecurityConfig};
use crate::proto::learner_server::Learner;
use crate::proto::{self, scan_request, scan_response};
use crate::service::{Service, ServiceError};
use crate::session::LineOutcome;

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
        let requested = match request.metadata().get(crate::service::AFFINITY_HEADER) {
            None => None,
            Some(v) => Some(v.to_str().map(str::to_owned).map_err(|_| {
                let e = ServiceError::InvalidArgument(format!(
                    "metadata {} must be ASCII",
                    crate::service::AFFINITY_HEADER
                ));
                Status::from(self.svc.count(e))
            })?),
        };
        let req = request.into_inner();
        let svc = &self.svc;
        let (session_id, (token, config)) = self
            .guard
            .create_within_quota(
                who,
                |id| svc.get(id).is_some(),
                || {
                    svc.create(req.config.as_ref(), requested.as_deref())
                        .map(|(id, tok, cfg)| (id, (tok, cfg)))
                },
            )
            .map_err(|s| self.limited(s))??;
        Ok(Response::new(proto::CreateSessionResponse {
            session_id,
            token,
            config: Some(config),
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
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn predict(
        &self,
        request: Request<proto::PredictRequest>,
    ) -> Result<Response<proto::PredictResponse>, Status> {
        let req = request.into_inner();
        self.session_call(&req.session_id, &req.token)?;
        let svc = self.svc.clone();
        let resp = blocking(move || svc.predict(&req.session_id, &req.token, &req.points)).await?;
        Ok(Response::new(resp))
    }

    async fn get_session(
        &self,
        request: Request<proto::GetSessionRequest>,
    ) -> Result<Response<proto::SessionInfo>, Status> {
        let req = request.into_inner();
        self.session_call(&req.session_id, &req.token)?;
        Ok(Response::new(self.svc.info(&req.session_id, &req.token)?))
    }

    async fn list_sessions(
        &self,
        request: Request<proto::ListSessionsRequest>,
    ) -> Result<Response<proto::ListSessionsResponse>, Status> {
        let who = self.guard.check_metadata(request.metadata())?;
        self.guard.key_request(who).map_err(|s| self.limited(s))?;
        Ok(Response::new(proto::ListSessionsResponse {
            sessions: self.svc.list(),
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
    tx: mpsc::Sender<Result<proto::ScanResponse, Status>>,
}

fn response(kind: scan_response::Kind) -> Result<proto::ScanResponse, Status> {
    Ok(proto::ScanResponse { kind: Some(kind) })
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
        let _ = self.tx.send(Err(Status::from(e))).await;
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
        if let Err(s) = self.guard.session_request(&slot.id) {
            self.svc.metrics().error("rate_limited");
            let _ = self.tx.send(Err(s)).await;
            return;
        }
        let span = tracing::info_span!("scan", session = %slot.id);
        async move {
            let opened = match self.svc.attach(&slot, self.tx.clone()) {
                Ok(o) => o,
                Err(e) => return self.fail(e).await,
            };
            tracing::debug!("stream opened");
            let msg = response(scan_response::Kind::Opened(proto::ScanOpened {
                session_id: slot.id.clone(),
                lines_received: opened.lines_received,
                last_line_index: opened.last_line_index,
            }));
            if self.tx.send(msg).await.is_err() {
                return;
            }
            while let Some(req) = self.next(&mut inbound).await {
                let line = match req.kind {
                    Some(scan_request::Kind::Line(line)) => line,
                    Some(scan_request::Kind::Open(_)) => {
                        let e = self.svc.count(ServiceError::FailedPrecondition(
                            "`open` may be sent only once, as the first message of the stream"
                                .into(),
                        ));
                        self.fail(e).await;
                        break;
                    }
                    None => {
                        let e = self.svc.count(ServiceError::InvalidArgument(
                            "request.kind is empty: send `line`".into(),
                        ));
                        let msg = response(scan_response::Kind::Error(proto::ScanError {
                            code: e.code() as u32,
                            message: e.to_string(),
                            line_index: 0,
                        }));
                        if self.tx.send(msg).await.is_err() {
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
    async fn line(
        &mut self,
        slot: &std::sync::Arc<crate::service::Slot>,
        line: proto::ScanLine,
    ) -> bool {
        let arrived = Instant::now();
        let index = line.line_index;
        // Over the rate a line is refused like a bad line: not stored, the stream carries on.
        if let Err(s) = self.guard.session_request(&slot.id) {
            self.svc.metrics().error("rate_limited");
            let msg = response(scan_response::Kind::Error(proto::ScanError {
                code: s.code() as u32,
                message: s.message().to_string(),
                line_index: index,
            }));
            return self.tx.send(msg).await.is_ok();
        }
        // A line the session will most likely condition on by reusing its factorisation (under
        // a millisecond at R2 size) runs here: the hop to a blocking thread and back would cost
        // a third as much again. Anything that may need a full conditioning (O(n m^2), ~10 ms at
        // R2) goes to the blocking pool, off the runtime's threads.
        let outcome = if self.svc.expects_cheap_line(slot) {
            self.svc.receive_line(slot, &line, arrived)
        } else {
            let svc = self.svc.clone();
            let s = slot.clone();
            match tokio::task::spawn_blocking(move || svc.receive_line(&s, &line, arrived)).await {
                Ok(o) => o,
                Err(e) => Err(ServiceError::Internal(format!("worker failed: {e}"))),
            }
        };
        let msg = match outcome {
            Ok(LineOutcome::Predicted(p)) => {
                response(scan_response::Kind::Prediction(p.to_proto()))
            }
            Ok(LineOutcome::EndOfGrid {
                lines_received,
                model_version,
            }) => response(scan_response::Kind::LastLine(proto::LastLineStored {
                line_index: index,
                lines_received,
                model_version,
            })),
            Ok(LineOutcome::NoData(why)) => {
                response(scan_response::Kind::Error(proto::ScanError {
                    code: tonic::Code::FailedPrecondition as u32,
                    message: why,
                    line_index: index,
                }))
            }
            Ok(LineOutcome::NoModel(why)) => {
                response(scan_response::Kind::Error(proto::ScanError {
                    code: tonic::Code::Internal as u32,
                    message: why,
                    line_index: index,
                }))
            }
            Err(e @ ServiceError::NotFound(_)) => {
                self.fail(e).await;
                return false;
            }
            Err(e) => response(scan_response::Kind::Error(proto::ScanError {
                code: e.code() as u32,
                message: e.to_string(),
                line_index: index,
            })),
        };
        let predicted = matches!(
            msg,
            Ok(proto::ScanResponse {
                kind: Some(scan_response::Kind::Prediction(_))
            })
        );
        if self.tx.send(msg).await.is_err() {
            return false;
        }
        if predicted {
            let m = self.svc.metrics();
            m.provisional.increment(1);
            m.provisional_latency
                .record(arrived.elapsed().as_secs_f64());
            self.svc.schedule_fit(slot);
        }
        true
    }
}
