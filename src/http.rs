//! The HTTP side (axum, its own port): liveness, readiness, Prometheus metrics, and read-only
//! JSON and PNG views of the sessions for a person watching a scan. No token is ever shown.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use axum::Router;
use axum::extract::{Path, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Json, Response};
use axum::routing::get;
use serde::Serialize;

use crate::service::{Service, SlotState};

/// What the handlers share.
#[derive(Debug, Clone)]
pub struct HttpState {
    /// The service.
    pub svc: Service,
    /// False once shutdown began: `/readyz` answers 503.
    pub ready: Arc<AtomicBool>,
}

/// The router.
pub fn router(state: HttpState) -> Router {
    Router::new()
        .route("/healthz", get(|| async { "ok\n" }))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/v1/sessions", get(list))
        .route("/v1/sessions/{id}", get(one))
        .route("/v1/sessions/{id}/image.png", get(image))
        .with_state(state)
}

async fn readyz(State(s): State<HttpState>) -> Response {
    if s.ready.load(Ordering::SeqCst) {
        (StatusCode::OK, "ready\n").into_response()
    } else {
        (StatusCode::SERVICE_UNAVAILABLE, "shutting down\n").into_response()
    }
}

async fn metrics(State(s): State<HttpState>) -> Response {
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        s.svc.metrics().render(),
    )
        .into_response()
}

/// One hyperparameter fit, as JSON.
#[derive(Debug, Serialize)]
pub struct FitView {
    /// Name -> value, physical units (ell or ell_x/ell_y nm, sf/sn/mean V).
    pub hyperparameters: std::collections::BTreeMap<String, f64>,
    /// NLML, `null` if it could not be evaluated.
    pub nlml: Option<f64>,
    /// CG evaluations.
    pub evaluations: u32,
    /// Seconds.
    pub fit_seconds: f64,
    /// The deadline ended the fit.
    pub deadline_hit: bool,
    /// The optimiser converged.
    pub converged: bool,
    /// Why it failed; empty on success.
    pub failure: String,
}

/// A session, as JSON (no token, no data).
#[derive(Debug, Serialize)]
pub struct SessionView {
    /// Id.
    pub session_id: String,
    /// Free-form label.
    pub label: String,
    /// e.g. "METHOD_FITC".
    pub method: String,
    /// e.g. "DIP_V_MINUS".
    pub dip: String,
    /// e.g. "SESSION_STATE_ACTIVE".
    pub state: String,
    /// Pixels per line.
    pub pixels_per_line: u32,
    /// Lines of the grid.
    pub lines: u32,
    /// Lines received.
    pub lines_received: u32,
    /// Index of the line received last, -1 if none.
    pub last_line_index: i64,
    /// Lines the model's training points come from (for the evolving GP: its scan-long set).
    pub active_lines: Vec<u32>,
    /// Training points of the current model (for the evolving GP: its set size).
    pub active_points: u32,
    /// Increases with every model built.
    pub model_version: u64,
    /// A fit is queued or running.
    pub fitting: bool,
    /// The last fit.
    pub last_fit: FitView,
    /// Seconds since the epoch.
    pub created_at: f64,
    /// Seconds since the epoch.
    pub updated_at: f64,
}

fn view(id: &str, st: &SlotState) -> SessionView {
    let s = &st.session;
    let info = s.info(id, st.fit_running);
    let name = |v: Option<&str>| v.unwrap_or("UNKNOWN").to_string();
    let f = s.last_fit();
    SessionView {
        session_id: id.to_string(),
        label: s.spec().label.clone(),
        method: crate::session::method_to_proto(s.spec().method)
            .as_str_name()
            .to_string(),
        dip: s.spec().dip.as_str_name().to_string(),
        state: name(
            crate::proto::SessionState::try_from(info.state)
                .ok()
                .map(|v| v.as_str_name()),
        ),
        pixels_per_line: s.spec().grid.pixels_per_line,
        lines: s.spec().grid.lines,
        lines_received: info.lines_received,
        last_line_index: i64::from(info.last_line_index),
        active_lines: s.model_lines(),
        active_points: info.active_points,
        model_version: s.model_version(),
        fitting: st.fit_running,
        last_fit: FitView {
            hyperparameters: f.hyperparameters.iter().cloned().collect(),
            nlml: f.nlml.is_finite().then_some(f.nlml),
            evaluations: f.evaluations,
            fit_seconds: f.fit_seconds,
            deadline_hit: f.deadline_hit,
            converged: f.converged,
            failure: f.failure.clone(),
        },
        created_at: info.created_at,
        updated_at: info.updated_at,
    }
}

fn not_found(id: &str) -> Response {
    (
        StatusCode::NOT_FOUND,
        Json(serde_json::json!({ "error": format!("session_id {id:?} is not a live session") })),
    )
        .into_response()
}

async fn list(State(s): State<HttpState>) -> Json<Vec<SessionView>> {
    Json(s.svc.each(view))
}

async fn one(State(s): State<HttpState>, Path(id): Path<String>) -> Response {
    match s.svc.get(&id) {
        Some(slot) => {
            let st = slot.lock();
            if st.closed {
                return not_found(&id);
            }
            Json(view(&id, &st)).into_response()
        }
        None => not_found(&id),
    }
}

async fn image(State(s): State<HttpState>, Path(id): Path<String>) -> Response {
    let Some(slot) = s.svc.get(&id) else {
        return not_found(&id);
    };
    let png = tokio::task::spawn_blocking(move || {
        let st = slot.lock();
        (!st.closed).then(|| crate::image::render(&st.session))
    })
    .await;
    match png {
        Ok(Some(Ok(bytes))) => ([(header::CONTENT_TYPE, "image/png")], bytes).into_response(),
        Ok(Some(Err(e))) => (StatusCode::UNPROCESSABLE_ENTITY, e).into_response(),
        Ok(None) => not_found(&id),
        Err(e) => (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()).into_response(),
    }
}
