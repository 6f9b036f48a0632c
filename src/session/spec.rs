//! What a session runs with: [`SessionSpec`], the client's [`SessionConfig`] with every default
//! filled in and every field checked (errors name the field), and back again for the store.

use std::time::Duration;

use faer::Mat;

use super::config::{
    DEFAULT_FIT_BUDGET_FRACTION, DEFAULT_TRANSPORT_MARGIN, Dip, Grid, InitialHyperparameters,
    MAX_ABS_NM, MAX_GRID_SIDE, MAX_LABEL_BYTES, MAX_TRANSPORT_MARGIN_SECONDS, PriorConfig,
    SessionConfig, SessionDefaults, SodConfig,
};
use super::error::{SessionError, invalid};
use super::forecast::{
    DEFAULT_LINEAR_MARGIN, DEFAULT_SELECTION_LINES, DEFAULT_SELECTION_MARGIN, EscLag,
    FeedforwardPolicy, MAX_SELECTION_LINES, Policy,
};
use super::guard::{GuardLimits, MAX_STEP_V};
use super::line::MAX_ABS_VOLTS;
use crate::gp::prior::{ParamRef, Prior, Priors};
use crate::gp::spec::{CheckedSpec, ModelSpec, SodSpec};
use crate::gp::types::{KernelForm, Method};

/// A prior on a named parameter (the name kept to echo the config back).
#[derive(Debug, Clone, PartialEq)]
pub struct NamedPrior {
    /// The name the client used.
    pub name: String,
    /// The parameter it names.
    pub param: ParamRef,
    /// The prior.
    pub prior: Prior,
}

/// A session's config with every default filled in and every field checked.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionSpec {
    /// Raster.
    pub grid: Grid,
    /// Which dip.
    pub dip: Dip,
    /// The GP approximation.
    pub method: Method,
    /// Isotropic or ARD.
    pub kernel: KernelForm,
    /// Lines in the active set.
    pub active_lines: u32,
    /// Inducing inputs or spectral points per training point.
    pub inducing_ratio: f64,
    /// Starting hyperparameters; `None` = data-driven.
    pub initial: Option<InitialHyperparameters>,
    /// Priors, with the names the client used.
    pub priors: Vec<NamedPrior>,
    /// Fixed FITC inducing inputs (nm); empty = learned.
    pub inducing_inputs: Vec<(f64, f64)>,
    /// Retrain after each line.
    pub optimize: bool,
    /// CG evaluations per fit.
    pub max_evaluations: u32,
    /// Seeds random choices.
    pub seed: u64,
    /// Subset-of-data options.
    pub sod: SodSpec,
    /// Free-form label.
    pub label: String,
    /// How the next line's feedforward is made.
    pub feedforward: Policy,
    /// Reserved before each line's deadline for the transport of its refined prediction.
    pub transport_margin: Duration,
    /// The ESC's lag, when the client said it (`pixel_dwell_s`, `esc_tau_s`).
    pub esc_lag: Option<EscLag>,
    /// The GP conditions on the measured lines through the lag in its likelihood and learns
    /// its time constant (`esc_likelihood`; needs `esc_lag` and FITC or the exact GP).
    pub esc_likelihood: bool,
    /// Share of each line's budget a fit's optimiser may use, in (0, 1]; 1 = the whole budget.
    pub fit_budget_fraction: f64,
    /// Evaluations a fit under the default cap may always run (at the last fit's cost per
    /// evaluation, within the line's budget): [`DEFAULT_CAPPED_MIN_EVALUATIONS`] when the
    /// fraction is the default, else 0 (another fraction is exactly that).
    pub fit_min_evaluations: u32,
    /// Select: linear extrapolation replaces the GP only below this fraction of its recent
    /// error, in (0, 1].
    pub selection_linear_margin: f64,
    /// What the guard on served values holds every prediction to.
    pub guard: GuardLimits,
    /// Adaptive line speed: the client's limits and margin, when it asked for recommendations.
    pub dwell: Option<super::dwell::DwellLimits>,
    /// Learned inducing inputs or spectral points at most (the server's `--max-inducing`; not
    /// part of the client's config).
    pub max_inducing: usize,
    /// The prior map, checked against the grid.
    pub prior: Option<std::sync::Arc<super::config::PriorMap>>,
}

