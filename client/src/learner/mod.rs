//! The learner service as a feedforward source: one gRPC session and Scan stream per scan.
//!
//! Each completed line goes out with `budget_seconds` = the backward-scan time. The server answers
//! at once with a PROVISIONAL prediction of the next line, then with a REFINED one after retraining.
//! The scan takes the REFINED one if it arrives within the backward-scan time, measured in
//! wall-clock time from sending the line, else the PROVISIONAL one, else (nothing in time) the
//! previous line.
//!
//! A server restart (or a replica down behind the router) does not end the scan: when the stream
//! breaks with a transient error (UNAVAILABLE, a reset stream), the line goes on the fallback
//! feedforward (the previous line, marked `learner_unavailable` in lines.csv) and each later line
//! first tries to re-open the session's stream for at most its backward-scan time, with the
//! reconnect policy's backoff between tries, until the policy's deadline (then the scan finishes
//! without the learner); once it is back, the lines the server lacks (after
//! `ScanOpened.lines_received`) are resent and the learner predicts again.
//!
//! Parts: [`options`] (what the session is asked for), [`session`] (the session as a
//! feedforward source).

use tonic::transport::Channel;

use sqdm_learner_client::proto;

pub mod options;
pub mod session;

pub use options::{
    FeedforwardPolicy, HandleSlot, KernelForm, LearnerOptions, PriorOption, SessionAccess,
};
pub use session::{LearnerFeedforward, scan_reconnect_policy};

/// The generated gRPC client on a tonic channel, as every learner source holds it.
pub type LearnerClient = proto::learner_client::LearnerClient<Channel>;

#[cfg(test)]
mod tests {
    use super::session::{esc_lag_fields, used_feedforward};
    use super::*;
    use crate::surface::Grid;
    use sqdm_learner_client::proto::SessionConfig;

    fn log_sn_priors(o: &LearnerOptions, w: f64) -> Vec<proto::Prior> {
        let mut c = SessionConfig::default();
        o.apply(&mut c, w);
        c.priors
            .into_iter()
            .filter(|p| p.parameter == "log_sn")
            .collect()
    }

    #[test]
    fn the_default_noise_prior_follows_the_dip_width_and_an_explicit_one_wins() {
        let d = LearnerOptions::default();
        let (wide, narrow) = (log_sn_priors(&d, 0.04), log_sn_priors(&d, 0.02));
        assert_eq!((wide.len(), narrow.len()), (1, 1));
        let mean = |p: &proto::Prior| match &p.kind {
            Some(proto::prior::Kind::Gaussian(g)) => g.mean,
            k => panic!("{k:?}"),
        };
        // Twice the width, twice sigma_n.
        assert!((mean(&wide[0]) - mean(&narrow[0]) - 2f64.ln()).abs() < 1e-12);
        let explicit = LearnerOptions {
            noise_prior: Some((3e-4, 0.5)),
            ..Default::default()
        };
        let p = log_sn_priors(&explicit, 0.04);
        assert_eq!(p.len(), 1);
        assert!((mean(&p[0]) - 3e-4f64.ln()).abs() < 1e-12);
        let off = LearnerOptions {
            noise_prior_dip_widths: None,
            ..Default::default()
        };
        assert!(log_sn_priors(&off, 0.02).is_empty());
    }

