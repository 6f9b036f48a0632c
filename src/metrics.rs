//! Prometheus metrics of one server. The recorder is owned by the server, not installed
//! globally, so several servers in one process (the integration tests) each count their own.
//! Handles are registered once at start; error counters are registered per kind on first use.

use std::sync::Arc;
use std::time::Duration;

use metrics::{Counter, Gauge, Histogram, Key, Label, Level, Metadata, Recorder};
use metrics_exporter_prometheus::{BuildError, Matcher, PrometheusBuilder, PrometheusRecorder};

/// Buckets of the provisional latency, seconds: the target is <= 5 ms p50.
/// Pixel chunk -> prediction: tens of microseconds to the pixel dwell (milliseconds).
const PIXEL_BUCKETS: &[f64] = &[
    5e-5, 1e-4, 2e-4, 3e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1,
];

const LATENCY_BUCKETS: &[f64] = &[
    0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0,
];
/// Buckets of the fit duration, seconds: R1's backward scan is 9.5 s, R2's 27 s.
const FIT_BUCKETS: &[f64] = &[0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0];

/// Buckets of the refined slack (deadline minus send time), seconds: the probe wants it
/// within 5 % of a 1 s budget; R2's budget is 6.75 s.
const SLACK_BUCKETS: &[f64] = &[
    0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];
/// Buckets of CG evaluations per fit (the default budget is 100).
/// A quarter to four times the stated time constant in steps of sqrt 2, and beyond.
const TAU_BUCKETS: &[f64] = &[
    0.125, 0.177, 0.25, 0.354, 0.5, 0.707, 0.8, 0.9, 1.0, 1.1, 1.25, 1.414, 2.0, 2.828, 4.0, 5.657,
    8.0,
];
const EVAL_BUCKETS: &[f64] = &[0.0, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0];
/// Buckets of the fit queue wait, seconds.
const WAIT_BUCKETS: &[f64] = &[
    0.0005, 0.001, 0.005, 0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];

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
    /// Gauge: memory the live sessions are charged against the server's budget, bytes.
    pub const SESSIONS_MEMORY: &str = "sqdm_sessions_memory_bytes";
    /// Gauge: sessions with a fit queued or running.
    pub const PENDING_FITS: &str = "sqdm_pending_fits";
    /// Counter: predictions sent, label `predictor` (gp, previous_line, linear): which
    /// predictor the session's feedforward policy served.
    pub const FEEDFORWARD_PREDICTOR: &str = "sqdm_feedforward_predictions_total";
    /// Counter: refined predictions by timeliness, label `outcome` (on_time, late, skipped).
    pub const REFINED: &str = "sqdm_refined_predictions_total";
    /// Histogram: deadline minus send time of the refined predictions sent, seconds.
    pub const REFINED_SLACK: &str = "sqdm_refined_slack_seconds";
    /// Histogram: CG evaluations per fit run.
    pub const FIT_EVALUATIONS: &str = "sqdm_fit_evaluations";
    /// Counter: fits that panicked (the session keeps its model and fits again on its next line).
    pub const FIT_PANICS: &str = "sqdm_fit_panics_total";
    /// Counter: fits stopped at a fair share of their window because other fits waited.
    pub const FITS_SHARED: &str = "sqdm_fits_shared_total";
    /// Gauge: fits waiting for a fit worker.
    pub const FIT_QUEUE: &str = "sqdm_fit_queue_length";
    /// Histogram: time a fit waited for a worker, seconds.
    pub const FIT_QUEUE_WAIT: &str = "sqdm_fit_queue_wait_seconds";
    /// Histogram: pixel chunk received -> its pixel prediction sent, seconds.
    pub const PIXEL_LATENCY: &str = "sqdm_pixel_latency_seconds";
    /// Counter: pixel chunks received (bad ones included).
    pub const PIXEL_CHUNKS: &str = "sqdm_pixel_chunks_total";
    /// Counter: pixel models rebuilt after a fit off the pixel path, label `outcome`
    /// (swapped: in use; discarded: the session had moved on).
    pub const PIXEL_REBUILDS: &str = "sqdm_pixel_rebuilds_total";
    /// Counter: predictions the guard replaced by the measured line, labels `path` (line,
    /// pixel, predict) and `reason` (non_finite_mean, variance, envelope, step).
    pub const GUARD_REPLACEMENTS: &str = "sqdm_guard_replacements_total";
    /// Histogram: per fit with `esc_likelihood`, the ESC time constant it learned over the
    /// stated one.
    pub const ESC_TAU_RATIO: &str = "sqdm_esc_tau_learned_ratio";
    /// Counter (rendered at scrape time from /proc): CPU time of the process, seconds.
    pub const PROCESS_CPU: &str = "process_cpu_seconds_total";
    /// Gauge (rendered at scrape time from /proc): resident memory, bytes.
    pub const PROCESS_RSS: &str = "process_resident_memory_bytes";
}

