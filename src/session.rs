//! One scan's learner as a plain state machine: validated config, the lines received, the active
//! set, the current hyperparameters and posterior. Lines in, predictions out; no async, no I/O, so
//! every rule here is unit-tested without a network.
//!
//! Pixel `(i, line)` sits at `(origin_x + i * pitch_x, origin_y + line * pitch_y)`. The active set
//! is the `active_lines` received lines with the highest indices not above the line received last
//! (the paper's "last five scanned lines"); invalid pixels (ESC lost the dip) are left out.
//!
//! The evolving GP (`Method::SodEvolving`) is the exception: its active set is a
//! [`sod::EvolvingActiveSet`] that lives for the whole scan (see [`Session::accept_line`]), so it
//! can keep points from lines long past while they still carry information.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

use faer::Mat;

use crate::gp::GpError;
use crate::gp::model::{
    self, CheckedSpec, Dataset, FitBudget, FitReport, Hyperparameters, KernelForm, Method,
    ModelSpec, Posterior, SodSpec,
};
use crate::gp::prior::{ParamRef, Prior, Priors};
use crate::gp::sod::{self, EvolvingActiveSet};
use crate::proto;
use crate::service::ServiceError;

/// Upper bound on `pixels_per_line` and on `lines`: keeps one session's memory and its image
/// bounded whatever a client asks for.
pub const MAX_GRID_SIDE: u32 = 65_536;
/// Upper bound on the label length, bytes.
pub const MAX_LABEL_BYTES: usize = 256;

/// Server-side defaults a config's zero fields fall back to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SessionDefaults {
    /// CG function evaluations per fit.
    pub max_evaluations: u32,
    /// Fit budget of a line whose `budget_seconds` is 0.
    pub budget: Duration,
}

impl Default for SessionDefaults {
    fn default() -> Self {
        Self {
            max_evaluations: 100,
            // R1's backward-scan time (63 lines in 20 min), the paper's smaller setting.
            budget: Duration::from_secs_f64(9.5),
        }
    }
}

/// The raster geometry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    /// Pixels per line (x).
    pub pixels_per_line: u32,
    /// Lines (y).
    pub lines: u32,
    /// nm between pixels.
    pub pitch_x: f64,
    /// nm between lines.
    pub pitch_y: f64,
    /// Position of pixel 0 of line 0, nm.
    pub origin_x: f64,
    /// Position of pixel 0 of line 0, nm.
    pub origin_y: f64,
}

impl Grid {
    /// Position of pixel `i` of line `line`, nm.
    pub fn position(&self, i: u32, line: u32) -> (f64, f64) {
        (
            self.origin_x + f64::from(i) * self.pitch_x,
            self.origin_y + f64::from(line) * self.pitch_y,
        )
    }

    /// The inputs of one whole line, `pixels_per_line x 2`.
    pub fn line_inputs(&self, line: u32) -> Mat<f64> {
        Mat::from_fn(self.pixels_per_line as usize, 2, |i, j| {
            let (x, y) = self.position(i as u32, line);
            if j == 0 { x } else { y }
        })
    }
}

/// User-given starting hyperparameters, physical units.
#[derive(Debug, Clone, PartialEq)]
pub struct InitialHyperparameters {
    /// One (isotropic) or two (ARD, x then y) length-scales, nm.
    pub length_scales: Vec<f64>,
    /// sigma_f, volts.
    pub signal_std: f64,
    /// sigma_n, volts.
    pub noise_std: f64,
    /// Constant mean, volts.
    pub mean: f64,
}

/// A session's config with every default filled in and every field checked.
#[derive(Debug, Clone)]
pub struct SessionSpec {
    /// Raster.
    pub grid: Grid,
    /// Which dip (proto enum value, kept for the views).
    pub dip: proto::Dip,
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
    /// Priors, with the names the client used (to echo the config back).
    pub priors: Vec<(String, ParamRef, Prior)>,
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
}

fn invalid(msg: impl Into<String>) -> ServiceError {
    ServiceError::InvalidArgument(msg.into())
}

fn positive_finite(field: &str, v: f64) -> Result<f64, ServiceError> {
    if v > 0.0 && v.is_finite() {
        Ok(v)
    } else {
        Err(invalid(format!("{field} must be > 0 and finite, got {v}")))
    }
}

fn finite(field: &str, v: f64) -> Result<f64, ServiceError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(invalid(format!("{field} must be finite, got {v}")))
    }
}

fn method_from_proto(v: i32) -> Result<Method, ServiceError> {
    use proto::Method as P;
    Ok(match P::try_from(v) {
        Ok(P::Unspecified) | Ok(P::Fitc) => Method::Fitc,
        Ok(P::Ssgpr) => Method::Ssgpr,
        Ok(P::Exact) => Method::Exact,
        Ok(P::SodSlidingWindow) => Method::SodSlidingWindow,
        Ok(P::SodEvolving) => Method::SodEvolving,
        Ok(P::SodClustered) => Method::SodClustered,
        Ok(P::Kronecker) => Method::Kronecker,
        Err(_) => return Err(invalid(format!("config.method {v} is not a known Method"))),
    })
}

/// The proto value of a GP method.
pub fn method_to_proto(m: Method) -> proto::Method {
    use proto::Method as P;
    match m {
        Method::Fitc => P::Fitc,
        Method::Ssgpr => P::Ssgpr,
        Method::Exact => P::Exact,
        Method::SodSlidingWindow => P::SodSlidingWindow,
        Method::SodEvolving => P::SodEvolving,
        Method::SodClustered => P::SodClustered,
        Method::Kronecker => P::Kronecker,
    }
}

fn param_ref(name: &str, kernel: KernelForm, field: &str) -> Result<ParamRef, ServiceError> {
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

impl SessionSpec {
    /// Validates a client's config and fills in every default. Errors name the field.
    pub fn from_proto(
        cfg: Option<&proto::SessionConfig>,
        defaults: &SessionDefaults,
    ) -> Result<Self, ServiceError> {
        let cfg = cfg.ok_or_else(|| invalid("config is required"))?;
        let g = cfg
            .grid
            .as_ref()
            .ok_or_else(|| invalid("config.grid is required"))?;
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
        let dip = proto::Dip::try_from(cfg.dip)
            .map_err(|_| invalid(format!("config.dip {} is not a known Dip", cfg.dip)))?;
        let method = method_from_proto(cfg.method)?;
        let kernel = match proto::KernelForm::try_from(cfg.kernel) {
            Ok(proto::KernelForm::Unspecified) => ModelSpec::new(method).kernel,
            Ok(proto::KernelForm::Isotropic) => KernelForm::Isotropic,
            Ok(proto::KernelForm::Ard) => KernelForm::Ard,
            Err(_) => {
                return Err(invalid(format!(
                    "config.kernel {} is not a known KernelForm",
                    cfg.kernel
                )));
            }
        };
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
            Some(h) => {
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
                Some(InitialHyperparameters {
                    length_scales: h.length_scales.clone(),
                    signal_std: positive_finite("config.initial.signal_std", h.signal_std)?,
                    noise_std: positive_finite("config.initial.noise_std", h.noise_std)?,
                    mean: finite("config.initial.mean", h.mean)?,
                })
            }
        };
        let mut priors = Vec::with_capacity(cfg.priors.len());
        for (k, p) in cfg.priors.iter().enumerate() {
            let field = format!("config.priors[{k}].parameter");
            let r = param_ref(&p.parameter, kernel, &field)?;
            let prior = match &p.kind {
                None => {
                    return Err(invalid(format!(
                        "config.priors[{k}] needs `gaussian` or `clamped`"
                    )));
                }
                Some(proto::prior::Kind::Gaussian(gp)) => Prior::Gaussian {
                    mean: finite(&format!("config.priors[{k}].gaussian.mean"), gp.mean)?,
                    std: positive_finite(&format!("config.priors[{k}].gaussian.std"), gp.std)?,
                },
                Some(proto::prior::Kind::Clamped(v)) => {
                    Prior::Clamped(finite(&format!("config.priors[{k}].clamped"), *v)?)
                }
            };
            priors.push((p.parameter.clone(), r, prior));
        }
        if !cfg.inducing_inputs.is_empty() && method != Method::Fitc {
            return Err(invalid(
                "config.inducing_inputs are only used by METHOD_FITC".to_string(),
            ));
        }
        let mut inducing_inputs = Vec::with_capacity(cfg.inducing_inputs.len());
        for (k, p) in cfg.inducing_inputs.iter().enumerate() {
            inducing_inputs.push((
                finite(&format!("config.inducing_inputs[{k}].x"), p.x)?,
                finite(&format!("config.inducing_inputs[{k}].y"), p.y)?,
            ));
        }
        let d = SodSpec::default();
        let sod = match &cfg.sod {
            None => d,
            Some(s) => SodSpec {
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
            },
        };
        if cfg.label.len() > MAX_LABEL_BYTES {
            return Err(invalid(format!(
                "config.label has {} bytes, at most {MAX_LABEL_BYTES} allowed",
                cfg.label.len()
            )));
        }
        let spec = Self {
            grid,
            dip,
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
        };
        // The GP's own validation catches what the proto layer does not know about.
        spec.model_spec()
            .check()
            .map_err(|e| invalid(format!("config: {e}")))?;
        Ok(spec)
    }

    /// The GP model spec (unchecked).
    pub fn model_spec(&self) -> ModelSpec {
        let mut s = ModelSpec::new(self.method);
        s.kernel = self.kernel;
        s.inducing_ratio = self.inducing_ratio;
        s.fixed_inducing = (!self.inducing_inputs.is_empty()).then(|| {
            Mat::from_fn(self.inducing_inputs.len(), 2, |i, j| {
                let (x, y) = self.inducing_inputs[i];
                if j == 0 { x } else { y }
            })
        });
        s.priors = Priors(self.priors.iter().map(|(_, r, p)| (*r, *p)).collect());
        s.seed = self.seed;
        s.sod = self.sod;
        s
    }

    /// The config as the client sees it, every default filled in.
    pub fn to_proto(&self) -> proto::SessionConfig {
        let g = &self.grid;
        proto::SessionConfig {
            grid: Some(proto::GridGeometry {
                pixels_per_line: g.pixels_per_line,
                lines: g.lines,
                pitch_x: g.pitch_x,
                pitch_y: g.pitch_y,
                origin_x: g.origin_x,
                origin_y: g.origin_y,
            }),
            dip: self.dip as i32,
            method: method_to_proto(self.method) as i32,
            kernel: match self.kernel {
                KernelForm::Isotropic => proto::KernelForm::Isotropic,
                KernelForm::Ard => proto::KernelForm::Ard,
            } as i32,
            active_lines: self.active_lines,
            inducing_ratio: self.inducing_ratio,
            initial: self.initial.as_ref().map(|h| proto::Hyperparameters {
                length_scales: h.length_scales.clone(),
                signal_std: h.signal_std,
                noise_std: h.noise_std,
                mean: h.mean,
            }),
            priors: self
                .priors
                .iter()
                .map(|(name, _, p)| proto::Prior {
                    parameter: name.clone(),
                    kind: Some(match *p {
                        Prior::Gaussian { mean, std } => {
                            proto::prior::Kind::Gaussian(proto::GaussianPrior { mean, std })
                        }
                        Prior::Clamped(v) => proto::prior::Kind::Clamped(v),
                    }),
                })
                .collect(),
            inducing_inputs: self
                .inducing_inputs
                .iter()
                .map(|&(x, y)| proto::Point { x, y })
                .collect(),
            optimize: Some(self.optimize),
            max_evaluations: self.max_evaluations,
            seed: self.seed,
            sod: Some(proto::SodOptions {
                error_threshold: self.sod.error_threshold,
                std_threshold: self.sod.std_threshold,
                clusters: self.sod.clusters as u32,
                active_size: self.sod.active_size as u32,
            }),
            label: self.label.clone(),
        }
    }
}

