//! A learner session as the scan's feedforward: each line sent with its budget, the answers
//! awaited until the backward-scan time, and the stream re-opened after a transient failure.

use std::time::{Duration, Instant};

use sqdm_learner_client::proto::{self, GridGeometry, SessionConfig};
use sqdm_learner_client::{
    ClientError, CreateOptions, LearnerSession, ReconnectPolicy, ScanEvent, ScanStream, scan_line,
};

use super::LearnerClient;
use super::options::LearnerOptions;
use crate::step;
use tokio::runtime::Handle;

use crate::feedforward::{
    DwellAdvice, Feedforward, FeedforwardError, FfKind, LearnerLineStats, PixelAnswer, Prediction,
};
use crate::plant::{Dip, PlantConfig};
use crate::surface::Grid;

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
    /// The line being scanned and its pixel dwell, s (sent with it where it is not the
    /// session's).
    dwell: Option<(usize, f64)>,
    /// A pixelwise scan's line scanned again after a lost attempt: its pixels are not
    /// streamed (the server holds the lost attempt's), the line goes as a whole.
    rescanning: Option<usize>,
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
        dwell: None,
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
            dwell: None,
            rescanning: None,
        }
    }

    /// The dwell to send with line `line`: its own where it is not the session's, else 0.
    fn dwell_field(&self, line: usize) -> f64 {
        match self.dwell {
            Some((l, d)) if l == line && (d - self.pixel_s).abs() > 1e-12 * self.pixel_s => d,
            _ => 0.0,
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
        if let Some((lo, hi)) = self.options.dwell_limits_s {
            config.min_pixel_dwell_s = lo;
            config.max_pixel_dwell_s = hi;
            config.dwell_margin_v = self.options.dwell_margin_v;
        }
        config.prior = self.options.access.prior_map.clone();
        if let Some((dwell, tau)) = esc_lag_fields(&self.options, grid, backward_s, self.esc_tau_s)
        {
            config.pixel_dwell_s = dwell;
            config.esc_tau_s = tau;
            config.esc_likelihood = self.options.esc_likelihood;
        }
        config
    }
}

/// The feedforward line `line` (the last of `measured`) was scanned with, as the scan chose it
/// (`scan.rs`): the values this source gave for it if they were a whole finite line, else the
/// previous measured line (the scan's fallback); empty for line 0 (a constant the source never
/// saw: the server's own rule).
pub(super) fn used_feedforward(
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
pub(super) fn esc_lag_fields(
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
            prior_session: self.options.access.prior_session.clone(),
        };
        let session = self.handle.block_on(async move {
            let s = LearnerSession::create_with(client, config, &create).await?;
            let stream = s.open().await?;
            Ok((s, stream))
        });
        let session = session.map_err(err)?;
        if let Some(slot) = &self.options.access.created {
            slot.set(session.0.handle().clone());
        }
        self.session = Some(session);
        Ok(())
    }

    /// A primed session predicts line 0 from the first pixel: `v00` goes as a one-pixel chunk
    /// and the prior's answer (the rest of the line) becomes line 0's feedforward. The line
    /// itself, sent when it is complete, replaces the chunk on the server.
    fn first_line(&mut self, v00: f64) -> Result<Option<Vec<f64>>, FeedforwardError> {
        if !self.options.access.primed() || self.pixelwise {
            return Ok(None);
        }
        let Some((_, session)) = self.session.as_mut() else {
            return Ok(None);
        };
        let chunk = proto::ScanPixels {
            line_index: 0,
            first_pixel: 0,
            values: vec![v00],
            ..Default::default()
        };
        let deadline = Instant::now() + Duration::from_secs_f64(self.backward_s.max(0.05));
        let outstanding = &mut self.outstanding;
        let answer = self.handle.block_on(async {
            session.send_pixels(chunk).await?;
            *outstanding += 1;
            read_chunk_answers(session, outstanding, Some((0, 1)), deadline).await
        });
        let ahead = match answer {
            Ok(Some(p)) if p.current_mean.len() + 1 == self.width => p.current_mean,
            Ok(_) => return Ok(None),
            Err(e) if e.is_transient() => return Ok(None),
            Err(e) => return Err(err(e)),
        };
        let line: Vec<f64> = std::iter::once(v00).chain(ahead).collect();
        self.fed = Some((0, line.clone()));
        Ok(Some(line))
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
        let dwell = self.dwell_field(line);
        let rescanned = self.rescanning.take() == Some(line);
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
                l.pixel_dwell_s = dwell;
                let outstanding = &mut self.outstanding;
                self.handle.block_on(async {
                    if rescanned {
                        // The lost attempt's chunks are answered first; the line replaces them.
                        let soon = Instant::now() + Duration::from_secs_f64(budget_s.max(0.0));
                        read_chunk_answers(session, outstanding, None, soon).await?;
                    }
                    step::line_with_deadline(session, l).await
                })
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
                dwell: None,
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
                proto::Predictor::Prior => "prior",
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
            // The ESC time constant the server's likelihood learned (`esc_likelihood`), s.
            if fit.esc_tau_s > 0.0 {
                stats
                    .hyperparameters
                    .push(("esc_tau_s".into(), fit.esc_tau_s));
            }
        }
        self.fed = Some((line + 1, p.mean.clone()));
        Ok(Prediction {
            values: Some(p.mean.clone()),
            kind: Some(kind),
            learner: Some(stats),
            std: (p.variance.len() == p.mean.len())
                .then(|| p.variance.iter().map(|v| v.max(0.0).sqrt()).collect()),
            dwell: p.dwell.as_ref().map(|d| DwellAdvice {
                pixel_dwell_s: d.pixel_dwell_s,
                reason: match d.reason() {
                    proto::DwellReason::Variance => "variance",
                    proto::DwellReason::Change => "change",
                    proto::DwellReason::EscMargin => "esc-margin",
                    proto::DwellReason::MinLimit => "min-limit",
                    proto::DwellReason::MaxLimit => "max-limit",
                    proto::DwellReason::Unspecified => "unspecified",
                }
                .into(),
                expected_error_v: d.expected_error_v,
            }),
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
        if !self.pixelwise || self.outage.is_some() || self.rescanning == Some(line) {
            return Ok(None);
        }
        let dwell = self.dwell_field(line);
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
            pixel_dwell_s: dwell,
            ..Default::default()
        };
        let sent = Instant::now();
        let own = if dwell > 0.0 { dwell } else { self.pixel_s };
        let deadline = sent + Duration::from_secs_f64(own.max(1e-4));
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

    fn line_dwell(&mut self, line: usize, pixel_dwell_s: f64) {
        self.dwell = Some((line, pixel_dwell_s));
    }

    fn line_lost(&mut self, line: usize) {
        if self.pixelwise {
            self.rescanning = Some(line);
            self.line_sent = None;
        }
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
