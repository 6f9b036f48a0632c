//! Session ids, tokens and replica ids: how they are made and what a client may choose.

use rand::Rng;

use super::ServiceError;

pub(super) fn random_hex<const N: usize>() -> String {
    let bytes: [u8; N] = rand::rng().random();
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Request metadata a Kubernetes/Envoy deployment hashes to route every call of a session to
/// one replica (deploy/README.md). On CreateSession its value becomes the session id.
pub use sqdm_proto::AFFINITY_HEADER;

/// A client-chosen session id must be 16-64 characters of `[A-Za-z0-9_-]` (a UUID or 128-bit
/// hex fits): it appears in URLs, logs and store keys, and a short one would collide.
pub fn check_requested_id(id: &str) -> Result<(), ServiceError> {
    let ok_char = |c: char| c.is_ascii_alphanumeric() || c == '-' || c == '_';
    if (16..=64).contains(&id.len()) && id.chars().all(ok_char) {
        Ok(())
    } else {
        Err(ServiceError::InvalidArgument(format!(
            "metadata {AFFINITY_HEADER} must be 16-64 characters of [A-Za-z0-9_-] (it becomes \
             the session id), got {id:?}"
        )))
    }
}

/// A replica id is 1-16 characters of `[a-z0-9]` (e.g. `r0`): it prefixes session ids (with a
/// `-`, which it may not contain, so `r1-` never matches `r10-...`) and a router's
/// header-prefix match.
pub fn check_replica_id(id: &str) -> Result<(), ServiceError> {
    let ok_char = |c: char| c.is_ascii_lowercase() || c.is_ascii_digit();
    if (1..=16).contains(&id.len()) && id.chars().all(ok_char) {
        Ok(())
    } else {
        Err(ServiceError::InvalidArgument(format!(
            "replica id must be 1-16 characters of [a-z0-9], got {id:?}"
        )))
    }
}