/// One received forward-scan line, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanLine {
    /// Line index in the grid.
    pub index: u32,
    /// One value per pixel, finite.
    pub values: Vec<f64>,
    /// One flag per pixel.
    pub valid: Vec<bool>,
    /// Fit budget (the backward-scan time).
    pub budget: Duration,
}

/// Whether a prediction came before or after retraining.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PredictionKind {
    /// Current hyperparameters, conditioned on the new line.
    Provisional,
    /// After the hyperparameter fit.
    Refined,
}

/// What the last fit (or, before any fit, the initial guess) produced.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FitSummary {
    /// Hyperparameters by name, physical units.
    pub hyperparameters: Vec<(String, f64)>,
    /// NLML at them.
    pub nlml: f64,
    /// CG function evaluations.
    pub evaluations: u32,
    /// Wall-clock seconds.
    pub fit_seconds: f64,
    /// The deadline ended the fit.
    pub deadline_hit: bool,
    /// The optimiser converged.
    pub converged: bool,
    /// Why the fit or the conditioning failed; empty on success.
    pub failure: String,
}

impl FitSummary {
    fn from_report(r: &FitReport) -> Self {
        Self {
            hyperparameters: r.hyperparameters.named(),
            nlml: r.nlml,
            evaluations: r.evals as u32,
            fit_seconds: r.elapsed.as_secs_f64(),
            deadline_hit: r.deadline_hit,
            converged: r.converged,
            failure: String::new(),
        }
    }

    /// The proto message.
    pub fn to_proto(&self) -> proto::FitSummary {
        proto::FitSummary {
            hyperparameters: self
                .hyperparameters
                .iter()
                .map(|(name, value)| proto::NamedValue {
                    name: name.clone(),
                    value: *value,
                })
                .collect(),
            // NaN never leaves the server: an NLML that could not be evaluated is sent as 0 (the
            // failure text says why).
            nlml: if self.nlml.is_finite() {
                self.nlml
            } else {
                0.0
            },
            evaluations: self.evaluations,
            fit_seconds: self.fit_seconds,
            deadline_hit: self.deadline_hit,
            converged: self.converged,
            failure: self.failure.clone(),
        }
    }
}

/// A prediction of one line.
#[derive(Debug, Clone, PartialEq)]
pub struct LinePrediction {
    /// The line predicted.
    pub target_line: u32,
    /// The line whose arrival triggered it.
    pub source_line: u32,
    /// Provisional or refined.
    pub kind: PredictionKind,
    /// Mean per pixel, volts.
    pub mean: Vec<f64>,
    /// Latent variance per pixel, V^2.
    pub variance: Vec<f64>,
    /// sigma_n^2.
    pub noise_variance: f64,
    /// The model that made it.
    pub model_version: u64,
    /// Training points the model used.
    pub points_used: u32,
    /// The fit behind the hyperparameters.
    pub fit: FitSummary,
}

impl LinePrediction {
    /// The proto message.
    pub fn to_proto(&self) -> proto::LinePrediction {
        proto::LinePrediction {
            target_line: self.target_line,
            source_line: self.source_line,
            kind: match self.kind {
                PredictionKind::Provisional => proto::PredictionKind::Provisional,
                PredictionKind::Refined => proto::PredictionKind::Refined,
            } as i32,
            mean: self.mean.clone(),
            variance: self.variance.clone(),
            noise_variance: self.noise_variance,
            model_version: self.model_version,
            points_used: self.points_used,
            fit: Some(self.fit.to_proto()),
        }
    }
}

/// What happened to a received line.
#[derive(Debug, Clone, PartialEq)]
pub enum LineOutcome {
    /// The provisional prediction of the next line.
    Predicted(LinePrediction),
    /// The line was the grid's last: there is no next line to predict. What its
    /// acknowledgement reports.
    EndOfGrid {
        /// Distinct lines held.
        lines_received: u32,
        /// The model version after the line.
        model_version: u64,
    },
    /// No valid pixel in the active set yet (the ESC lost every pixel so far), so no model: a
    /// state the client can change by sending valid lines. Why.
    NoData(String),
    /// The GP failed on the data (and there was no earlier model to fall back on): why.
    NoModel(String),
}

/// Everything a hyperparameter fit needs, copied out of the session so the fit runs without its
/// lock.
#[derive(Debug, Clone)]
pub struct FitJob {
    /// The model spec.
    pub spec: CheckedSpec,
    /// The active set at the time the job was made.
    pub data: Dataset,
    /// Warm start.
    pub init: Hyperparameters,
    /// Evaluations and deadline.
    pub budget: FitBudget,
    /// `Session::data_version` the job saw; a newer one at the end means the data moved on.
    pub data_version: u64,
    /// The active-set line the job's inducing inputs were placed for.
    pub points_anchor: Option<u32>,
    /// The training-set size the job's point count was chosen for.
    pub points_n: usize,
    /// `data` is already the active set (the evolving GP's): fit on all of it instead of
    /// letting the method select from it again.
    pub preselected: bool,
}

impl FitJob {
    /// Runs the fit (blocking, CPU-bound: call it from a fit worker thread).
    pub fn run(&self) -> Result<(Box<dyn Posterior>, FitReport), GpError> {
        if self.preselected {
            let (post, report) =
                sod::fit_active_set(&self.data, &self.init, &self.spec.priors, &self.budget)?;
            return Ok((Box::new(post), report));
        }
        model::fit(&self.spec, &self.data, &self.init, &self.budget)
    }
}

/// The evolving GP's active set over the whole scan, and where each of its points was measured.
#[derive(Debug, Clone)]
struct EvolvingState {
    set: EvolvingActiveSet,
    /// `(line, pixel)` of every point in the set, by point id.
    origin: BTreeMap<u64, (u32, u32)>,
}

