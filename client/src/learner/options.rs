//! What a scan asks of its learner session: the kernel's form, the feedforward policy, the
//! session options and priors (and how they fill a `SessionConfig`), and how the session is
//! created and left.

use serde::{Deserialize, Deserializer, Serialize, Serializer};

use sqdm_learner_client::proto::{self, SessionConfig};

/// The kernel's form over (x, y).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
#[value(rename_all = "kebab-case")]
pub enum KernelForm {
    /// One length scale for x and y.
    #[value(alias = "iso")]
    Isotropic,
    /// A length scale per axis.
    Ard,
}

impl KernelForm {
    fn to_proto(self) -> proto::KernelForm {
        match self {
            KernelForm::Isotropic => proto::KernelForm::Isotropic,
            KernelForm::Ard => proto::KernelForm::Ard,
        }
    }
}

impl Serialize for KernelForm {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let v = clap::ValueEnum::to_possible_value(self)
            .ok_or_else(|| serde::ser::Error::custom("kernel form without a name"))?;
        s.serialize_str(v.get_name())
    }
}

/// By hand so that a typo names the field and the choices, where serde's derived message would
/// name only the value.
impl<'de> Deserialize<'de> for KernelForm {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        <KernelForm as clap::ValueEnum>::from_str(&s, false).map_err(|_| {
            serde::de::Error::custom(format!(
                "kernel {s:?} is not a kernel form: use \"isotropic\" (or \"iso\") or \"ard\""
            ))
        })
    }
}

/// The session's feedforward policy, as the client asks for it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
#[value(rename_all = "kebab-case")]
pub enum FeedforwardPolicy {
    /// The GP's mean (the paper's method).
    Gp,
    /// Per line the GP, the previous line or linear extrapolation, by recent one-line-ahead
    /// error (the server's default).
    Select,
}

impl FeedforwardPolicy {
    fn to_proto(self) -> proto::FeedforwardPolicy {
        match self {
            FeedforwardPolicy::Gp => proto::FeedforwardPolicy::Gp,
            FeedforwardPolicy::Select => proto::FeedforwardPolicy::Select,
        }
    }
}

/// Session options the client sends to the learner (0 / absent = the server's defaults, except
/// the noise prior, which the client sets from the plant by default).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerOptions {
    /// Kernel form: "isotropic" ("iso"), "ard", or absent = the method's default (isotropic for
    /// FITC and SSGPR, ARD otherwise, as the paper). Any other name is an error.
    pub kernel: Option<KernelForm>,
    /// Lines in the active training set.
    pub active_lines: u32,
    /// Inducing inputs (FITC) or spectral points (SSGPR) per training point.
    pub inducing_ratio: f64,
    /// CG evaluations per fit.
    pub max_evaluations: u32,
    /// A Gaussian prior on log sigma_n: (sigma_n in V, std of its log); overrides
    /// `noise_prior_dip_widths`.
    pub noise_prior: Option<(f64, f64)>,
    /// The same prior with sigma_n as a fraction of the plant's dip width w, used when
    /// `noise_prior` is absent; `null` = no prior (sigma_n by maximum likelihood alone).
    /// Default (0.05, 0.02): sigma_n held near w / 20 (1 mV). A measured line's error is mostly
    /// the ESC's lag, smooth along the line, so the likelihood explains it as signal and fits
    /// sigma_n to ~0; FITC and SSGPR then extrapolate the lag into the next line and the ESC
    /// loses the dip at short scan times (docs/results/paper/README.md). Errors well under w cost the ESC
    /// nothing, so the feedforward need not resolve them.
    pub noise_prior_dip_widths: Option<(f64, f64)>,
    /// Further priors, sent as they are (GPML's: on the log hyperparameters or the mean).
    pub priors: Vec<PriorOption>,
    /// The session's feedforward policy: "gp" (the GP's mean: the paper), "select", or absent =
    /// the source's own (`gp` for the method sources, the server's default for `robust`).
    pub feedforward: Option<FeedforwardPolicy>,
    /// Lines the selection's error is averaged over; 0 = the server's default.
    pub selection_lines: u32,
    /// Fraction of the previous line's recent MSE another predictor must beat; 0 = default.
    pub selection_margin: f64,
    /// Tell the server the pixel dwell and the ESC's time constant (`pixel_dwell_s`,
    /// `esc_tau_s`), so that its selection scores against lines with the ESC's lag undone.
    /// Default true; false sends 0 (unknown), the behaviour before.
    pub esc_lag: bool,
    /// With the lag sent (`esc_lag`): ask the server to put the ESC's lag in the GP's likelihood
    /// and learn its time constant (`esc_likelihood`; FITC and exact only). Default false.
    pub esc_likelihood: bool,
    /// Share of each line's budget a fit may use (`fit_budget_fraction`); 0 = the server's
    /// default (a cap of 0.03 under SELECT when `max_evaluations` is 0, else the whole budget).
    pub fit_budget_fraction: f64,
    /// Fraction of the GP's recent MSE linear extrapolation must beat to be chosen over it
    /// (`selection_linear_margin`); 0 = the server's default.
    pub selection_linear_margin: f64,
    /// Ask the server to recommend each line's pixel dwell within these limits, s (set from
    /// the scan's limits by an adaptive scan); absent = no recommendation.
    pub dwell_limits_s: Option<(f64, f64)>,
    /// The feedforward error the ESC may be left with, V (`dwell_margin_v`); 0 = the
    /// server's default.
    pub dwell_margin_v: f64,
    /// How the session is created and left: not a learner setting, never in a report.
    #[serde(skip)]
    pub access: SessionAccess,
}