/// `config.prior`: one value per pixel of the grid (valid ones finite and within the input
/// range), a valid mask of the same length or none, and at least one valid pixel.
fn check_prior(
    cfg: &SessionConfig,
    grid: &Grid,
) -> Result<Option<std::sync::Arc<super::config::PriorMap>>, SessionError> {
    let Some(p) = &cfg.prior else {
        return Ok(None);
    };
    let n = grid.pixels_per_line as usize * grid.lines as usize;
    if p.values.len() != n {
        return Err(invalid(format!(
            "config.prior.values has {} entries, expected pixels_per_line x lines = {n}",
            p.values.len()
        )));
    }
    if !p.valid.is_empty() && p.valid.len() != n {
        return Err(invalid(format!(
            "config.prior.valid has {} entries, expected 0 or {n}",
            p.valid.len()
        )));
    }
    for (k, &v) in p.values.iter().enumerate() {
        if p.valid.get(k).copied().unwrap_or(true) && !(v.is_finite() && v.abs() <= 100.0) {
            return Err(invalid(format!(
                "config.prior.values[{k}] must be finite and within [-100, 100] V, got {v}"
            )));
        }
    }
    if p.valid_pixels() == 0 {
        return Err(invalid("config.prior has no valid pixel"));
    }
    Ok(Some(p.clone()))
}

pub(crate) fn positive_finite(field: &str, v: f64) -> Result<f64, SessionError> {
    if v > 0.0 && v.is_finite() {
        Ok(v)
    } else {
        Err(invalid(format!("{field} must be > 0 and finite, got {v}")))
    }
}

fn finite(field: &str, v: f64) -> Result<f64, SessionError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(invalid(format!("{field} must be finite, got {v}")))
    }
}

fn param_ref(name: &str, kernel: KernelForm, field: &str) -> Result<ParamRef, SessionError> {
    Ok(match name {
        "log_ell" => ParamRef::LogEll(None),
        "log_ell_x" | "log_ell_y" if kernel == KernelForm::Isotropic => {
            return Err(invalid(format!(
                "{field} \"{name}\" needs KERNEL_FORM_ARD; the isotropic kernel has only \"log_ell\""
            )));
        }
        "log_ell_x" => ParamRef::LogEll(Some(0)),
        "log_ell_y" => ParamRef::LogEll(Some(1)),
        "log_sf" => ParamRef::LogSf,
        "log_sn" => ParamRef::LogSn,
        "mean" => ParamRef::Mean,
        other => {
            return Err(invalid(format!(
                "{field} \"{other}\" is not one of log_ell, log_ell_x, log_ell_y, log_sf, log_sn, mean"
            )));
        }
    })
}

fn check_grid(g: &Grid) -> Result<Grid, SessionError> {
    for (name, v) in [("pixels_per_line", g.pixels_per_line), ("lines", g.lines)] {
        if !(2..=MAX_GRID_SIDE).contains(&v) {
            return Err(invalid(format!(
                "config.grid.{name} must be in [2, {MAX_GRID_SIDE}], got {v}"
            )));
        }
    }
    let grid = Grid {
        pixels_per_line: g.pixels_per_line,
        lines: g.lines,
        pitch_x: positive_finite("config.grid.pitch_x", g.pitch_x)?,
        pitch_y: positive_finite("config.grid.pitch_y", g.pitch_y)?,
        origin_x: finite("config.grid.origin_x", g.origin_x)?,
        origin_y: finite("config.grid.origin_y", g.origin_y)?,
    };
    // The far corner too: origin + pitch x (side - 1).
    let (x1, y1) = grid.position(grid.pixels_per_line - 1, grid.lines - 1);
    for (axis, v0, v1) in [("x", grid.origin_x, x1), ("y", grid.origin_y, y1)] {
        if !(v0.abs() <= MAX_ABS_NM && v1.abs() <= MAX_ABS_NM) {
            return Err(invalid(format!(
                "config.grid spans {axis} from {v0:e} to {v1:e} nm; every position must be within \
                 {MAX_ABS_NM:e} nm of 0 (config.grid.origin_{axis}, config.grid.pitch_{axis})"
            )));
        }
    }
    Ok(grid)
}