impl EvolvingState {
    /// Forgets the origins of evicted points.
    fn sync_origin(&mut self) {
        let ids: BTreeSet<u64> = self.set.ids().into_iter().collect();
        self.origin.retain(|id, _| ids.contains(id));
    }

    /// Lines the set's points come from, ascending.
    fn lines(&self) -> Vec<u32> {
        let v: BTreeSet<u32> = self.origin.values().map(|&(l, _)| l).collect();
        v.into_iter().collect()
    }
}

/// Coarse state for the views.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// No line yet.
    Waiting,
    /// Receiving lines.
    Active,
    /// Every line of the grid received.
    Complete,
}

/// One scan's learner.
#[derive(Debug)]
pub struct Session {
    spec: SessionSpec,
    checked: CheckedSpec,
    lines: BTreeMap<u32, ScanLine>,
    /// Index of the line received last (not necessarily the highest).
    newest: Option<u32>,
    /// When the newest line arrived and its budget: the fit deadline.
    newest_deadline: Option<Instant>,
    hyp: Option<Hyperparameters>,
    /// Lowest line of the active set the learned point set (FITC inducing inputs) was placed for.
    points_anchor: Option<u32>,
    /// Training points the current point set's size was chosen for.
    points_n: usize,
    posterior: Option<Arc<dyn Posterior>>,
    /// `Some` once a `SodEvolving` session has data.
    evolving: Option<EvolvingState>,
    model_version: u64,
    data_version: u64,
    last_fit: FitSummary,
    last_prediction: Option<LinePrediction>,
    /// Whether the last line's conditioning reused the previous factorisation (`None`: it
    /// failed).
    last_conditioning_reused: Option<bool>,
    created_at: SystemTime,
    updated_at: SystemTime,
}

fn finite_prediction(p: &model::Predictive) -> bool {
    p.noise_var.is_finite()
        && p.mean.iter().all(|v| v.is_finite())
        && p.var.iter().all(|v| v.is_finite())
}

impl Session {
    /// A fresh session.
    pub fn new(spec: SessionSpec) -> Result<Self, ServiceError> {
        let checked = spec
            .model_spec()
            .check()
            .map_err(|e| invalid(format!("config: {e}")))?;
        let now = SystemTime::now();
        Ok(Self {
            spec,
            checked,
            lines: BTreeMap::new(),
            newest: None,
            newest_deadline: None,
            hyp: None,
            points_anchor: None,
            points_n: 0,
            posterior: None,
            evolving: None,
            model_version: 0,
            data_version: 0,
            last_fit: FitSummary::default(),
            last_prediction: None,
            last_conditioning_reused: None,
            created_at: now,
            updated_at: now,
        })
    }

    /// The validated config.
    pub fn spec(&self) -> &SessionSpec {
        &self.spec
    }

    /// The lines received, by index.
    pub fn lines(&self) -> &BTreeMap<u32, ScanLine> {
        &self.lines
    }

    /// Index of the line received last.
    pub fn newest_line(&self) -> Option<u32> {
        self.newest
    }

    /// Increases with every model built.
    pub fn model_version(&self) -> u64 {
        self.model_version
    }

    /// Summary of the last fit.
    pub fn last_fit(&self) -> &FitSummary {
        &self.last_fit
    }

    /// The current hyperparameters.
    pub fn hyperparameters(&self) -> Option<&Hyperparameters> {
        self.hyp.as_ref()
    }

    /// The current posterior.
    pub fn posterior(&self) -> Option<Arc<dyn Posterior>> {
        self.posterior.clone()
    }

    /// The most recent prediction of any kind (for the image).
    pub fn last_prediction(&self) -> Option<&LinePrediction> {
        self.last_prediction.as_ref()
    }

    /// Whether the last accepted line was conditioned on by reusing the previous model's
    /// factorisation (`Some(false)`: afresh; `None`: conditioning failed).
    pub fn last_conditioning_reused(&self) -> Option<bool> {
        self.last_conditioning_reused
    }

    /// Creation time.
    pub fn created_at(&self) -> SystemTime {
        self.created_at
    }

    /// Time of the last change.
    pub fn updated_at(&self) -> SystemTime {
        self.updated_at
    }

    /// Waiting, active or complete.
    pub fn phase(&self) -> Phase {
        if self.lines.is_empty() {
            Phase::Waiting
        } else if self.lines.len() as u32 == self.spec.grid.lines {
            Phase::Complete
        } else {
            Phase::Active
        }
    }

    /// Checks a line against the grid. Errors name the field and, for a bad value, the pixel.
    pub fn validate_line(
        &self,
        line: &proto::ScanLine,
        defaults: &SessionDefaults,
    ) -> Result<ScanLine, ServiceError> {
        let g = &self.spec.grid;
        if line.line_index >= g.lines {
            return Err(invalid(format!(
                "line.line_index must be < config.grid.lines ({}), got {}",
                g.lines, line.line_index
            )));
        }
        let n = g.pixels_per_line as usize;
        if line.values.len() != n {
            return Err(invalid(format!(
                "line.values has {} entries, expected {n}",
                line.values.len()
            )));
        }
        if let Some(i) = line.values.iter().position(|v| !v.is_finite()) {
            return Err(invalid(format!(
                "line.values[{i}] is {}, values must be finite",
                line.values[i]
            )));
        }
        let valid = if line.valid.is_empty() {
            vec![true; n]
        } else if line.valid.len() == n {
            line.valid.clone()
        } else {
            return Err(invalid(format!(
                "line.valid has {} entries, expected 0 (all valid) or {n}",
                line.valid.len()
            )));
        };
        let budget = if line.budget_seconds == 0.0 {
            defaults.budget
        } else if line.budget_seconds > 0.0 && line.budget_seconds <= 86_400.0 {
            Duration::from_secs_f64(line.budget_seconds)
        } else {
            return Err(invalid(format!(
                "line.budget_seconds must be in [0, 86400], got {}",
                line.budget_seconds
            )));
        };
        Ok(ScanLine {
            index: line.line_index,
            values: line.values.clone(),
            valid,
            budget,
        })
    }

    /// The lines of the active set, ascending.
    pub fn active_lines(&self) -> Vec<u32> {
        let Some(newest) = self.newest else {
            return Vec::new();
        };
        let mut v: Vec<u32> = self
            .lines
            .range(..=newest)
            .rev()
            .take(self.spec.active_lines as usize)
            .map(|(&k, _)| k)
            .collect();
        v.reverse();
        v
    }

    /// The training data: the valid pixels of the active set. `None` if there is none.
    pub fn active_dataset(&self) -> Option<Dataset> {
        let g = &self.spec.grid;
        let mut xs = Vec::new();
        let mut ys = Vec::new();
        for k in self.active_lines() {
            let line = &self.lines[&k];
            for (i, (&v, &ok)) in line.values.iter().zip(&line.valid).enumerate() {
                if ok {
                    xs.push(g.position(i as u32, k));
                    ys.push(v);
                }
            }
        }
        if ys.is_empty() {
            return None;
        }
        let x = Mat::from_fn(xs.len(), 2, |i, j| if j == 0 { xs[i].0 } else { xs[i].1 });
        Dataset::new(x, ys).ok()
    }

    /// The hyperparameters to condition the active set on: the session's current ones (warm
    /// start), or a data-driven guess overridden by the user's `initial`. The learned point set
    /// follows the active set: when the method would now place a different number of points it is
    /// re-initialised; FITC inducing inputs (positions) slide in y with the active window, so the
    /// learned layout carries over from line to line.
    fn hyperparameters_for(&self, data: &Dataset) -> Result<(Hyperparameters, u32), GpError> {
        let anchor = self.active_lines().first().copied().unwrap_or(0);
        let fresh = || model::initial_hyperparameters(&self.checked, data);
        let Some(cur) = &self.hyp else {
            let mut h = fresh()?;
            if let Some(init) = &self.spec.initial {
                h.log_ell = init.length_scales.iter().map(|l| l.ln()).collect();
                h.log_sf = init.signal_std.ln();
                h.log_sn = init.noise_std.ln();
                h.mean = init.mean;
            }
            return Ok((h, anchor));
        };
        let mut h = cur.clone();
        if cur.points.is_some() {
            // The method's point count depends on n only: ask it (SSGPR's initialisation is a
            // best-of-several search, too dear for every line) only when n changed.
            let m_cur = cur.points.as_ref().map_or(0, |p| p.nrows());
            let replace = if self.points_n == data.len() {
                None
            } else {
                let init = fresh()?;
                let m_new = init.points.as_ref().map_or(0, |p| p.nrows());
                (m_new != m_cur).then_some(init.points)
            };
            if let Some(points) = replace {
                h.points = points;
            } else if self.spec.method == Method::Fitc {
                let shift = (f64::from(anchor) - f64::from(self.points_anchor.unwrap_or(anchor)))
                    * self.spec.grid.pitch_y;
                if shift != 0.0
                    && let Some(p) = &mut h.points
                {
                    for i in 0..p.nrows() {
                        p[(i, 1)] += shift;
                    }
                }
            }
        }
        Ok((h, anchor))
    }

