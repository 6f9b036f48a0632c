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

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::time::{Duration, Instant};

use sqdm_learner_client::proto::{self, GridGeometry, SessionConfig};
use sqdm_learner_client::{
    ClientError, CreateOptions, LearnerSession, ReconnectPolicy, ScanEvent, ScanStream, scan_line,
};

use crate::step;
use tokio::runtime::Handle;
use tonic::transport::Channel;

use crate::feedforward::{
    Feedforward, FeedforwardError, FfKind, LearnerLineStats, PixelAnswer, Prediction,
};
use crate::plant::{Dip, PlantConfig};
use crate::surface::Grid;

/// The generated gRPC client on a tonic channel, as every learner source holds it.
pub type LearnerClient = proto::learner_client::LearnerClient<Channel>;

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
    /// Share of each line's budget a fit may use (`fit_budget_fraction`); 0 = the server's
    /// default (a cap of 0.03 under SELECT when `max_evaluations` is 0, else the whole budget).
    pub fit_budget_fraction: f64,
    /// Fraction of the GP's recent MSE linear extrapolation must beat to be chosen over it
    /// (`selection_linear_margin`); 0 = the server's default.
    pub selection_linear_margin: f64,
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
            fit_budget_fraction: 0.0,
            selection_linear_margin: 0.0,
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

    fn apply(&self, c: &mut SessionConfig, dip_width_v: f64) {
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

/// A learner session as feedforward. Blocking: call it from a thread outside the runtime
/// (`spawn_blocking`), it drives its gRPC calls on `handle`.
pub struct LearnerFeedforward {
    client: LearnerClient,
    handle: Handle,
    method: proto::Method,
    seed: u64,
    label: String,
    /// Session options.
    pub options: LearnerOptions,
    /// The plant's dip width w, V (scales `options.noise_prior_dip_widths`).
    pub dip_width_v: f64,
    /// Backoff between re-open tries while the learner is unreachable (each line tries for at
    /// most its backward-scan time), and when to stop trying (the scan then finishes on the
    /// fallback).
    pub reconnect: ReconnectPolicy,
    /// Pixelwise streaming: every pixel goes to the learner as a one-pixel chunk, and its answer
    /// refreshes the feedforward of the pixels ahead (`fitc-pixel`).
    pub pixelwise: bool,
    /// The ESC's time constant, s, sent with the pixel dwell when `options.esc_lag`.
    pub esc_tau_s: f64,
    /// The scan's session and its open stream.
    session: Option<(LearnerSession, ScanStream)>,
    outage: Option<Outage>,
    /// Times the stream was re-opened after a break.
    pub reconnects: u32,
    /// Backward-scan time and pixel dwell of the scan, s.
    backward_s: f64,
    pixel_s: f64,
    width: usize,
    /// When the chunk that completed the last line was sent.
    line_sent: Option<Instant>,
    /// Chunks sent whose answer (a pixel prediction or an error: exactly one each, in order)
    /// has not been read yet.
    outstanding: usize,
    /// The values this source last gave the scan and the line they were for: what the line
    /// is scanned with (sent back with it as `ScanLine.feedforward`).
    fed: Option<(usize, Vec<f64>)>,
}

/// The stream is broken since `since`; `gave_up` once the policy's deadline has passed.
#[derive(Debug)]
struct Outage {
    since: Instant,
    gave_up: bool,
}

/// Reads the answers of the chunks sent until none is outstanding or `deadline` passes; the
/// pixel prediction answering the last chunk if it is the one `expect`s (line, first pixel).
async fn read_chunk_answers(
    session: &mut ScanStream,
    outstanding: &mut usize,
    expect: Option<(u32, u32)>,
    deadline: Instant,
) -> Result<Option<proto::PixelPrediction>, ClientError> {
    let mut last = None;
    while *outstanding > 0 {
        match session.next_event(deadline).await? {
            None => break,
            Some(ScanEvent::Pixels(p)) => {
                *outstanding -= 1;
                last = (*outstanding == 0 && expect == Some((p.line_index, p.first_pixel)))
                    .then_some(p);
            }
            Some(ScanEvent::Error(_)) => {
                *outstanding -= 1;
                last = None;
            }
            // Late refined predictions of earlier lines.
            Some(_) => {}
        }
    }
    Ok(last)
}

/// The default reconnect policy of a scan: a restart of a replica takes seconds to a minute.
pub fn scan_reconnect_policy() -> ReconnectPolicy {
    ReconnectPolicy {
        max_attempts: 200,
        deadline: Duration::from_secs(300),
        ..ReconnectPolicy::default()
    }
}

/// No prediction: the scan uses the previous line.
fn unavailable(backward_s: f64) -> Prediction {
    Prediction {
        values: None,
        kind: Some(FfKind::Fallback),
        learner: Some(LearnerLineStats {
            budget_s: backward_s,
            compute_s: 0.0,
            learner_unavailable: true,
            ..Default::default()
        }),
        std: None,
    }
}

impl LearnerFeedforward {
    /// A source that will create its session at `start`.
    pub fn new(
        client: LearnerClient,
        handle: Handle,
        method: proto::Method,
        seed: u64,
        label: String,
    ) -> Self {
        Self {
            client,
            handle,
            method,
            seed,
            label,
            options: LearnerOptions::default(),
            dip_width_v: PlantConfig::default().dip_width_v,
            reconnect: scan_reconnect_policy(),
            pixelwise: false,
            esc_tau_s: crate::esc::EscConfig::default().tau_esc_s,
            session: None,
            outage: None,
            reconnects: 0,
            backward_s: 0.0,
            pixel_s: 0.0,
            width: 0,
            line_sent: None,
            outstanding: 0,
            fed: None,
        }
    }

    /// While the stream is broken: tries to re-open it for at most this line's budget (the
    /// backward-scan time the line would have waited for its prediction anyway), with the
    /// policy's backoff between tries, and resends the lines before `line` that the server
    /// lacks. The budget left for the line itself when the stream is back; `None` if it is not.
    fn try_resume(&mut self, measured: &[Vec<f64>], line: usize, backward_s: f64) -> Option<f64> {
        let (Some(o), Some((_, session))) = (self.outage.as_mut(), self.session.as_mut()) else {
            return None;
        };
        if o.gave_up {
            return None;
        }
        let t0 = Instant::now();
        let within_line = ReconnectPolicy {
            max_attempts: u32::MAX,
            deadline: Duration::from_secs_f64(backward_s.max(0.05)),
            ..self.reconnect
        };
        let sent: Vec<_> = measured[..line]
            .iter()
            .enumerate()
            .map(|(k, v)| scan_line(k as u32, v.clone(), backward_s))
            .collect();
        match self.handle.block_on(session.resume(&within_line, &sent)) {
            Ok(opened) => {
                tracing::info!(
                    line,
                    lines_held = opened.lines_received,
                    down_s = o.since.elapsed().as_secs_f64(),
                    "the learner is back: stream re-opened, lines resent"
                );
                self.outage = None;
                self.reconnects += 1;
                Some((backward_s - t0.elapsed().as_secs_f64()).max(0.05))
            }
            Err(e) => {
                let transient =
                    matches!(e, ClientError::ReconnectFailed { .. }) || e.is_transient();
                if !transient || o.since.elapsed() > self.reconnect.deadline {
                    tracing::warn!(
                        line,
                        "giving up on the learner, the scan goes on without it: {e}"
                    );
                    o.gave_up = true;
                }
                None
            }
        }
    }

    /// The session config of a scan of `grid` tracking `dip` with `backward_s` a line (the
    /// pixel dwell is `backward_s / width`: forward and backward halves take the same time).
    fn session_config(&self, grid: &Grid, dip: Dip, backward_s: f64) -> SessionConfig {
        let mut config = SessionConfig {
            grid: Some(GridGeometry {
                pixels_per_line: grid.width as u32,
                lines: grid.height as u32,
                pitch_x: grid.pitch_x_nm,
                pitch_y: grid.pitch_y_nm,
                origin_x: grid.origin_x_nm,
                origin_y: grid.origin_y_nm,
            }),
            dip: match dip {
                Dip::Minus => proto::Dip::VMinus,
                Dip::Plus => proto::Dip::VPlus,
            } as i32,
            method: self.method as i32,
            seed: self.seed,
            label: self.label.clone(),
            ..Default::default()
        };
        self.options.apply(&mut config, self.dip_width_v);
        if let Some((dwell, tau)) = esc_lag_fields(&self.options, grid, backward_s, self.esc_tau_s)
        {
            config.pixel_dwell_s = dwell;
            config.esc_tau_s = tau;
        }
        config
    }
}

/// The feedforward line `line` (the last of `measured`) was scanned with, as the scan chose it
/// (`scan.rs`): the values this source gave for it if they were a whole finite line, else the
/// previous measured line (the scan's fallback); empty for line 0 (a constant the source never
/// saw: the server's own rule).
fn used_feedforward(
    fed: Option<&(usize, Vec<f64>)>,
    measured: &[Vec<f64>],
    width: usize,
) -> Vec<f64> {
    let Some(line) = measured.len().checked_sub(1) else {
        return Vec::new();
    };
    match fed {
        Some((l, v)) if *l == line && v.len() == width && v.iter().all(|x| x.is_finite()) => {
            v.clone()
        }
        _ if line > 0 => measured[line - 1].clone(),
        _ => Vec::new(),
    }
}

/// `(pixel_dwell_s, esc_tau_s)` to send, when `options.esc_lag` and both are known: the dwell
/// is `backward_s / width` (forward and backward halves of a line take the same time).
fn esc_lag_fields(
    options: &LearnerOptions,
    grid: &Grid,
    backward_s: f64,
    esc_tau_s: f64,
) -> Option<(f64, f64)> {
    let dwell = backward_s / grid.width.max(1) as f64;
    (options.esc_lag && dwell > 0.0 && dwell.is_finite() && esc_tau_s > 0.0)
        .then_some((dwell, esc_tau_s))
}

fn err(e: ClientError) -> FeedforwardError {
    FeedforwardError::Learner(e.to_string())
}

impl Feedforward for LearnerFeedforward {
    fn name(&self) -> String {
        self.method.as_str_name().to_string()
    }

    fn start(&mut self, grid: &Grid, dip: Dip, backward_s: f64) -> Result<(), FeedforwardError> {
        // The forward half of a line is as long as the backward half: t_px = backward / width.
        self.backward_s = backward_s;
        self.pixel_s = backward_s / grid.width.max(1) as f64;
        self.width = grid.width;
        let config = self.session_config(grid, dip, backward_s);
        let client = self.client.clone();
        let create = CreateOptions {
            api_key: self
                .options
                .access
                .api_key
                .as_ref()
                .map(|k| k.expose().to_string()),
            affinity_key: None,
        };
        let session = self.handle.block_on(async move {
            let s = LearnerSession::create_with(client, config, &create).await?;
            let stream = s.open().await?;
            Ok((s, stream))
        });
        self.session = Some(session.map_err(err)?);
        Ok(())
    }

    fn predict_next(
        &mut self,
        measured: &[Vec<f64>],
        backward_s: f64,
    ) -> Result<Prediction, FeedforwardError> {
        if self.session.is_none() {
            return Err(FeedforwardError::Learner(
                "predict_next before start".into(),
            ));
        }
        let line = measured.len().saturating_sub(1);
        let used = used_feedforward(self.fed.take().as_ref(), measured, self.width);
        let mut budget_s = backward_s;
        if self.outage.is_some() {
            match self.try_resume(measured, line, backward_s) {
                Some(left) => budget_s = left,
                None => return Ok(unavailable(backward_s)),
            }
        }
        let (_, session) = self
            .session
            .as_mut()
            .ok_or_else(|| FeedforwardError::Learner("predict_next before start".into()))?;
        let values = measured.last().cloned().unwrap_or_default();
        let answers = match self.line_sent.take() {
            // Pixelwise: the line's last chunk completed it on the server already.
            Some(sent) if self.pixelwise => {
                let deadline = sent + Duration::from_secs_f64(budget_s.max(0.0));
                let outstanding = &mut self.outstanding;
                self.handle.block_on(async {
                    // The chunks' own answers come first on the stream.
                    read_chunk_answers(session, outstanding, None, deadline).await?;
                    step::answers(session, line as u32 + 1, sent, deadline).await
                })
            }
            _ => {
                let mut l = scan_line(line as u32, values, budget_s);
                l.feedforward = used;
                self.handle.block_on(step::line_with_deadline(session, l))
            }
        };
        let answers = match answers {
            Ok(a) => a,
            Err(e) if e.is_transient() => {
                tracing::warn!(
                    line,
                    "the learner is unreachable, going on with the previous line: {e}"
                );
                self.outage = Some(Outage {
                    since: Instant::now(),
                    gave_up: false,
                });
                // The chunks in flight died with the stream.
                self.outstanding = 0;
                return Ok(unavailable(backward_s));
            }
            Err(e) => return Err(err(e)),
        };
        if let Some(e) = &answers.rejected {
            tracing::warn!(
                line,
                code = e.code,
                "the learner rejected the line: {}",
                e.message
            );
        }
        let refined_s = answers.refined.as_ref().map(|t| t.after.as_secs_f64());
        let mut stats = LearnerLineStats {
            budget_s: backward_s,
            // The whole budget when the refined prediction did not come in time.
            compute_s: refined_s.unwrap_or(backward_s),
            provisional_s: answers.provisional.as_ref().map(|t| t.after.as_secs_f64()),
            refined_s,
            ..Default::default()
        };
        let kind = if answers.refined.is_some() {
            FfKind::Refined
        } else {
            FfKind::Provisional
        };
        let Some(best) = answers.best() else {
            return Ok(Prediction {
                values: None,
                kind: Some(FfKind::Fallback),
                learner: Some(stats),
                std: None,
            });
        };
        let p = &best.prediction;
        stats.model_version = p.model_version;
        stats.predictor = Some(
            match p.predictor() {
                proto::Predictor::Gp => "gp",
                proto::Predictor::PreviousLine => "previous_line",
                proto::Predictor::Linear => "linear",
                proto::Predictor::MeasuredLine => "measured_line",
                proto::Predictor::Unspecified => "unspecified",
            }
            .to_string(),
        );
        stats.points_used = p.points_used;
        if let Some(fit) = &p.fit {
            stats.fit_seconds = Some(fit.fit_seconds);
            stats.deadline_hit = fit.deadline_hit;
            stats.hyperparameters = fit
                .hyperparameters
                .iter()
                .map(|h| (h.name.clone(), h.value))
                .collect();
        }
        self.fed = Some((line + 1, p.mean.clone()));
        Ok(Prediction {
            values: Some(p.mean.clone()),
            kind: Some(kind),
            learner: Some(stats),
            std: (p.variance.len() == p.mean.len())
                .then(|| p.variance.iter().map(|v| v.max(0.0).sqrt()).collect()),
        })
    }

    fn is_pixelwise(&self) -> bool {
        self.pixelwise
    }
    fn stated_esc_tau_s(&self) -> Option<f64> {
        Some(self.esc_tau_s)
    }

    /// Sends the pixel as a one-pixel chunk and waits for its answer at most one pixel dwell
    /// (wall clock); a later answer is skipped when it arrives, and the last prediction stays.
    fn pixel_measured(
        &mut self,
        line: usize,
        pixel: usize,
        value: f64,
        feedforward: f64,
    ) -> Result<Option<PixelAnswer>, FeedforwardError> {
        // While the learner is unreachable, pixels wait for the stream to come back with their
        // line (resent by `try_resume`).
        if !self.pixelwise || self.outage.is_some() {
            return Ok(None);
        }
        let (_, session) = self
            .session
            .as_mut()
            .ok_or_else(|| FeedforwardError::Learner("pixel_measured before start".into()))?;
        let chunk = proto::ScanPixels {
            line_index: line as u32,
            first_pixel: pixel as u32,
            values: vec![value],
            budget_seconds: self.backward_s,
            feedforward: if self.options.esc_lag {
                vec![feedforward]
            } else {
                Vec::new()
            },
            ..Default::default()
        };
        let sent = Instant::now();
        let deadline = sent + Duration::from_secs_f64(self.pixel_s.max(1e-4));
        let expect = Some((line as u32, pixel as u32 + 1));
        let outstanding = &mut self.outstanding;
        let answer = self.handle.block_on(async {
            session.send_pixels(chunk).await?;
            *outstanding += 1;
            read_chunk_answers(session, outstanding, expect, deadline).await
        });
        if pixel + 1 == self.width {
            self.line_sent = Some(sent);
        }
        let p = match answer {
            Ok(Some(p)) => p,
            Ok(None) => return Ok(None),
            // The stream broke: the line goes on with the last prediction; `predict_next`
            // re-opens it for the next line.
            Err(e) if e.is_transient() => {
                tracing::warn!(line, pixel, "the learner is unreachable mid-line: {e}");
                self.outage = Some(Outage {
                    since: Instant::now(),
                    gave_up: false,
                });
                self.outstanding = 0;
                self.line_sent = None;
                return Ok(None);
            }
            Err(e) => return Err(err(e)),
        };
        Ok(Some(PixelAnswer {
            ahead: p.current_mean,
            latency_s: sent.elapsed().as_secs_f64(),
        }))
    }

    fn finish(&mut self) {
        if self.options.access.keep_open {
            return;
        }
        if let Some((s, stream)) = self.session.take() {
            drop(stream);
            // Closing is a courtesy (the server evicts idle sessions): its failure changes
            // nothing about the scan.
            if let Err(e) = self.handle.block_on(s.close()) {
                tracing::debug!("closing the learner session: {e}");
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
