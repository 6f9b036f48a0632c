//! The server's /metrics as the report reads it: CPU seconds and the provisional-latency
//! quantiles from the difference of two scrapes.

use std::net::SocketAddr;
use std::time::Duration;

/// The server's /metrics text (plain HTTP/1.0 on `addr`); `None` if it cannot be read.
pub(super) async fn scrape(addr: SocketAddr) -> Option<String> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let read = async {
        let mut s = tokio::net::TcpStream::connect(addr).await.ok()?;
        s.write_all(b"GET /metrics HTTP/1.0\r\nHost: sqdm\r\n\r\n")
            .await
            .ok()?;
        let mut body = String::new();
        s.read_to_string(&mut body).await.ok()?;
        Some(body)
    };
    tokio::time::timeout(Duration::from_secs(5), read)
        .await
        .ok()
        .flatten()
}

/// The server's `process_cpu_seconds_total` from its /metrics; `None` if it cannot be read.
pub async fn server_cpu_seconds(addr: SocketAddr) -> Option<f64> {
    cpu_seconds(&scrape(addr).await?)
}

pub(super) fn cpu_seconds(metrics: &str) -> Option<f64> {
    metrics
        .lines()
        .find_map(|l| l.strip_prefix("process_cpu_seconds_total "))
        .and_then(|v| v.trim().parse().ok())
}

/// `sqdm_provisional_latency_seconds`' cumulative buckets (upper bound s, count), in order.
fn provisional_buckets(metrics: &str) -> Vec<(f64, u64)> {
    metrics
        .lines()
        .filter_map(|l| l.strip_prefix("sqdm_provisional_latency_seconds_bucket{le=\""))
        .filter_map(|l| {
            let (le, rest) = l.split_once("\"}")?;
            let le = if le == "+Inf" {
                f64::INFINITY
            } else {
                le.parse().ok()?
            };
            Some((le, rest.trim().parse().ok()?))
        })
        .collect()
}

/// The server's own provisional latency (line received -> prediction handed to the stream)
/// between two scrapes, as the upper bounds of the buckets holding its p50 and p99, ms; `None`
/// without samples, or if the p99 lies past the last finite bucket.
pub(super) fn server_provisional_bounds(before: &str, after: &str) -> Option<[f64; 2]> {
    let (b, a) = (provisional_buckets(before), provisional_buckets(after));
    let diff: Vec<(f64, u64)> = a
        .iter()
        .map(|&(le, n)| {
            let n0 = b.iter().find(|(l, _)| *l == le).map_or(0, |&(_, n)| n);
            (le, n.saturating_sub(n0))
        })
        .collect();
    let total = diff.last()?.1;
    if total == 0 {
        return None;
    }
    let bound = |q: f64| {
        diff.iter()
            .find(|&&(_, n)| n as f64 >= q * total as f64)
            .map(|&(le, _)| le * 1e3)
            .filter(|v| v.is_finite())
    };
    Some([bound(0.5)?, bound(0.99)?])
}
