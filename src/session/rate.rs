//! A token bucket: the one rate limit of the server (a session's chunk rate here, the request
//! rates of `auth` on the adapters' side). Plain numbers in, a yes or no out; the caller says
//! what the refusal means.

use std::time::Instant;

/// Tokens refilled at `per_second` up to `capacity`; each request takes one.
#[derive(Debug, Clone, Copy)]
pub struct TokenBucket {
    tokens: f64,
    at: Instant,
}

impl TokenBucket {
    /// A full bucket at `now`.
    pub fn full(capacity: f64, now: Instant) -> Self {
        Self {
            tokens: capacity,
            at: now,
        }
    }

    /// The tokens at `now` (refilled at `per_second` since the last request, at most
    /// `capacity`).
    pub fn tokens_at(&self, now: Instant, per_second: f64, capacity: f64) -> f64 {
        let dt = now.saturating_duration_since(self.at).as_secs_f64();
        (self.tokens + dt * per_second).min(capacity)
    }

    /// Takes a token at `now`: `false` (and nothing taken) if less than one is left.
    pub fn take(&mut self, now: Instant, per_second: f64, capacity: f64) -> bool {
        self.tokens = self.tokens_at(now, per_second, capacity);
        self.at = now;
        if self.tokens < 1.0 {
            return false;
        }
        self.tokens -= 1.0;
        true
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    #[test]
    fn a_full_bucket_gives_its_capacity_then_refills_at_the_rate() {
        let t0 = Instant::now();
        let mut b = TokenBucket::full(3.0, t0);
        assert!((0..3).all(|_| b.take(t0, 2.0, 3.0)));
        assert!(!b.take(t0, 2.0, 3.0));
        // Half a second at 2 per second: one token.
        let t1 = t0 + Duration::from_millis(500);
        assert!(b.take(t1, 2.0, 3.0));
        assert!(!b.take(t1, 2.0, 3.0));
        // Never above capacity however long it waits.
        let t2 = t1 + Duration::from_secs(60);
        assert_eq!(b.tokens_at(t2, 2.0, 3.0), 3.0);
    }
}
