//! What a load test reports, and the tally the microscopes count into while it runs (latency
//! histograms, outcomes, and the JSON events of `events_path`).

use std::io::Write;
use std::time::{SystemTime, UNIX_EPOCH};

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

use super::config::LoadConfig;

/// Load-test results.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LoadReport {
    /// The config.
    pub config: LoadConfig,
    /// Lines sent.
    pub lines: u64,
    /// Lines per second over all microscopes.
    pub lines_per_second: f64,
    /// Provisional latency p50/p99/max, ms.
    pub provisional_ms: [f64; 3],
    /// The server's own provisional latency over the measured lines (from its
    /// `sqdm_provisional_latency_seconds` histogram: line received -> prediction handed to the
    /// stream), p50 and p99 as the upper bounds of their buckets, ms; beside the client's figure
    /// it tells the server's time from transport and client scheduling. `None` without
    /// `metrics_addr` samples.
    pub server_provisional_ms: Option<[f64; 2]>,
    /// Refined latency p50/p99/max (lines whose refined answer came), ms.
    pub refined_ms: [f64; 3],
    /// Lines whose refined prediction did not arrive within the budget (late + missing).
    pub deadlines_missed: u64,
    /// Lines with a next line to predict (the denominator of the fractions).
    pub predicted_lines: u64,
    /// Refined predictions that arrived within the budget.
    pub refined_on_time: u64,
    /// Refined predictions that arrived after the budget.
    pub refined_late: u64,
    /// Lines whose refined prediction never came.
    pub refined_missing: u64,
    /// refined_on_time / predicted_lines.
    pub on_time_fraction: f64,
    /// Slack of the on-time ones (budget minus arrival) p50, min and max, ms.
    pub slack_ms: [f64; 3],
    /// On-time refined predictions of fits the deadline cut (not shared ones, which end at their
    /// share) that still arrived more than 5 % of the budget early (time wasted without reason:
    /// the target is 0).
    pub cut_early: u64,
    /// The first few of those: slack and the server's `FitSummary.reason` (how far before the
    /// deadline the fit stopped, and what the next evaluation would have cost).
    pub cut_early_samples: Vec<String>,
    /// CG evaluations per refined prediction, mean and p50.
    pub evaluations_per_fit: [f64; 2],
    /// Refined predictions whose fit was cut to a fair share (the server was loaded).
    pub shared_fits: u64,
    /// Fits the server reported skipped or late (the status in the next prediction).
    pub reported_skipped: u64,
    /// As above, late (withheld).
    pub reported_late: u64,
    /// Server CPU per line sent (warm-up lines included: their fits ran too), ms (from
    /// /metrics; 0 when no metrics address).
    pub server_cpu_ms_per_line: f64,
    /// Lines sent, warm-up lines included.
    pub lines_sent: u64,
    /// Failed calls (each also ends that microscope's current image) and rejected lines.
    pub errors: u64,
    /// The first few error messages.
    pub error_samples: Vec<String>,
    /// Wall time, s.
    pub elapsed_s: f64,
    /// Pixel chunks sent (by the pixel-streaming microscopes).
    pub pixel_chunks: u64,
    /// Pixel chunks answered with their `PixelPrediction` before the next chunk was due.
    pub pixel_answered: u64,
    /// Pixel chunk latency p50/p99/max (answered ones), ms.
    pub pixel_ms: [f64; 3],
    /// Stream resumes (after a transient failure or the deliberate disconnect).
    pub resumes: u64,
    /// Acknowledged lines the server no longer held when a stream resumed.
    pub lines_lost: u64,
    /// Acknowledged pixels of a line in progress the server no longer held when a stream resumed.
    pub pixels_lost: u64,
    /// Acknowledged lines the session did not hold when its image ended (each resume resends
    /// what the server lacks, so this is 0 unless the server lost some for good).
    pub lines_missing_at_close: u64,
    /// Images scanned to their last line (each then closed and followed by a new session).
    #[serde(default)]
    pub images_completed: u64,
}

#[derive(Default)]
pub(super) struct Tally {
    pub(super) provisional: Option<Histogram<u64>>,
    pub(super) refined: Option<Histogram<u64>>,
    pub(super) slack: Option<Histogram<u64>>,
    pub(super) evals: Option<Histogram<u64>>,
    pub(super) lines: u64,
    pub(super) warmup: u64,
    pub(super) predicted: u64,
    pub(super) on_time: u64,
    pub(super) late: u64,
    pub(super) missing: u64,
    pub(super) shared: u64,
    pub(super) cut_early: u64,
    pub(super) cut_early_samples: Vec<String>,
    pub(super) reported_skipped: u64,
    pub(super) reported_late: u64,
    pub(super) errors: u64,
    pub(super) samples: Vec<String>,
    pub(super) pixel_latency: Option<Histogram<u64>>,
    pub(super) pixel_chunks: u64,
    pub(super) pixel_answered: u64,
    pub(super) resumes: u64,
    pub(super) lines_lost: u64,
    pub(super) pixels_lost: u64,
    pub(super) lines_missing_at_close: u64,
    pub(super) images_completed: u64,
    pub(super) events: Option<std::io::BufWriter<std::fs::File>>,
}

impl Tally {
    pub(super) fn error(&mut self, e: String) {
        self.event(serde_json::json!({"kind": "error", "message": e}));
        self.errors += 1;
        if self.samples.len() < 5 {
            self.samples.push(e);
        }
    }

    /// Appends `record` with the Unix time to the events file, if any (flushed at once: a run
    /// cut short keeps what it saw).
    pub(super) fn event(&mut self, mut record: serde_json::Value) {
        let Some(w) = self.events.as_mut() else {
            return;
        };
        let t = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        record["t"] = serde_json::json!(t);
        let ok = writeln!(w, "{record}").and_then(|_| w.flush());
        if ok.is_err() {
            // The run goes on; the file is incomplete, which the next write would not fix.
            self.events = None;
        }
    }
}
