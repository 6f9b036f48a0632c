//! The HTTP side (axum, its own port): liveness, readiness, Prometheus metrics, and read-only
//! JSON and PNG views of the sessions for a person watching a scan. No token is ever shown.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use axum::Router;
use axum::extract::{Path, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Json, Response};
use axum::routing::get;
use serde::Serialize;
use tokio::sync::Semaphore;

use crate::service::Service;
use crate::session::{
    Dip, FitSummary, Policy, Predictor, SessionInfo, SessionState, epoch_seconds,
};

/// What the handlers share.
#[derive(Debug, Clone)]
pub struct HttpState {
    /// The service.
    pub svc: Service,
    /// False once shutdown began: `/readyz` answers 503.
    pub ready: Arc<AtomicBool>,
    /// Permits of the whole-grid views (PNG, GSF): at most [`VIEW_CONCURRENCY`] are built at
    /// once, so their memory is that many sessions' largest view, however many requests come.
    pub views: Arc<Semaphore>,
}

/// Whole-grid views built at once; the rest wait their turn.
pub const VIEW_CONCURRENCY: usize = 2;

impl HttpState {
    /// The state of a fresh router.
    pub fn new(svc: Service, ready: Arc<AtomicBool>) -> Self {
        Self {
            svc,
            ready,
            views: Arc::new(Semaphore::new(VIEW_CONCURRENCY)),
        }
    }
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
        .route("/v1/sessions/{id}/scan.gsf", get(scan_gsf))
        .merge(crate::live::page::routes())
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
    /// How it ended against its line's deadline: none, complete, cut, shared, skipped, late.
    pub status: &'static str,
    /// Why it was cut, shared, skipped or late.
    pub reason: String,
}

impl From<&FitSummary> for FitView {
    fn from(f: &FitSummary) -> Self {
        Self {
            hyperparameters: f.hyperparameters.iter().cloned().collect(),
            nlml: f.finite_nlml(),
            evaluations: f.evaluations,
            fit_seconds: f.fit_seconds,
            deadline_hit: f.deadline_hit,
            converged: f.converged,
            failure: f.failure.clone(),
            status: f.status.name(),
            reason: f.reason.clone(),
        }
    }
}

/// A session, as JSON (no token, no data). The enum names are the API's (`METHOD_FITC`), so a
/// person reads the same words in both views.
#[derive(Debug, Serialize)]
pub struct SessionView {
    /// Id.
    pub session_id: String,
    /// Free-form label.
    pub label: String,
    /// e.g. "METHOD_FITC".
    pub method: &'static str,
    /// e.g. "DIP_V_MINUS".
    pub dip: &'static str,
    /// e.g. "SESSION_STATE_ACTIVE".
    pub state: &'static str,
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
    /// e.g. "FEEDFORWARD_POLICY_SELECT".
    pub feedforward: &'static str,
    /// Which predictor made the last prediction ("gp", "previous_line", "linear",
    /// "measured_line").
    pub last_predictor: Option<&'static str>,
    /// Predictions served per predictor.
    pub predictor_lines: BTreeMap<&'static str, u64>,
    /// Each predictor's recent RMS one-line-ahead error, V.
    pub predictor_rms_error: BTreeMap<&'static str, f64>,
    /// Refined predictions of this session by timeliness: on_time, late (withheld), skipped,
    /// and fits cut to a fair share under load (shared).
    pub refined: BTreeMap<&'static str, u64>,
    /// The guard on served values: its bounds in force and the predictions it replaced.
    pub guard: GuardView,
}

/// The guard on served values, as the session view shows it.
#[derive(Debug, Clone, Serialize)]
pub struct GuardView {
    /// Lowest and highest mean the session may serve, V (absent before the first line).
    pub envelope_v: Option<(f64, f64)>,
    /// Largest served change from the line measured last, V.
    pub max_step_v: Option<f64>,
    /// Whether the envelope is the config's bias limits (else derived from the lines).
    pub bias_limits_set: bool,
    /// Predictions replaced by the measured line, by reason.
    pub replacements: BTreeMap<&'static str, u64>,
    /// Noise amplification of the ESC-lag correction (absent when the lag is unknown).
    pub esc_lag_gain: Option<f64>,
    /// The ESC time constant the lag is undone with, s (the stated one unless the measured
    /// lines contradict it).
    pub esc_tau_in_force_s: Option<f64>,
}

pub use crate::session::spec::method_name;

/// The API's name of a dip.
pub fn dip_name(d: Dip) -> &'static str {
    match d {
        Dip::Unspecified => "DIP_UNSPECIFIED",
        Dip::VMinus => "DIP_V_MINUS",
        Dip::VPlus => "DIP_V_PLUS",
    }
}

