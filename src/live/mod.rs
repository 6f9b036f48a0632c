//! Watching a scan live in a browser.
//!
//! - [`feed`]: each session's feed of small events (lines, predictions, fits, pixel chunks),
//!   published by the service as they happen and fanned out through a bounded ring, so a slow
//!   or stalled browser drops frames and never makes the session wait; the bounded history a
//!   reloaded page starts from. Below the service: domain types and a broadcast channel only.
//! - [`page`]: the HTTP side, an adapter beside [`crate::http`]: the session's live page, the
//!   index of sessions, the server-sent event stream, and the page's script and style (plain
//!   canvas, compiled in with `include_str!`; no CDN, no third-party code).
pub mod feed;
pub mod page;

#[cfg(test)]
mod tests;