fn check_initial(
    h: &InitialHyperparameters,
    kernel: KernelForm,
) -> Result<InitialHyperparameters, SessionError> {
    let want = if kernel == KernelForm::Isotropic {
        1
    } else {
        2
    };
    if h.length_scales.len() != want {
        return Err(invalid(format!(
            "config.initial.length_scales has {} entries, expected {want} for the {} kernel",
            h.length_scales.len(),
            if want == 1 { "isotropic" } else { "ARD" }
        )));
    }
    for (k, &l) in h.length_scales.iter().enumerate() {
        positive_finite(&format!("config.initial.length_scales[{k}]"), l)?;
    }
    Ok(InitialHyperparameters {
        length_scales: h.length_scales.clone(),
        signal_std: positive_finite("config.initial.signal_std", h.signal_std)?,
        noise_std: positive_finite("config.initial.noise_std", h.noise_std)?,
        mean: finite("config.initial.mean", h.mean)?,
    })
}

fn check_priors(
    priors: &[PriorConfig],
    kernel: KernelForm,
) -> Result<Vec<NamedPrior>, SessionError> {
    let mut out = Vec::with_capacity(priors.len());
    for (k, p) in priors.iter().enumerate() {
        let field = format!("config.priors[{k}].parameter");
        let param = param_ref(&p.parameter, kernel, &field)?;
        let prior = match p.prior {
            None => {
                return Err(invalid(format!(
                    "config.priors[{k}] needs `gaussian` or `clamped`"
                )));
            }
            Some(Prior::Gaussian { mean, std }) => Prior::Gaussian {
                mean: finite(&format!("config.priors[{k}].gaussian.mean"), mean)?,
                std: positive_finite(&format!("config.priors[{k}].gaussian.std"), std)?,
            },
            Some(Prior::Clamped(v)) => {
                Prior::Clamped(finite(&format!("config.priors[{k}].clamped"), v)?)
            }
        };
        out.push(NamedPrior {
            name: p.parameter.clone(),
            param,
            prior,
        });
    }
    Ok(out)
}

fn check_sod(s: Option<&SodConfig>) -> Result<SodSpec, SessionError> {
    let d = SodSpec::default();
    let Some(s) = s else {
        return Ok(d);
    };
    Ok(SodSpec {
        error_threshold: if s.error_threshold == 0.0 {
            d.error_threshold
        } else {
            positive_finite("config.sod.error_threshold", s.error_threshold)?
        },
        std_threshold: if s.std_threshold == 0.0 {
            d.std_threshold
        } else {
            positive_finite("config.sod.std_threshold", s.std_threshold)?
        },
        clusters: if s.clusters == 0 {
            d.clusters
        } else {
            s.clusters as usize
        },
        active_size: s.active_size as usize,
    })
}

fn check_transport_margin(v: Option<f64>) -> Result<Duration, SessionError> {
    match v {
        None => Ok(DEFAULT_TRANSPORT_MARGIN),
        Some(s) if (0.0..=MAX_TRANSPORT_MARGIN_SECONDS).contains(&s) => {
            Ok(Duration::from_secs_f64(s))
        }
        Some(s) => Err(invalid(format!(
            "config.transport_margin_seconds must be in [0, {MAX_TRANSPORT_MARGIN_SECONDS}] \
             seconds, got {s}"
        ))),
    }
}

