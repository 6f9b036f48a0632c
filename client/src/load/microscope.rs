//! One simulated microscope: image after image, each scanned line by line against its session,
//! with disconnects and resumes that check what the server kept.

use std::sync::Arc;
use std::time::{Duration, Instant};

use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use sqdm_learner_client::proto::{self, GridGeometry, SessionConfig};
use sqdm_learner_client::{ClientError, LearnerSession, ScanStream, scan_line};
use tokio::sync::Mutex;

use super::config::LoadConfig;
use super::pixels::pixel_line;
use super::report::Tally;
use super::resume::{ImageState, disconnect, resume};
use crate::learner::LearnerClient;
use crate::plant::{Dip, SimRng};
use crate::step::{self, LineAnswers, Timed};
use crate::surface::{Grid, Surface};

/// The session config of one microscope's image.
fn session_config(
    g: &Grid,
    method: proto::Method,
    max_evaluations: u32,
    id: u64,
    image: u64,
) -> SessionConfig {
    SessionConfig {
        grid: Some(GridGeometry {
            pixels_per_line: g.width as u32,
            lines: g.height as u32,
            pitch_x: g.pitch_x_nm,
            pitch_y: g.pitch_y_nm,
            origin_x: 0.0,
            origin_y: 0.0,
        }),
        dip: proto::Dip::VPlus as i32,
        method: method as i32,
        max_evaluations,
        seed: id,
        label: format!("load-{id}-{image}"),
        ..Default::default()
    }
}

/// One microscope: image after image until `end`.
#[allow(clippy::too_many_arguments)]
pub(super) async fn microscope(
    client: LearnerClient,
    surface: Surface,
    method: proto::Method,
    cfg: LoadConfig,
    id: u64,
    start: Instant,
    end: Instant,
    tally: Arc<Mutex<Tally>>,
) {
    let mut rng = SimRng::seed_from_u64(cfg.seed ^ (id << 32));
    let noise = Normal::new(0.0, cfg.noise_v.max(0.0)).ok();
    let surface_grid = surface.grid;
    // Each image is `lines_per_image` lines of the surface's width; the session's grid too.
    let g = Grid {
        height: cfg.lines_per_image().min(surface_grid.height),
        ..surface_grid
    };
    let reference = surface.reference(Dip::Plus);
    let mut image = 0u64;
    let mut disconnect_at = cfg
        .disconnect_at_s
        .filter(|_| id == 0)
        .map(|s| start + Duration::from_secs_f64(s));
    if cfg.stagger {
        let delay = cfg.image_seconds() * id as f64 / cfg.microscopes as f64;
        let at = (start + Duration::from_secs_f64(delay)).min(end);
        tokio::time::sleep_until(tokio::time::Instant::from_std(at)).await;
    }
    while Instant::now() < end {
        let config = session_config(&g, method, cfg.max_evaluations, id, image);
        let mut session = match LearnerSession::create(client.clone(), config).await {
            Ok(s) => s,
            Err(e) => {
                tally.lock().await.error(e.to_string());
                tokio::time::sleep(Duration::from_millis(200)).await;
                continue;
            }
        };
        let mut st = ImageState {
            id,
            image,
            pixels: (id as usize) < cfg.pixel_microscopes,
            sent: Vec::with_capacity(g.height),
            acked_lines: 0,
            disconnect_at,
        };
        // Successive images scan successive bands of the surface.
        let band = (image as usize * g.height) % (surface_grid.height - g.height + 1);
        image += 1;
        let mut noisy = |line: usize| -> Vec<f64> {
            let row = band + line;
            reference[row * g.width..(row + 1) * g.width]
                .iter()
                .map(|v| v + noise.map(|n| n.sample(&mut rng)).unwrap_or(0.0))
                .collect()
        };
        if let Err(e) = scan_image(&session, &g, &cfg, end, &tally, &mut noisy, &mut st).await {
            tally.lock().await.error(e.to_string());
        }
        disconnect_at = st.disconnect_at;
        let complete = st
            .sent
            .last()
            .is_some_and(|l| l.line_index as usize + 1 == g.height);
        tally.lock().await.images_completed += u64::from(complete);
        // Every acknowledged line should be held (each resume resent what the server lacked).
        // Lines sent but not acknowledged yet may still be in flight, so they are not judged.
        if let Ok(info) = session.info().await {
            let missing = st.acked_lines.saturating_sub(info.lines_received);
            let mut t = tally.lock().await;
            t.lines_missing_at_close += u64::from(missing);
            t.event(serde_json::json!({
                "kind": "image_end", "microscope": id, "image": st.image, "complete": complete,
                "lines_sent": st.sent.len(), "acked_lines": st.acked_lines,
                "lines_held": info.lines_received,
            }));
        }
        // Closing is a courtesy (the server evicts idle sessions); a failure is not counted.
        let _ = session.close().await;
    }
}

