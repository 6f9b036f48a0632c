//! The live pages on the HTTP side: a page per session drawn from server-sent events, an index
//! of the sessions, and their scripts, all compiled into the binary (a lab's network may have
//! no way out).
//!
//! `GET /v1/live` (index), `/v1/sessions/{id}/live` (page) and `/v1/sessions/{id}/live/events`
//! (the SSE stream: a `snapshot` event first, then one `frame` per feed event, and a fresh
//! `snapshot` whenever this watcher fell behind and frames were dropped) sit behind the API key
//! like every `/v1/` view. The static assets (`/live/...`) carry no data and are open.

use std::convert::Infallible;
use std::fmt::Write as _;
use std::sync::Arc;

use axum::Router;
use axum::extract::{Path, State};
use axum::http::{StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use serde::Serialize;
use tokio_stream::StreamExt;
use tokio_stream::wrappers::BroadcastStream;
use tokio_stream::wrappers::errors::BroadcastStreamRecvError;

use super::feed::{LiveEvent, MAX_WATCHERS, Snapshot};
use crate::http::view::{HttpState, SessionView};
use crate::service::Slot;

const PAGE: &str = include_str!("assets/live.html");
const SCRIPT: &str = include_str!("assets/live.js");
const STYLE: &str = include_str!("assets/live.css");

/// The live routes, to merge into the HTTP router.
pub fn routes() -> Router<HttpState> {
    Router::new()
        .route("/v1/live", get(index))
        .route("/v1/sessions/{id}/live", get(page))
        .route("/v1/sessions/{id}/live/events", get(events))
        .route("/live/live.js", get(script))
        .route("/live/live.css", get(style))
}

fn asset(kind: &'static str, body: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, kind),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

async fn script() -> Response {
    asset("text/javascript; charset=utf-8", SCRIPT)
}

async fn style() -> Response {
    asset("text/css; charset=utf-8", STYLE)
}

fn not_found(id: &str) -> Response {
    (
        StatusCode::NOT_FOUND,
        Html(format!(
            "<!doctype html><title>not found</title><p>session_id {} is not a live session. \
             <a href=\"/v1/live\">All sessions</a></p>",
            escape(id)
        )),
    )
        .into_response()
}

/// Text for HTML, attribute-safe.
fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

async fn page(State(s): State<HttpState>, Path(id): Path<String>) -> Response {
    if s.svc.get(&id).and_then(|slot| slot.info()).is_none() {
        return not_found(&id);
    }
    Html(PAGE.replace("{{SESSION_ID}}", &escape(&id))).into_response()
}

/// The share of a session's refined predictions that were sent in time, of those it judged.
pub fn on_time_share(v: &SessionView) -> Option<f64> {
    let on_time = v.refined.get("on_time").copied().unwrap_or(0);
    let judged = on_time
        + v.refined.get("late").copied().unwrap_or(0)
        + v.refined.get("skipped").copied().unwrap_or(0);
    (judged > 0).then(|| on_time as f64 / judged as f64)
}

async fn index(State(s): State<HttpState>) -> Html<String> {
    let mut rows = String::new();
    let infos = s.svc.infos();
    for info in &infos {
        let v = SessionView::from(info);
        let share =
            on_time_share(&v).map_or("&ndash;".to_string(), |f| format!("{:.0} %", 100.0 * f));
        let label = if v.label.is_empty() {
            String::new()
        } else {
            escape(&v.label)
        };
        let _ = write!(
            rows,
            "<tr data-session=\"{id}\"><td><a href=\"/v1/sessions/{id}/live\">{id}</a></td>\
             <td>{label}</td><td>{method}</td><td>{state}</td>\
             <td class=\"num\" data-lines=\"{n}\">{n} / {total}</td><td class=\"num\">{share}</td>\
             <td class=\"num\">{guarded}</td></tr>",
            id = escape(&v.session_id),
            method = v.method.trim_start_matches("METHOD_"),
            state = v.state.trim_start_matches("SESSION_STATE_").to_lowercase(),
            n = v.lines_received,
            total = v.lines,
            guarded = v.guard.replacements.values().sum::<u64>(),
        );
    }
    if infos.is_empty() {
        rows.push_str("<tr><td colspan=\"7\">No live session.</td></tr>");
    }
    Html(format!(
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\">\
         <meta name=\"viewport\" content=\"width=device-width\">\
         <title>sqdm-learner: sessions</title><link rel=\"stylesheet\" href=\"/live/live.css\">\
         </head><body><header><h1>sqdm-learner sessions</h1>\
         <p class=\"muted\">{n} live; reload for the current list.</p></header>\
         <main><table class=\"sessions\"><thead><tr><th>Session</th><th>Label</th>\
         <th>Method</th><th>State</th><th>Lines</th><th>Refined on time</th>\
         <th>Replaced by the guard</th></tr></thead>\
         <tbody>{rows}</tbody></table></main></body></html>",
        n = infos.len()
    ))
}

/// The grid in nm, for the page's axes.
#[derive(Debug, Serialize)]
struct GridView {
    pixels_per_line: u32,
    lines: u32,
    pitch_x: f64,
    pitch_y: f64,
    origin_x: f64,
    origin_y: f64,
}

/// What the first event (and every resynchronisation) carries.
#[derive(Debug, Serialize)]
struct SnapshotEvent {
    session: SessionView,
    grid: GridView,
    max_watchers: usize,
    #[serde(flatten)]
    snapshot: Snapshot,
}

fn snapshot_event(slot: &Slot, snapshot: Snapshot) -> Option<Event> {
    let info = slot.info()?;
    let g = info.spec.grid;
    let body = SnapshotEvent {
        session: SessionView::from(&info),
        grid: GridView {
            pixels_per_line: g.pixels_per_line,
            lines: g.lines,
            pitch_x: g.pitch_x,
            pitch_y: g.pitch_y,
            origin_x: g.origin_x,
            origin_y: g.origin_y,
        },
        max_watchers: MAX_WATCHERS,
        snapshot,
    };
    let json = serde_json::to_string(&body).ok()?;
    Some(Event::default().event("snapshot").data(json))
}

async fn events(State(s): State<HttpState>, Path(id): Path<String>) -> Response {
    let Some(slot) = s.svc.get(&id) else {
        return not_found(&id);
    };
    let Some((rx, snapshot)) = slot.watch() else {
        return if slot.info().is_none() {
            not_found(&id)
        } else {
            (
                StatusCode::SERVICE_UNAVAILABLE,
                format!("this session has its maximum of {MAX_WATCHERS} watchers; close one\n"),
            )
                .into_response()
        };
    };
    let Some(first) = snapshot_event(&slot, snapshot) else {
        return not_found(&id);
    };
    let first = tokio_stream::once(Ok::<_, Infallible>(first));
    let watched: Arc<Slot> = slot.clone();
    let mut ended = false;
    let frames = BroadcastStream::new(rx).map_while(move |item| {
        if ended {
            return None;
        }
        let event = match item {
            Ok(frame) => {
                ended = frame.event == LiveEvent::Closed;
                Event::default().event("frame").data(frame.json())
            }
            // Fell behind: what was dropped is in a fresh snapshot.
            Err(BroadcastStreamRecvError::Lagged(n)) => {
                let snap = watched.live_snapshot(n)?;
                snapshot_event(&watched, snap)?
            }
        };
        Some(Ok::<_, Infallible>(event))
    });
    Sse::new(first.chain(frames))
        .keep_alive(KeepAlive::default())
        .into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn html_is_escaped() {
        assert_eq!(
            escape("<a href=\"x\">'&'</a>"),
            "&lt;a href=&quot;x&quot;&gt;&#39;&amp;&#39;&lt;/a&gt;"
        );
    }
}
