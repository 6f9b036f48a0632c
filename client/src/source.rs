//! Every feedforward source the command line and the configs offer, and how each is built.
//!
//! One list: its spellings on the command line (`clap::ValueEnum`), in JSON configs and reports
//! (serde) and in [`std::fmt::Display`] are the same kebab-case names (`sod-sw`), which a test
//! checks.

use serde::{Deserialize, Serialize};
use sqdm_learner::proto;
use tokio::runtime::Handle;

use crate::feedforward::{
    EscOnly, Feedforward, FeedforwardError, LinearExtrapolation, PreviousLine,
};
use crate::learner::{FeedforwardPolicy, LearnerClient, LearnerFeedforward, LearnerOptions};
use crate::plant::PlantConfig;

/// A feedforward source.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
#[value(rename_all = "kebab-case")]
pub enum Source {
    /// ESC only.
    None,
    /// Previous line.
    Previous,
    /// Linear extrapolation from the last two lines.
    Linear,
    /// FITC on the learner.
    Fitc,
    /// SSGPR on the learner.
    Ssgpr,
    /// Exact GP on the learner's active set.
    Exact,
    /// Subset of data, sliding window.
    SodSw,
    /// Subset of data, evolving GP.
    SodEvolving,
    /// Subset of data, clustered.
    SodClustered,
    /// Kronecker method.
    Kronecker,
    /// The true next line (needs the surface: built by `run::run_job`, or `oracle::Oracle::new`).
    Oracle,
    /// FITC with the server's default feedforward policy (per-line selection between the GP
    /// and simple predictors); the method sources above keep the paper's GP-only one.
    Robust,
    /// FITC streamed pixel by pixel: each line starts with line-wise FITC's
    /// prediction, and after every pixel the learner's answer refreshes the pixels ahead.
    FitcPixel,
    /// `fitc-pixel` on the robust default: each line starts with the server's selected
    /// prediction (`robust`), and the pixel answers refresh the pixels ahead.
    RobustPixel,
}

impl Source {
    /// Every source, in the command line's order.
    pub fn all() -> &'static [Source] {
        <Source as clap::ValueEnum>::value_variants()
    }

    /// The learner's method, for the sources the learner computes.
    pub fn method(self) -> Option<proto::Method> {
        Some(match self {
            Source::None | Source::Previous | Source::Linear | Source::Oracle => return None,
            Source::Fitc | Source::Robust | Source::FitcPixel | Source::RobustPixel => {
                proto::Method::Fitc
            }
            Source::Ssgpr => proto::Method::Ssgpr,
            Source::Exact => proto::Method::Exact,
            Source::SodSw => proto::Method::SodSlidingWindow,
            Source::SodEvolving => proto::Method::SodEvolving,
            Source::SodClustered => proto::Method::SodClustered,
            Source::Kronecker => proto::Method::Kronecker,
        })
    }

    /// The session options this source sends: the paper's methods ask for the GP-only policy
    /// unless `options` names one (so the reproduction is the paper's); `robust` leaves it to
    /// the server's default.
    pub fn learner_options(self, options: &LearnerOptions) -> LearnerOptions {
        let mut o = options.clone();
        if !matches!(self, Source::Robust | Source::RobustPixel) && o.feedforward.is_none() {
            o.feedforward = Some(FeedforwardPolicy::Gp);
        }
        o
    }

    /// The feedforward; learner sources need `learner` (a connected client and a runtime handle).
    pub fn build(
        self,
        learner: Option<(LearnerClient, Handle)>,
        options: &LearnerOptions,
        plant: &PlantConfig,
        esc_tau_s: f64,
        seed: u64,
        label: String,
    ) -> Result<Box<dyn Feedforward>, FeedforwardError> {
        let method = match (self, self.method()) {
            (_, Some(m)) => m,
            (Source::None, None) => return Ok(Box::new(EscOnly)),
            (Source::Previous, None) => return Ok(Box::new(PreviousLine)),
            (Source::Linear, None) => return Ok(Box::new(LinearExtrapolation)),
            (Source::Oracle, None) => {
                return Err(FeedforwardError::Config(
                    "oracle needs the surface: use run::run_job or oracle::Oracle::new".into(),
                ));
            }
            (s, None) => {
                return Err(FeedforwardError::Learner(format!(
                    "{s} is neither a learner method nor built here"
                )));
            }
        };
        let (client, handle) =
            learner.ok_or_else(|| FeedforwardError::Learner(format!("{self} needs a learner")))?;
        let mut f = LearnerFeedforward::new(client, handle, method, seed, label);
        f.options = self.learner_options(options);
        f.dip_width_v = plant.dip_width_v;
        f.pixelwise = matches!(self, Source::FitcPixel | Source::RobustPixel);
        f.esc_tau_s = esc_tau_s;
        Ok(Box::new(f))
    }
}

impl std::fmt::Display for Source {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let v = clap::ValueEnum::to_possible_value(self).ok_or(std::fmt::Error)?;
        f.write_str(v.get_name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::ValueEnum;

    #[test]
    fn every_source_is_spelled_the_same_on_the_command_line_in_json_and_in_reports() {
        for &s in Source::all() {
            let json = serde_json::to_string(&s).unwrap();
            assert_eq!(json, format!("\"{s}\""));
            assert_eq!(Source::from_str(&s.to_string(), false), Ok(s));
        }
        // The spellings README and the scripts use.
        let names: Vec<String> = Source::all().iter().map(Source::to_string).collect();
        assert_eq!(
            names,
            [
                "none",
                "previous",
                "linear",
                "fitc",
                "ssgpr",
                "exact",
                "sod-sw",
                "sod-evolving",
                "sod-clustered",
                "kronecker",
                "oracle",
                "robust",
                "fitc-pixel",
                "robust-pixel"
            ]
        );
    }

    #[test]
    fn the_paper_methods_send_the_gp_policy_and_robust_the_servers_default() {
        let d = LearnerOptions::default();
        for &s in Source::all() {
            let want = match (s, s.method()) {
                (Source::Robust | Source::RobustPixel, _) => None,
                (_, Some(_)) => Some(FeedforwardPolicy::Gp),
                (_, None) => continue,
            };
            assert_eq!(s.learner_options(&d).feedforward, want, "{s}");
        }
        let asked = LearnerOptions {
            feedforward: Some(FeedforwardPolicy::Select),
            ..Default::default()
        };
        assert_eq!(
            Source::Fitc.learner_options(&asked).feedforward,
            Some(FeedforwardPolicy::Select)
        );
        assert_eq!(Source::Robust.method(), Some(proto::Method::Fitc));
        let oracle = Source::Oracle.build(None, &d, &PlantConfig::default(), 0.04, 1, "t".into());
        assert!(matches!(oracle, Err(FeedforwardError::Config(_))));
    }

    #[test]
    fn a_learner_source_without_a_learner_is_an_error() {
        let r = Source::Fitc.build(
            None,
            &LearnerOptions::default(),
            &PlantConfig::default(),
            0.04,
            1,
            "t".into(),
        );
        assert!(matches!(r, Err(FeedforwardError::Learner(m)) if m.contains("fitc")));
        assert!(
            Source::Linear
                .build(
                    None,
                    &LearnerOptions::default(),
                    &PlantConfig::default(),
                    0.04,
                    1,
                    "t".into()
                )
                .is_ok()
        );
    }
}
