//! What a [`ScanStream`](crate::ScanStream) keeps of its pixel chunks so that a resumed stream loses none
//! (the protocol's rule, `ScanOpened` in the proto): the chunks of the line in progress, as one
//! coalesced partial line, until the line is complete; then that line, until the server
//! acknowledges it. After a re-open the server's `ScanOpened` says what it holds, and
//! [`PixelBuffer::resend`] gives what it lacks.
//!
//! Coalescing is exact: the server pushes a chunk's pixels one by one into its pixel model, and
//! undoes the ESC's lag causally, so pixels `a..c` sent as one chunk leave the model as chunks
//! `a..b` and `b..c` do (only the answers differ: one prediction instead of two).

use sqdm_proto as proto;

/// The largest |V| the server accepts (a chunk beyond it is refused, so it is not kept).
const MAX_ABS_VOLTS: f64 = 100.0;

/// The line in progress as sent so far.
#[derive(Clone, Debug, Default, PartialEq)]
pub(super) struct PartialLine {
    pub(super) line_index: u32,
    pub(super) values: Vec<f64>,
    /// One flag per value (all `true` unless a chunk sent a mask).
    pub(super) valid: Vec<bool>,
    /// Some chunk sent a mask.
    masked: bool,
    /// One per value when the chunks carry it (every chunk of a line or none).
    pub(super) feedforward: Vec<f64>,
    /// Of the latest chunk.
    budget_seconds: f64,
    no_prediction: bool,
    /// The line's pixel dwell (its chunks'; 0 = the session's).
    pixel_dwell_s: f64,
}

impl PartialLine {
    /// Pixels `from..` as one chunk (`None` if there are none).
    fn chunk_from(&self, from: usize) -> Option<proto::ScanPixels> {
        (from < self.values.len()).then(|| proto::ScanPixels {
            line_index: self.line_index,
            first_pixel: from as u32,
            values: self.values[from..].to_vec(),
            valid: if self.masked {
                self.valid[from..].to_vec()
            } else {
                Vec::new()
            },
            no_prediction: self.no_prediction,
            budget_seconds: self.budget_seconds,
            feedforward: self.feedforward.get(from..).unwrap_or_default().to_vec(),
            pixel_dwell_s: self.pixel_dwell_s,
        })
    }

    fn into_line(self) -> proto::ScanLine {
        proto::ScanLine {
            line_index: self.line_index,
            values: self.values,
            valid: if self.masked { self.valid } else { Vec::new() },
            budget_seconds: self.budget_seconds,
            feedforward: self.feedforward,
            pixel_dwell_s: self.pixel_dwell_s,
        }
    }
}

/// What to send again after a re-open, in this order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Resend {
    /// A line completed by chunks that the server may lack (sent as a `line`).
    pub line: Option<proto::ScanLine>,
    /// The pixels of the line in progress the server lacks, as one chunk.
    pub chunk: Option<proto::ScanPixels>,
}

/// The chunks a session keeps for a resume.
#[derive(Clone, Debug, Default)]
pub(super) struct PixelBuffer {
    /// The line in progress.
    pub(super) partial: Option<PartialLine>,
    /// The last line completed by chunks, until its acknowledgement.
    completed: Option<PartialLine>,
}

/// Whether the server would take `c` by its content (a chunk it refuses for its content is
/// not stored there, so it is not kept here either).
fn acceptable(c: &proto::ScanPixels) -> bool {
    let n = c.values.len();
    n > 0
        && c.values
            .iter()
            .all(|v| v.is_finite() && v.abs() <= MAX_ABS_VOLTS)
        && (c.valid.is_empty() || c.valid.len() == n)
        && (c.feedforward.is_empty()
            || (c.feedforward.len() == n
                && c.feedforward
                    .iter()
                    .all(|v| v.is_finite() && v.abs() <= MAX_ABS_VOLTS)))
        && (0.0..=86_400.0).contains(&c.budget_seconds)
}

impl PixelBuffer {
    /// Notes a chunk about to be sent; `pixels_per_line` (from `ScanOpened`) tells when it
    /// completes its line.
    pub(super) fn sent(&mut self, c: &proto::ScanPixels, pixels_per_line: u32) {
        if !acceptable(c) {
            return;
        }
        if pixels_per_line > 0 && c.first_pixel as usize + c.values.len() > pixels_per_line as usize
        {
            return; // beyond the line's end
        }
        let p = match self.partial.as_mut() {
            Some(p) if p.line_index == c.line_index && p.values.len() == c.first_pixel as usize => {
                if p.feedforward.is_empty() != c.feedforward.is_empty() {
                    return; // refused by the server: feedforward on every chunk or none
                }
                p
            }
            // The server refuses a chunk of another line while one is in progress, and any
            // chunk that leaves a gap or overlaps.
            Some(_) => return,
            None if c.first_pixel != 0 => return,
            None => self.partial.insert(PartialLine {
                line_index: c.line_index,
                ..PartialLine::default()
            }),
        };
        p.values.extend_from_slice(&c.values);
        if c.valid.is_empty() {
            p.valid.extend(std::iter::repeat_n(true, c.values.len()));
        } else {
            p.masked = true;
            p.valid.extend_from_slice(&c.valid);
        }
        p.feedforward.extend_from_slice(&c.feedforward);
        p.budget_seconds = c.budget_seconds;
        p.pixel_dwell_s = c.pixel_dwell_s;
        p.no_prediction = c.no_prediction;
        if p.values.len() == pixels_per_line as usize {
            self.completed = self.partial.take();
        }
    }

