//! A line streamed as pixel chunks over the forward scan, and what a chunk's answer says about
//! the pixels the server holds.

use std::time::{Duration, Instant};

use sqdm_learner_client::proto;
use sqdm_learner_client::{ClientError, ScanEvent, ScanStream, scan_line};
use tokio::sync::Mutex;

use super::config::LoadConfig;
use super::report::Tally;
use super::resume::{ImageState, disconnect, resume};
use crate::step::{self, LineAnswers};

/// The answer to one pixel chunk.
enum PixelAck {
    /// Its `PixelPrediction` came.
    Answered,
    /// A `ScanError` about its line came instead.
    Rejected(proto::ScanError),
    /// Neither before the deadline.
    TimedOut,
}

/// Waits for the `PixelPrediction` that says the server holds pixels `..end` of `line`.
async fn pixel_ack(
    session: &mut ScanStream,
    line: u32,
    end: u32,
    deadline: Instant,
) -> Result<PixelAck, ClientError> {
    while let Some(ev) = session.next_event(deadline).await? {
        match ev {
            ScanEvent::Pixels(p) if p.line_index == line && p.first_pixel == end => {
                return Ok(PixelAck::Answered);
            }
            ScanEvent::Error(e) if e.line_index == line => return Ok(PixelAck::Rejected(e)),
            _ => {}
        }
    }
    Ok(PixelAck::TimedOut)
}

/// Pixels of its line in progress the server says it holds, from the refusal of a chunk after
/// a resume (`None` if the refusal is about something else).
fn pixels_held(message: &str) -> Option<usize> {
    if message.contains("must be 0 to start line") {
        return Some(0);
    }
    let (_, rest) = message.split_once("out of order: expected ")?;
    rest.split(|c: char| !c.is_ascii_digit())
        .next()?
        .parse()
        .ok()
}

/// Streams `line` as chunks over the forward scan (the period minus the budget) from `t_line`,
/// each awaiting its answer until the next is due; the chunk that completes the line carries
/// the budget. Then waits for the next line's answers as a line does. After a resume mid-line,
/// the next chunk's answer says whether the server kept the line's pixels; if it did not, the
/// acknowledged ones are counted lost and the line is completed as one `ScanLine`. Returns the
/// answers and when the line was completed.
#[allow(clippy::too_many_arguments)]
pub(super) async fn pixel_line(
    session: &mut ScanStream,
    st: &mut ImageState,
    line: u32,
    values: Vec<f64>,
    t_line: Instant,
    cfg: &LoadConfig,
    end: Instant,
    last_line: bool,
    tally: &Mutex<Tally>,
) -> Result<(LineAnswers, Instant), ClientError> {
    let budget = cfg.budget();
    let n = values.len();
    let size = cfg.pixel_chunk.clamp(1, n.max(1));
    let chunks = n.div_ceil(size).max(1);
    let dt = Duration::from_secs_f64((cfg.line_period_s - budget).max(0.0) / chunks as f64);
    let whole_line = scan_line(line, values.clone(), budget);
    let (mut first, mut acked, mut j) = (0usize, 0usize, 0u32);
    // Set after a resume mid-line: the next chunk's answer tells what the server kept.
    let mut probing = false;
    let mut whole = false;
    let mut t_sent = t_line;
    while first < n {
        let due = t_line + dt * j;
        tokio::time::sleep_until(tokio::time::Instant::from_std(due)).await;
        let stop = (first + size).min(n);
        let last = stop == n;
        if last {
            // Complete from here on: a resume resends it whole if the server lacks it.
            st.sent.push(whole_line.clone());
        }
        let chunk = proto::ScanPixels {
            line_index: line,
            first_pixel: first as u32,
            values: values[first..stop].to_vec(),
            budget_seconds: if last { budget } else { 0.0 },
            ..Default::default()
        };
        t_sent = Instant::now();
        tally.lock().await.pixel_chunks += 1;
        // Until the next chunk is due, and at least one chunk period after this one was sent
        // (after a resume the schedule is behind: an answer must still get its time, or the
        // refusal of a chunk would be read as the answer to a later one).
        let deadline = if last {
            t_sent + Duration::from_secs_f64(budget)
        } else {
            (due + dt).max(t_sent + dt)
        };
        let answer = match session.send_pixels(chunk).await {
            Ok(()) => pixel_ack(session, line, stop as u32, deadline).await,
            Err(e) => Err(e),
        };
        match answer {
            Ok(PixelAck::Answered) => {
                probing = false;
                acked = stop;
                let mut t = tally.lock().await;
                t.pixel_answered += 1;
                if let Some(h) = t.pixel_latency.as_mut() {
                    let _ = h.record((t_sent.elapsed().as_micros() as u64).max(1));
                }
            }
            Ok(PixelAck::Rejected(e)) => {
                let held = if probing {
                    pixels_held(&e.message)
                } else {
                    None
                };
                let mut t = tally.lock().await;
                if let Some(held) = held {
                    let lost = acked.saturating_sub(held);
                    t.pixels_lost += lost as u64;
                    t.event(serde_json::json!({
                        "kind": "pixels_after_resume", "microscope": st.id, "image": st.image,
                        "line": line, "acked": acked, "held": held, "lost": lost,
                    }));
                } else {
                    t.error(format!(
                        "line {line} pixels {first}..{stop} rejected: {}",
                        e.message
                    ));
                }
                drop(t);
                if probing || last {
                    // The server lacks the line's start: finish it as one line.
                    whole = !last;
                    probing = false;
                    if whole {
                        break;
                    }
                }
            }
            Ok(PixelAck::TimedOut) => {}
            Err(e) if e.is_transient() => {
                tally
                    .lock()
                    .await
                    .error(format!("line {line} pixels {first}..{stop}: {e}; resuming"));
                resume(session, st, end, tally, "transient").await?;
                probing = !last;
            }
            Err(e) => return Err(e),
        }
        if !last && j + 1 == chunks as u32 / 2 && st.disconnect_due() {
            disconnect(session, cfg, st, line, tally).await;
            resume(session, st, end, tally, "disconnect").await?;
            probing = true;
        }
        first = stop;
        j += 1;
    }
    if whole {
        let due = t_line + dt * (chunks as u32 - 1);
        tokio::time::sleep_until(tokio::time::Instant::from_std(due)).await;
        st.sent.push(whole_line.clone());
        t_sent = Instant::now();
        session.send_line(whole_line).await?;
    }
    // Wait as a line does: until 80 % of what is left of the period after the budget.
    let next = t_line + Duration::from_secs_f64(cfg.line_period_s);
    let after_budget = t_sent + Duration::from_secs_f64(budget);
    let until = after_budget + next.saturating_duration_since(after_budget).mul_f64(0.8);
    let answers = if last_line {
        LineAnswers::default()
    } else {
        match step::answers(session, line + 1, t_sent, until).await {
            Ok(a) => a,
            Err(e) if e.is_transient() => {
                tally
                    .lock()
                    .await
                    .error(format!("line {line}: {e}; resuming"));
                resume(session, st, end, tally, "transient").await?;
                LineAnswers::default()
            }
            Err(e) => return Err(e),
        }
    };
    Ok((answers, t_sent))
}
