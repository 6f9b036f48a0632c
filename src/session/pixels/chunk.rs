//! A chunk's checks: each violation is [`SessionError::Invalid`] naming the field (nothing is
//! stored); over the server's chunk rate it is [`SessionError::RateLimited`].

use std::time::Instant;

use super::super::config::SessionDefaults;
use super::super::error::{SessionError, invalid};
use super::super::line::{MAX_ABS_VOLTS, check_dwell, check_feedforward};
use super::super::rate::TokenBucket;
use super::super::spec::SessionSpec;
use super::model::{has_pixel_path, no_pixel_path};
use super::{PixelState, PixelsInput};

impl PixelState {
    /// A chunk's checks against the grid and the line in progress (nothing stored).
    pub(super) fn check_chunk(
        &self,
        spec: &SessionSpec,
        c: &PixelsInput,
    ) -> Result<(), SessionError> {
        let g = &spec.grid;
        if !has_pixel_path(spec.method) {
            return Err(no_pixel_path(spec.method));
        }
        if c.line_index >= g.lines {
            return Err(invalid(format!(
                "pixels.line_index must be < config.grid.lines ({}), got {}",
                g.lines, c.line_index
            )));
        }
        let n = g.pixels_per_line as usize;
        check_dwell("pixels.pixel_dwell_s", c.pixel_dwell_s)?;
        if c.values.is_empty() {
            return Err(invalid("pixels.values is empty: send at least one pixel"));
        }
        let end = c.first_pixel as usize + c.values.len();
        if end > n {
            return Err(invalid(format!(
                "pixels.values: pixels {}..{end} go beyond the line's end ({n} pixels)",
                c.first_pixel
            )));
        }
        match self.line.as_ref().map(|l| (l.index, &l.values)) {
            Some((i, _)) if i != c.line_index => {
                return Err(invalid(format!(
                    "pixels.line_index is {}, but line {i} is in progress: finish it (or send it \
                     as a `line`) first",
                    c.line_index
                )));
            }
            Some((_, v)) if (c.first_pixel as usize) < v.len() => {
                return Err(invalid(format!(
                    "pixels.first_pixel {} overlaps pixels already received (the line has {})",
                    c.first_pixel,
                    v.len()
                )));
            }
            Some((_, v)) if c.first_pixel as usize > v.len() => {
                return Err(invalid(format!(
                    "pixels.first_pixel {} is out of order: expected {}",
                    c.first_pixel,
                    v.len()
                )));
            }
            None if c.first_pixel != 0 => {
                return Err(invalid(format!(
                    "pixels.first_pixel must be 0 to start line {}, got {}",
                    c.line_index, c.first_pixel
                )));
            }
            _ => {}
        }
        if let Some(i) = c.values.iter().position(|v| !v.is_finite()) {
            return Err(invalid(format!(
                "pixels.values[{i}] is {}, values must be finite",
                c.values[i]
            )));
        }
        if let Some(i) = c.values.iter().position(|v| v.abs() > MAX_ABS_VOLTS) {
            return Err(invalid(format!(
                "pixels.values[{i}] is {:e} V, outside the physical range [-{MAX_ABS_VOLTS}, {MAX_ABS_VOLTS}] V",
                c.values[i]
            )));
        }
        if !c.valid.is_empty() && c.valid.len() != c.values.len() {
            return Err(invalid(format!(
                "pixels.valid has {} entries, expected 0 (all valid) or {} (one per value)",
                c.valid.len(),
                c.values.len()
            )));
        }
        check_feedforward(
            "pixels.feedforward",
            &c.feedforward,
            c.values.len(),
            "not sent",
        )?;
        if let Some(l) = &self.line
            && l.feedforward.is_some() == c.feedforward.is_empty()
        {
            return Err(invalid(format!(
                "pixels.feedforward: send it on every chunk of line {} or on none (its earlier \
                 chunks {} it)",
                l.index,
                if l.feedforward.is_some() {
                    "had"
                } else {
                    "did not have"
                }
            )));
        }
        if !(0.0..=86_400.0).contains(&c.budget_seconds) {
            return Err(invalid(format!(
                "pixels.budget_seconds must be in [0, 86400], got {}",
                c.budget_seconds
            )));
        }
        Ok(())
    }

    /// Token bucket: `defaults.max_chunks_per_second` sustained, a second's worth of burst.
    pub(super) fn take_chunk_token(
        &mut self,
        now: Instant,
        defaults: &SessionDefaults,
    ) -> Result<(), SessionError> {
        let rate = defaults.max_chunks_per_second;
        if rate <= 0.0 {
            return Ok(());
        }
        let bucket = self
            .bucket
            .get_or_insert_with(|| TokenBucket::full(rate, now));
        if !bucket.take(now, rate, rate) {
            return Err(SessionError::RateLimited(format!(
                "pixels: more than {rate} chunks per second on this session"
            )));
        }
        Ok(())
    }
}
