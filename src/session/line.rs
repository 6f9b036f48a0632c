//! Scan lines: as a client sent them ([`LineInput`]) and as the session keeps them
//! ([`ScanLine`], checked against the grid).

use std::time::Duration;

use super::config::{Grid, SessionDefaults};
use super::error::{SessionError, invalid};

/// Longest fit budget a line may ask for, seconds (a day).
const MAX_BUDGET_SECONDS: f64 = 86_400.0;

/// A forward-scan line as a transport decoded it, unchecked.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LineInput {
    /// Line index in the grid.
    pub index: u32,
    /// One value per pixel.
    pub values: Vec<f64>,
    /// One flag per pixel, or empty (all valid).
    pub valid: Vec<bool>,
    /// Fit budget, seconds; 0 = the server's default.
    pub budget_seconds: f64,
    /// The feedforward the line was scanned with, V per pixel; empty = the mean last served.
    pub feedforward: Vec<f64>,
    /// The pixel dwell the line was measured at, s; 0 = the session's.
    pub pixel_dwell_s: f64,
}

/// One received forward-scan line, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanLine {
    /// Line index in the grid.
    pub index: u32,
    /// One value per pixel, finite.
    pub values: Vec<f64>,
    /// One flag per pixel.
    pub valid: Vec<bool>,
    /// Fit budget (the backward-scan time).
    pub budget: Duration,
    /// The feedforward the client says it scanned the line with (finite, one per pixel), or
    /// empty: the mean the server last served for it. Not persisted (only the lag correction of
    /// the live session uses it).
    pub feedforward: Vec<f64>,
    /// The pixel dwell the line was measured at, s, when the client gave one (else the
    /// session's): the lag correction of this line uses it. Not persisted, as `feedforward`.
    pub pixel_dwell_s: Option<f64>,
}

/// Largest |V| a line may carry. A dip position is a bias voltage, a few volts in any SQDM;
/// far outside that a value is a client's unit or encoding error, and near f64's range (~1e154)
/// the GP's squares overflow: such input is INVALID_ARGUMENT, never a server fault.
pub const MAX_ABS_VOLTS: f64 = 100.0;

/// Checks a line against the grid. Errors name the field and, for a bad value, the pixel.
pub fn check_line(
    grid: &Grid,
    line: LineInput,
    defaults: &SessionDefaults,
) -> Result<ScanLine, SessionError> {
    if line.index >= grid.lines {
        return Err(invalid(format!(
            "line.line_index must be < config.grid.lines ({}), got {}",
            grid.lines, line.index
        )));
    }
    let n = grid.pixels_per_line as usize;
    if line.values.len() != n {
        return Err(invalid(format!(
            "line.values has {} entries, expected {n}",
            line.values.len()
        )));
    }
    if let Some(i) = line.values.iter().position(|v| !v.is_finite()) {
        return Err(invalid(format!(
            "line.values[{i}] is {}, values must be finite",
            line.values[i]
        )));
    }
    if let Some(i) = line.values.iter().position(|v| v.abs() > MAX_ABS_VOLTS) {
        return Err(invalid(format!(
            "line.values[{i}] is {:e} V, outside the physical range [-{MAX_ABS_VOLTS}, {MAX_ABS_VOLTS}] V",
            line.values[i]
        )));
    }
    let valid = if line.valid.is_empty() {
        vec![true; n]
    } else if line.valid.len() == n {
        line.valid
    } else {
        return Err(invalid(format!(
            "line.valid has {} entries, expected 0 (all valid) or {n}",
            line.valid.len()
        )));
    };
    let budget = if line.budget_seconds == 0.0 {
        defaults.budget
    } else if line.budget_seconds > 0.0 && line.budget_seconds <= MAX_BUDGET_SECONDS {
        Duration::from_secs_f64(line.budget_seconds)
    } else {
        return Err(invalid(format!(
            "line.budget_seconds must be in [0, 86400], got {}",
            line.budget_seconds
        )));
    };
    check_feedforward("line.feedforward", &line.feedforward, n, "the served mean")?;
    let pixel_dwell_s = check_dwell("line.pixel_dwell_s", line.pixel_dwell_s)?;
    Ok(ScanLine {
        index: line.index,
        values: line.values,
        valid,
        budget,
        feedforward: line.feedforward,
        pixel_dwell_s,
    })
}

/// Longest pixel dwell a line may say it was measured at, s (an hour, as the config's).
pub const MAX_LINE_DWELL_S: f64 = 3600.0;

/// A line's or a chunk's pixel dwell: 0 = the session's (`None`), else in (0, 3600] s; errors
/// name `field`.
pub(super) fn check_dwell(field: &str, dwell: f64) -> Result<Option<f64>, SessionError> {
    if dwell == 0.0 {
        Ok(None)
    } else if dwell > 0.0 && dwell <= MAX_LINE_DWELL_S {
        Ok(Some(dwell))
    } else {
        Err(invalid(format!(
            "{field} must be 0 (the session's) or in (0, {MAX_LINE_DWELL_S}] s, got {dwell}"
        )))
    }
}

/// A line's or a chunk's optional feedforward (the V_FF each pixel was measured with): empty
/// (`empty_means` says what the server then uses) or one finite value per value, within the
/// physical range; errors name `field`.
pub(super) fn check_feedforward(
    field: &str,
    ff: &[f64],
    n: usize,
    empty_means: &str,
) -> Result<(), SessionError> {
    if !ff.is_empty() && ff.len() != n {
        return Err(invalid(format!(
            "{field} has {} entries, expected 0 ({empty_means}) or {n} (one per value)",
            ff.len()
        )));
    }
    if let Some(i) = ff
        .iter()
        .position(|v| !v.is_finite() || v.abs() > MAX_ABS_VOLTS)
    {
        return Err(invalid(format!(
            "{field}[{i}] is {:e} V: it must be finite and within [-{MAX_ABS_VOLTS}, \
             {MAX_ABS_VOLTS}] V",
            ff[i]
        )));
    }
    Ok(())
}