    fn predict_line(&self, post: &dyn Posterior, target: u32) -> Result<model::Predictive, String> {
        let xs = self.spec.grid.line_inputs(target);
        let p = post.predict(xs.as_ref()).map_err(|e| e.to_string())?;
        if p.mean.len() != self.spec.grid.pixels_per_line as usize
            || p.var.len() != p.mean.len()
            || !finite_prediction(&p)
        {
            return Err("the model predicted non-finite values".into());
        }
        Ok(p)
    }

    /// Takes a validated line (already committed to the store): the active set moves, the current
    /// hyperparameters are conditioned on it and the next line is predicted. If the GP fails the
    /// previous model stays in use (and predicts), and `fit.failure` says why.
    ///
    /// Evolving GP: instead of taking the last lines, the line's valid pixels are offered in
    /// pixel order to the scan-long active set (see [`Self::evolve`]), and the provisional
    /// prediction is the exact GP on that set.
    pub fn accept_line(&mut self, line: ScanLine, arrived: Instant) -> LineOutcome {
        let index = line.index;
        self.newest_deadline = Some(arrived + line.budget);
        let rescan = self.lines.insert(index, line).is_some();
        self.newest = Some(index);
        self.data_version += 1;
        self.updated_at = SystemTime::now();

        let target = index + 1;
        self.last_conditioning_reused = None;
        let built = if self.spec.method == Method::SodEvolving {
            self.evolve(index, rescan)
                .map(|(post, h, anchor, n)| (post, false, h, anchor, n))
        } else {
            match self.active_dataset() {
                None => Err("the active set has no valid pixel".to_string()),
                Some(data) => self
                    .hyperparameters_for(&data)
                    .and_then(|(h, anchor)| {
                        // The window slid by a line at unchanged hyperparameters: FITC reuses
                        // the previous factorisation (O(n m) instead of O(n m^2)).
                        let (post, reused) = model::condition_reusing(
                            self.posterior.as_deref(),
                            &self.checked,
                            &data,
                            &h,
                        )?;
                        Ok((post, reused, h, anchor, data.len()))
                    })
                    .map_err(|e| e.to_string()),
            }
        };
        let failure = match built {
            Ok((post, reused, h, anchor, n)) => {
                self.last_conditioning_reused = Some(reused);
                if self.last_fit.hyperparameters.is_empty() {
                    self.last_fit = FitSummary {
                        hyperparameters: h.named(),
                        nlml: post.nlml(),
                        ..FitSummary::default()
                    };
                } else {
                    self.last_fit.failure.clear();
                }
                self.hyp = Some(h);
                self.points_anchor = Some(anchor);
                self.points_n = n;
                self.posterior = Some(Arc::from(post));
                self.model_version += 1;
                None
            }
            Err(e) => Some(e),
        };
        if let Some(e) = &failure {
            self.last_fit.failure = format!("conditioning on line {index} failed: {e}");
        }
        if target >= self.spec.grid.lines {
            return LineOutcome::EndOfGrid {
                lines_received: self.lines.len() as u32,
                model_version: self.model_version,
            };
        }
        let Some(post) = self.posterior.clone() else {
            let why = self.last_fit.failure.clone();
            return if self.active_dataset().is_none() {
                LineOutcome::NoData(why)
            } else {
                LineOutcome::NoModel(why)
            };
        };
        match self.predict_line(post.as_ref(), target) {
            Ok(p) => {
                let pred = self.make_prediction(PredictionKind::Provisional, index, p, &*post);
                self.last_prediction = Some(pred.clone());
                LineOutcome::Predicted(pred)
            }
            Err(e) => {
                self.last_fit.failure = format!("predicting line {target} failed: {e}");
                LineOutcome::NoModel(self.last_fit.failure.clone())
            }
        }
    }

    /// Evolving GP: offers the valid pixels of line `index` (just stored) to the scan-long active
    /// set, judged under the current hyperparameters (a fit's result takes over here, at the next
    /// line). Capacity n_I is `sod.active_size`, or `active_lines x pixels_per_line` (the paper's
    /// two lines). While the set has no GP yet (the first line with valid pixels, or after a
    /// rescan emptied it) every point is admitted unjudged: there is no model to judge by. A
    /// rescanned line first takes its old points out of the set (they describe the surface as it
    /// was before), then its new pixels are offered like any new line's and count as the newest.
    /// On a GP failure midway the points handled so far stay admitted and the error is returned.
    /// Returns the set's posterior with the hyperparameters it used.
    #[allow(clippy::type_complexity)]
    fn evolve(
        &mut self,
        index: u32,
        rescan: bool,
    ) -> Result<(Box<dyn Posterior>, Hyperparameters, u32, usize), String> {
        let anchor = self.active_lines().first().copied().unwrap_or(0);
        let g = self.spec.grid;
        let line = &self.lines[&index];
        let pixels: Vec<u32> = (0..g.pixels_per_line)
            .filter(|&i| line.valid[i as usize])
            .collect();
        let ys: Vec<f64> = pixels.iter().map(|&i| line.values[i as usize]).collect();
        let x = Mat::from_fn(pixels.len(), 2, |r, c| {
            let (px, py) = g.position(pixels[r], index);
            if c == 0 { px } else { py }
        });
        let h = match &self.hyp {
            Some(h) => h.clone(),
            None => match self.active_dataset() {
                Some(d) => self.hyperparameters_for(&d).map_err(|e| e.to_string())?.0,
                None => return Err("the active set has no valid pixel".into()),
            },
        };
        if self.evolving.is_none() {
            if pixels.is_empty() {
                return Err("the active set has no valid pixel".into());
            }
            let capacity = match self.spec.sod.active_size {
                0 => self.spec.active_lines as usize * g.pixels_per_line as usize,
                n => n,
            };
            let set = EvolvingActiveSet::new(
                capacity,
                2,
                &self.spec.sod,
                h.clone(),
                self.checked.priors.clone(),
            )
            .map_err(|e| e.to_string())?;
            self.evolving = Some(EvolvingState {
                set,
                origin: BTreeMap::new(),
            });
        }
        let Some(ev) = self.evolving.as_mut() else {
            return Err("no evolving active set".into());
        };
        if ev.set.hyperparameters() != &h {
            ev.set
                .set_hyperparameters(h.clone())
                .map_err(|e| e.to_string())?;
        }
        let mut result = Ok(());
        if rescan {
            let origin = &ev.origin;
            result = ev
                .set
                .retain(|id| origin.get(&id).is_none_or(|&(l, _)| l != index))
                .map(|_| ());
            ev.sync_origin();
        }
        // Point k of this line gets id first + k, admitted or not.
        let first = ev.set.next_id();
        if result.is_ok() && !pixels.is_empty() {
            result = if ev.set.posterior().is_none() {
                ev.set.admit_all(x.as_ref(), &ys)
            } else {
                (0..pixels.len())
                    .try_for_each(|k| ev.set.offer(&[x[(k, 0)], x[(k, 1)]], ys[k]).map(|_| ()))
            };
        }
        let handled = (ev.set.next_id() - first) as usize;
        for (id, &pixel) in (first..).zip(&pixels[..handled]) {
            ev.origin.insert(id, (index, pixel));
        }
        ev.sync_origin();
        result.map_err(|e| e.to_string())?;
        let post = ev
            .set
            .posterior()
            .ok_or("the evolving active set is empty")?
            .clone();
        let n = ev.set.len();
        Ok((Box::new(post), h, anchor, n))
    }

    /// Lines the current training points come from, ascending: the evolving GP's set (which can
    /// reach far below the newest line), or the active lines.
    pub fn model_lines(&self) -> Vec<u32> {
        match &self.evolving {
            Some(ev) => ev.lines(),
            None => self.active_lines(),
        }
    }

    /// Training points of the current model: the evolving GP's set size, or what the posterior
    /// uses; 0 before a model.
    pub fn model_points(&self) -> usize {
        match &self.evolving {
            Some(ev) => ev.set.len(),
            None => self.posterior.as_ref().map_or(0, |p| p.points_used()),
        }
    }

    /// The training data of the next fit: the evolving GP's set (oldest first) or the valid
    /// pixels of the active lines.
    pub fn training_dataset(&self) -> Option<Dataset> {
        match &self.evolving {
            Some(ev) if !ev.set.is_empty() => ev.set.active().ok(),
            Some(_) => None,
            None => self.active_dataset(),
        }
    }

