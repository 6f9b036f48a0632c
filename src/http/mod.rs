//! The HTTP side (axum, its own port): liveness, readiness, Prometheus metrics, and read-only
//! JSON and PNG views of the sessions for a person watching a scan. No token is ever shown.
//! [`view`]: the state the handlers share and the JSON views; here: the router and handlers.

pub mod view;

pub use view::{FitView, GuardView, HttpState, SessionView, VIEW_CONCURRENCY};

use std::sync::atomic::Ordering;

use axum::Router;
use axum::extract::{Path, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Json, Response};
use axum::routing::get;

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
