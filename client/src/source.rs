//! Every feedforward source the command line and the configs offer, and how each is built.
//!
//! A [`Source`] is a method (a simple predictor, the oracle, or a learner method), the policy a
//! learner source asks for (the paper's GP-only feedforward, or the server's robust default) and
//! whether it streams pixel by pixel. [`Source::all`] lists the sources offered; each has one
//! kebab-case name (`sod-sw`, `robust`, `ssgpr-pixel`) on the command line (`clap::ValueEnum`),
//! in JSON configs and reports (serde) and in [`std::fmt::Display`], which a test checks. The
//! composed spellings (`fitc-robust`, `fitc-robust-pixel`) are aliases of the short ones.

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use sqdm_learner_client::proto;
use tokio::runtime::Handle;

use crate::feedforward::{
    EscOnly, Feedforward, FeedforwardError, LinearExtrapolation, PreviousLine,
};
use crate::learner::{FeedforwardPolicy, LearnerClient, LearnerFeedforward, LearnerOptions};
use crate::plant::PlantConfig;

/// Where a source's prediction comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Method {
    /// No feedforward (ESC only).
    None,
    /// The previous line.
    Previous,
    /// Linear extrapolation from the last two lines.
    Linear,
    /// The true next line (needs the surface).
    Oracle,
    /// A method of the learner service.
    Learner(proto::Method),
}

/// The feedforward policy a learner source asks the server for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Policy {
    /// The GP's mean (the paper's method), unless the options name a policy.
    Paper,
    /// The server's default: per line the GP or a simple predictor, whichever predicted the
    /// recent lines best.
    Robust,
}

/// A feedforward source.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Source {
    /// Where the prediction comes from.
    pub method: Method,
    /// The policy a learner source asks for ([`Policy::Paper`] for the others).
    pub policy: Policy,
    /// Streamed pixel by pixel: each line starts with the line-wise prediction, and after every
    /// pixel the learner's answer refreshes the pixels ahead.
    pub pixelwise: bool,
}

/// The learner methods' source names: paper, paper streamed pixel by pixel, robust, robust
/// streamed (FITC's robust sources keep their short names, `robust` and `robust-pixel`).
const LEARNER_NAMES: [(proto::Method, [&str; 4]); 7] = [
    (
        proto::Method::Fitc,
        ["fitc", "fitc-pixel", "robust", "robust-pixel"],
    ),
    (
        proto::Method::Ssgpr,
        ["ssgpr", "ssgpr-pixel", "ssgpr-robust", "ssgpr-robust-pixel"],
    ),
    (
        proto::Method::Exact,
        ["exact", "exact-pixel", "exact-robust", "exact-robust-pixel"],
    ),
    (
        proto::Method::SodSlidingWindow,
        [
            "sod-sw",
            "sod-sw-pixel",
            "sod-sw-robust",
            "sod-sw-robust-pixel",
        ],
    ),
    (
        proto::Method::SodEvolving,
        [
            "sod-evolving",
            "sod-evolving-pixel",
            "sod-evolving-robust",
            "sod-evolving-robust-pixel",
        ],
    ),
    (
        proto::Method::SodClustered,
        [
            "sod-clustered",
            "sod-clustered-pixel",
            "sod-clustered-robust",
            "sod-clustered-robust-pixel",
        ],
    ),
    (
        proto::Method::Kronecker,
        [
            "kronecker",
            "kronecker-pixel",
            "kronecker-robust",
            "kronecker-robust-pixel",
        ],
    ),
];

/// What `--help` says of each learner method's paper source.
const LEARNER_HELP: [(proto::Method, &str); 7] = [
    (proto::Method::Fitc, "FITC on the learner"),
    (proto::Method::Ssgpr, "SSGPR on the learner"),
    (proto::Method::Exact, "Exact GP on the learner's active set"),
    (
        proto::Method::SodSlidingWindow,
        "Subset of data, sliding window",
    ),
    (proto::Method::SodEvolving, "Subset of data, evolving GP"),
    (proto::Method::SodClustered, "Subset of data, clustered"),
    (proto::Method::Kronecker, "Kronecker method"),
];