    fn make_prediction(
        &self,
        kind: PredictionKind,
        source: u32,
        p: model::Predictive,
        post: &dyn Posterior,
    ) -> LinePrediction {
        LinePrediction {
            target_line: source + 1,
            source_line: source,
            kind,
            mean: p.mean,
            variance: p.var,
            noise_variance: p.noise_var,
            model_version: self.model_version,
            points_used: post.points_used() as u32,
            fit: self.last_fit.clone(),
        }
    }

    /// A fit of the current active set, warm-started from the current hyperparameters. `None` if
    /// the session does not optimise or has no model yet.
    pub fn fit_job(&self) -> Option<FitJob> {
        if !self.spec.optimize {
            return None;
        }
        let init = self.hyp.clone()?;
        let data = self.training_dataset()?;
        Some(FitJob {
            spec: self.checked.clone(),
            data,
            init,
            budget: FitBudget {
                max_evals: self.spec.max_evaluations as usize,
                deadline: self.newest_deadline,
            },
            data_version: self.data_version,
            points_anchor: self.points_anchor,
            points_n: self.points_n,
            preselected: self.evolving.is_some(),
        })
    }

    /// Whether lines arrived since `job` was made.
    pub fn is_stale(&self, job: &FitJob) -> bool {
        job.data_version != self.data_version
    }

    /// Applies a finished fit. On success the fitted hyperparameters become the warm start; if
    /// the data did not move on meanwhile they also become the model and the refined prediction
    /// of the next line is returned. On failure the previous model stays and `last_fit.failure`
    /// says why.
    pub fn apply_fit(
        &mut self,
        job: &FitJob,
        result: Result<(Box<dyn Posterior>, FitReport), GpError>,
    ) -> Option<LinePrediction> {
        self.updated_at = SystemTime::now();
        let (post, report) = match result {
            Ok(ok) => ok,
            Err(e) => {
                self.last_fit.failure = format!("fit failed: {e}");
                return None;
            }
        };
        let stale = self.is_stale(job);
        let mut summary = FitSummary::from_report(&report);
        let newest = self.newest?;
        let target = newest + 1;
        if stale {
            // Newer lines are waiting for the coalesced fit: keep only the warm start. Its point
            // set was placed for the job's active set, so the next conditioning slides it from
            // the job's anchor.
            self.hyp = Some(report.hyperparameters);
            self.points_anchor = job.points_anchor;
            self.points_n = job.points_n;
            self.last_fit = summary;
            return None;
        }
        if target >= self.spec.grid.lines {
            self.hyp = Some(report.hyperparameters);
            self.posterior = Some(Arc::from(post));
            self.model_version += 1;
            self.last_fit = summary;
            return None;
        }
        match self.predict_line(post.as_ref(), target) {
            Ok(p) => {
                self.hyp = Some(report.hyperparameters);
                self.posterior = Some(Arc::from(post));
                self.model_version += 1;
                self.last_fit = summary;
                let post = self.posterior.clone()?;
                let pred = self.make_prediction(PredictionKind::Refined, newest, p, &*post);
                self.last_prediction = Some(pred.clone());
                Some(pred)
            }
            Err(e) => {
                summary.failure = format!("fitted model failed to predict line {target}: {e}");
                self.last_fit.failure = summary.failure;
                None
            }
        }
    }

    /// Predicts at arbitrary points from the current model.
    pub fn predict_points(&self, points: &[(f64, f64)]) -> Result<model::Predictive, ServiceError> {
        let post = self.posterior.clone().ok_or_else(|| {
            ServiceError::FailedPrecondition(
                "the session has no model yet: send a line first".into(),
            )
        })?;
        predict_with(post.as_ref(), points)
    }

    /// Restores a session from the store: its lines (in commit order) and latest
    /// hyperparameters. The posterior is rebuilt by [`Self::resume`].
    ///
    /// The evolving GP's active set is not stored: it is rebuilt deterministically by replaying
    /// the lines in commit order through [`Self::evolve`] (rescans included) under the stored
    /// hyperparameters, so the same store always gives the same set. It equals the set before
    /// the restart when the hyperparameters did not change during the scan (`optimize` false);
    /// after refits it can differ, since the original set judged early lines under earlier
    /// hyperparameters, which the store does not keep. Cost: one offer per stored valid pixel,
    /// O(n_I^2) per admission.
    pub fn restore(
        spec: SessionSpec,
        lines: Vec<ScanLine>,
        hyp: Option<Hyperparameters>,
    ) -> Result<Self, ServiceError> {
        let mut s = Self::new(spec)?;
        if let Some(h) = &hyp {
            s.last_fit.hyperparameters = h.named();
        }
        s.hyp = hyp;
        for l in lines {
            let index = l.index;
            let rescan = s.lines.insert(index, l).is_some();
            s.newest = Some(index);
            s.data_version += 1;
            if s.spec.method == Method::SodEvolving {
                match s.evolve(index, rescan) {
                    // As in accept_line: the first model's guess becomes the hyperparameters.
                    Ok((_, h, _, _)) => {
                        s.hyp.get_or_insert(h);
                    }
                    Err(e) => {
                        s.last_fit.failure = format!("replaying line {index} failed: {e}");
                    }
                }
            }
        }
        s.points_anchor = s.active_lines().first().copied();
        Ok(s)
    }

    /// The active-set line the learned point set was placed for (saved with the model, so a
    /// restored FITC session slides its inducing inputs exactly as an uninterrupted one).
    pub fn points_anchor(&self) -> Option<u32> {
        self.points_anchor
    }

    /// After [`Self::restore`]: takes the stored model version and point anchor and conditions
    /// the active set at the stored hyperparameters (or the initial ones if none were saved) at
    /// once, so a restarted server predicts before the next line arrives. The new model's version
    /// is above `version`, which bounds every version the session had before the restart.
    pub fn resume(&mut self, version: u64, points_anchor: Option<u32>) -> Result<(), String> {
        self.model_version = self.model_version.max(version);
        if self.hyp.is_some() && points_anchor.is_some() {
            self.points_anchor = points_anchor;
        }
        let (post, h, anchor, n) = if let Some(ev) = &self.evolving {
            // Already replayed by restore: the set's GP is the model.
            let Some(p) = ev.set.posterior() else {
                return if self.last_fit.failure.is_empty() {
                    Ok(())
                } else {
                    Err(self.last_fit.failure.clone())
                };
            };
            let post: Box<dyn Posterior> = Box::new(p.clone());
            let anchor = self.active_lines().first().copied().unwrap_or(0);
            (post, ev.set.hyperparameters().clone(), anchor, ev.set.len())
        } else {
            let Some(data) = self.active_dataset() else {
                return Ok(());
            };
            let (h, anchor) = self.hyperparameters_for(&data).map_err(|e| e.to_string())?;
            let post = model::condition(&self.checked, &data, &h).map_err(|e| e.to_string())?;
            (post, h, anchor, data.len())
        };
        if self.last_fit.hyperparameters.is_empty() {
            self.last_fit = FitSummary {
                hyperparameters: h.named(),
                nlml: post.nlml(),
                ..FitSummary::default()
            };
        }
        self.hyp = Some(h);
        self.points_anchor = Some(anchor);
        self.points_n = n;
        self.posterior = Some(Arc::from(post));
        self.model_version += 1;
        Ok(())
    }

    /// The session as the proto `SessionInfo` (no token).
    pub fn info(&self, id: &str, fitting: bool) -> proto::SessionInfo {
        let secs = |t: SystemTime| {
            t.duration_since(SystemTime::UNIX_EPOCH)
                .map_or(0.0, |d| d.as_secs_f64())
        };
        let lines = self.model_lines();
        proto::SessionInfo {
            session_id: id.to_string(),
            config: Some(self.spec.to_proto()),
            state: self.state(fitting) as i32,
            lines_received: self.lines.len() as u32,
            last_line_index: self.newest.map_or(-1, |v| v as i32),
            model_version: self.model_version,
            last_fit: Some(self.last_fit.to_proto()),
            inducing_inputs: self
                .hyp
                .as_ref()
                .and_then(|h| h.points.as_ref())
                .map(|p| {
                    (0..p.nrows())
                        .map(|i| proto::Point {
                            x: p[(i, 0)],
                            y: if p.ncols() > 1 { p[(i, 1)] } else { 0.0 },
                        })
                        .collect()
                })
                .unwrap_or_default(),
            created_at: secs(self.created_at),
            updated_at: secs(self.updated_at),
            active_points: self.model_points() as u32,
            active_first_line: lines.first().map_or(-1, |&l| l as i32),
            active_last_line: lines.last().map_or(-1, |&l| l as i32),
        }
    }

    /// The proto state.
    pub fn state(&self, fitting: bool) -> proto::SessionState {
        match self.phase() {
            Phase::Waiting => proto::SessionState::Waiting,
            _ if fitting => proto::SessionState::Fitting,
            Phase::Active => proto::SessionState::Active,
            Phase::Complete => proto::SessionState::Complete,
        }
    }
}

