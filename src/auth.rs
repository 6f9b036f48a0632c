//! Who may do what: API keys for creating and listing sessions, sessions per key, request rate
//! limits, and a [`Secret`] type that keeps keys out of logs.
//!
//! - Session calls (Scan, Predict, GetSession, CloseSession) need the session's token (checked
//!   in constant time by the service); with API keys configured they need no key: the token is
//!   the capability, handed out once to the key holder who created the session.
//! - CreateSession and ListSessions (which reveals what runs) need an API key when any is
//!   configured, in gRPC metadata `authorization: Bearer <key>`. The HTTP session views
//!   (`/v1/sessions...`) then need the same header; `/healthz`, `/readyz`, `/metrics`, gRPC
//!   health and reflection stay open for probes and scrapers.
//! - Keys are compared in constant time against every configured key (no early exit).
//! - Rate limits are token buckets: per session (every call and every Scan line, counted after
//!   the token is verified, so a stranger cannot spend a session's budget), and per API key (or
//!   per server without keys) for CreateSession and ListSessions. Over the limit is
//!   RESOURCE_EXHAUSTED with a message stating the limit.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::Instant;

use subtle::ConstantTimeEq;
use tonic::Status;
use tonic::metadata::MetadataMap;

use crate::session::rate::TokenBucket;

/// A secret string (API key, token, PEM key) whose `Debug` and `Display` never show it.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(String);

impl Secret {
    /// Wraps a secret.
    pub fn new(s: impl Into<String>) -> Self {
        Self(s.into())
    }

    /// The secret itself: for comparing and sending, never for logging.
    pub fn expose(&self) -> &str {
        &self.0
    }
}

impl std::str::FromStr for Secret {
    type Err = std::convert::Infallible;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(Self::new(s))
    }
}

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Secret(<redacted>)")
    }
}

impl std::fmt::Display for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("<redacted>")
    }
}

/// A token bucket's parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateLimit {
    /// Sustained requests per second (> 0).
    pub per_second: f64,
    /// Requests allowed at once from a full bucket (>= 1).
    pub burst: u32,
}

/// The security settings of a server.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SecurityConfig {
    /// Accepted API keys; empty = creation and listing are open.
    pub api_keys: Vec<Secret>,
    /// Live sessions one API key may hold; 0 = no limit besides the server's max sessions.
    /// Without keys only the server's max sessions applies.
    pub max_sessions_per_key: usize,
    /// Per-session request rate; `None` = unlimited.
    pub session_rate: Option<RateLimit>,
    /// Per-API-key rate of CreateSession and ListSessions; `None` = unlimited.
    pub key_rate: Option<RateLimit>,
}

/// Why an API key file could not be used. Names the file, never shows its content.
#[derive(Debug, thiserror::Error)]
pub enum KeyFileError {
    /// The file could not be read.
    #[error("cannot read API key file {}: {cause}", path.display())]
    Read {
        /// The file.
        path: std::path::PathBuf,
        /// Why (in the message, so not a `source`: the chain would print it twice).
        cause: std::io::Error,
    },
    /// The file holds no key.
    #[error("API key file {} holds no key", path.display())]
    Empty {
        /// The file.
        path: std::path::PathBuf,
    },
}

impl SecurityConfig {
    /// Reads API keys, one per line (blank lines and `#` comments skipped), from a file. The
    /// error names the file but never shows its content.
    pub fn read_key_file(path: &std::path::Path) -> Result<Vec<Secret>, KeyFileError> {
        let text = std::fs::read_to_string(path).map_err(|cause| KeyFileError::Read {
            path: path.to_path_buf(),
            cause,
        })?;
        let keys: Vec<Secret> = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty() && !l.starts_with('#'))
            .map(Secret::new)
            .collect();
        if keys.is_empty() {
            return Err(KeyFileError::Empty {
                path: path.to_path_buf(),
            });
        }
        Ok(keys)
    }
}

/// Which API key a request presented: its index in the configured list, or `None` when no keys
/// are configured (every caller is the same anonymous principal).
pub type Principal = Option<usize>;

/// Enforces a [`SecurityConfig`]. One per server.
#[derive(Debug)]
pub struct Guard {
    cfg: SecurityConfig,
    buckets: Mutex<HashMap<String, TokenBucket>>,
    /// Sessions created per principal (pruned of dead ones at each check). Its lock also makes
    /// check-then-create atomic per server, so concurrent creates cannot overshoot the quota.
    owners: Mutex<HashMap<Principal, Vec<String>>>,
}