    /// A `line` message for `index` replaces the pixels sent for it (the server does the same).
    pub(super) fn line_sent(&mut self, index: u32) {
        if self.partial.as_ref().is_some_and(|p| p.line_index == index) {
            self.partial = None;
        }
        if self
            .completed
            .as_ref()
            .is_some_and(|p| p.line_index == index)
        {
            self.completed = None;
        }
    }

    /// The server acknowledged line `index` (it is stored): its chunks are no longer needed.
    pub(super) fn acknowledged(&mut self, index: u32) {
        if self
            .completed
            .as_ref()
            .is_some_and(|p| p.line_index == index)
        {
            self.completed = None;
        }
    }

    /// What the server that answered `opened` lacks: the completed, unacknowledged line unless
    /// the server holds it (`lines_received` past it in a forward scan; a rescan whose
    /// acknowledgement was lost is sent again, the same data), and the pixels of the line in
    /// progress from `pixels_received` if the server holds a part of it, else from pixel 0.
    pub(super) fn resend(&mut self, opened: &proto::ScanOpened) -> Resend {
        let line = self.completed.take().map(PartialLine::into_line);
        let chunk = self.partial.as_ref().and_then(|p| {
            let from = if opened.line_in_progress == p.line_index as i32 {
                opened.pixels_received as usize
            } else {
                0
            };
            p.chunk_from(from)
        });
        // The resent line is acknowledged like any other: keep it until then.
        if let Some(l) = &line {
            self.completed = Some(PartialLine {
                line_index: l.line_index,
                values: l.values.clone(),
                valid: if l.valid.is_empty() {
                    vec![true; l.values.len()]
                } else {
                    l.valid.clone()
                },
                masked: !l.valid.is_empty(),
                feedforward: l.feedforward.clone(),
                budget_seconds: l.budget_seconds,
                no_prediction: false,
                pixel_dwell_s: l.pixel_dwell_s,
            });
        }
        Resend { line, chunk }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(line: u32, first: u32, values: &[f64]) -> proto::ScanPixels {
        proto::ScanPixels {
            line_index: line,
            first_pixel: first,
            values: values.to_vec(),
            ..Default::default()
        }
    }

    fn opened(in_progress: i32, held: u32) -> proto::ScanOpened {
        proto::ScanOpened {
            line_in_progress: in_progress,
            pixels_received: held,
            pixels_per_line: 6,
            ..Default::default()
        }
    }

    #[test]
    fn the_line_in_progress_is_resent_from_what_the_server_holds() {
        let mut b = PixelBuffer::default();
        b.sent(&chunk(3, 0, &[0.1, 0.2]), 6);
        let mut masked = chunk(3, 2, &[0.3, 0.4]);
        masked.valid = vec![true, false];
        b.sent(&masked, 6);
        // A gap and a non-finite value would be refused by the server: not kept.
        b.sent(&chunk(3, 5, &[0.9]), 6);
        b.sent(&chunk(3, 4, &[f64::NAN]), 6);
        // The server holds 3 pixels of line 3: pixel 3 on.
        let r = b.resend(&opened(3, 3));
        assert_eq!(r.line, None);
        let c = r.chunk.unwrap();
        assert_eq!((c.line_index, c.first_pixel), (3, 3));
        assert_eq!((c.values, c.valid), (vec![0.4], vec![false]));
        // A restarted server holds none of it: from pixel 0, the mask as sent.
        let c = b.resend(&opened(-1, 0)).chunk.unwrap();
        assert_eq!(c.first_pixel, 0);
        assert_eq!(c.values, vec![0.1, 0.2, 0.3, 0.4]);
        assert_eq!(c.valid, vec![true, true, true, false]);
        // Everything held: nothing to send.
        assert_eq!(b.resend(&opened(3, 4)), Resend::default());
    }

    #[test]
    fn a_completed_line_is_kept_until_acknowledged_and_resent_as_a_line() {
        let mut b = PixelBuffer::default();
        b.sent(&chunk(1, 0, &[0.1, 0.2, 0.3]), 6);
        let mut last = chunk(1, 3, &[0.4, 0.5, 0.6]);
        last.budget_seconds = 2.5;
        b.sent(&last, 6);
        assert_eq!(b.partial, None);
        let r = b.resend(&opened(-1, 0));
        let l = r.line.unwrap();
        assert_eq!((l.line_index, l.budget_seconds), (1, 2.5));
        assert_eq!(l.values, vec![0.1, 0.2, 0.3, 0.4, 0.5, 0.6]);
        assert!(l.valid.is_empty());
        assert_eq!(r.chunk, None);
        // Resent, still unacknowledged: resent again on the next re-open.
        assert!(b.resend(&opened(-1, 0)).line.is_some());
        b.acknowledged(1);
        assert_eq!(b.resend(&opened(-1, 0)), Resend::default());
        // A `line` message replaces the chunks of its line.
        b.sent(&chunk(2, 0, &[0.1]), 6);
        b.line_sent(2);
        assert_eq!(b.resend(&opened(-1, 0)), Resend::default());
    }

    #[test]
    fn feedforward_travels_with_the_pixels_and_a_mixed_chunk_is_not_kept() {
        let mut b = PixelBuffer::default();
        let mut c = chunk(0, 0, &[0.1, 0.2]);
        c.feedforward = vec![0.0, 0.05];
        b.sent(&c, 6);
        b.sent(&chunk(0, 2, &[0.3]), 6); // no feedforward: the server refuses it
        let mut c = chunk(0, 2, &[0.3]);
        c.feedforward = vec![0.1];
        b.sent(&c, 6);
        let c = b.resend(&opened(0, 1)).chunk.unwrap();
        assert_eq!((c.first_pixel, c.values.len()), (1, 2));
        assert_eq!(c.feedforward, vec![0.05, 0.1]);
    }
}