/// The names of the simple sources.
const SIMPLE_NAMES: [(Method, &str); 4] = [
    (Method::None, "none"),
    (Method::Previous, "previous"),
    (Method::Linear, "linear"),
    (Method::Oracle, "oracle"),
];

/// The composed spellings of FITC's robust sources, kept as aliases.
const ALIASES: [(&str, Source); 2] = [
    ("fitc-robust", Source::ROBUST),
    ("fitc-robust-pixel", Source::ROBUST_PIXEL),
];

/// The learner methods with a pixel path on the server.
const PIXEL_METHODS: [proto::Method; 3] = [
    proto::Method::Fitc,
    proto::Method::Ssgpr,
    proto::Method::SodSlidingWindow,
];

const fn simple(method: Method) -> Source {
    Source {
        method,
        policy: Policy::Paper,
        pixelwise: false,
    }
}

const fn learner(m: proto::Method, policy: Policy, pixelwise: bool) -> Source {
    Source {
        method: Method::Learner(m),
        policy,
        pixelwise,
    }
}

impl Source {
    /// ESC only.
    pub const NONE: Source = simple(Method::None);
    /// Previous line.
    pub const PREVIOUS: Source = simple(Method::Previous);
    /// Linear extrapolation from the last two lines.
    pub const LINEAR: Source = simple(Method::Linear);
    /// FITC on the learner.
    pub const FITC: Source = learner(proto::Method::Fitc, Policy::Paper, false);
    /// SSGPR on the learner.
    pub const SSGPR: Source = learner(proto::Method::Ssgpr, Policy::Paper, false);
    /// Exact GP on the learner's active set.
    pub const EXACT: Source = learner(proto::Method::Exact, Policy::Paper, false);
    /// Subset of data, sliding window.
    pub const SOD_SW: Source = learner(proto::Method::SodSlidingWindow, Policy::Paper, false);
    /// Subset of data, evolving GP.
    pub const SOD_EVOLVING: Source = learner(proto::Method::SodEvolving, Policy::Paper, false);
    /// Subset of data, clustered.
    pub const SOD_CLUSTERED: Source = learner(proto::Method::SodClustered, Policy::Paper, false);
    /// Kronecker method.
    pub const KRONECKER: Source = learner(proto::Method::Kronecker, Policy::Paper, false);
    /// The true next line (needs the surface: built by `run::run_job`, or `oracle::Oracle::new`).
    pub const ORACLE: Source = simple(Method::Oracle);
    /// FITC with the server's default feedforward policy (per-line selection between the GP
    /// and simple predictors); the method sources above keep the paper's GP-only one.
    pub const ROBUST: Source = learner(proto::Method::Fitc, Policy::Robust, false);
    /// FITC streamed pixel by pixel.
    pub const FITC_PIXEL: Source = learner(proto::Method::Fitc, Policy::Paper, true);
    /// `fitc-pixel` on the robust default.
    pub const ROBUST_PIXEL: Source = learner(proto::Method::Fitc, Policy::Robust, true);
    /// SSGPR streamed pixel by pixel.
    pub const SSGPR_PIXEL: Source = learner(proto::Method::Ssgpr, Policy::Paper, true);
    /// The sliding-window subset of data streamed pixel by pixel.
    pub const SOD_SW_PIXEL: Source = learner(proto::Method::SodSlidingWindow, Policy::Paper, true);