/// The bearer credential of `authorization: Bearer <key>`, if present and well formed.
fn bearer(md: &MetadataMap) -> Option<&str> {
    let v = md.get("authorization")?.to_str().ok()?;
    let (scheme, rest) = v.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| rest.trim())
}

/// The key of an HTTP `Authorization` value: `Bearer <key>`, or `Basic` with the key as the
/// password (any user name), which is what a browser sends after asking for it.
fn http_key(v: &str) -> Option<String> {
    use base64::Engine;
    let (scheme, rest) = v.split_once(' ')?;
    if scheme.eq_ignore_ascii_case("bearer") {
        return Some(rest.trim().to_string());
    }
    if !scheme.eq_ignore_ascii_case("basic") {
        return None;
    }
    let raw = base64::engine::general_purpose::STANDARD
        .decode(rest.trim())
        .ok()?;
    let text = String::from_utf8(raw).ok()?;
    let (_, key) = text.split_once(':')?;
    Some(key.to_string())
}

impl Guard {
    /// A guard for `cfg`.
    pub fn new(cfg: SecurityConfig) -> Self {
        Self {
            cfg,
            buckets: Mutex::new(HashMap::new()),
            owners: Mutex::new(HashMap::new()),
        }
    }

    /// Whether API keys are configured.
    pub fn keys_required(&self) -> bool {
        !self.cfg.api_keys.is_empty()
    }

    /// Checks a presented key (`None` = none presented). UNAUTHENTICATED without one or with a
    /// wrong one; the message says how to present it and never echoes it.
    pub fn check_key(&self, presented: Option<&str>) -> Result<Principal, Status> {
        if !self.keys_required() {
            return Ok(None);
        }
        let Some(k) = presented else {
            return Err(Status::unauthenticated(
                "an API key is required: send metadata `authorization: Bearer <key>`",
            ));
        };
        // Every key is compared (no early exit), each in constant time for its length.
        let mut found = None;
        for (i, key) in self.cfg.api_keys.iter().enumerate() {
            if bool::from(key.expose().as_bytes().ct_eq(k.as_bytes())) && found.is_none() {
                found = Some(i);
            }
        }
        found
            .map(Some)
            .ok_or_else(|| Status::unauthenticated("the API key is not valid"))
    }

    /// [`Self::check_key`] on gRPC metadata.
    pub fn check_metadata(&self, md: &MetadataMap) -> Result<Principal, Status> {
        if !self.keys_required() {
            return Ok(None);
        }
        if md.get("authorization").is_some() && bearer(md).is_none() {
            return Err(Status::unauthenticated(
                "malformed authorization metadata: expected `Bearer <key>`",
            ));
        }
        self.check_key(bearer(md))
    }

    fn take(&self, bucket: String, limit: Option<RateLimit>, what: &str) -> Result<(), Status> {
        let Some(l) = limit else {
            return Ok(());
        };
        let now = Instant::now();
        let (rate, full) = (l.per_second, f64::from(l.burst));
        let mut map = self.buckets.lock().unwrap_or_else(|e| e.into_inner());
        // Bound the map: forget buckets that have refilled (they equal a fresh one).
        if map.len() > 10_000 {
            map.retain(|_, b| b.tokens_at(now, rate, full) < full);
        }
        let b = map
            .entry(bucket)
            .or_insert_with(|| TokenBucket::full(full, now));
        if b.take(now, rate, full) {
            Ok(())
        } else {
            Err(Status::resource_exhausted(format!(
                "rate limit exceeded: at most {} requests per second (burst {}) {what}; retry later",
                l.per_second, l.burst
            )))
        }
    }

    /// Spends one request of the session's rate budget.
    pub fn session_request(&self, session_id: &str) -> Result<(), Status> {
        self.take(
            format!("s/{session_id}"),
            self.cfg.session_rate,
            "per session",
        )
    }

    /// Spends one request of the principal's rate budget (CreateSession, ListSessions).
    pub fn key_request(&self, who: Principal) -> Result<(), Status> {
        let name = who.map_or_else(|| "-".to_string(), |i| i.to_string());
        let scope = if who.is_some() {
            "per API key"
        } else {
            "per server"
        };
        self.take(format!("k/{name}"), self.cfg.key_rate, scope)
    }

    /// Runs `create` if `who` is below its session quota, recording the new session as its own.
    /// `live` tells whether a recorded session still exists (closed and evicted ones no longer
    /// count).
    pub fn create_within_quota<T, E>(
        &self,
        who: Principal,
        live: impl Fn(&str) -> bool,
        create: impl FnOnce() -> Result<(String, T), E>,
    ) -> Result<Result<(String, T), E>, Status> {
        let mut owners = self.owners.lock().unwrap_or_else(|e| e.into_inner());
        let mine = owners.entry(who).or_default();
        mine.retain(|id| live(id));
        let max = self.cfg.max_sessions_per_key;
        if who.is_some() && max > 0 && mine.len() >= max {
            return Err(Status::resource_exhausted(format!(
                "this API key holds its maximum of {max} sessions; close one first"
            )));
        }
        let out = create();
        if let Ok((id, _)) = &out {
            mine.push(id.clone());
        }
        Ok(out)
    }