/// Predicts at `points` with `post`, refusing non-finite output.
pub fn predict_with(
    post: &dyn Posterior,
    points: &[(f64, f64)],
) -> Result<model::Predictive, ServiceError> {
    if points.is_empty() {
        return Ok(model::Predictive {
            mean: Vec::new(),
            var: Vec::new(),
            noise_var: (2.0 * post.hyperparameters().log_sn).exp(),
        });
    }
    let xs = Mat::from_fn(points.len(), 2, |i, j| {
        if j == 0 { points[i].0 } else { points[i].1 }
    });
    let p = post
        .predict(xs.as_ref())
        .map_err(|e| ServiceError::Internal(format!("prediction failed: {e}")))?;
    if !finite_prediction(&p) {
        return Err(ServiceError::Internal(
            "the model predicted non-finite values".into(),
        ));
    }
    Ok(p)
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn config(ppl: u32, lines: u32) -> proto::SessionConfig {
        proto::SessionConfig {
            grid: Some(proto::GridGeometry {
                pixels_per_line: ppl,
                lines,
                pitch_x: 1.0,
                pitch_y: 2.0,
                origin_x: 10.0,
                origin_y: -5.0,
            }),
            ..Default::default()
        }
    }

    fn spec(cfg: &proto::SessionConfig) -> Result<SessionSpec, ServiceError> {
        SessionSpec::from_proto(Some(cfg), &SessionDefaults::default())
    }

    fn err_msg(r: Result<SessionSpec, ServiceError>) -> String {
        match r {
            Err(ServiceError::InvalidArgument(m)) => m,
            other => panic!("expected INVALID_ARGUMENT, got {other:?}"),
        }
    }

    #[test]
    fn defaults_follow_the_method() {
        let s = spec(&config(8, 6)).unwrap();
        assert_eq!(s.method, Method::Fitc);
        assert_eq!(s.kernel, KernelForm::Isotropic);
        assert_eq!(s.active_lines, 5);
        assert!((s.inducing_ratio - 1.0 / 3.0).abs() < 1e-15);
        assert!(s.optimize);
        assert_eq!(
            s.max_evaluations,
            SessionDefaults::default().max_evaluations
        );

        let mut c = config(8, 6);
        c.method = proto::Method::Exact as i32;
        let s = spec(&c).unwrap();
        assert_eq!(s.kernel, KernelForm::Ard);
        assert_eq!(s.active_lines, 2);

        let mut c = config(8, 3);
        c.method = proto::Method::Ssgpr as i32;
        c.optimize = Some(false);
        c.max_evaluations = 7;
        let s = spec(&c).unwrap();
        assert_eq!(s.kernel, KernelForm::Isotropic);
        // The default of 5 is capped by a 3-line grid.
        assert_eq!(s.active_lines, 3);
        assert!(!s.optimize);
        assert_eq!(s.max_evaluations, 7);
    }

    #[test]
    fn filled_config_round_trips() {
        let mut c = config(8, 6);
        c.priors = vec![proto::Prior {
            parameter: "log_sn".into(),
            kind: Some(proto::prior::Kind::Gaussian(proto::GaussianPrior {
                mean: -3.0,
                std: 1.0,
            })),
        }];
        c.label = "V- of molecule A".into();
        let s = spec(&c).unwrap();
        let back = s.to_proto();
        assert_eq!(back.method, proto::Method::Fitc as i32);
        assert_eq!(back.active_lines, 5);
        assert_eq!(back.optimize, Some(true));
        let again = spec(&back).unwrap();
        assert_eq!(again.to_proto(), back);
    }

    #[test]
    fn bad_configs_name_the_field() {
        assert_eq!(
            err_msg(SessionSpec::from_proto(None, &SessionDefaults::default())),
            "config is required"
        );
        let mut c = config(8, 6);
        c.grid.as_mut().unwrap().pitch_x = -1.0;
        assert_eq!(
            err_msg(spec(&c)),
            "config.grid.pitch_x must be > 0 and finite, got -1"
        );
        let mut c = config(8, 6);
        c.grid.as_mut().unwrap().pitch_y = f64::NAN;
        assert!(err_msg(spec(&c)).starts_with("config.grid.pitch_y"));
        let mut c = config(1, 6);
        c.grid.as_mut().unwrap().pixels_per_line = 1;
        assert!(err_msg(spec(&c)).starts_with("config.grid.pixels_per_line"));
        let mut c = config(8, 6);
        c.grid = None;
        assert_eq!(err_msg(spec(&c)), "config.grid is required");
        let mut c = config(8, 6);
        c.method = 42;
        assert!(err_msg(spec(&c)).starts_with("config.method 42"));
        let mut c = config(8, 6);
        c.inducing_ratio = 1.5;
        assert!(err_msg(spec(&c)).starts_with("config.inducing_ratio"));
        let mut c = config(8, 6);
        c.active_lines = 7;
        assert!(err_msg(spec(&c)).starts_with("config.active_lines"));
        let mut c = config(8, 6);
        c.initial = Some(proto::Hyperparameters {
            length_scales: vec![1.0, 2.0],
            signal_std: 1.0,
            noise_std: 0.1,
            mean: 0.0,
        });
        assert!(err_msg(spec(&c)).starts_with("config.initial.length_scales has 2 entries"));
        let mut c = config(8, 6);
        c.initial = Some(proto::Hyperparameters {
            length_scales: vec![1.0],
            signal_std: 0.0,
            noise_std: 0.1,
            mean: 0.0,
        });
        assert!(err_msg(spec(&c)).starts_with("config.initial.signal_std"));
        let mut c = config(8, 6);
        c.priors = vec![proto::Prior {
            parameter: "log_ell_x".into(),
            kind: Some(proto::prior::Kind::Clamped(1.0)),
        }];
        assert!(err_msg(spec(&c)).starts_with("config.priors[0].parameter"));
        let mut c = config(8, 6);
        c.priors = vec![proto::Prior {
            parameter: "log_sf".into(),
            kind: Some(proto::prior::Kind::Gaussian(proto::GaussianPrior {
                mean: 0.0,
                std: -1.0,
            })),
        }];
        assert!(err_msg(spec(&c)).starts_with("config.priors[0].gaussian.std"));
        let mut c = config(8, 6);
        c.method = proto::Method::Exact as i32;
        c.inducing_inputs = vec![proto::Point { x: 0.0, y: 0.0 }];
        assert!(err_msg(spec(&c)).starts_with("config.inducing_inputs"));
        let mut c = config(8, 6);
        c.label = "x".repeat(MAX_LABEL_BYTES + 1);
        assert!(err_msg(spec(&c)).starts_with("config.label"));
    }

    fn session(ppl: u32, lines: u32) -> Session {
        Session::new(spec(&config(ppl, lines)).unwrap()).unwrap()
    }

    fn line(index: u32, values: Vec<f64>) -> proto::ScanLine {
        proto::ScanLine {
            line_index: index,
            values,
            valid: Vec::new(),
            budget_seconds: 0.0,
        }
    }

    fn line_err(s: &Session, l: proto::ScanLine) -> String {
        match s.validate_line(&l, &SessionDefaults::default()) {
            Err(ServiceError::InvalidArgument(m)) => m,
            other => panic!("expected INVALID_ARGUMENT, got {other:?}"),
        }
    }

    #[test]
    fn bad_lines_name_the_field() {
        let s = session(4, 3);
        assert_eq!(
            line_err(&s, line(0, vec![0.0; 3])),
            "line.values has 3 entries, expected 4"
        );
        assert_eq!(
            line_err(&s, line(0, vec![0.0, 1.0, f64::NAN, 0.0])),
            "line.values[2] is NaN, values must be finite"
        );
        assert!(
            line_err(&s, line(0, vec![0.0, f64::INFINITY, 0.0, 0.0])).starts_with("line.values[1]")
        );
        assert!(line_err(&s, line(3, vec![0.0; 4])).starts_with("line.line_index must be < "));
        let mut l = line(0, vec![0.0; 4]);
        l.valid = vec![true; 2];
        assert_eq!(
            line_err(&s, l),
            "line.valid has 2 entries, expected 0 (all valid) or 4"
        );
        let mut l = line(0, vec![0.0; 4]);
        l.budget_seconds = -1.0;
        assert!(line_err(&s, l).starts_with("line.budget_seconds"));
        let ok = s
            .validate_line(&line(2, vec![1.0; 4]), &SessionDefaults::default())
            .unwrap();
        assert_eq!(ok.valid, vec![true; 4]);
        assert_eq!(ok.budget, SessionDefaults::default().budget);
    }

    fn accept(s: &mut Session, index: u32, values: Vec<f64>, valid: Vec<bool>) -> LineOutcome {
        let mut l = line(index, values);
        l.valid = valid;
        let l = s.validate_line(&l, &SessionDefaults::default()).unwrap();
        s.accept_line(l, Instant::now())
    }

    #[test]
    fn active_set_is_the_last_lines_by_index_without_invalid_pixels() {
        let mut s = session(4, 10);
        for k in [0, 1, 2, 3, 4, 5, 6] {
            accept(&mut s, k, vec![k as f64; 4], Vec::new());
        }
        assert_eq!(s.active_lines(), vec![2, 3, 4, 5, 6]);
        // A rescan of line 3 replaces it and makes it the newest: the active set ends there.
        accept(&mut s, 3, vec![30.0; 4], vec![true, false, true, false]);
        assert_eq!(s.lines().len(), 7);
        assert_eq!(s.active_lines(), vec![0, 1, 2, 3]);
        let d = s.active_dataset().unwrap();
        assert_eq!(d.len(), 3 * 4 + 2);
        // Positions follow the grid: pixel 2 of line 3 at (10 + 2*1, -5 + 3*2).
        let row = (0..d.len())
            .find(|&r| d.y[r] == 30.0 && d.x[(r, 0)] == 12.0)
            .unwrap();
        assert_eq!(d.x[(row, 1)], 1.0);
        assert!(!(0..d.len()).any(|r| d.y[r] == 30.0 && d.x[(r, 0)] == 11.0));
    }

    #[test]
    fn last_line_of_the_grid_predicts_nothing() {
        let mut s = session(4, 3);
        let out = accept(&mut s, 2, vec![1.0; 4], Vec::new());
        assert_eq!(
            out,
            LineOutcome::EndOfGrid {
                lines_received: 1,
                model_version: 1
            }
        );
        assert_eq!(s.phase(), Phase::Active);
    }

    #[test]
    fn all_invalid_line_gives_no_model_and_keeps_the_session() {
        let mut s = session(4, 3);
        match accept(&mut s, 0, vec![1.0; 4], vec![false; 4]) {
            LineOutcome::NoData(why) => assert!(why.contains("no valid pixel"), "{why}"),
            other => panic!("{other:?}"),
        }
        assert_eq!(s.model_version(), 0);
        assert!(s.fit_job().is_none());
        assert!(matches!(
            s.predict_points(&[(0.0, 0.0)]),
            Err(ServiceError::FailedPrecondition(_))
        ));
    }

    fn wave(k: u32, n: u32) -> Vec<f64> {
        (0..n)
            .map(|i| (0.5 * f64::from(i)).sin() + 0.2 * f64::from(k))
            .collect()
    }

    #[test]
    fn a_fit_refines_the_next_line_with_a_higher_version() {
        let mut c = config(8, 6);
        c.max_evaluations = 15;
        let mut s = Session::new(spec(&c).unwrap()).unwrap();
        let LineOutcome::Predicted(p0) = accept(&mut s, 0, wave(0, 8), Vec::new()) else {
            panic!()
        };
        assert_eq!(
            (p0.source_line, p0.target_line, p0.model_version),
            (0, 1, 1)
        );
        let LineOutcome::Predicted(p1) = accept(&mut s, 1, wave(1, 8), Vec::new()) else {
            panic!()
        };
        assert_eq!(p1.model_version, 2);
        let job = s.fit_job().unwrap();
        assert_eq!(job.data.len(), 16);
        let r = job.run();
        let refined = s.apply_fit(&job, r).expect("a refined prediction");
        assert_eq!(refined.kind, PredictionKind::Refined);
        assert_eq!((refined.source_line, refined.target_line), (1, 2));
        assert_eq!(refined.model_version, 3);
        assert!(refined.fit.evaluations > 0);
        assert_ne!(refined.fit.hyperparameters, p1.fit.hyperparameters);
        assert!(s.last_fit().failure.is_empty());
    }

    /// The provisional path reuses the previous factorisation once the window is full, and its
    /// predictions are those of conditioning the active set afresh; a lost pixel, a fit that
    /// moved the hyperparameters or a rescan falls back to conditioning afresh.
    #[test]
    fn a_full_sliding_window_reuses_the_factorisation_and_predicts_the_same() {
        let (ppl, lines) = (12, 30);
        let mut s = session(ppl, lines);
        let fresh_prediction = |s: &Session, target: u32| {
            let data = s.active_dataset().unwrap();
            let post = model::condition(&s.checked, &data, s.hyperparameters().unwrap()).unwrap();
            post.predict(s.spec.grid.line_inputs(target).as_ref())
                .unwrap()
        };
        let mut reused = Vec::new();
        for k in 0..9 {
            let LineOutcome::Predicted(p) = accept(&mut s, k, wave(k, ppl), Vec::new()) else {
                panic!("line {k}")
            };
            reused.push(s.last_conditioning_reused().unwrap());
            let want = fresh_prediction(&s, k + 1);
            for (i, (a, b)) in p.mean.iter().zip(&want.mean).enumerate() {
                assert!((a - b).abs() < 1e-9, "line {k} pixel {i}: mean {a} vs {b}");
            }
            for (a, b) in p.variance.iter().zip(&want.var) {
                assert!((a - b).abs() < 1e-9, "line {k}: var {a} vs {b}");
            }
        }
        // Lines 0-4 fill the 5-line window (n changes, the inducing inputs are re-placed).
        assert_eq!(
            reused,
            [false, false, false, false, false, true, true, true, true]
        );
        // A lost pixel changes the geometry.
        let mut valid = vec![true; ppl as usize];
        valid[3] = false;
        accept(&mut s, 9, wave(9, ppl), valid);
        assert_eq!(s.last_conditioning_reused(), Some(false));
        accept(&mut s, 10, wave(10, ppl), Vec::new());
        assert_eq!(
            s.last_conditioning_reused(),
            Some(false),
            "line 9 is still active"
        );
        // A fit that moves the hyperparameters.
        for k in 11..16 {
            accept(&mut s, k, wave(k, ppl), Vec::new());
        }
        assert_eq!(s.last_conditioning_reused(), Some(true));
        let job = s.fit_job().unwrap();
        let r = job.run();
        s.apply_fit(&job, r).expect("refined");
        accept(&mut s, 16, wave(16, ppl), Vec::new());
        assert_eq!(
            s.last_conditioning_reused(),
            Some(true),
            "the fitted model's factorisation moves with the window"
        );
        let mut h = s.hyperparameters().unwrap().clone();
        h.log_ell[0] += 0.1;
        s.hyp = Some(h);
        accept(&mut s, 17, wave(17, ppl), Vec::new());
        assert_eq!(s.last_conditioning_reused(), Some(false));
        // A rescan of an older line.
        accept(&mut s, 17, wave(17, ppl), Vec::new());
        assert_eq!(
            s.last_conditioning_reused(),
            Some(true),
            "same window, same geometry"
        );
        accept(&mut s, 12, wave(12, ppl), Vec::new());
        assert_eq!(s.last_conditioning_reused(), Some(false));
    }

    #[test]
    fn a_stale_fit_only_moves_the_warm_start() {
        let mut s = session(8, 6);
        accept(&mut s, 0, wave(0, 8), Vec::new());
        accept(&mut s, 1, wave(1, 8), Vec::new());
        let job = s.fit_job().unwrap();
        accept(&mut s, 2, wave(2, 8), Vec::new());
        assert!(s.is_stale(&job));
        let v = s.model_version();
        let r = job.run().unwrap();
        let fitted = r.1.hyperparameters.log_ell.clone();
        assert!(s.apply_fit(&job, Ok(r)).is_none());
        assert_eq!(s.model_version(), v);
        assert_eq!(s.hyperparameters().unwrap().log_ell, fitted);
        // The next fit starts from there on the newest data.
        let next = s.fit_job().unwrap();
        assert_eq!(next.init.log_ell, fitted);
        assert_eq!(next.data.len(), 24);
    }

    #[test]
    fn fitc_inducing_inputs_slide_with_the_active_window() {
        let mut c = config(9, 8);
        c.active_lines = 2;
        let mut s = Session::new(spec(&c).unwrap()).unwrap();
        accept(&mut s, 0, wave(0, 9), Vec::new());
        accept(&mut s, 1, wave(1, 9), Vec::new());
        let z1 = s.hyperparameters().unwrap().points.clone().unwrap();
        accept(&mut s, 2, wave(2, 9), Vec::new());
        let z2 = s.hyperparameters().unwrap().points.clone().unwrap();
        assert_eq!(z1.nrows(), z2.nrows());
        for i in 0..z1.nrows() {
            assert_eq!(z2[(i, 0)], z1[(i, 0)]);
            // One line further, pitch_y = 2 nm.
            assert!((z2[(i, 1)] - z1[(i, 1)] - 2.0).abs() < 1e-12);
        }
    }

    #[test]
    fn a_failed_fit_keeps_the_model() {
        let mut s = session(8, 6);
        accept(&mut s, 0, wave(0, 8), Vec::new());
        let job = s.fit_job().unwrap();
        let v = s.model_version();
        let h = s.hyperparameters().cloned();
        let out = s.apply_fit(&job, Err(GpError::FitFailed("no step".into())));
        assert!(out.is_none());
        assert_eq!(s.model_version(), v);
        assert_eq!(s.hyperparameters().cloned(), h);
        assert!(s.last_fit().failure.contains("no step"));
        assert!(s.posterior().is_some());
        assert_eq!(s.last_fit().to_proto().failure, s.last_fit().failure);
    }

    /// An evolving-GP session on a `ppl x lines` grid (pitch 1 nm x 2 nm) with fixed starting
    /// hyperparameters, so which points carry information is known.
    fn evolving(ppl: u32, lines: u32, threshold: f64, optimize: bool) -> Session {
        let mut c = config(ppl, lines);
        c.method = proto::Method::SodEvolving as i32;
        c.optimize = Some(optimize);
        c.max_evaluations = 10;
        c.initial = Some(proto::Hyperparameters {
            length_scales: vec![2.0, 200.0],
            signal_std: 1.0,
            noise_std: 1e-3,
            mean: 0.0,
        });
        c.sod = Some(proto::SodOptions {
            error_threshold: threshold,
            std_threshold: threshold,
            ..Default::default()
        });
        Session::new(spec(&c).unwrap()).unwrap()
    }

    /// A surface constant in y over lines `< 10`, another one from line 10 on.
    fn shifted(k: u32, n: u32) -> Vec<f64> {
        (0..n)
            .map(|i| {
                let x = f64::from(i);
                if k < 10 {
                    (0.5 * x).sin()
                } else {
                    (0.5 * x).cos() + 1.0
                }
            })
            .collect()
    }

    fn predicted(out: LineOutcome) -> LinePrediction {
        match out {
            LineOutcome::Predicted(p) => p,
            other => panic!("expected a prediction, got {other:?}"),
        }
    }

    /// Points of the evolving set from line `k`.
    fn points_from(s: &Session, k: u32) -> usize {
        let ev = s.evolving.as_ref().unwrap();
        ev.origin.values().filter(|o| o.0 == k).count()
    }

    #[test]
    fn evolving_set_keeps_old_informative_lines_and_skips_redundant_ones() {
        let mut s = evolving(8, 20, 0.02, false);
        for k in 0..10 {
            let p = predicted(accept(&mut s, k, shifted(k, 8), Vec::new()));
            // The provisional prediction is the GP on the evolving set.
            assert_eq!(p.points_used as usize, s.model_points());
            assert_eq!(s.training_dataset().unwrap().len(), s.model_points());
        }
        // 80 points offered, capacity 16 (two lines): the repeats of the surface stayed out, so
        // the whole first line, older than the last two (8, 9), is still in the set.
        let lines = s.model_lines();
        assert_eq!(points_from(&s, 0), 8, "{lines:?}");
        assert!(s.model_points() < 16, "{lines:?}");
        assert!((4..=8).all(|k| points_from(&s, k) == 0), "{lines:?}");

        // A new surface from line 10: its points carry information, enter and evict the oldest;
        // its own repeats stay out again.
        for k in 10..14 {
            let p = predicted(accept(&mut s, k, shifted(k, 8), Vec::new()));
            assert_eq!(p.points_used as usize, s.model_points());
        }
        let lines = s.model_lines();
        assert_eq!(s.model_points(), 16, "{lines:?}");
        assert!((0..10).all(|k| points_from(&s, k) == 0), "{lines:?}");
        assert_eq!(lines.first(), Some(&10), "{lines:?}");
        assert!(points_from(&s, 10) + points_from(&s, 11) >= 12, "{lines:?}");
        // A sliding window would hold 12 and 13 only.
        assert_eq!(s.active_lines(), vec![12, 13]);
        let info = s.info("id", false);
        assert_eq!(info.active_points, 16);
        assert_eq!(info.active_first_line, 10);
        assert_eq!(info.active_last_line, *lines.last().unwrap() as i32);
    }

    #[test]
    fn evolving_first_line_is_admitted_whole_then_judged() {
        // Thresholds no point exceeds: only the unjudged first line is in the set.
        let mut s = evolving(8, 6, 10.0, false);
        let info = s.info("id", false);
        assert_eq!((info.active_points, info.active_first_line), (0, -1));
        let p = predicted(accept(
            &mut s,
            0,
            wave(0, 8),
            vec![false; 8]
                .into_iter()
                .enumerate()
                .map(|(i, _)| i != 3)
                .collect(),
        ));
        assert_eq!(p.points_used, 7);
        let p = predicted(accept(&mut s, 1, wave(1, 8), Vec::new()));
        assert_eq!(p.points_used, 7);
        assert_eq!(s.model_lines(), vec![0]);
    }

    #[test]
    fn evolving_fit_runs_on_the_set_and_refines_with_it() {
        let mut s = evolving(8, 20, 0.02, true);
        for k in 0..8 {
            accept(&mut s, k, shifted(k, 8), Vec::new());
        }
        let job = s.fit_job().unwrap();
        assert!(job.preselected);
        assert_eq!(job.data.len(), s.model_points());
        assert!(s.model_lines().iter().any(|&l| l < 6));
        let refined = s.apply_fit(&job, job.run()).expect("a refined prediction");
        assert_eq!(refined.points_used as usize, s.model_points());
        assert!(refined.fit.evaluations > 0);
        // The next line is judged under the fitted hyperparameters.
        let fitted = s.hyperparameters().cloned().unwrap();
        accept(&mut s, 8, shifted(8, 8), Vec::new());
        assert_eq!(s.hyperparameters(), Some(&fitted));
        let ev = s.evolving.as_ref().unwrap();
        assert_eq!(ev.set.hyperparameters(), &fitted);
    }

    #[test]
    fn evolving_rescan_replaces_the_old_points_of_the_line() {
        let mut s = evolving(8, 20, 0.02, false);
        for k in 0..4 {
            accept(&mut s, k, shifted(k, 8), Vec::new());
        }
        assert!(s.model_lines().contains(&0));
        // Line 0 again, 5 V higher: its old points leave, the new ones are news and enter.
        let new: Vec<f64> = shifted(0, 8).iter().map(|v| v + 5.0).collect();
        accept(&mut s, 0, new.clone(), Vec::new());
        let d = s.training_dataset().unwrap();
        let y0 = s.spec().grid.position(0, 0).1;
        let on_line0: Vec<f64> = (0..d.len())
            .filter(|&r| d.x[(r, 1)] == y0)
            .map(|r| d.y[r])
            .collect();
        assert!(!on_line0.is_empty());
        assert!(on_line0.iter().all(|v| new.contains(v)), "{on_line0:?}");
        // The rescanned points are the newest: last in the set.
        assert_eq!(d.x[(d.len() - 1, 1)], y0);
        assert_eq!(s.model_points(), d.len());
    }

    #[test]
    fn evolving_restore_replays_to_the_same_set_and_predictions() {
        let mut a = evolving(8, 20, 0.02, false);
        let mut stored = Vec::new();
        for (k, values) in (0..13)
            .map(|k| (k, shifted(k, 8)))
            .chain([(5, shifted(12, 8)), (13, shifted(13, 8))])
        {
            let mut l = line(k, values);
            l.valid = (0..8).map(|i| (i + k) % 5 != 0).collect();
            let l = a.validate_line(&l, &SessionDefaults::default()).unwrap();
            stored.push(l.clone());
            a.accept_line(l, Instant::now());
        }
        let mut b =
            Session::restore(a.spec().clone(), stored, a.hyperparameters().cloned()).unwrap();
        b.resume(a.model_version(), a.points_anchor()).unwrap();
        assert!(b.model_version() > a.model_version());
        assert_eq!(b.model_lines(), a.model_lines());
        assert_eq!(b.model_points(), a.model_points());
        // Old lines survive, so the replay is more than the last two lines.
        assert!(b.model_lines().len() > 2, "{:?}", b.model_lines());
        let pts: Vec<(f64, f64)> = (0..8)
            .flat_map(|i| [14, 3].map(|k| a.spec().grid.position(i, k)))
            .collect();
        let (pa, pb) = (
            a.predict_points(&pts).unwrap(),
            b.predict_points(&pts).unwrap(),
        );
        for i in 0..pts.len() {
            assert!((pa.mean[i] - pb.mean[i]).abs() < 1e-9);
            assert!((pa.var[i] - pb.var[i]).abs() < 1e-9);
        }
    }

    #[test]
    fn grid_positions() {
        let g = spec(&config(3, 4)).unwrap().grid;
        assert_eq!(g.position(2, 3), (12.0, 1.0));
        let m = g.line_inputs(1);
        assert_eq!((m.nrows(), m.ncols()), (3, 2));
        assert_eq!((m[(1, 0)], m[(1, 1)]), (11.0, -3.0));
    }
}
