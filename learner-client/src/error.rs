//! What a learner call or stream failed with, said for a person at the microscope PC.

use std::time::Duration;

use thiserror::Error;

/// What a learner call or stream failed with.
#[derive(Debug, Error)]
pub enum ClientError {
    /// The address has no `http://` or `https://` (tonic would say only "scheme is missing").
    #[error(
        "the learner address {url:?} has no scheme: write http://{url} (or https://{url} if the \
         learner runs with --tls-cert)"
    )]
    NoScheme {
        /// The address given.
        url: String,
    },
    /// The URL is not a gRPC endpoint.
    #[error("learner URL {url:?}: {source}")]
    Url {
        /// The URL given.
        url: String,
        /// Why tonic refused it.
        source: tonic::transport::Error,
    },
    /// No connection could be made.
    #[error("cannot connect to the learner at {url}: {cause}")]
    Connect {
        /// The URL given.
        url: String,
        /// What failed, with what to try (from the transport error's chain).
        cause: String,
        /// The transport's error (not a `source`: `cause` already says what its chain does).
        transport: tonic::transport::Error,
    },
    /// The API key cannot be sent as gRPC metadata (it must be visible ASCII).
    #[error("the API key is not valid gRPC metadata (visible ASCII only)")]
    ApiKey,
    /// The affinity key cannot be sent as gRPC metadata.
    #[error("the affinity key {0:?} is not valid gRPC metadata")]
    AffinityKey(String),
    /// A call was refused or failed.
    #[error("{call}: {}", describe_status(status))]
    Status {
        /// The RPC (or stream step) that failed.
        call: &'static str,
        /// The server's or the transport's status (boxed: it is large).
        status: Box<tonic::Status>,
    },
    /// The stream's first response was not `opened`.
    #[error("expected ScanOpened as the first response of the stream, got {0}")]
    NotOpened(String),
    /// The server ended the Scan stream without a status.
    #[error("the server closed the scan stream")]
    StreamClosed,
    /// Re-opening the Scan stream failed for as long as the reconnect policy allowed.
    #[error(
        "could not re-open the scan stream: {attempts} attempts in {elapsed:.1?}, last: {last}"
    )]
    ReconnectFailed {
        /// Open attempts made.
        attempts: u32,
        /// From the first attempt to giving up.
        elapsed: Duration,
        /// The last attempt's error.
        last: Box<ClientError>,
    },
    /// The server rejected the line (or built no model for it); the stream stays open.
    #[error("line {line_index} rejected ({}): {message}", code_name(*code))]
    LineRejected {
        /// The offending line.
        line_index: u32,
        /// The status code the server gave (`ScanError.code`).
        code: tonic::Code,
        /// The server's message (it names the field).
        message: String,
    },
}

impl ClientError {
    pub(crate) fn status(call: &'static str) -> impl FnOnce(tonic::Status) -> ClientError {
        move |s| ClientError::Status {
            call,
            status: Box::new(s),
        }
    }

    /// A failure of the way to the server, not the server's verdict: no connection, UNAVAILABLE
    /// (a replica down: the router says so), a stream reset in transit (a killed server or
    /// proxy ends it with RST_STREAM, seen as INTERNAL or UNKNOWN), or a stream the server ended
    /// without a status (a draining server). Re-opening the session may cure it; NOT_FOUND,
    /// PERMISSION_DENIED and the like it will not.
    pub fn is_transient(&self) -> bool {
        match self {
            ClientError::Connect { .. } | ClientError::StreamClosed => true,
            ClientError::Status { status, .. } => status_is_transient(status),
            _ => false,
        }
    }
}

fn status_is_transient(s: &tonic::Status) -> bool {
    use tonic::Code;
    match s.code() {
        Code::Unavailable => true,
        Code::Internal | Code::Unknown | Code::Cancelled => {
            let m = s.message().to_ascii_lowercase();
            [
                "rst_stream",
                "stream removed",
                "h2 protocol error",
                "stream error",
                "connection reset",
                "broken pipe",
                "goaway",
                "transport error",
                "error reading a body",
                // hyper cancels a request whose connection died (seen re-opening the stream
                // right after a server was killed): CANCELLED "operation was canceled".
                "operation was canceled",
                "connection closed",
            ]
            .iter()
            .any(|k| m.contains(k))
        }
        _ => false,
    }
}

