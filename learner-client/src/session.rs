//! One session on a learner: created (or attached to by its [`SessionHandle`]), its Scan stream
//! opened ([`LearnerSession::open`] returns the [`ScanStream`]), its state read, and closed.

use serde::{Deserialize, Serialize};
use sqdm_proto::learner_client::LearnerClient;
use sqdm_proto::{self as proto, AFFINITY_HEADER};
use tonic::metadata::MetadataValue;
use tonic::transport::Channel;

use crate::{ClientError, ReconnectPolicy, ScanStream};

/// A fresh random affinity key (128-bit hex: valid as a session id and as metadata).
pub fn affinity_key() -> String {
    format!("{:032x}", rand::random::<u128>())
}

/// How a session is created besides its config.
#[derive(Clone, Debug, Default)]
pub struct CreateOptions {
    /// Sent as `authorization: Bearer <key>` on CreateSession (servers started with API keys
    /// need it; session calls do not, the token is the capability).
    pub api_key: Option<String>,
    /// The affinity key (and so the session id); `None` = a fresh random one.
    pub affinity_key: Option<String>,
    /// Prime the session with another one's lines (`CreateSessionRequest.prior_session`): that
    /// session's handle (its token authorises the read).
    pub prior_session: Option<SessionHandle>,
}

/// What names a session to the server: enough to attach to it again from another process or
/// after a restart (it serialises, e.g. to a JSON file beside a scan). The token is the
/// session's capability: `Debug` never prints it; keep serialised handles private.
#[derive(Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SessionHandle {
    /// The session id the server gave.
    pub session_id: String,
    /// The secret every call on the session carries.
    pub token: String,
    /// The key sent in [`AFFINITY_HEADER`] on every call (the id, when the server adopted the
    /// key the session was created with).
    pub affinity: String,
}

impl SessionHandle {
    /// The handle of session `session_id` whose affinity key is its id (every session this
    /// client creates).
    pub fn new(session_id: impl Into<String>, token: impl Into<String>) -> Self {
        let session_id = session_id.into();
        Self {
            affinity: session_id.clone(),
            session_id,
            token: token.into(),
        }
    }
}

impl std::fmt::Debug for SessionHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SessionHandle")
            .field("session_id", &self.session_id)
            .field("affinity", &self.affinity)
            .finish_non_exhaustive()
    }
}

/// `msg` with the affinity key and, if given, the API key as `authorization: Bearer`.
pub(crate) fn with_metadata<T>(
    msg: T,
    affinity: &str,
    api_key: Option<&str>,
) -> Result<tonic::Request<T>, ClientError> {
    let mut req = tonic::Request::new(msg);
    let v = MetadataValue::try_from(affinity)
        .map_err(|_| ClientError::AffinityKey(affinity.to_string()))?;
    req.metadata_mut().insert(AFFINITY_HEADER, v);
    if let Some(key) = api_key {
        let v =
            MetadataValue::try_from(format!("Bearer {key}")).map_err(|_| ClientError::ApiKey)?;
        req.metadata_mut().insert("authorization", v);
    }
    Ok(req)
}

/// One session on a learner: created (or attached to), its Scan stream opened, its state read,
/// and closed. Every call carries the session's id in [`AFFINITY_HEADER`].
#[derive(Clone)]
pub struct LearnerSession {
    client: LearnerClient<Channel>,
    handle: SessionHandle,
}

impl std::fmt::Debug for LearnerSession {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LearnerSession")
            .field("handle", &self.handle)
            .finish_non_exhaustive()
    }
}

impl LearnerSession {
    /// Creates a session with `config` under a fresh affinity key and no API key.
    pub async fn create(
        client: LearnerClient<Channel>,
        config: proto::SessionConfig,
    ) -> Result<Self, ClientError> {
        Self::create_with(client, config, &CreateOptions::default()).await
    }

    /// Creates a session with `config` and `options`.
    pub async fn create_with(
        mut client: LearnerClient<Channel>,
        config: proto::SessionConfig,
        options: &CreateOptions,
    ) -> Result<Self, ClientError> {
        let key = options.affinity_key.clone().unwrap_or_else(affinity_key);
        let req = with_metadata(
            proto::CreateSessionRequest {
                config: Some(config),
                prior_session: options.prior_session.as_ref().map(|h| proto::PriorSession {
                    session_id: h.session_id.clone(),
                    token: h.token.clone(),
                }),
            },
            &key,
            options.api_key.as_deref(),
        )?;
        let created = client
            .create_session(req)
            .await
            .map_err(ClientError::status("CreateSession"))?
            .into_inner();
        // Later calls carry the id the server returned: a replica with a replica id prefixes it
        // (`r1-<key>`), and the router routes on that prefix (deploy/README.md).
        Ok(Self::attach(
            client,
            SessionHandle::new(created.session_id, created.token),
        ))
    }