/// Streams one image's lines, one every `line_period_s`, until the image or the time is up.
#[allow(clippy::too_many_arguments)]
async fn scan_image(
    session: &LearnerSession,
    g: &Grid,
    cfg: &LoadConfig,
    end: Instant,
    tally: &Mutex<Tally>,
    noisy: &mut impl FnMut(usize) -> Vec<f64>,
    st: &mut ImageState,
) -> Result<(), ClientError> {
    let budget = cfg.budget();
    // A refined prediction after the budget is late: wait for one until 80 % of the rest of the
    // period (the next line goes out on time regardless).
    let wait = budget + 0.8 * (cfg.line_period_s - budget);
    let session = &mut session.open().await?;
    let warm_budget = budget.min(1.0);
    for line in 0..g.height {
        let t_line = Instant::now();
        if t_line >= end {
            break;
        }
        let warm = line < cfg.warmup_lines && line + 1 < g.height;
        // The first line goes whole: no model yet to answer its chunks.
        let pixelwise = st.pixels && !warm && line > 0;
        let values = noisy(line);
        // The last line has no next line to predict.
        let last = line + 1 == g.height;
        let (answers, t_sent) = if pixelwise {
            pixel_line(
                session,
                st,
                line as u32,
                values,
                t_line,
                cfg,
                end,
                last,
                tally,
            )
            .await?
        } else {
            let l = scan_line(line as u32, values, if warm { warm_budget } else { budget });
            st.sent.push(l.clone());
            let until = t_line + Duration::from_secs_f64(if warm { warm_budget } else { wait });
            let answers = match line_step(session, l, last, t_line, until).await {
                Ok(a) => a,
                // A restart or a replica down: re-open and resend what the server lacks; this
                // line counts as missed.
                Err(e) if e.is_transient() => {
                    tally
                        .lock()
                        .await
                        .error(format!("line {line}: {e}; resuming"));
                    resume(session, st, end, tally, "transient").await?;
                    LineAnswers::default()
                }
                Err(e) => return Err(e),
            };
            if !st.pixels && !warm && st.disconnect_due() {
                disconnect(session, cfg, st, line as u32, tally).await;
                resume(session, st, end, tally, "disconnect").await?;
            }
            (answers, t_line)
        };
        st.acked(line as u32, &answers);
        if warm {
            tally.lock().await.warmup += 1;
            let until = t_line + Duration::from_secs_f64(warm_budget);
            tokio::time::sleep_until(tokio::time::Instant::from_std(until.min(end))).await;
            continue;
        }
        let mut t = tally.lock().await;
        t.lines += 1;
        if !last {
            t.predicted += 1;
            let us = |d: Duration| (d.as_micros() as u64).max(1);
            let budget_d = Duration::from_secs_f64(budget);
            let mut on_time = false;
            if let Some(p) = &answers.provisional {
                if let Some(h) = t.provisional.as_mut() {
                    let _ = h.record(us(p.after));
                }
                // The fit before this line, as the server reports it.
                match p.prediction.fit.as_ref().map(|f| f.status()) {
                    Some(proto::FitStatus::Skipped) => t.reported_skipped += 1,
                    Some(proto::FitStatus::Late) => t.reported_late += 1,
                    _ => {}
                }
            }
            match &answers.refined {
                Some(r) => {
                    if let Some(h) = t.refined.as_mut() {
                        let _ = h.record(us(r.after));
                    }
                    if r.after <= budget_d {
                        on_time = true;
                        t.on_time += 1;
                        let slack = budget_d - r.after;
                        if let Some(h) = t.slack.as_mut() {
                            let _ = h.record(us(slack));
                        }
                        // A shared fit ends early by design (its share); a cut one should not.
                        let cut = r
                            .prediction
                            .fit
                            .as_ref()
                            .is_some_and(|f| f.status() == proto::FitStatus::Cut);
                        if cut && slack > budget_d / 20 {
                            t.cut_early += 1;
                            if t.cut_early_samples.len() < 5 {
                                let why = r.prediction.fit.as_ref().map_or("", |f| &f.reason);
                                let ms = slack.as_secs_f64() * 1e3;
                                t.cut_early_samples.push(format!("slack {ms:.1} ms: {why}"));
                            }
                        }
                    } else {
                        t.late += 1;
                    }
                    if let Some(f) = &r.prediction.fit {
                        if let Some(h) = t.evals.as_mut() {
                            let _ = h.record(u64::from(f.evaluations) + 1);
                        }
                        if f.status() == proto::FitStatus::Shared {
                            t.shared += 1;
                        }
                    }
                }
                None => t.missing += 1,
            }
            if let Some(e) = &answers.rejected {
                t.error(format!("line {} rejected: {}", e.line_index, e.message));
            }
            let ms = |a: &Option<Timed>| a.as_ref().map(|p| p.after.as_secs_f64() * 1e3);
            t.event(serde_json::json!({
                "kind": "line", "microscope": st.id, "image": st.image, "line": line,
                "pixelwise": pixelwise, "provisional_ms": ms(&answers.provisional),
                "refined_ms": ms(&answers.refined), "on_time": on_time,
                "sent_after_ms": (t_sent - t_line).as_secs_f64() * 1e3,
            }));
        }
        drop(t);
        let next = t_line + Duration::from_secs_f64(cfg.line_period_s);
        tokio::time::sleep_until(tokio::time::Instant::from_std(next.min(end))).await;
    }
    Ok(())
}

/// Sends one line and waits for the next line's answers until `until`.
async fn line_step(
    session: &mut ScanStream,
    l: proto::ScanLine,
    last: bool,
    t_line: Instant,
    until: Instant,
) -> Result<LineAnswers, ClientError> {
    let target = l.line_index + 1;
    session.send_line(l).await?;
    if last {
        return Ok(LineAnswers::default());
    }
    step::answers(session, target, t_line, until).await
}