    /// Whether `who` (an API key, not the anonymous principal) created session `id`.
    pub fn owns(&self, who: Principal, id: &str) -> bool {
        who.is_some()
            && self
                .owners
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .get(&who)
                .is_some_and(|ids| ids.iter().any(|s| s == id))
    }

    /// Axum middleware: with API keys configured, the session views (`/v1/...`) need
    /// `Authorization: Bearer <key>` (401 otherwise); health, readiness and metrics stay open.
    pub async fn http_views(
        axum::extract::State(guard): axum::extract::State<std::sync::Arc<Guard>>,
        req: axum::extract::Request,
        next: axum::middleware::Next,
    ) -> axum::response::Response {
        use axum::response::IntoResponse;
        if guard.keys_required() && req.uri().path().starts_with("/v1/") {
            let presented = req
                .headers()
                .get(axum::http::header::AUTHORIZATION)
                .and_then(|v| v.to_str().ok())
                .and_then(http_key);
            if let Err(s) = guard.check_key(presented.as_deref()) {
                use axum::http::header::WWW_AUTHENTICATE;
                // Basic too, so a browser opening a live page asks for the key (as password).
                return (
                    axum::http::StatusCode::UNAUTHORIZED,
                    axum::response::AppendHeaders([
                        (WWW_AUTHENTICATE, "Bearer"),
                        (
                            WWW_AUTHENTICATE,
                            "Basic realm=\"sqdm-learner\", charset=\"UTF-8\"",
                        ),
                    ]),
                    axum::Json(serde_json::json!({ "error": s.message() })),
                )
                    .into_response();
            }
        }
        next.run(req).await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn secrets_never_print() {
        let cfg = SecurityConfig {
            api_keys: vec![Secret::new("hunter2-key")],
            ..Default::default()
        };
        let s = format!("{cfg:?} {}", cfg.api_keys[0]);
        assert!(!s.contains("hunter2"), "{s}");
    }

    #[test]
    fn keys_are_checked_and_bearer_parsed() {
        let g = Guard::new(SecurityConfig {
            api_keys: vec![Secret::new("k1"), Secret::new("k2")],
            ..Default::default()
        });
        assert_eq!(g.check_key(Some("k2")).unwrap(), Some(1));
        assert_eq!(
            g.check_key(Some("k3")).unwrap_err().code(),
            tonic::Code::Unauthenticated
        );
        assert_eq!(
            g.check_key(None).unwrap_err().code(),
            tonic::Code::Unauthenticated
        );
        let mut md = MetadataMap::new();
        md.insert("authorization", "bearer k1".parse().unwrap());
        assert_eq!(g.check_metadata(&md).unwrap(), Some(0));
        md.insert("authorization", "k1".parse().unwrap());
        assert!(g.check_metadata(&md).is_err());
        // No keys configured: everyone is the anonymous principal.
        let open = Guard::new(SecurityConfig::default());
        assert_eq!(open.check_metadata(&MetadataMap::new()).unwrap(), None);
    }

    #[test]
    fn http_keys_come_as_bearer_or_as_the_basic_password() {
        assert_eq!(http_key("Bearer k1").as_deref(), Some("k1"));
        // "viewer:k 2" in base64.
        assert_eq!(http_key("Basic dmlld2VyOmsgMg==").as_deref(), Some("k 2"));
        assert_eq!(http_key("basic !!").as_deref(), None);
        assert_eq!(http_key("Digest k1").as_deref(), None);
        // No colon: not a user:password pair.
        assert_eq!(http_key("Basic azE=").as_deref(), None);
    }

    #[test]
    fn the_bucket_allows_the_burst_then_refuses_then_refills() {
        let g = Guard::new(SecurityConfig {
            session_rate: Some(RateLimit {
                per_second: 20.0,
                burst: 3,
            }),
            ..Default::default()
        });
        for _ in 0..3 {
            g.session_request("a").unwrap();
        }
        let e = g.session_request("a").unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(
            e.message().contains("at most 20 requests per second"),
            "{e}"
        );
        // Another session has its own bucket.
        g.session_request("b").unwrap();
        std::thread::sleep(std::time::Duration::from_millis(120));
        g.session_request("a").unwrap();
    }
}