    /// An existing session (e.g. to resume a scan after a reconnect or in another process).
    pub fn attach(client: LearnerClient<Channel>, handle: SessionHandle) -> Self {
        Self { client, handle }
    }

    /// What names the session (serialisable: keep it to [`attach`](Self::attach) later).
    pub fn handle(&self) -> &SessionHandle {
        &self.handle
    }

    /// The session id.
    pub fn id(&self) -> &str {
        &self.handle.session_id
    }

    /// The session's token (its capability: keep it out of logs).
    pub fn token(&self) -> &str {
        &self.handle.token
    }

    /// Opens a Scan stream on the session and waits for its `opened`, which says how many lines
    /// the session holds already ([`ScanStream::opened`]). A stream opened before on the
    /// session is superseded (the server refuses its chunks from then on).
    pub async fn open(&self) -> Result<ScanStream, ClientError> {
        ScanStream::open(self.client.clone(), self.handle.clone()).await
    }

    /// [`open`](Self::open), retried after transient failures as
    /// [`ScanStream::reopen`] does; an error that is not transient (the session is gone, the
    /// token is wrong) is returned at once.
    pub async fn open_with(&self, policy: &ReconnectPolicy) -> Result<ScanStream, ClientError> {
        ScanStream::open_with(self.client.clone(), self.handle.clone(), policy).await
    }

    /// GetSession.
    pub async fn info(&mut self) -> Result<proto::SessionInfo, ClientError> {
        let req = with_metadata(
            proto::GetSessionRequest {
                session_id: self.handle.session_id.clone(),
                token: self.handle.token.clone(),
            },
            &self.handle.affinity,
            None,
        )?;
        Ok(self
            .client
            .get_session(req)
            .await
            .map_err(ClientError::status("GetSession"))?
            .into_inner())
    }

    /// Closes the session on the server (its streams end).
    pub async fn close(mut self) -> Result<(), ClientError> {
        let req = with_metadata(
            proto::CloseSessionRequest {
                session_id: std::mem::take(&mut self.handle.session_id),
                token: std::mem::take(&mut self.handle.token),
            },
            &self.handle.affinity,
            None,
        )?;
        self.client
            .close_session(req)
            .await
            .map_err(ClientError::status("CloseSession"))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_carry_the_affinity_key_and_the_api_key_as_bearer() {
        let r = with_metadata((), "0123456789abcdef0123", Some("k3y")).unwrap();
        assert_eq!(
            r.metadata().get(AFFINITY_HEADER).unwrap(),
            "0123456789abcdef0123"
        );
        assert_eq!(r.metadata().get("authorization").unwrap(), "Bearer k3y");
        let key = affinity_key();
        let r = with_metadata((), &key, None).unwrap();
        assert!(r.metadata().get("authorization").is_none());
        // A valid session id: 16-64 characters of [A-Za-z0-9_-].
        assert_eq!(key.len(), 32);
        assert!(key.bytes().all(|b| b.is_ascii_hexdigit()), "{key}");
    }

    #[test]
    fn a_key_that_is_not_metadata_is_an_error_not_a_panic() {
        assert!(matches!(
            with_metadata((), "ok-key-0123456789", Some("bad\nkey")),
            Err(ClientError::ApiKey)
        ));
        assert!(matches!(
            with_metadata((), "bad\u{7f}", None),
            Err(ClientError::AffinityKey(_))
        ));
    }

    #[test]
    fn a_handle_serialises_and_its_debug_hides_the_token() {
        let h = SessionHandle::new("r1-0123456789abcdef", "s3cret-token");
        let json = serde_json::to_string(&h).unwrap();
        assert_eq!(
            json,
            r#"{"session_id":"r1-0123456789abcdef","token":"s3cret-token","affinity":"r1-0123456789abcdef"}"#
        );
        assert_eq!(serde_json::from_str::<SessionHandle>(&json).unwrap(), h);
        assert!(!format!("{h:?}").contains("s3cret"), "{h:?}");
    }
}