/// The API's name of a feedforward policy.
pub fn feedforward_name(p: Policy) -> &'static str {
    match p {
        Policy::Gp => "FEEDFORWARD_POLICY_GP",
        Policy::Select { .. } => "FEEDFORWARD_POLICY_SELECT",
    }
}

/// The API's name of a session state.
pub fn state_name(s: SessionState) -> &'static str {
    match s {
        SessionState::Waiting => "SESSION_STATE_WAITING",
        SessionState::Active => "SESSION_STATE_ACTIVE",
        SessionState::Fitting => "SESSION_STATE_FITTING",
        SessionState::Complete => "SESSION_STATE_COMPLETE",
    }
}

impl From<&SessionInfo> for SessionView {
    fn from(i: &SessionInfo) -> Self {
        Self {
            session_id: i.session_id.clone(),
            label: i.spec.label.clone(),
            method: method_name(i.spec.method),
            dip: dip_name(i.spec.dip),
            state: state_name(i.state),
            pixels_per_line: i.spec.grid.pixels_per_line,
            lines: i.spec.grid.lines,
            lines_received: i.lines_received,
            last_line_index: i.last_line.map_or(-1, i64::from),
            active_lines: i.model_lines.clone(),
            active_points: i.active_points,
            model_version: i.model_version,
            fitting: i.fitting,
            last_fit: (&i.last_fit).into(),
            created_at: epoch_seconds(i.created_at),
            updated_at: epoch_seconds(i.updated_at),
            feedforward: feedforward_name(i.spec.feedforward),
            last_predictor: i.last_predictor.map(Predictor::name),
            predictor_lines: i
                .predictor_lines
                .iter()
                .map(|(p, n)| (p.name(), *n))
                .collect(),
            predictor_rms_error: i
                .predictor_rms_error
                .iter()
                .map(|(p, e)| (p.name(), *e))
                .collect(),
            refined: BTreeMap::from([
                ("on_time", i.timeliness.on_time),
                ("late", i.timeliness.late),
                ("skipped", i.timeliness.skipped),
                ("shared", i.timeliness.shared),
            ]),
            guard: GuardView {
                envelope_v: i.guard_bounds.map(|b| (b.lo, b.hi)),
                max_step_v: i.guard_bounds.map(|b| b.max_step),
                bias_limits_set: i.spec.guard.bias.is_some(),
                replacements: i
                    .guard_replacements
                    .iter()
                    .map(|(r, n)| (r.name(), *n))
                    .collect(),
                esc_lag_gain: i.esc_lag_gain,
                esc_tau_in_force_s: i.esc_tau_in_force_s,
            },
        }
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
    Json(s.svc.infos().iter().map(SessionView::from).collect())
}

async fn one(State(s): State<HttpState>, Path(id): Path<String>) -> Response {
    match s.svc.get(&id).and_then(|slot| slot.info()) {
        Some(info) => Json(SessionView::from(&info)).into_response(),
        None => not_found(&id),
    }
}

/// 413 with a message naming the limit.
fn too_large(why: String) -> Response {
    (
        StatusCode::PAYLOAD_TOO_LARGE,
        Json(serde_json::json!({ "error": why })),
    )
        .into_response()
}

/// A grid beyond `--max-grid-pixels` (a session restored from before the limit was lowered
/// would be refused at load; this holds whatever the registry holds).
fn over_grid_limit(s: &HttpState, grid: crate::session::Grid) -> Option<Response> {
    let max = s.svc.config().defaults.limits.max_grid_pixels;
    let pixels = u64::from(grid.pixels_per_line) * u64::from(grid.lines);
    (pixels > max).then(|| {
        too_large(format!(
            "the grid has {pixels} pixels, above the server's limit of {max} pixels per grid \
             (--max-grid-pixels)"
        ))
    })
}

async fn image(State(s): State<HttpState>, Path(id): Path<String>) -> Response {
    let Some(slot) = s.svc.get(&id) else {
        return not_found(&id);
    };
    let Some(grid) = slot.read(|s| s.spec().grid) else {
        return not_found(&id);
    };
    if let Some(r) = over_grid_limit(&s, grid) {
        return r;
    }
    let side = crate::image::MAX_SIDE;
    if grid.pixels_per_line > side || grid.lines > side {
        return too_large(format!(
            "the grid is {} x {}; the PNG view draws at most {side} pixels a side: read \
             scan.gsf instead",
            grid.pixels_per_line, grid.lines
        ));
    }
    let Ok(_permit) = s.views.acquire().await else {
        return (StatusCode::SERVICE_UNAVAILABLE, "shutting down\n").into_response();
    };
    let png = tokio::task::spawn_blocking(move || slot.read(crate::image::render)).await;
    match png {
        Ok(Some(Ok(bytes))) => ([(header::CONTENT_TYPE, "image/png")], bytes).into_response(),
        Ok(Some(Err(e @ crate::image::ImageError::Size { .. }))) => too_large(e.to_string()),
        Ok(Some(Err(e))) => (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()).into_response(),
        Ok(None) => not_found(&id),
        Err(e) => (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()).into_response(),
    }
}

/// The lines received so far as a Gwyddion Simple Field file (V, positions in m); pixels not
/// scanned yet or flagged invalid are NaN.
async fn scan_gsf(State(s): State<HttpState>, Path(id): Path<String>) -> Response {
    let Some(slot) = s.svc.get(&id) else {
        return not_found(&id);
    };
    let Some(grid) = slot.read(|s| s.spec().grid) else {
        return not_found(&id);
    };
    if let Some(r) = over_grid_limit(&s, grid) {
        return r;
    }
    let Ok(_permit) = s.views.acquire().await else {
        return (StatusCode::SERVICE_UNAVAILABLE, "shutting down\n").into_response();
    };
    let bytes = tokio::task::spawn_blocking(move || slot.read(|s| scan_gsf_bytes(&id, s))).await;
    match bytes {
        Ok(Some(b)) => (
            [
                (header::CONTENT_TYPE, "application/octet-stream"),
                (
                    header::CONTENT_DISPOSITION,
                    "attachment; filename=\"scan.gsf\"",
                ),
            ],
            b,
        )
            .into_response(),
        Ok(None) => (StatusCode::NOT_FOUND, "session closed\n").into_response(),
        Err(e) => (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()).into_response(),
    }
}

/// The session's received lines as a GSF file, written row by row into the file's own buffer:
/// 4 bytes per grid pixel, no intermediate field.
pub fn scan_gsf_bytes(id: &str, session: &crate::session::Session) -> Vec<u8> {
    let spec = session.spec();
    let g = spec.grid;
    let w = g.pixels_per_line as usize;
    let h = g.lines as usize;
    let title = if spec.label.is_empty() {
        format!("sqdm-learner session {id}")
    } else {
        spec.label.clone()
    };
    let mut head = crate::gsf::GsfField::volts(
        &title,
        w,
        Vec::new(),
        (g.pitch_x, g.pitch_y),
        (g.origin_x - g.pitch_x / 2.0, g.origin_y - g.pitch_y / 2.0),
    );
    head.height = h;
    head.y_real = h as f64 * g.pitch_y * 1e-9;
    let mut out = head.header_bytes(4 * w * h);
    let nan = f32::NAN.to_le_bytes();
    let mut next = 0;
    for (&k, l) in session.lines() {
        for _ in next..k as usize * w {
            out.extend_from_slice(&nan);
        }
        for (&v, &ok) in l.values.iter().zip(&l.valid) {
            out.extend_from_slice(&if ok { v as f32 } else { f32::NAN }.to_le_bytes());
        }
        next = (k as usize + 1) * w;
    }
    for _ in next..w * h {
        out.extend_from_slice(&nan);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gp::types::Method;
    use crate::proto;

    /// The JSON view spells every enum as the gRPC API does.
    #[test]
    fn view_names_are_the_api_enum_names() {
        for m in [
            Method::Fitc,
            Method::Ssgpr,
            Method::Exact,
            Method::SodSlidingWindow,
            Method::SodEvolving,
            Method::SodClustered,
            Method::Kronecker,
        ] {
            assert_eq!(method_name(m), proto::Method::from(m).as_str_name());
        }
        for d in [Dip::Unspecified, Dip::VMinus, Dip::VPlus] {
            assert_eq!(dip_name(d), proto::Dip::from(d).as_str_name());
        }
        for st in [
            SessionState::Waiting,
            SessionState::Active,
            SessionState::Fitting,
            SessionState::Complete,
        ] {
            assert_eq!(state_name(st), proto::SessionState::from(st).as_str_name());
        }
        use crate::session::FeedforwardPolicy as F;
        for (p, f) in [
            (Policy::Gp, F::Gp),
            (
                Policy::Select {
                    lines: 2,
                    margin: 0.5,
                },
                F::Select,
            ),
        ] {
            assert_eq!(
                feedforward_name(p),
                proto::FeedforwardPolicy::from(f).as_str_name()
            );
        }
    }
}