/// The feedforward policy of a config; errors name the field.
fn check_feedforward(cfg: &SessionConfig) -> Result<Policy, SessionError> {
    if cfg.selection_lines > MAX_SELECTION_LINES {
        return Err(invalid(format!(
            "config.selection_lines must be <= {MAX_SELECTION_LINES}, got {}",
            cfg.selection_lines
        )));
    }
    let lines = match cfg.selection_lines {
        0 => DEFAULT_SELECTION_LINES,
        n => n,
    };
    let margin = match cfg.selection_margin {
        0.0 => DEFAULT_SELECTION_MARGIN,
        m if m > 0.0 && m <= 1.0 => m,
        m => {
            return Err(invalid(format!(
                "config.selection_margin must be in (0, 1], got {m}"
            )));
        }
    };
    Ok(match cfg.feedforward {
        None | Some(FeedforwardPolicy::Select) => Policy::Select { lines, margin },
        Some(FeedforwardPolicy::Gp) => Policy::Gp,
    })
}

/// Longest pixel dwell or ESC time constant accepted, s (an hour).
const MAX_LAG_SECONDS: f64 = 3600.0;

/// The ESC's lag of a config: both fields 0 (unknown) or both in (0, 3600] s; errors name the
/// field.
fn check_esc_lag(cfg: &SessionConfig) -> Result<Option<EscLag>, SessionError> {
    let field = |name: &str, v: f64| {
        if v == 0.0 || (v > 0.0 && v <= MAX_LAG_SECONDS) {
            Ok(v)
        } else {
            Err(invalid(format!(
                "config.{name} must be 0 (unknown) or in (0, {MAX_LAG_SECONDS}] s, got {v}"
            )))
        }
    };
    let dwell = field("pixel_dwell_s", cfg.pixel_dwell_s)?;
    let tau = field("esc_tau_s", cfg.esc_tau_s)?;
    match (dwell > 0.0, tau > 0.0) {
        (true, true) => Ok(Some(EscLag {
            pixel_dwell_s: dwell,
            tau_s: tau,
        })),
        (false, false) => Ok(None),
        (true, false) => Err(invalid(
            "config.esc_tau_s must be > 0 when config.pixel_dwell_s is set".to_string(),
        )),
        (false, true) => Err(invalid(
            "config.pixel_dwell_s must be > 0 when config.esc_tau_s is set".to_string(),
        )),
    }
}

/// `esc_likelihood` needs the lag (both fields set) and a method whose GP conditions through
/// it ([`crate::gp::model::supports_lag`]).
fn check_esc_likelihood(cfg: &SessionConfig, method: Method) -> Result<bool, SessionError> {
    if !cfg.esc_likelihood {
        return Ok(false);
    }
    if !(cfg.pixel_dwell_s > 0.0 && cfg.esc_tau_s > 0.0) {
        return Err(invalid(
            "config.esc_likelihood needs config.pixel_dwell_s and config.esc_tau_s".to_string(),
        ));
    }
    if !crate::gp::model::supports_lag(method) {
        return Err(invalid(format!(
            "config.esc_likelihood needs method FITC or EXACT, got {}",
            method_name(method)
        )));
    }
    Ok(true)
}

/// The guard's limits of a config: the bias limits both 0 (derived) or
/// -100 <= min < max <= 100; `max_step_v` 0 (derived) or in (0, 200]. Errors name the field.
fn check_guard_limits(cfg: &SessionConfig) -> Result<GuardLimits, SessionError> {
    let (lo, hi) = (cfg.bias_min_v, cfg.bias_max_v);
    let bias = if lo == 0.0 && hi == 0.0 {
        None
    } else {
        for (name, v) in [("bias_min_v", lo), ("bias_max_v", hi)] {
            if !(v.is_finite() && v.abs() <= MAX_ABS_VOLTS) {
                return Err(invalid(format!(
                    "config.{name} must be finite and within [-{MAX_ABS_VOLTS}, {MAX_ABS_VOLTS}] V, got {v}"
                )));
            }
        }
        if lo >= hi {
            return Err(invalid(format!(
                "config.bias_min_v must be below config.bias_max_v (both 0 = derived from the \
                 measured lines), got {lo} >= {hi}"
            )));
        }
        Some((lo, hi))
    };
    let max_step = match cfg.max_step_v {
        0.0 => None,
        v if v > 0.0 && v <= MAX_STEP_V => Some(v),
        v => {
            return Err(invalid(format!(
                "config.max_step_v must be 0 (derived) or in (0, {MAX_STEP_V}] V, got {v}"
            )));
        }
    };
    Ok(GuardLimits { bias, max_step })
}