/// How a scan's session is created and left.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SessionAccess {
    /// The API key CreateSession presents (a server started with keys needs one).
    pub api_key: Option<sqdm_learner::auth::Secret>,
    /// Leave the session open when the scan ends (for its live page); else it is closed.
    pub keep_open: bool,
    /// Prime the session with another session's lines (the other dip's scan).
    pub prior_session: Option<sqdm_learner_client::SessionHandle>,
    /// Prime the session with a map the client holds (`SessionConfig.prior`).
    pub prior_map: Option<proto::PriorMap>,
    /// Where the source leaves its session's handle once created (to prime another with it).
    pub created: Option<HandleSlot>,
}

impl SessionAccess {
    /// Whether the session is primed (by a session or a map).
    pub fn primed(&self) -> bool {
        self.prior_session.is_some() || self.prior_map.is_some()
    }
}

/// A place a source leaves its session's handle in; two slots are equal when they are the same.
#[derive(Clone, Debug, Default)]
pub struct HandleSlot(
    pub std::sync::Arc<std::sync::Mutex<Option<sqdm_learner_client::SessionHandle>>>,
);

impl HandleSlot {
    /// The handle left there, if any.
    pub fn get(&self) -> Option<sqdm_learner_client::SessionHandle> {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Leaves `h` there.
    pub fn set(&self, h: sqdm_learner_client::SessionHandle) {
        *self.0.lock().unwrap_or_else(|e| e.into_inner()) = Some(h);
    }
}

impl PartialEq for HandleSlot {
    fn eq(&self, other: &Self) -> bool {
        std::sync::Arc::ptr_eq(&self.0, &other.0)
    }
}

impl Default for LearnerOptions {
    fn default() -> Self {
        Self {
            kernel: None,
            active_lines: 0,
            inducing_ratio: 0.0,
            max_evaluations: 0,
            noise_prior: None,
            noise_prior_dip_widths: Some((0.05, 0.02)),
            priors: Vec::new(),
            feedforward: None,
            selection_lines: 0,
            selection_margin: 0.0,
            esc_lag: true,
            esc_likelihood: false,
            fit_budget_fraction: 0.0,
            selection_linear_margin: 0.0,
            dwell_limits_s: None,
            dwell_margin_v: 0.0,
            access: SessionAccess::default(),
        }
    }
}

/// One prior of [`LearnerOptions::priors`]: exactly one of `gaussian` and `clamped`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PriorOption {
    /// `log_ell`, `log_ell_x`, `log_ell_y`, `log_sf`, `log_sn` or `mean`.
    pub parameter: String,
    /// A normal prior: (mean, std) of the parameter (log space for the log ones).
    #[serde(default)]
    pub gaussian: Option<(f64, f64)>,
    /// The parameter held at this value.
    #[serde(default)]
    pub clamped: Option<f64>,
}

impl LearnerOptions {
    /// The prior on log sigma_n sent for a plant of dip width `dip_width_v`: (sigma_n in V, std).
    pub fn noise_prior_for(&self, dip_width_v: f64) -> Option<(f64, f64)> {
        self.noise_prior.or_else(|| {
            self.noise_prior_dip_widths
                .map(|(fraction, std)| (fraction * dip_width_v, std))
        })
    }

    pub(super) fn apply(&self, c: &mut SessionConfig, dip_width_v: f64) {
        c.kernel = self
            .kernel
            .map_or(proto::KernelForm::Unspecified, KernelForm::to_proto) as i32;
        c.active_lines = self.active_lines;
        c.inducing_ratio = self.inducing_ratio;
        c.max_evaluations = self.max_evaluations;
        c.feedforward = self.feedforward.map_or(
            proto::FeedforwardPolicy::Unspecified,
            FeedforwardPolicy::to_proto,
        ) as i32;
        c.selection_lines = self.selection_lines;
        c.selection_margin = self.selection_margin;
        c.fit_budget_fraction = self.fit_budget_fraction;
        c.selection_linear_margin = self.selection_linear_margin;
        if let Some((sn, std)) = self.noise_prior_for(dip_width_v) {
            c.priors.push(proto::Prior {
                parameter: "log_sn".into(),
                kind: Some(proto::prior::Kind::Gaussian(proto::GaussianPrior {
                    mean: sn.ln(),
                    std,
                })),
            });
        }
        for p in &self.priors {
            let kind = match (p.gaussian, p.clamped) {
                (Some((mean, std)), None) => {
                    Some(proto::prior::Kind::Gaussian(proto::GaussianPrior {
                        mean,
                        std,
                    }))
                }
                (None, Some(v)) => Some(proto::prior::Kind::Clamped(v)),
                // Neither or both: sent without a kind, which the server refuses naming the field.
                _ => None,
            };
            c.priors.push(proto::Prior {
                parameter: p.parameter.clone(),
                kind,
            });
        }
    }
}
