//! Prometheus metrics of one server. The recorder is owned by the server, not installed
//! globally, so several servers in one process (the integration tests) each count their own.
//! Handles are registered once at start; error counters are registered per kind on first use.

use std::sync::Arc;
use std::time::Duration;

use metrics::{Counter, Gauge, Histogram, Key, Label, Level, Metadata, Recorder};
use metrics_exporter_prometheus::{BuildError, Matcher, PrometheusBuilder, PrometheusRecorder};

/// Buckets of the provisional latency, seconds: the target is <= 5 ms p50.
const LATENCY_BUCKETS: &[f64] = &[
    0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0,
];
/// Buckets of the fit duration, seconds: R1's backward scan is 9.5 s, R2's 27 s.
const FIT_BUCKETS: &[f64] = &[0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0];

const META: Metadata<'static> = Metadata::new("sqdm_learner", Level::INFO, Some(module_path!()));

/// Metric names.
pub mod names {
    /// Counter: lines accepted.
    pub const LINES: &str = "sqdm_lines_received_total";
    /// Counter: errors returned, label `kind`.
    pub const ERRORS: &str = "sqdm_errors_total";
    /// Counter: predictions sent, label `kind` (provisional, refined).
    pub const PREDICTIONS: &str = "sqdm_predictions_sent_total";
    /// Histogram: line received -> provisional prediction sent, seconds.
    pub const PROVISIONAL_LATENCY: &str = "sqdm_provisional_latency_seconds";
    /// Histogram: hyperparameter fit wall-clock time, seconds.
    pub const FIT_DURATION: &str = "sqdm_fit_duration_seconds";
    /// Counter: fits finished, label `outcome` (ok, failed, stale).
    pub const FITS: &str = "sqdm_fits_total";
    /// Counter: provisional conditionings, label `path`: `reused` (the previous factorisation
    /// moved with the window, O(n m)) or `fresh` (O(n m^2): first lines, new hyperparameters,
    /// lost pixels, rescans).
    pub const CONDITIONINGS: &str = "sqdm_conditionings_total";
    /// Gauge: live sessions.
    pub const SESSIONS: &str = "sqdm_sessions";
    /// Gauge: sessions with a fit queued or running.
    pub const PENDING_FITS: &str = "sqdm_pending_fits";
    /// Counter: predictions sent, label `predictor` (gp, previous_line, linear): which
    /// predictor the session's feedforward policy served.
    pub const FEEDFORWARD_PREDICTOR: &str = "sqdm_feedforward_predictions_total";
}

/// The server's metrics.
#[derive(Clone)]
pub struct Metrics {
    recorder: Arc<PrometheusRecorder>,
    /// Lines accepted.
    pub lines: Counter,
    /// Provisional predictions sent.
    pub provisional: Counter,
    /// Refined predictions sent.
    pub refined: Counter,
    /// Provisional latency.
    pub provisional_latency: Histogram,
    /// Fit duration.
    pub fit_duration: Histogram,
    /// Live sessions.
    pub sessions: Gauge,
    /// Sessions with a fit queued or running.
    pub pending_fits: Gauge,
}

impl std::fmt::Debug for Metrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Metrics").finish_non_exhaustive()
    }
}

impl Metrics {
    /// A fresh recorder with explicit histogram buckets.
    pub fn new() -> Result<Self, BuildError> {
        let recorder = PrometheusBuilder::new()
            .set_buckets_for_metric(
                Matcher::Full(names::PROVISIONAL_LATENCY.into()),
                LATENCY_BUCKETS,
            )?
            .set_buckets_for_metric(Matcher::Full(names::FIT_DURATION.into()), FIT_BUCKETS)?
            .build_recorder();
        let recorder = Arc::new(recorder);
        let r = &*recorder;
        let kind = |k: &'static str| vec![Label::new("kind", k)];
        Ok(Self {
            lines: r.register_counter(&Key::from_name(names::LINES), &META),
            provisional: r.register_counter(
                &Key::from_parts(names::PREDICTIONS, kind("provisional")),
                &META,
            ),
            refined: r
                .register_counter(&Key::from_parts(names::PREDICTIONS, kind("refined")), &META),
            provisional_latency: r
                .register_histogram(&Key::from_name(names::PROVISIONAL_LATENCY), &META),
            fit_duration: r.register_histogram(&Key::from_name(names::FIT_DURATION), &META),
            sessions: r.register_gauge(&Key::from_name(names::SESSIONS), &META),
            pending_fits: r.register_gauge(&Key::from_name(names::PENDING_FITS), &META),
            recorder,
        })
    }

    /// Counts one error of `kind`.
    pub fn error(&self, kind: &'static str) {
        self.count(names::ERRORS, "kind", kind);
    }

    /// Adds one to counter `name{label="value"}`, registering it on first use.
    fn count(&self, name: &'static str, label: &'static str, value: &'static str) {
        self.recorder
            .register_counter(
                &Key::from_parts(name, vec![Label::new(label, value)]),
                &META,
            )
            .increment(1);
    }

    /// Counts one finished fit.
    pub fn fit(&self, outcome: &'static str, took: Duration) {
        self.fit_duration.record(took.as_secs_f64());
        self.count(names::FITS, "outcome", outcome);
    }

    /// Counts one prediction sent whose mean `predictor` made.
    pub fn predictor(&self, predictor: crate::session::Predictor) {
        self.count(names::FEEDFORWARD_PREDICTOR, "predictor", predictor.name());
    }

    /// Counts one provisional conditioning.
    pub fn conditioning(&self, reused: bool) {
        let path = if reused { "reused" } else { "fresh" };
        self.count(names::CONDITIONINGS, "path", path);
    }

    /// The Prometheus text exposition.
    pub fn render(&self) -> String {
        let h = self.recorder.handle();
        h.run_upkeep();
        h.render()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_recorders_count_apart() {
        let a = Metrics::new().unwrap();
        let b = Metrics::new().unwrap();
        a.lines.increment(3);
        a.error("invalid_argument");
        a.provisional_latency.record(0.003);
        b.lines.increment(1);
        let ta = a.render();
        let tb = b.render();
        assert!(ta.contains("sqdm_lines_received_total 3"), "{ta}");
        assert!(
            ta.contains("sqdm_errors_total{kind=\"invalid_argument\"} 1"),
            "{ta}"
        );
        assert!(
            ta.contains("sqdm_provisional_latency_seconds_bucket{le=\"0.005\"} 1"),
            "{ta}"
        );
        assert!(tb.contains("sqdm_lines_received_total 1"), "{tb}");
        assert!(!tb.contains("sqdm_errors_total"), "{tb}");
    }
}