/// Evaluations the default fit cap always allows (their time from the session's last fit,
/// within the line's budget). The fraction alone suits small active sets, whose evaluations are
/// cheap; the larger a line, the dearer an evaluation, and 3 % of a short scan's budget on a
/// 200-pixel line may hold only one or two, too few to follow the surface. 20 is the evaluation
/// budget the R2 reproduction runs (`docs/design/adaptive-speed.md`).
pub const DEFAULT_CAPPED_MIN_EVALUATIONS: u32 = 20;

/// The fit budget fraction of a config: 0 = the default (a cap only for a SELECT session whose
/// client left `max_evaluations` to the server, so the paper's settings and an explicit
/// evaluation budget keep fits that use the whole line budget), else in (0, 1].
fn check_fit_budget_fraction(cfg: &SessionConfig, policy: Policy) -> Result<f64, SessionError> {
    match cfg.fit_budget_fraction {
        0.0 if matches!(policy, Policy::Select { .. }) && cfg.max_evaluations == 0 => {
            Ok(DEFAULT_FIT_BUDGET_FRACTION)
        }
        0.0 => Ok(1.0),
        f if f > 0.0 && f <= 1.0 => Ok(f),
        f => Err(invalid(format!(
            "config.fit_budget_fraction must be 0 (default) or in (0, 1], got {f}"
        ))),
    }
}

/// The adaptive line speed's limits: both dwells 0 = none (the margin must then be 0 too),
/// else 0 < min <= max <= 3600 s with the ESC's time constant set; the margin 0 (the
/// default) or in (0, 10] V.
fn check_dwell_limits(
    cfg: &SessionConfig,
) -> Result<Option<super::dwell::DwellLimits>, SessionError> {
    let (lo, hi, m) = (
        cfg.min_pixel_dwell_s,
        cfg.max_pixel_dwell_s,
        cfg.dwell_margin_v,
    );
    if lo == 0.0 && hi == 0.0 {
        return if m == 0.0 {
            Ok(None)
        } else {
            Err(invalid(
                "config.dwell_margin_v is set but config.min_pixel_dwell_s and \
                 config.max_pixel_dwell_s are not"
                    .to_string(),
            ))
        };
    }
    if !(lo > 0.0 && hi >= lo && hi <= MAX_LAG_SECONDS) {
        return Err(invalid(format!(
            "config.min_pixel_dwell_s and config.max_pixel_dwell_s must be both 0 or \
             0 < min <= max <= {MAX_LAG_SECONDS} s, got {lo} and {hi}"
        )));
    }
    if !(cfg.esc_tau_s > 0.0) {
        return Err(invalid(
            "config.esc_tau_s must be set for dwell recommendations (config.min_pixel_dwell_s)"
                .to_string(),
        ));
    }
    let margin_v = match m {
        0.0 => super::dwell::DEFAULT_DWELL_MARGIN_V,
        m if m > 0.0 && m <= 10.0 => m,
        m => {
            return Err(invalid(format!(
                "config.dwell_margin_v must be 0 (default) or in (0, 10] V, got {m}"
            )));
        }
    };
    Ok(Some(super::dwell::DwellLimits {
        min_s: lo,
        max_s: hi,
        margin_v,
    }))
}

fn check_linear_margin(v: f64) -> Result<f64, SessionError> {
    match v {
        0.0 => Ok(DEFAULT_LINEAR_MARGIN),
        m if m > 0.0 && m <= 1.0 => Ok(m),
        m => Err(invalid(format!(
            "config.selection_linear_margin must be 0 (default) or in (0, 1], got {m}"
        ))),
    }
}

