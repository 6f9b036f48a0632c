//! The learner service as a feedforward source: one gRPC session and Scan stream per scan.
//!
//! Each completed line goes out with `budget_seconds` = the backward-scan time. The server answers
//! at once with a PROVISIONAL prediction of the next line, then with a REFINED one after retraining.
//! The scan takes the REFINED one if it arrives within the backward-scan time, measured in
//! wall-clock time from sending the line, else the PROVISIONAL one, else (nothing in time) the
//! previous line.

use std::str::FromStr;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use sqdm_learner::proto::{
    self, CloseSessionRequest, CreateSessionRequest, GridGeometry, OpenScan, PredictionKind,
    ScanLine, ScanRequest, ScanResponse, SessionConfig, learner_client::LearnerClient,
    scan_request, scan_response,
};
use tokio::runtime::Handle;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;

use crate::feedforward::{
    EscOnly, Feedforward, FeedforwardError, FfKind, LearnerLineStats, LinearExtrapolation,
    Prediction, PreviousLine,
};
use crate::plant::{Dip, PlantConfig};
use crate::surface::Grid;

/// Session options the client sends to the learner (0 / absent = the server's defaults, except
/// the noise prior, which the client sets from the plant by default).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerOptions {
    /// Kernel form: "isotropic", "ard", or absent = the method's default (isotropic for FITC
    /// and SSGPR, ARD otherwise, as the paper).
    pub kernel: Option<String>,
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
    /// loses the dip at short scan times (docs/experiments.md). Errors well under w cost the ESC
    /// nothing, so the feedforward need not resolve them.
    pub noise_prior_dip_widths: Option<(f64, f64)>,
    /// Further priors, sent as they are (GPML's: on the log hyperparameters or the mean).
    pub priors: Vec<PriorOption>,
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
        c.kernel = match self.kernel.as_deref() {
            Some("isotropic") | Some("iso") => proto::KernelForm::Isotropic,
            Some("ard") => proto::KernelForm::Ard,
            _ => proto::KernelForm::Unspecified,
        } as i32;
        c.active_lines = self.active_lines;
        c.inducing_ratio = self.inducing_ratio;
        c.max_evaluations = self.max_evaluations;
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

/// Every feedforward source the command line offers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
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
}

impl Source {
    /// All sources, in the command line's order.
    pub const ALL: [Source; 10] = [
        Source::None,
        Source::Previous,
        Source::Linear,
        Source::Fitc,
        Source::Ssgpr,
        Source::Exact,
        Source::SodSw,
        Source::SodEvolving,
        Source::SodClustered,
        Source::Kronecker,
    ];

    /// The command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Source::None => "none",
            Source::Previous => "previous",
            Source::Linear => "linear",
            Source::Fitc => "fitc",
            Source::Ssgpr => "ssgpr",
            Source::Exact => "exact",
            Source::SodSw => "sod-sw",
            Source::SodEvolving => "sod-evolving",
            Source::SodClustered => "sod-clustered",
            Source::Kronecker => "kronecker",
        }
    }

    /// The learner's method, for the sources the learner computes.
    pub fn method(self) -> Option<proto::Method> {
        Some(match self {
            Source::None | Source::Previous | Source::Linear => return None,
            Source::Fitc => proto::Method::Fitc,
            Source::Ssgpr => proto::Method::Ssgpr,
            Source::Exact => proto::Method::Exact,
            Source::SodSw => proto::Method::SodSlidingWindow,
            Source::SodEvolving => proto::Method::SodEvolving,
            Source::SodClustered => proto::Method::SodClustered,
            Source::Kronecker => proto::Method::Kronecker,
        })
    }

    /// The feedforward; learner sources need `learner` (a connected client and a runtime handle).
    pub fn build(
        self,
        learner: Option<(LearnerClient<Channel>, Handle)>,
        options: &LearnerOptions,
        plant: &PlantConfig,
        seed: u64,
        label: String,
    ) -> Result<Box<dyn Feedforward>, FeedforwardError> {
        Ok(match (self, self.method()) {
            (Source::None, _) => Box::new(EscOnly),
            (Source::Previous, _) => Box::new(PreviousLine),
            (Source::Linear, _) => Box::new(LinearExtrapolation),
            (_, Some(method)) => {
                let (client, handle) = learner.ok_or_else(|| {
                    FeedforwardError::Learner(format!("{} needs a learner", self.name()))
                })?;
                let mut f = LearnerFeedforward::new(client, handle, method, seed, label);
                f.options = options.clone();
                f.dip_width_v = plant.dip_width_v;
                Box::new(f)
            }
            (_, None) => unreachable!("every other source has a method"),
        })
    }
}

impl FromStr for Source {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Source::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                let names: Vec<_> = Source::ALL.iter().map(|m| m.name()).collect();
                format!("unknown feedforward `{s}` (one of {})", names.join(", "))
            })
    }
}

