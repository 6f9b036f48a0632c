//! Priming a new session with another's lines: the other session's scan so far becomes the new
//! one's prior map, if the caller may read it (its token, or the API key that created it) and
//! it has the same grid.

use std::sync::Arc;

use super::{Service, ServiceError};
use crate::session::{PriorMap, SessionConfig};

/// Another session named as a prior: its id and the token presented for it.
#[derive(Debug, Clone, Copy)]
pub struct PriorSessionRef<'a> {
    /// The session's id.
    pub session_id: &'a str,
    /// Its token as presented (may be empty).
    pub token: &'a str,
    /// The API key of the request created that session (a key that owns both).
    pub owned_by_caller: bool,
}

impl Service {
    /// `cfg` with its prior map taken from the session `from` names: its stored lines as
    /// measured, pixels of lines not stored (and invalid pixels) invalid. Errors name the field:
    /// `prior_session.session_id` (missing, not live, another grid, no line yet),
    /// `prior_session.token` (not that session's, and the caller's key does not own it).
    pub fn primed_config(
        &self,
        cfg: Option<SessionConfig>,
        from: PriorSessionRef<'_>,
    ) -> Result<Option<SessionConfig>, ServiceError> {
        let Some(mut cfg) = cfg else {
            return Ok(None);
        };
        let invalid = |m: String| self.count(ServiceError::InvalidArgument(m));
        if cfg.prior.is_some() {
            return Err(invalid(
                "prior_session and config.prior are exclusive: send one".into(),
            ));
        }
        let id = from.session_id;
        if id.is_empty() {
            return Err(invalid("prior_session.session_id is required".into()));
        }
        let Some(slot) = self.get(id) else {
            return Err(self.count(ServiceError::NotFound(format!(
                "prior_session.session_id {id:?} is not a live session"
            ))));
        };
        if !from.owned_by_caller && !slot.token_matches(from.token) {
            return Err(self.count(ServiceError::PermissionDenied(format!(
                "prior_session.token does not match prior_session.session_id {id:?}: send that \
                 session's token, or create with the API key that created it"
            ))));
        }
        let st = slot.lock();
        if st.closed {
            return Err(self.count(ServiceError::NotFound(format!(
                "prior_session.session_id {id:?} was closed"
            ))));
        }
        let other = st.session.spec().grid;
        if cfg.grid != Some(other) {
            return Err(invalid(format!(
                "prior_session.session_id {id:?} has another grid ({} x {} pixels, pitch {} x {} nm, \
                 origin ({}, {}) nm) than config.grid: a prior must be a map of the same raster",
                other.pixels_per_line,
                other.lines,
                other.pitch_x,
                other.pitch_y,
                other.origin_x,
                other.origin_y
            )));
        }
        let w = other.pixels_per_line as usize;
        let n = w * other.lines as usize;
        let mut values = vec![0.0; n];
        let mut valid = vec![false; n];
        for (&k, line) in st.session.lines() {
            let at = k as usize * w;
            if at + w > n {
                continue;
            }
            values[at..at + w].copy_from_slice(&line.values);
            for (i, &ok) in line.valid.iter().enumerate() {
                valid[at + i] = ok;
            }
        }
        drop(st);
        if !valid.iter().any(|&v| v) {
            return Err(invalid(format!(
                "prior_session.session_id {id:?} holds no valid pixel yet: prime from a session \
                 that has scanned"
            )));
        }
        cfg.prior = Some(Arc::new(PriorMap {
            values,
            valid,
            source_session_id: id.to_string(),
        }));
        Ok(Some(cfg))
    }
}