    #[test]
    fn a_config_without_the_field_keeps_the_default_and_null_turns_it_off() {
        let o: LearnerOptions = serde_json::from_str(r#"{"kernel": "ard"}"#).unwrap();
        assert_eq!(o.kernel, Some(KernelForm::Ard));
        assert_eq!(
            o.noise_prior_dip_widths,
            LearnerOptions::default().noise_prior_dip_widths
        );
        let o: LearnerOptions =
            serde_json::from_str(r#"{"noise_prior_dip_widths": null}"#).unwrap();
        assert_eq!(o.noise_prior_dip_widths, None);
    }

    /// The feedforward sent back with line k is what the scan used for it: this source's
    /// prediction of line k if it was a whole finite line, else the scan's fallback (line k - 1);
    /// nothing for line 0 (the server's own rule) or for a prediction of another line.
    #[test]
    fn the_feedforward_sent_with_a_line_is_the_one_the_scan_used() {
        let measured = vec![vec![0.1, 0.2], vec![0.3, 0.4], vec![0.5, 0.6]];
        assert!(used_feedforward(None, &measured[..1], 2).is_empty());
        let fed = (2, vec![0.45, 0.55]);
        assert_eq!(used_feedforward(Some(&fed), &measured, 2), vec![0.45, 0.55]);
        // No prediction (the learner was unreachable), or one for another line: the fallback.
        assert_eq!(used_feedforward(None, &measured, 2), measured[1]);
        let other = (1, vec![0.45, 0.55]);
        assert_eq!(used_feedforward(Some(&other), &measured, 2), measured[1]);
        // A prediction the scan refused (wrong length, not finite): the fallback too.
        for bad in [vec![0.45], vec![0.45, f64::NAN]] {
            assert_eq!(used_feedforward(Some(&(2, bad)), &measured, 2), measured[1]);
        }
    }

    #[test]
    fn the_pixel_dwell_and_the_escs_time_constant_are_sent_unless_turned_off() {
        let grid = Grid {
            width: 48,
            height: 48,
            pitch_x_nm: 0.1,
            pitch_y_nm: 0.1,
            origin_x_nm: 0.0,
            origin_y_nm: 0.0,
        };
        let o = LearnerOptions::default();
        let (dwell, tau) = esc_lag_fields(&o, &grid, 0.625, 0.04).unwrap();
        assert!((dwell - 0.625 / 48.0).abs() < 1e-15 && tau == 0.04);
        let off: LearnerOptions = serde_json::from_str(r#"{"esc_lag": false}"#).unwrap();
        assert_eq!(esc_lag_fields(&off, &grid, 0.625, 0.04), None);
        assert_eq!(esc_lag_fields(&o, &grid, 0.0, 0.04), None);
    }

    #[test]
    fn the_feedforward_policy_is_sent_only_when_set() {
        let mut c = SessionConfig::default();
        LearnerOptions::default().apply(&mut c, 0.02);
        assert_eq!(c.feedforward, proto::FeedforwardPolicy::Unspecified as i32);
        let o: LearnerOptions = serde_json::from_str(
            r#"{"feedforward": "select", "selection_lines": 3, "selection_margin": 0.8}"#,
        )
        .unwrap();
        o.apply(&mut c, 0.02);
        assert_eq!(c.feedforward, proto::FeedforwardPolicy::Select as i32);
        assert_eq!((c.selection_lines, c.selection_margin), (3, 0.8));
        let e = serde_json::from_str::<LearnerOptions>(r#"{"feedforward": "best"}"#).unwrap_err();
        assert!(e.to_string().contains("gp"), "{e}");
    }

    #[test]
    fn a_kernel_name_that_is_not_a_form_is_an_error_naming_the_field() {
        let e = serde_json::from_str::<LearnerOptions>(r#"{"kernel": "isotropc"}"#).unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("kernel \"isotropc\""), "{msg}");
        assert!(msg.contains("ard"), "{msg}");
        let o: LearnerOptions = serde_json::from_str(r#"{"kernel": "iso"}"#).unwrap();
        assert_eq!(o.kernel, Some(KernelForm::Isotropic));
        let mut c = SessionConfig::default();
        o.apply(&mut c, 0.02);
        assert_eq!(c.kernel, proto::KernelForm::Isotropic as i32);
        // Written back under its full name, and read again.
        let json = serde_json::to_string(&o).unwrap();
        assert!(json.contains(r#""kernel":"isotropic""#), "{json}");
        assert_eq!(serde_json::from_str::<LearnerOptions>(&json).unwrap(), o);
    }
}
