//! What one image's scan knows of the server's copy, and the disconnect and resume that check it:
//! acknowledged lines and pixels the server no longer holds are counted lost.

use std::time::{Duration, Instant};

use sqdm_learner_client::proto;
use sqdm_learner_client::{ClientError, ReconnectPolicy, ScanStream};
use tokio::sync::Mutex;

use super::config::LoadConfig;
use super::report::Tally;
use crate::step::LineAnswers;

/// What one image's scan knows of the server's copy, to tell lost data from resent data.
pub(super) struct ImageState {
    pub(super) id: u64,
    pub(super) image: u64,
    /// Whether counted lines go out as pixel chunks.
    pub(super) pixels: bool,
    /// Lines sent so far (a resume resends those past what the server holds).
    pub(super) sent: Vec<proto::ScanLine>,
    /// Every line below this was acknowledged (a prediction of the next line came).
    pub(super) acked_lines: u32,
    /// When this microscope drops its stream once; taken when done.
    pub(super) disconnect_at: Option<Instant>,
}

impl ImageState {
    pub(super) fn acked(&mut self, line: u32, answers: &LineAnswers) {
        if answers.provisional.is_some() || answers.refined.is_some() {
            self.acked_lines = self.acked_lines.max(line + 1);
        }
    }

    /// Whether the deliberate disconnect is due now (true once).
    pub(super) fn disconnect_due(&mut self) -> bool {
        let due = self.disconnect_at.is_some_and(|t| Instant::now() >= t);
        if due {
            self.disconnect_at = None;
        }
        due
    }
}

/// Drops the session's stream (the server sees the client go) and waits `disconnect_for_s`.
pub(super) async fn disconnect(
    stream: &mut ScanStream,
    cfg: &LoadConfig,
    st: &ImageState,
    line: u32,
    tally: &Mutex<Tally>,
) {
    stream.disconnect();
    tally.lock().await.event(serde_json::json!({
        "kind": "disconnect", "microscope": st.id, "image": st.image, "line": line,
        "for_s": cfg.disconnect_for_s,
    }));
    tokio::time::sleep(Duration::from_secs_f64(cfg.disconnect_for_s)).await;
}

/// Re-opens the stream with bounded backoff (until the run's end) and resends the lines the
/// server lacks; counts acknowledged lines it no longer held.
pub(super) async fn resume(
    session: &mut ScanStream,
    st: &ImageState,
    end: Instant,
    tally: &Mutex<Tally>,
    why: &str,
) -> Result<proto::ScanOpened, ClientError> {
    let policy = ReconnectPolicy {
        deadline: end
            .saturating_duration_since(Instant::now())
            .max(Duration::from_secs(1)),
        max_attempts: u32::MAX,
        ..ReconnectPolicy::default()
    };
    let opened = session.resume(&policy, &st.sent).await?;
    let lost = st.acked_lines.saturating_sub(opened.lines_received);
    let mut t = tally.lock().await;
    t.resumes += 1;
    t.lines_lost += u64::from(lost);
    t.event(serde_json::json!({
        "kind": "resume", "microscope": st.id, "image": st.image, "why": why,
        "lines_received": opened.lines_received, "acked_lines": st.acked_lines,
        "lines_lost": lost, "lines_sent": st.sent.len(),
    }));
    Ok(opened)
}