    /// Every source offered, in the command line's order.
    pub fn all() -> &'static [Source] {
        &ALL
    }

    /// The learner's method, for the sources the learner computes.
    pub fn method(self) -> Option<proto::Method> {
        match self.method {
            Method::Learner(m) => Some(m),
            _ => None,
        }
    }

    /// The source's name: the learner method's, `-robust` for the robust policy (FITC's robust
    /// sources are `robust` and `robust-pixel`), `-pixel` when streamed pixel by pixel.
    pub fn name(self) -> &'static str {
        let m = match self.method {
            Method::Learner(m) => m,
            simple => {
                return SIMPLE_NAMES
                    .iter()
                    .find(|(s, _)| *s == simple)
                    .map_or("none", |(_, n)| n);
            }
        };
        let k = usize::from(self.pixelwise) + 2 * usize::from(self.policy == Policy::Robust);
        LEARNER_NAMES
            .iter()
            .find(|(l, _)| *l == m)
            .map_or("fitc", |(_, names)| names[k])
    }

    /// Reads a source's name or one of its aliases (`fitc-robust`, `fitc-robust-pixel`).
    pub fn parse(s: &str) -> Option<Source> {
        let by_name = SIMPLE_NAMES
            .iter()
            .find(|(_, n)| *n == s)
            .map(|&(m, _)| simple(m));
        let by_learner_name = || {
            LEARNER_NAMES.iter().find_map(|&(m, names)| {
                let k = names.iter().position(|n| *n == s)?;
                let policy = if k >= 2 {
                    Policy::Robust
                } else {
                    Policy::Paper
                };
                Some(learner(m, policy, k % 2 == 1))
            })
        };
        let by_alias = || ALIASES.iter().find(|(n, _)| *n == s).map(|&(_, src)| src);
        by_name
            .or_else(by_learner_name)
            .or_else(by_alias)
            .filter(|src| src.is_valid())
    }

    /// Only learner sources have a policy, and only the methods with a pixel path stream
    /// pixels.
    fn is_valid(self) -> bool {
        match self.method {
            Method::Learner(m) => !self.pixelwise || PIXEL_METHODS.contains(&m),
            _ => self.policy == Policy::Paper && !self.pixelwise,
        }
    }

    /// What `--help` says of the source.
    fn help(self) -> &'static str {
        let m = match self.method {
            Method::None => return "ESC only",
            Method::Previous => return "Previous line",
            Method::Linear => return "Linear extrapolation from the last two lines",
            Method::Oracle => return "The true next line",
            Method::Learner(m) => m,
        };
        match (self.policy, self.pixelwise) {
            (Policy::Paper, false) => LEARNER_HELP
                .iter()
                .find(|(l, _)| *l == m)
                .map_or("A learner method", |(_, h)| h),
            (Policy::Robust, false) => {
                "The method with the server's default feedforward policy (per-line selection \
                 between the GP and simple predictors); the method sources keep the paper's \
                 GP-only one"
            }
            (Policy::Paper, true) => {
                "The method streamed pixel by pixel: each line starts with the line-wise \
                 prediction, and after every pixel the learner's answer refreshes the pixels \
                 ahead"
            }
            (Policy::Robust, true) => {
                "Pixel by pixel on the robust default: each line starts with the server's \
                 selected prediction, and the pixel answers refresh the pixels ahead"
            }
        }
    }

    /// The session options this source sends: the paper's methods ask for the GP-only policy
    /// unless `options` names one (so the reproduction is the paper's); the robust sources
    /// leave it to the server's default.
    pub fn learner_options(self, options: &LearnerOptions) -> LearnerOptions {
        let mut o = options.clone();
        if self.policy == Policy::Paper && o.feedforward.is_none() {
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
        let method = match self.method {
            Method::Learner(m) => m,
            Method::None => return Ok(Box::new(EscOnly)),
            Method::Previous => return Ok(Box::new(PreviousLine)),
            Method::Linear => return Ok(Box::new(LinearExtrapolation)),
            Method::Oracle => {
                return Err(FeedforwardError::Config(
                    "oracle needs the surface: use run::run_job or oracle::Oracle::new".into(),
                ));
            }
        };
        let (client, handle) =
            learner.ok_or_else(|| FeedforwardError::Learner(format!("{self} needs a learner")))?;
        let mut f = LearnerFeedforward::new(client, handle, method, seed, label);
        f.options = self.learner_options(options);
        f.dip_width_v = plant.dip_width_v;
        f.pixelwise = self.pixelwise;
        f.esc_tau_s = esc_tau_s;
        Ok(Box::new(f))
    }
}