impl SessionSpec {
    /// Points a session-held SoD set keeps (the evolving GP's, the pixel path's sliding
    /// window): `sod.active_size`, or `active_lines` lines' worth when it is 0.
    pub(crate) fn sod_capacity(&self) -> usize {
        match self.sod.active_size {
            0 => self.active_lines as usize * self.grid.pixels_per_line as usize,
            n => n,
        }
    }

    /// Validates a client's config and fills in every default. Errors name the field.
    pub fn new(
        cfg: Option<&SessionConfig>,
        defaults: &SessionDefaults,
    ) -> Result<Self, SessionError> {
        let cfg = cfg.ok_or_else(|| invalid("config is required"))?;
        let grid = check_grid(
            cfg.grid
                .as_ref()
                .ok_or_else(|| invalid("config.grid is required"))?,
        )?;
        let method = cfg.method.unwrap_or(Method::Fitc);
        let kernel = cfg.kernel.unwrap_or(ModelSpec::new(method).kernel);
        let active_lines = match cfg.active_lines {
            0 if matches!(method, Method::Fitc | Method::Ssgpr) => 5,
            0 => 2,
            n => n,
        }
        .min(grid.lines);
        if cfg.active_lines > grid.lines {
            return Err(invalid(format!(
                "config.active_lines must be <= config.grid.lines ({}), got {}",
                grid.lines, cfg.active_lines
            )));
        }
        let inducing_ratio = if cfg.inducing_ratio == 0.0 {
            1.0 / 3.0
        } else if cfg.inducing_ratio > 0.0 && cfg.inducing_ratio <= 1.0 {
            cfg.inducing_ratio
        } else {
            return Err(invalid(format!(
                "config.inducing_ratio must be in (0, 1], got {}",
                cfg.inducing_ratio
            )));
        };
        let initial = match &cfg.initial {
            None => None,
            Some(h) => Some(check_initial(h, kernel)?),
        };
        let priors = check_priors(&cfg.priors, kernel)?;
        if !cfg.inducing_inputs.is_empty() && method != Method::Fitc {
            return Err(invalid(
                "config.inducing_inputs are only used by METHOD_FITC",
            ));
        }
        let mut inducing_inputs = Vec::with_capacity(cfg.inducing_inputs.len());
        for (k, &(x, y)) in cfg.inducing_inputs.iter().enumerate() {
            inducing_inputs.push((
                finite(&format!("config.inducing_inputs[{k}].x"), x)?,
                finite(&format!("config.inducing_inputs[{k}].y"), y)?,
            ));
        }
        let sod = check_sod(cfg.sod.as_ref())?;
        if cfg.label.len() > MAX_LABEL_BYTES {
            return Err(invalid(format!(
                "config.label has {} bytes, at most {MAX_LABEL_BYTES} allowed",
                cfg.label.len()
            )));
        }
        let feedforward = check_feedforward(cfg)?;
        let mut spec = Self {
            grid,
            dip: cfg.dip,
            method,
            kernel,
            active_lines,
            inducing_ratio,
            initial,
            priors,
            inducing_inputs,
            optimize: cfg.optimize.unwrap_or(true),
            max_evaluations: if cfg.max_evaluations == 0 {
                defaults.max_evaluations
            } else {
                cfg.max_evaluations
            },
            seed: cfg.seed,
            sod,
            label: cfg.label.clone(),
            feedforward,
            fit_budget_fraction: check_fit_budget_fraction(cfg, feedforward)?,
            // Only the default cap has the floor: a function of the resolved fraction, so an
            // echoed config gives the same spec.
            fit_min_evaluations: 0,
            selection_linear_margin: check_linear_margin(cfg.selection_linear_margin)?,
            transport_margin: check_transport_margin(cfg.transport_margin_seconds)?,
            esc_lag: check_esc_lag(cfg)?,
            esc_likelihood: check_esc_likelihood(cfg, method)?,
            guard: check_guard_limits(cfg)?,
            dwell: check_dwell_limits(cfg)?,
            max_inducing: defaults.limits.max_inducing.max(1),
            prior: check_prior(cfg, &grid)?,
        };
        spec.fit_min_evaluations = if spec.fit_budget_fraction == DEFAULT_FIT_BUDGET_FRACTION {
            DEFAULT_CAPPED_MIN_EVALUATIONS
        } else {
            0
        };
        // The GP's own validation catches what the field checks above do not know about.
        spec.checked()?;
        spec.check_limits(&defaults.limits)?;
        Ok(spec)
    }

