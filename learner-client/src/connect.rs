//! Connecting to a learner, and the backoff of re-opening a broken stream.

use std::time::Duration;

use sqdm_proto::learner_client::LearnerClient;
use tonic::transport::{Channel, Endpoint};

use crate::ClientError;

/// Largest gRPC message either way (an R2-size line with its variance is far below it).
const MAX_MESSAGE_BYTES: usize = 64 << 20;

/// Bounded exponential backoff for re-opening a broken Scan stream: the n-th wait is
/// `min(max_delay, initial_delay * multiplier^(n-1))`; give up after `max_attempts` attempts or
/// once `deadline` has passed since the stream broke, whichever comes first. The same shape and
/// defaults as the Python package's `ReconnectPolicy`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReconnectPolicy {
    /// The first wait.
    pub initial_delay: Duration,
    /// Growth per attempt (>= 1).
    pub multiplier: f64,
    /// The longest wait.
    pub max_delay: Duration,
    /// Attempts at most (0 = never reconnect).
    pub max_attempts: u32,
    /// From the break to giving up.
    pub deadline: Duration,
}

impl Default for ReconnectPolicy {
    fn default() -> Self {
        Self {
            initial_delay: Duration::from_millis(100),
            multiplier: 2.0,
            max_delay: Duration::from_secs(2),
            max_attempts: 20,
            deadline: Duration::from_secs(30),
        }
    }
}

impl ReconnectPolicy {
    /// The wait before attempt `n` (1-based) after a failed one.
    pub fn delay(&self, n: u32) -> Duration {
        let f = self
            .multiplier
            .max(1.0)
            .powi(n.saturating_sub(1).min(64) as i32);
        let d = self.initial_delay.as_secs_f64() * f;
        Duration::from_secs_f64(d.min(self.max_delay.as_secs_f64()).max(0.0))
    }
}

/// Connects a gRPC client to `url` (e.g. `http://127.0.0.1:50051`), with message limits large
/// enough for any grid the server accepts.
pub async fn connect(url: &str) -> Result<LearnerClient<Channel>, ClientError> {
    if !url.contains("://") {
        return Err(ClientError::NoScheme {
            url: url.to_string(),
        });
    }
    let endpoint = Endpoint::from_shared(url.to_string()).map_err(|source| ClientError::Url {
        url: url.to_string(),
        source,
    })?;
    let channel = endpoint
        .connect()
        .await
        .map_err(|transport| ClientError::Connect {
            url: url.to_string(),
            cause: describe_connect(url, &transport),
            transport,
        })?;
    Ok(LearnerClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES))
}

/// The innermost cause of a failed connection, said for a person at the microscope PC, with what
/// to try. tonic's own message is only "transport error"; the reason is in its source chain.
fn describe_connect(url: &str, e: &tonic::transport::Error) -> String {
    use std::error::Error as _;
    let mut io_kind = None;
    let mut innermost = e.to_string();
    let mut cur: Option<&(dyn std::error::Error + 'static)> = e.source();
    while let Some(c) = cur {
        if let Some(io) = c.downcast_ref::<std::io::Error>() {
            io_kind = Some(io.kind());
        }
        innermost = c.to_string();
        cur = c.source();
    }
    let tls = url.starts_with("https://");
    use std::io::ErrorKind as K;
    match io_kind {
        Some(K::ConnectionRefused) => format!(
            "connection refused ({innermost}): no learner listens there; start one \
             (`sqdm-learner serve`, default 127.0.0.1:50051) or check the host and port"
        ),
        Some(K::TimedOut) => {
            format!("timed out ({innermost}): check the address, the network and any firewall")
        }
        Some(K::ConnectionReset | K::ConnectionAborted | K::UnexpectedEof) => format!(
            "the server closed the connection ({innermost}): {}",
            if tls {
                "it may not speak TLS: try http:// instead of https://"
            } else {
                "if it uses TLS (--tls-cert), use https://"
            }
        ),
        _ if innermost.contains("dns") || innermost.contains("lookup") => {
            format!("cannot resolve the host ({innermost}): check its name")
        }
        _ if tls && (innermost.contains("certificate") || innermost.contains("tls")) => format!(
            "TLS failed ({innermost}): check the server's certificate and that it runs with \
             --tls-cert"
        ),
        _ => innermost,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_refused_connection_says_so_and_what_to_try() {
        // Port 1 on loopback: nothing listens there, so the kernel refuses at once.
        let e = connect("http://127.0.0.1:1").await.unwrap_err().to_string();
        assert!(
            e.starts_with(
                "cannot connect to the learner at http://127.0.0.1:1: connection refused"
            ),
            "{e}"
        );
        assert!(e.contains("sqdm-learner serve"), "{e}");
    }

    #[tokio::test]
    async fn an_address_without_a_scheme_says_how_to_write_it() {
        let e = connect("127.0.0.1:50051").await.unwrap_err().to_string();
        assert!(e.contains("write http://127.0.0.1:50051"), "{e}");
    }

    #[test]
    fn the_backoff_grows_to_its_cap() {
        let p = ReconnectPolicy::default();
        let ms = |n| p.delay(n).as_millis();
        assert_eq!(
            (ms(1), ms(2), ms(3), ms(5), ms(6), ms(60)),
            (100, 200, 400, 1600, 2000, 2000)
        );
    }
}