/// HELP text of every metric the recorder renders (the process ones are written by
/// [`Metrics::render`] itself).
const HELP: &[(&str, &str)] = &[
    (names::LINES, "Scan lines accepted."),
    (
        names::ESC_TAU_RATIO,
        "Per fit with esc_likelihood: the ESC time constant learned over the stated esc_tau_s.",
    ),
    (
        names::ERRORS,
        "Errors returned to clients or counted internally, by kind.",
    ),
    (
        names::PREDICTIONS,
        "Predictions sent, by kind (provisional, refined).",
    ),
    (
        names::PROVISIONAL_LATENCY,
        "Seconds from a line's arrival to its provisional prediction being sent.",
    ),
    (
        names::FIT_DURATION,
        "Wall-clock seconds of a hyperparameter fit.",
    ),
    (
        names::FITS,
        "Fits finished, by outcome (ok, failed, stale, skipped).",
    ),
    (
        names::CONDITIONINGS,
        "Provisional conditionings, by path (reused factorisation or fresh).",
    ),
    (names::SESSIONS, "Live sessions."),
    (
        names::SESSIONS_MEMORY,
        "Memory the live sessions are charged against the server's memory budget \
         (--server-memory-mib), bytes: the sum of their estimated footprints.",
    ),
    (
        names::PENDING_FITS,
        "Sessions with a fit queued or running.",
    ),
    (
        names::FEEDFORWARD_PREDICTOR,
        "Predictions sent, by the predictor whose mean was served.",
    ),
    (
        names::REFINED,
        "Refined predictions by timeliness: on_time (sent before the line's deadline), late \
         (ready after it, withheld), skipped (no evaluation fitted before it).",
    ),
    (
        names::REFINED_SLACK,
        "Seconds between sending a refined prediction and its line's deadline.",
    ),
    (
        names::FIT_EVALUATIONS,
        "CG evaluations (NLML + gradient) per fit run.",
    ),
    (
        names::FITS_SHARED,
        "Fits stopped at a fair share of their time to the deadline because other fits waited.",
    ),
    (names::FIT_QUEUE, "Fits waiting for a fit worker."),
    (
        names::FIT_PANICS,
        "Fits that panicked; the session kept its model and fits again on its next line.",
    ),
    (
        names::PIXEL_LATENCY,
        "Seconds from a pixel chunk's arrival to its pixel prediction being sent.",
    ),
    (
        names::PIXEL_CHUNKS,
        "Pixel chunks received on Scan streams, bad ones included.",
    ),
    (
        names::PIXEL_REBUILDS,
        "Pixel models conditioned afresh after a fit off the pixel path, by outcome (swapped, \
         discarded).",
    ),
    (
        names::FIT_QUEUE_WAIT,
        "Seconds a fit waited for a fit worker.",
    ),
    (
        names::GUARD_REPLACEMENTS,
        "Served predictions the guard replaced by the line measured last, by path (line, pixel, \
         predict) and reason (non_finite_mean, variance, envelope, step).",
    ),
];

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
    /// The live sessions' estimated memory, bytes.
    pub sessions_memory: Gauge,
    /// Sessions with a fit queued or running.
    pub pending_fits: Gauge,
    /// Deadline minus send time of refined predictions.
    pub refined_slack: Histogram,
    /// Evaluations per fit.
    pub fit_evaluations: Histogram,
    /// Fits cut to a fair share.
    pub fits_shared: Counter,
    /// Fits waiting for a worker.
    pub fit_queue: Gauge,
    /// Queue wait of a fit.
    pub fit_queue_wait: Histogram,
    /// Pixel chunk -> pixel prediction.
    pub pixel_latency: Histogram,
    /// Pixel chunks received.
    pub pixel_chunks: Counter,
    /// Fits that panicked.
    pub fit_panics: Counter,
    /// Learned over stated ESC time constant, per fit with `esc_likelihood`.
    pub esc_tau_ratio: Histogram,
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
            .set_buckets_for_metric(Matcher::Full(names::REFINED_SLACK.into()), SLACK_BUCKETS)?
            .set_buckets_for_metric(Matcher::Full(names::FIT_EVALUATIONS.into()), EVAL_BUCKETS)?
            .set_buckets_for_metric(Matcher::Full(names::FIT_QUEUE_WAIT.into()), WAIT_BUCKETS)?
            .set_buckets_for_metric(Matcher::Full(names::PIXEL_LATENCY.into()), PIXEL_BUCKETS)?
            .set_buckets_for_metric(Matcher::Full(names::ESC_TAU_RATIO.into()), TAU_BUCKETS)?
            .build_recorder();
        let recorder = Arc::new(recorder);
        let r = &*recorder;
        for &(name, help) in HELP {
            // The recorder renders one HELP line per name whatever its type.
            r.describe_counter(name.into(), None, help.into());
        }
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
            sessions_memory: r.register_gauge(&Key::from_name(names::SESSIONS_MEMORY), &META),
            pending_fits: r.register_gauge(&Key::from_name(names::PENDING_FITS), &META),
            refined_slack: r.register_histogram(&Key::from_name(names::REFINED_SLACK), &META),
            fit_evaluations: r.register_histogram(&Key::from_name(names::FIT_EVALUATIONS), &META),
            fits_shared: r.register_counter(&Key::from_name(names::FITS_SHARED), &META),
            fit_queue: r.register_gauge(&Key::from_name(names::FIT_QUEUE), &META),
            fit_queue_wait: r.register_histogram(&Key::from_name(names::FIT_QUEUE_WAIT), &META),
            pixel_latency: r.register_histogram(&Key::from_name(names::PIXEL_LATENCY), &META),
            pixel_chunks: r.register_counter(&Key::from_name(names::PIXEL_CHUNKS), &META),
            fit_panics: r.register_counter(&Key::from_name(names::FIT_PANICS), &META),
            esc_tau_ratio: r.register_histogram(&Key::from_name(names::ESC_TAU_RATIO), &META),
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

    /// Counts one pixel model rebuilt after a fit: `swapped` in, or discarded.
    pub fn pixel_rebuild(&self, swapped: bool) {
        let outcome = if swapped { "swapped" } else { "discarded" };
        self.count(names::PIXEL_REBUILDS, "outcome", outcome);
    }

    /// Counts one prediction sent whose mean `predictor` made.
    pub fn predictor(&self, predictor: crate::session::Predictor) {
        self.count(names::FEEDFORWARD_PREDICTOR, "predictor", predictor.name());
    }

    /// Counts one prediction the session's guard replaced by the measured line.
    pub fn guard(&self, path: crate::session::ServedPath, why: crate::session::GuardReason) {
        self.recorder
            .register_counter(
                &Key::from_parts(
                    names::GUARD_REPLACEMENTS,
                    vec![
                        Label::new("path", path.name()),
                        Label::new("reason", why.name()),
                    ],
                ),
                &META,
            )
            .increment(1);
    }

    /// Counts one provisional conditioning.
    pub fn conditioning(&self, reused: bool) {
        let path = if reused { "reused" } else { "fresh" };
        self.count(names::CONDITIONINGS, "path", path);
    }

    /// Counts one refined prediction by timeliness: `on_time`, `late` or `skipped`.
    pub fn refined_outcome(&self, outcome: &'static str) {
        self.count(names::REFINED, "outcome", outcome);
    }

    /// The Prometheus text exposition, with the process's CPU time and resident memory read
    /// from /proc at scrape time (two small reads; absent where there is no /proc).
    pub fn render(&self) -> String {
        let h = self.recorder.handle();
        h.run_upkeep();
        let mut text = h.render();
        if let Some(p) = process_stats() {
            use std::fmt::Write;
            let _ = write!(
                text,
                "# HELP {cpu} Total user and system CPU time of the process, seconds.\n\
                 # TYPE {cpu} counter\n{cpu} {}\n\n\
                 # HELP {rss} Resident memory of the process, bytes.\n\
                 # TYPE {rss} gauge\n{rss} {}\n\n",
                p.cpu_seconds,
                p.resident_bytes,
                cpu = names::PROCESS_CPU,
                rss = names::PROCESS_RSS,
            );
        }
        text
    }
}

