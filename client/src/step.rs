//! The simulation's step on a learner's Scan stream: a line sent with its budget, and the next
//! line's predictions awaited until the budget has passed (the backward scan), each timed from
//! the send.

use std::time::{Duration, Instant};

use sqdm_learner_client::proto::{self, PredictionKind};
use sqdm_learner_client::{ClientError, ScanStream};

/// A prediction and when it arrived, measured from the moment its line was sent.
#[derive(Clone, Debug, PartialEq)]
pub struct Timed {
    /// From sending the line to receiving this.
    pub after: Duration,
    /// The prediction.
    pub prediction: proto::LinePrediction,
}

/// What the server answered about one line before the deadline.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LineAnswers {
    /// The provisional prediction of the next line, if it came in time.
    pub provisional: Option<Timed>,
    /// The refined prediction, if it came in time (waiting stops at it).
    pub refined: Option<Timed>,
    /// The line was rejected (waiting stops at it: no prediction will follow).
    pub rejected: Option<proto::ScanError>,
}

impl LineAnswers {
    /// The best prediction: the refined one, else the provisional one.
    pub fn best(&self) -> Option<&Timed> {
        self.refined.as_ref().or(self.provisional.as_ref())
    }
}

/// Waits for the predictions of `target_line` until `deadline`: the provisional one, then the
/// refined one (it ends the wait), each timed from `sent`. A rejection of the line ends the wait
/// too and is reported in [`LineAnswers::rejected`], not as an error.
pub async fn answers(
    stream: &mut ScanStream,
    target_line: u32,
    sent: Instant,
    deadline: Instant,
) -> Result<LineAnswers, ClientError> {
    let mut a = LineAnswers::default();
    loop {
        let p = match stream.next_prediction(target_line, deadline).await {
            Ok(Some(p)) => p,
            Ok(None) => break,
            Err(ClientError::LineRejected {
                line_index,
                code,
                message,
            }) => {
                a.rejected = Some(proto::ScanError {
                    code: code as u32,
                    message,
                    line_index,
                });
                break;
            }
            Err(e) => return Err(e),
        };
        let timed = Timed {
            after: sent.elapsed(),
            prediction: p,
        };
        if timed.prediction.kind() == PredictionKind::Refined {
            a.refined = Some(timed);
            break;
        }
        a.provisional = Some(timed);
    }
    Ok(a)
}

/// Sends `line` with its budget and waits for the next line's predictions until the budget has
/// passed (wall clock, from just before sending).
pub async fn line_with_deadline(
    stream: &mut ScanStream,
    line: proto::ScanLine,
) -> Result<LineAnswers, ClientError> {
    let sent = Instant::now();
    let deadline = sent + Duration::from_secs_f64(line.budget_seconds.max(0.0));
    let target = line.line_index + 1;
    stream.send_line(line).await?;
    answers(stream, target, sent, deadline).await
}