/// The sources offered, in the command line's order.
const ALL: [Source; 16] = [
    Source::NONE,
    Source::PREVIOUS,
    Source::LINEAR,
    Source::FITC,
    Source::SSGPR,
    Source::EXACT,
    Source::SOD_SW,
    Source::SOD_EVOLVING,
    Source::SOD_CLUSTERED,
    Source::KRONECKER,
    Source::ORACLE,
    Source::ROBUST,
    Source::FITC_PIXEL,
    Source::ROBUST_PIXEL,
    Source::SSGPR_PIXEL,
    Source::SOD_SW_PIXEL,
];

impl clap::ValueEnum for Source {
    fn value_variants<'a>() -> &'a [Self] {
        &ALL
    }

    fn to_possible_value(&self) -> Option<clap::builder::PossibleValue> {
        let aliases = ALIASES.iter().filter(|(_, s)| s == self).map(|(n, _)| *n);
        Some(
            clap::builder::PossibleValue::new(self.name())
                .help(self.help())
                .aliases(aliases),
        )
    }
}

impl std::str::FromStr for Source {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Source::parse(s).ok_or_else(|| {
            let names: Vec<&str> = ALL.iter().map(|s| s.name()).collect();
            format!("unknown source {s:?}: one of {}", names.join(", "))
        })
    }
}

impl Serialize for Source {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> Deserialize<'de> for Source {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

impl std::fmt::Display for Source {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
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
            assert_eq!(
                <Source as ValueEnum>::from_str(&s.to_string(), false),
                Ok(s)
            );
            assert_eq!(s.to_string().parse::<Source>(), Ok(s));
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
                "robust-pixel",
                "ssgpr-pixel",
                "sod-sw-pixel"
            ]
        );
    }

    #[test]
    fn a_source_is_its_method_policy_and_streaming_and_the_old_spellings_stay() {
        let parse = |n: &str| <Source as ValueEnum>::from_str(n, false);
        assert_eq!(parse("fitc-robust"), Ok(Source::ROBUST));
        assert_eq!(parse("fitc-robust-pixel"), Ok(Source::ROBUST_PIXEL));
        assert_eq!(
            Source::ROBUST_PIXEL,
            Source {
                method: Method::Learner(proto::Method::Fitc),
                policy: Policy::Robust,
                pixelwise: true
            }
        );
        assert_eq!(
            Source::SOD_SW_PIXEL.method(),
            Some(proto::Method::SodSlidingWindow)
        );
        assert!(Source::SSGPR_PIXEL.pixelwise);
        // Composed spellings beyond the list parse from configs; impossible ones do not.
        assert_eq!(
            "ssgpr-robust-pixel"
                .parse::<Source>()
                .map(|s| s.to_string()),
            Ok("ssgpr-robust-pixel".to_string())
        );
        for bad in [
            "kronecker-pixel",
            "previous-pixel",
            "oracle-robust",
            "fitcc",
            "",
        ] {
            assert!(bad.parse::<Source>().is_err(), "{bad}");
        }
        let e = serde_json::from_str::<Source>("\"exact-pixel\"").unwrap_err();
        assert!(
            e.to_string().contains("unknown source \"exact-pixel\""),
            "{e}"
        );
    }

    #[test]
    fn the_paper_methods_send_the_gp_policy_and_robust_the_servers_default() {
        let d = LearnerOptions::default();
        for &s in Source::all() {
            let want = match (s, s.method()) {
                _ if s.policy == Policy::Robust => None,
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
            Source::FITC.learner_options(&asked).feedforward,
            Some(FeedforwardPolicy::Select)
        );
        assert_eq!(Source::ROBUST.method(), Some(proto::Method::Fitc));
        let oracle = Source::ORACLE.build(None, &d, &PlantConfig::default(), 0.04, 1, "t".into());
        assert!(matches!(oracle, Err(FeedforwardError::Config(_))));
    }

    #[test]
    fn a_learner_source_without_a_learner_is_an_error() {
        let r = Source::FITC.build(
            None,
            &LearnerOptions::default(),
            &PlantConfig::default(),
            0.04,
            1,
            "t".into(),
        );
        assert!(matches!(r, Err(FeedforwardError::Learner(m)) if m.contains("fitc")));
        assert!(
            Source::LINEAR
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