/// The process's CPU time and resident memory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProcessStats {
    /// User + system CPU, seconds.
    pub cpu_seconds: f64,
    /// Resident set, bytes.
    pub resident_bytes: u64,
}

/// Reads /proc/self/stat (utime, stime: fields 14 and 15, after the parenthesised command) and
/// /proc/self/statm (resident pages); `None` where they cannot be read.
pub fn process_stats() -> Option<ProcessStats> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    // The command may contain spaces and parentheses: fields are counted after the last ')'.
    let rest = &stat[stat.rfind(')')? + 1..];
    let mut f = rest.split_whitespace().skip(11);
    let utime: f64 = f.next()?.parse().ok()?;
    let stime: f64 = f.next()?.parse().ok()?;
    let resident: u64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    // SAFETY: sysconf takes and returns plain integers.
    let (ticks, page) = unsafe {
        (
            libc::sysconf(libc::_SC_CLK_TCK),
            libc::sysconf(libc::_SC_PAGESIZE),
        )
    };
    (ticks > 0 && page > 0).then(|| ProcessStats {
        cpu_seconds: (utime + stime) / ticks as f64,
        resident_bytes: resident * page as u64,
    })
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

    /// Every metric rendered has a HELP line (what `promtool check metrics` asks for), and the
    /// process metrics are there.
    #[test]
    fn every_metric_has_help() {
        let m = Metrics::new().unwrap();
        m.error("internal");
        m.refined_outcome("late");
        m.refined_slack.record(0.01);
        m.fit("ok", Duration::from_millis(5));
        m.conditioning(true);
        m.predictor(crate::session::Predictor::Gp);
        m.pixel_latency.record(2e-4);
        m.pixel_chunks.increment(1);
        m.pixel_rebuild(true);
        m.esc_tau_ratio.record(0.95);
        let text = m.render();
        assert!(
            text.contains("sqdm_esc_tau_learned_ratio_bucket{le=\"1\"} 1"),
            "{text}"
        );
        assert!(
            text.contains("sqdm_pixel_latency_seconds_bucket{le=\"0.0002\"} 1"),
            "{text}"
        );
        assert!(
            text.contains("sqdm_pixel_rebuilds_total{outcome=\"swapped\"} 1"),
            "{text}"
        );
        let mut seen = 0;
        for line in text.lines().filter(|l| l.starts_with("# TYPE ")) {
            let name = line.split_whitespace().nth(2).unwrap();
            assert!(
                text.contains(&format!("# HELP {name} ")),
                "{name} has no HELP in {text}"
            );
            seen += 1;
        }
        assert!(seen >= 15, "{seen} metrics in {text}");
        if cfg!(target_os = "linux") {
            let p = process_stats().unwrap();
            assert!(p.resident_bytes > 0 && p.cpu_seconds >= 0.0, "{p:?}");
            assert!(
                text.contains("# TYPE process_cpu_seconds_total counter"),
                "{text}"
            );
        }
    }
}
