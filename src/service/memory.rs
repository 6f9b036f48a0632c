//! The server-wide memory budget: the sum of the live sessions' footprints, each as the
//! per-session budget estimates what it holds now ([`crate::session::Session::footprint`]),
//! held to `--server-memory-mib`. A session is charged when it is created or restored and
//! again each time it stores a line; the charge is released when it is closed or evicted.

use std::sync::Mutex;

use metrics::Gauge;

use crate::session::budget::MIB;

/// The sum of the live sessions' charges, against the limit.
pub(super) struct Ledger {
    total: Mutex<u64>,
    limit: u64,
    gauge: Gauge,
}

impl Ledger {
    pub(super) fn new(limit: u64, gauge: Gauge) -> Self {
        gauge.set(0.0);
        Self {
            total: Mutex::new(0),
            limit,
            gauge,
        }
    }

    /// Moves one session's charge from `old` to `new` bytes if the total stays within the
    /// limit (a charge that shrinks always does); else leaves it and returns the total the
    /// change would have made.
    pub(super) fn change(&self, old: u64, new: u64) -> Result<(), u64> {
        let mut t = self.total.lock().unwrap_or_else(|e| e.into_inner());
        let next = t.saturating_sub(old).saturating_add(new);
        if new > old && next > self.limit {
            return Err(next);
        }
        *t = next;
        self.gauge.set(next as f64);
        Ok(())
    }

    /// Bytes the live sessions are charged.
    pub(super) fn total(&self) -> u64 {
        *self.total.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The limit, bytes.
    pub(super) fn limit(&self) -> u64 {
        self.limit
    }
}

/// Bytes as MiB, one decimal.
pub(super) fn mib(b: u64) -> String {
    format!("{:.1} MiB", b as f64 / MIB as f64)
}