    /// The GP model spec (unchecked).
    pub fn model_spec(&self) -> ModelSpec {
        let mut s = ModelSpec::new(self.method);
        s.kernel = self.kernel;
        s.inducing_ratio = self.inducing_ratio;
        s.max_inducing = self.max_inducing;
        s.fixed_inducing = (!self.inducing_inputs.is_empty()).then(|| {
            Mat::from_fn(self.inducing_inputs.len(), 2, |i, j| {
                let (x, y) = self.inducing_inputs[i];
                if j == 0 { x } else { y }
            })
        });
        s.priors = Priors(self.priors.iter().map(|p| (p.param, p.prior)).collect());
        s.seed = self.seed;
        s.sod = self.sod;
        s
    }

    /// The GP model spec, checked; its error names the config.
    pub fn checked(&self) -> Result<CheckedSpec, SessionError> {
        self.model_spec()
            .check()
            .map_err(|e| invalid(format!("config: {e}")))
    }

    /// The config as the client sees it: every default filled in (what a transport echoes
    /// back, and what the store keeps).
    pub fn to_config(&self) -> SessionConfig {
        let (feedforward, selection_lines, selection_margin) = match self.feedforward {
            Policy::Gp => (FeedforwardPolicy::Gp, 0, 0.0),
            Policy::Select { lines, margin } => (FeedforwardPolicy::Select, lines, margin),
        };
        SessionConfig {
            grid: Some(self.grid),
            dip: self.dip,
            method: Some(self.method),
            kernel: Some(self.kernel),
            active_lines: self.active_lines,
            inducing_ratio: self.inducing_ratio,
            initial: self.initial.clone(),
            priors: self
                .priors
                .iter()
                .map(|p| PriorConfig {
                    parameter: p.name.clone(),
                    prior: Some(p.prior),
                })
                .collect(),
            inducing_inputs: self.inducing_inputs.clone(),
            optimize: Some(self.optimize),
            max_evaluations: self.max_evaluations,
            seed: self.seed,
            sod: Some(SodConfig {
                error_threshold: self.sod.error_threshold,
                std_threshold: self.sod.std_threshold,
                clusters: self.sod.clusters as u32,
                active_size: self.sod.active_size as u32,
            }),
            label: self.label.clone(),
            feedforward: Some(feedforward),
            selection_lines,
            selection_margin,
            transport_margin_seconds: Some(self.transport_margin.as_secs_f64()),
            pixel_dwell_s: self.esc_lag.map_or(0.0, |l| l.pixel_dwell_s),
            esc_tau_s: self.esc_lag.map_or(0.0, |l| l.tau_s),
            esc_likelihood: self.esc_likelihood,
            fit_budget_fraction: self.fit_budget_fraction,
            selection_linear_margin: self.selection_linear_margin,
            bias_min_v: self.guard.bias.map_or(0.0, |b| b.0),
            bias_max_v: self.guard.bias.map_or(0.0, |b| b.1),
            max_step_v: self.guard.max_step.unwrap_or(0.0),
            min_pixel_dwell_s: self.dwell.map_or(0.0, |d| d.min_s),
            max_pixel_dwell_s: self.dwell.map_or(0.0, |d| d.max_s),
            dwell_margin_v: self.dwell.map_or(0.0, |d| d.margin_v),
            prior: self.prior.clone(),
        }
    }
}

/// The API's name of a GP method.
pub fn method_name(m: Method) -> &'static str {
    crate::proto::wire::Wire::wire_name(m)
}