/// A status with a hint for the codes a user can act on.
fn describe_status(s: &tonic::Status) -> String {
    use tonic::Code;
    let hint = match s.code() {
        Code::Unauthenticated => {
            " (the server requires an API key: send `authorization: Bearer <key>`)"
        }
        Code::PermissionDenied => " (the API key or the session token is wrong)",
        Code::Unavailable => {
            " (the learner is not reachable: is it running, and is the address right? If it \
             uses TLS, use https://; if not, http://)"
        }
        Code::DeadlineExceeded => " (the learner did not answer in time)",
        _ => "",
    };
    format!("{}: {}{hint}", code_name(s.code()), s.message())
}

/// The gRPC name of a status code (`INVALID_ARGUMENT`).
pub fn code_name(c: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match c {
        Ok => "OK",
        Cancelled => "CANCELLED",
        Unknown => "UNKNOWN",
        InvalidArgument => "INVALID_ARGUMENT",
        DeadlineExceeded => "DEADLINE_EXCEEDED",
        NotFound => "NOT_FOUND",
        AlreadyExists => "ALREADY_EXISTS",
        PermissionDenied => "PERMISSION_DENIED",
        ResourceExhausted => "RESOURCE_EXHAUSTED",
        FailedPrecondition => "FAILED_PRECONDITION",
        Aborted => "ABORTED",
        OutOfRange => "OUT_OF_RANGE",
        Unimplemented => "UNIMPLEMENTED",
        Internal => "INTERNAL",
        Unavailable => "UNAVAILABLE",
        DataLoss => "DATA_LOSS",
        Unauthenticated => "UNAUTHENTICATED",
    }
}

/// The ScanError's code as a status code.
pub(crate) fn scan_error_code(code: u32) -> tonic::Code {
    tonic::Code::from(i32::try_from(code).unwrap_or(i32::MAX))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transport_failures_are_transient_and_server_verdicts_are_not() {
        let st = |s: tonic::Status| ClientError::Status {
            call: "Scan",
            status: Box::new(s),
        };
        for t in [
            tonic::Status::unavailable("no healthy upstream"),
            tonic::Status::internal("h2 protocol error: stream error received: unspecific"),
            tonic::Status::unknown("Received RST_STREAM with error code 2"),
            tonic::Status::cancelled("operation was canceled"),
        ] {
            assert!(st(t.clone()).is_transient(), "{t:?}");
        }
        for t in [
            tonic::Status::not_found("session_id \"r1-x\" is not a live session"),
            tonic::Status::permission_denied("token"),
            tonic::Status::internal("the fit failed"),
            tonic::Status::invalid_argument("values"),
        ] {
            assert!(!st(t.clone()).is_transient(), "{t:?}");
        }
        assert!(ClientError::StreamClosed.is_transient());
        assert!(!ClientError::ApiKey.is_transient());
    }

    #[test]
    fn a_status_names_its_code_and_a_hint_where_the_user_can_act() {
        let s = describe_status(&tonic::Status::unauthenticated("missing API key"));
        assert_eq!(
            s,
            "UNAUTHENTICATED: missing API key (the server requires an API key: send \
             `authorization: Bearer <key>`)"
        );
        let s = describe_status(&tonic::Status::invalid_argument(
            "line.values has 2 entries",
        ));
        assert_eq!(s, "INVALID_ARGUMENT: line.values has 2 entries");
    }

    #[test]
    fn a_rejected_line_names_its_code() {
        let e = ClientError::LineRejected {
            line_index: 3,
            code: scan_error_code(3),
            message: "line.values has 7 entries, expected 8".into(),
        };
        assert_eq!(
            e.to_string(),
            "line 3 rejected (INVALID_ARGUMENT): line.values has 7 entries, expected 8"
        );
        assert_eq!(scan_error_code(9), tonic::Code::FailedPrecondition);
        assert_eq!(scan_error_code(u32::MAX), tonic::Code::Unknown);
    }
}
