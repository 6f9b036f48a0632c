//! Load test: N simulated microscopes stream lines to one learner for a bounded time.
//!
//! Each microscope scans a seeded random surface: it sends the surface's reference line plus
//! measurement-like noise every `line_period_s`, with budget = half the period (the backward
//! scan) unless set, and times the PROVISIONAL and REFINED answers. A REFINED answer is on time
//! if it arrives within the budget, late if it arrives after (the client waits on until most of
//! the rest of the period), missing if it never comes (the server skipped the fit or withheld a
//! late result; the next prediction's `FitSummary` says which). When a microscope's image is
//! complete it closes the session and starts the next image; `image_lines` makes images shorter
//! than the surface (successive bands of it), so a long run at R2 speed sees many of them. A transient failure (a restart, a
//! replica down behind the router) is counted as an error and the session resumed with bounded
//! backoff.
//!
//! Some microscopes may stream their counted lines as pixel chunks instead (`pixel_microscopes`):
//! each line goes out in chunks spread over the forward scan (the period minus the budget), each
//! chunk awaits its `PixelPrediction`, and the chunk that completes the line starts its budget.
//! One microscope may drop its stream mid-line and resume later (`disconnect_at_s`). Every resume
//! checks what the server kept: acknowledged lines (a prediction or `LastLineStored` came for
//! them) and acknowledged pixels (their chunk's `PixelPrediction` came) the server no longer holds
//! are counted as lost. With `events_path` each counted line, error and resume is also written
//! as one JSON record with its Unix time, for a long run's analysis (`scripts/soak.sh`).
//!
//! What a lab reads off it: the on-time fraction of refined predictions, the provisional p50/p99,
//! CG evaluations per refined prediction, and the server's CPU per line (from its /metrics
//! `process_cpu_seconds_total`, when a metrics URL is known). [`Preset`]s give R1- and R2-like
//! sizes at line periods from real scan times.
//!
//! Parts: [`config`] (parameters and checks), [`run`] (the test), [`microscope`] (one
//! microscope's images), [`pixels`] (lines as pixel chunks),
//! [`resume`] (what the server kept, disconnect and resume), [`report`] (results and the tally),
//! [`metrics`] (what the server's /metrics says).

pub mod config;
pub mod metrics;
pub mod microscope;
pub mod pixels;
pub mod report;
pub mod resume;
pub mod run;

pub use config::{LoadConfig, LoadError, Preset, check_loopback};
pub use metrics::server_cpu_seconds;
pub use report::LoadReport;
pub use run::run;

#[cfg(test)]
mod tests {
    use super::metrics::{cpu_seconds, server_provisional_bounds};
    use super::*;
    use crate::source::Source;

    #[test]
    fn the_servers_provisional_quantiles_come_from_the_histograms_difference() {
        let text = |c: [u64; 4]| {
            format!(
                "# HELP sqdm_provisional_latency_seconds x\n\
                 sqdm_provisional_latency_seconds_bucket{{le=\"0.001\"}} {}\n\
                 sqdm_provisional_latency_seconds_bucket{{le=\"0.005\"}} {}\n\
                 sqdm_provisional_latency_seconds_bucket{{le=\"0.01\"}} {}\n\
                 sqdm_provisional_latency_seconds_bucket{{le=\"+Inf\"}} {}\n\
                 process_cpu_seconds_total 12.5\n",
                c[0], c[1], c[2], c[3]
            )
        };
        // Before: 50 slow warm-up lines. Between: 100 lines, 60 <= 1 ms, 99 <= 5 ms, 100 <= 10 ms.
        let before = text([0, 0, 0, 50]);
        let after = text([60, 99, 100, 150]);
        assert_eq!(cpu_seconds(&after), Some(12.5));
        assert_eq!(server_provisional_bounds(&before, &after), Some([1.0, 5.0]));
        // The warm-up lines alone would have put the p99 past the last finite bucket.
        assert_eq!(server_provisional_bounds("", &after), None);
        assert_eq!(server_provisional_bounds(&after, &after), None);
    }

    #[test]
    fn a_setting_the_test_cannot_run_with_is_named() {
        assert!(LoadConfig::default().check().is_ok());
        let msg = |c: LoadConfig| c.check().unwrap_err().to_string();
        let e = msg(LoadConfig {
            microscopes: 0,
            ..LoadConfig::default()
        });
        assert!(e.contains("microscopes must be >= 1, got 0"), "{e}");
        let e = msg(LoadConfig {
            line_period_s: f64::NAN,
            ..LoadConfig::default()
        });
        assert!(e.contains("line period must be > 0 s, got NaN"), "{e}");
        let e = msg(LoadConfig {
            duration_s: -1.0,
            ..LoadConfig::default()
        });
        assert!(e.contains("duration must be > 0 s, got -1"), "{e}");
        for n in [0, 1, 33] {
            let e = msg(LoadConfig {
                image_lines: Some(n),
                ..LoadConfig::default()
            });
            assert!(e.contains("image lines must be in [2, 32]"), "{e}");
            assert!(e.contains(&format!("got {n}")), "{e}");
        }
        assert!(
            LoadConfig {
                image_lines: Some(32),
                ..LoadConfig::default()
            }
            .check()
            .is_ok()
        );
    }

    #[test]
    fn only_loopback_without_the_flag() {
        assert!(check_loopback("http://127.0.0.1:50051", false).is_ok());
        assert!(check_loopback("http://[::1]:50051", false).is_ok());
        assert!(check_loopback("http://localhost:1", false).is_ok());
        assert!(check_loopback("http://10.0.0.2:50051", false).is_err());
        assert!(check_loopback("http://example.org:50051", false).is_err());
        assert!(check_loopback("http://10.0.0.2:50051", true).is_ok());
    }

    #[test]
    fn a_source_without_a_learner_method_or_no_microscope_is_refused() {
        let no_learner = LoadConfig {
            method: Source::PREVIOUS,
            ..Default::default()
        };
        assert!(matches!(
            no_learner.check(),
            Err(LoadError::NotALearnerMethod(Source::PREVIOUS))
        ));
        let none = LoadConfig {
            microscopes: 0,
            ..Default::default()
        };
        let e = none.check().unwrap_err();
        assert!(e.to_string().contains("microscopes"), "{e}");
        assert!(LoadConfig::default().check().is_ok());
    }
}