impl std::fmt::Display for Source {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

struct Stream {
    session_id: String,
    token: String,
    tx: mpsc::Sender<ScanRequest>,
    rx: tonic::Streaming<ScanResponse>,
}

/// A learner session as feedforward. Blocking: call it from a thread outside the runtime
/// (`spawn_blocking`), it drives its gRPC calls on `handle`.
pub struct LearnerFeedforward {
    client: LearnerClient<Channel>,
    handle: Handle,
    method: proto::Method,
    seed: u64,
    label: String,
    /// Session options.
    pub options: LearnerOptions,
    /// The plant's dip width w, V (scales `options.noise_prior_dip_widths`).
    pub dip_width_v: f64,
    stream: Option<Stream>,
}

impl LearnerFeedforward {
    /// A source that will create its session at `start`.
    pub fn new(
        client: LearnerClient<Channel>,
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
            stream: None,
        }
    }
}

fn err(e: impl std::fmt::Display) -> FeedforwardError {
    FeedforwardError::Learner(e.to_string())
}

impl Feedforward for LearnerFeedforward {
    fn name(&self) -> String {
        self.method.as_str_name().to_string()
    }

    fn start(&mut self, grid: &Grid, dip: Dip, _backward_s: f64) -> Result<(), FeedforwardError> {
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
        let mut client = self.client.clone();
        let affinity = crate::run::affinity_key();
        let stream = self.handle.block_on(async move {
            let created = client
                .create_session(crate::run::with_affinity(
                    CreateSessionRequest {
                        config: Some(config),
                    },
                    &affinity,
                ))
                .await
                .map_err(err)?
                .into_inner();
            let (tx, rx) = mpsc::channel(16);
            tx.send(ScanRequest {
                kind: Some(scan_request::Kind::Open(OpenScan {
                    session_id: created.session_id.clone(),
                    token: created.token.clone(),
                })),
            })
            .await
            .map_err(err)?;
            let mut rx = client
                .scan(crate::run::with_affinity(
                    ReceiverStream::new(rx),
                    &affinity,
                ))
                .await
                .map_err(err)?
                .into_inner();
            match rx.message().await.map_err(err)? {
                Some(ScanResponse {
                    kind: Some(scan_response::Kind::Opened(_)),
                }) => {}
                other => return Err(err(format!("expected ScanOpened, got {other:?}"))),
            }
            Ok::<_, FeedforwardError>(Stream {
                session_id: created.session_id,
                token: created.token,
                tx,
                rx,
            })
        })?;
        self.stream = Some(stream);
        Ok(())
    }

    fn predict_next(
        &mut self,
        measured: &[Vec<f64>],
        backward_s: f64,
    ) -> Result<Prediction, FeedforwardError> {
        let stream = self
            .stream
            .as_mut()
            .ok_or_else(|| err("predict_next before start"))?;
        let line = measured.len().saturating_sub(1);
        let values = measured.last().cloned().unwrap_or_default();
        self.handle.block_on(async {
            let sent = Instant::now();
            let deadline =
                tokio::time::Instant::from_std(sent + Duration::from_secs_f64(backward_s));
            stream
                .tx
                .send(ScanRequest {
                    kind: Some(scan_request::Kind::Line(ScanLine {
                        line_index: line as u32,
                        values,
                        valid: vec![],
                        budget_seconds: backward_s,
                    })),
                })
                .await
                .map_err(err)?;
            let mut stats = LearnerLineStats {
                budget_s: backward_s,
                compute_s: backward_s,
                ..Default::default()
            };
            let mut best: Option<(FfKind, proto::LinePrediction)> = None;
            loop {
                let msg = match tokio::time::timeout_at(deadline, stream.rx.message()).await {
                    Err(_) => break,
                    Ok(m) => m.map_err(err)?,
                };
                let Some(ScanResponse {
                    kind: Some(scan_response::Kind::Prediction(p)),
                }) = msg
                else {
                    if msg.is_none() {
                        return Err(err("the server closed the scan stream"));
                    }
                    continue;
                };
                // Late answers to earlier lines are dropped.
                if p.target_line as usize != line + 1 {
                    continue;
                }
                let t = sent.elapsed().as_secs_f64();
                match p.kind() {
                    PredictionKind::Refined => {
                        stats.refined_s = Some(t);
                        stats.compute_s = t;
                        best = Some((FfKind::Refined, p));
                        break;
                    }
                    _ => {
                        stats.provisional_s.get_or_insert(t);
                        best = Some((FfKind::Provisional, p));
                    }
                }
            }
            Ok(match best {
                Some((kind, p)) => {
                    stats.model_version = p.model_version;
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
                    Prediction {
                        values: Some(p.mean),
                        kind: Some(kind),
                        learner: Some(stats),
                    }
                }
                None => Prediction {
                    values: None,
                    kind: Some(FfKind::Fallback),
                    learner: Some(stats),
                },
            })
        })
    }

    fn finish(&mut self) {
        if let Some(s) = self.stream.take() {
            let mut client = self.client.clone();
            drop(s.tx);
            let _ = self.handle.block_on(async move {
                client
                    .close_session(CloseSessionRequest {
                        session_id: s.session_id,
                        token: s.token,
                    })
                    .await
            });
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
        assert_eq!(
            o.noise_prior_dip_widths,
            LearnerOptions::default().noise_prior_dip_widths
        );
        let o: LearnerOptions =
            serde_json::from_str(r#"{"noise_prior_dip_widths": null}"#).unwrap();
        assert_eq!(o.noise_prior_dip_widths, None);
    }
}
