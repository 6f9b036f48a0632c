//! What a session's stream carries: the events, the channel they go down, what `open` reports.

use tokio::sync::mpsc;

use super::ServiceError;
use crate::session::{LinePrediction, PixelPrediction};

/// What a session's stream carries, in order.
#[derive(Debug, Clone, PartialEq)]
pub enum StreamEvent {
    /// The stream is bound to the session.
    Opened(Opened),
    /// A line's provisional prediction of the next line.
    Provisional(LinePrediction),
    /// A fit's refined prediction of the next line.
    Refined(LinePrediction),
    /// A pixel chunk's prediction of the rest of its line and the next line.
    Pixels(PixelPrediction),
    /// The grid's last line is stored: there is no next line to predict.
    LastLine {
        /// The line.
        line_index: u32,
        /// Distinct lines held.
        lines_received: u32,
        /// The model version after the line.
        model_version: u64,
    },
    /// A line was refused or gave no prediction; the stream carries on.
    LineError {
        /// The line (0 when the request named none).
        line_index: u32,
        /// Why.
        error: ServiceError,
    },
    /// The stream ends with this error.
    End(ServiceError),
}

/// Where a session's stream events go.
pub type Subscriber = mpsc::Sender<StreamEvent>;

/// What `open` on a stream reports back.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Opened {
    /// The session id.
    pub session_id: String,
    /// Lines the session holds.
    pub lines_received: u32,
    /// Highest line index received, -1 if none.
    pub last_line_index: i32,
    /// The line the pixel path holds a part of and the pixels of it held (`None`: no line in
    /// progress): where a reconnecting client resends its chunks from.
    pub line_in_progress: Option<(u32, u32)>,
    /// The grid's pixels per line.
    pub pixels_per_line: u32,
}
