//! The last check of every value the session serves.
//!
//! A served mean ends up on a real instrument's bias. However the GP, the lag correction or the
//! selector behave (a mis-stated ESC time constant makes the corrected line overshoot, and the
//! overshoot grows line after line), a prediction leaves the session only if every mean is
//! finite, every variance finite and >= 0, every mean within the envelope, and every mean within
//! the step bound of the line measured last. Otherwise it is replaced, whole, by that line as it
//! was measured: the instrument's own feedforward, which needs no model to be right.
//!
//! The envelope is the config's bias limits when set. Otherwise it is derived from what was
//! measured: the range of every valid pixel so far, widened by its own width, and by at least
//! [`MIN_MARGIN_V`], on each side. A next line may leave the range seen so far (a molecule comes
//! into view), but a line predicted further beyond it than the whole range spans is no longer
//! an extrapolation anyone can vouch for. The step bound is the config's `max_step_v`, or
//! [`STEP_FACTOR`] times the largest change of a pixel between consecutive measured lines, and
//! at least [`MIN_STEP_V`]: on the simulation's surfaces the largest line-to-line change is 1-3
//! dip widths (20-60 mV), and a feedforward off by more than 3 dip widths loses the dip anyway.
//!
//! Pure: the session calls [`Guard::observe`] per measured line and [`Guard::check`] (or
//! [`Guard::apply`]) on everything it serves.

use std::collections::BTreeMap;

use super::line::{MAX_ABS_VOLTS, ScanLine};

/// Smallest widening of the measured range on each side of the derived envelope, V.
pub const MIN_MARGIN_V: f64 = 0.1;
/// The derived step bound's multiple of the largest line-to-line change measured.
pub const STEP_FACTOR: f64 = 3.0;
/// Smallest derived step bound, V.
pub const MIN_STEP_V: f64 = 0.1;
/// Largest `max_step_v` a config may set, V (the whole input range).
pub const MAX_STEP_V: f64 = 2.0 * MAX_ABS_VOLTS;

/// Why the guard replaced a prediction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum GuardReason {
    /// A mean was NaN or infinite.
    NonFiniteMean,
    /// A variance was NaN, infinite or negative.
    Variance,
    /// A mean lay outside the envelope.
    Envelope,
    /// A mean moved more than the step bound from the line measured last.
    Step,
}

impl GuardReason {
    /// Every reason, in the order they are checked.
    pub const ALL: [GuardReason; 4] = [
        GuardReason::NonFiniteMean,
        GuardReason::Variance,
        GuardReason::Envelope,
        GuardReason::Step,
    ];

    /// Lower-case name for metrics labels and views.
    pub fn name(self) -> &'static str {
        match self {
            GuardReason::NonFiniteMean => "non_finite_mean",
            GuardReason::Variance => "variance",
            GuardReason::Envelope => "envelope",
            GuardReason::Step => "step",
        }
    }
}

/// Which of the session's outputs a value was served on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum ServedPath {
    /// A line prediction (provisional or refined).
    Line,
    /// A pixel prediction (the rest of the line in progress, or the next line).
    Pixel,
    /// `Predict` at arbitrary points.
    Points,
}

impl ServedPath {
    /// Lower-case name for metrics labels.
    pub fn name(self) -> &'static str {
        match self {
            ServedPath::Line => "line",
            ServedPath::Pixel => "pixel",
            ServedPath::Points => "predict",
        }
    }
}

/// The limits a config sets (validated by the spec).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct GuardLimits {
    /// `(bias_min_v, bias_max_v)`; `None`: the envelope is derived from the measured lines.
    pub bias: Option<(f64, f64)>,
    /// `max_step_v`; `None`: derived.
    pub max_step: Option<f64>,
}

/// The bounds in force.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds {
    /// Lowest mean allowed, V.
    pub lo: f64,
    /// Highest mean allowed, V.
    pub hi: f64,
    /// Largest change from the line measured last, V.
    pub max_step: f64,
}

/// What the guard keeps between lines.
#[derive(Debug, Clone, PartialEq)]
pub struct Guard {
    limits: GuardLimits,
    /// Range of the valid measured pixels so far (`lo > hi` before any).
    lo: f64,
    hi: f64,
    /// Largest change of a pixel, valid in both, between lines measured one after the other.
    max_change: f64,
    /// Replacements by path and reason.
    replaced: BTreeMap<(ServedPath, GuardReason), u64>,
}

impl Guard {
    /// A guard with the config's limits and nothing measured.
    pub fn new(limits: GuardLimits) -> Self {
        Self {
            limits,
            lo: f64::INFINITY,
            hi: f64::NEG_INFINITY,
            max_change: 0.0,
            replaced: BTreeMap::new(),
        }
    }

    /// A measured line (values checked finite and within the input range): widens the
    /// measured range; with `neighbour`, the line measured before it if adjacent, the largest
    /// line-to-line change too.
    pub fn observe(
        &mut self,
        values: &[f64],
        valid: &[bool],
        neighbour: Option<(&[f64], &[bool])>,
    ) {
        let ok = |v: &[bool], i: usize| v.get(i).copied().unwrap_or(true);
        for (i, &v) in values.iter().enumerate() {
            if ok(valid, i) && v.is_finite() {
                self.lo = self.lo.min(v);
                self.hi = self.hi.max(v);
            }
        }
        if let Some((prev, prev_valid)) = neighbour {
            for (i, (&a, &b)) in values.iter().zip(prev).enumerate() {
                if ok(valid, i) && ok(prev_valid, i) && (a - b).is_finite() {
                    self.max_change = self.max_change.max((a - b).abs());
                }
            }
        }
    }

    /// The bounds in force; `None` before a valid pixel was measured (without bias limits).
    pub fn bounds(&self) -> Option<Bounds> {
        let derived_step = (STEP_FACTOR * self.max_change).max(MIN_STEP_V);
        let max_step = self.limits.max_step.unwrap_or(derived_step);
        let (lo, hi) = match self.limits.bias {
            Some(b) => b,
            None if self.lo <= self.hi => {
                let margin = (self.hi - self.lo).max(MIN_MARGIN_V);
                (
                    (self.lo - margin).max(-MAX_ABS_VOLTS),
                    (self.hi + margin).min(MAX_ABS_VOLTS),
                )
            }
            None => return None,
        };
        Some(Bounds { lo, hi, max_step })
    }

    /// Why `mean`/`var` may not be served, if so: `reference[i]` is the line measured last at
    /// the same pixel (same length as `mean`). Without bounds (nothing measured, no limits)
    /// only finiteness is checked.
    pub fn check(&self, mean: &[f64], var: &[f64], reference: &[f64]) -> Option<GuardReason> {
        check_against(self.bounds(), mean, var, reference)
    }

    /// Counts one replacement made elsewhere with this guard's bounds (`Predict`, outside the
    /// session's lock).
    pub fn count(&mut self, path: ServedPath, why: GuardReason) {
        *self.replaced.entry((path, why)).or_default() += 1;
    }

    /// Checks `mean`/`var` against `reference` (the line measured last, uncorrected, one value
    /// per mean); on failure replaces them by `reference` (clamped into the envelope) with
    /// `fallback_var` (`None`: the step bound squared), counts it under `path` and returns why.
    pub fn apply(
        &mut self,
        path: ServedPath,
        mean: &mut Vec<f64>,
        var: &mut Vec<f64>,
        reference: &[f64],
        fallback_var: Option<f64>,
    ) -> Option<GuardReason> {
        let b = self.bounds();
        let why = check_against(b, mean, var, reference)?;
        *mean = reference.iter().map(|&r| fallback_mean(b, r)).collect();
        let v = fallback_var
            .filter(|v| v.is_finite() && *v >= 0.0)
            .unwrap_or_else(|| default_fallback_var(b));
        *var = vec![v; mean.len()];
        self.count(path, why);
        Some(why)
    }

    /// Replacements this scan, by reason (summed over paths), every reason listed.
    pub fn replacements(&self) -> Vec<(GuardReason, u64)> {
        GuardReason::ALL
            .iter()
            .map(|r| {
                let n = self
                    .replaced
                    .iter()
                    .filter(|((_, why), _)| why == r)
                    .map(|(_, n)| n)
                    .sum();
                (*r, n)
            })
            .collect()
    }
}

/// [`Guard::check`] with `bounds` (`None`: only finiteness is checked).
pub fn check_against(
    bounds: Option<Bounds>,
    mean: &[f64],
    var: &[f64],
    reference: &[f64],
) -> Option<GuardReason> {
    if mean.iter().any(|m| !m.is_finite()) {
        return Some(GuardReason::NonFiniteMean);
    }
    if var.len() != mean.len() || var.iter().any(|v| !(v.is_finite() && *v >= 0.0)) {
        return Some(GuardReason::Variance);
    }
    let b = bounds?;
    if mean.iter().any(|m| *m < b.lo || *m > b.hi) {
        return Some(GuardReason::Envelope);
    }
    if mean
        .iter()
        .zip(reference)
        .any(|(m, r)| (m - r).abs() > b.max_step)
    {
        return Some(GuardReason::Step);
    }
    None
}

/// What replaces a failing mean: its reference, clamped into the bounds.
fn fallback_mean(bounds: Option<Bounds>, reference: f64) -> f64 {
    match bounds {
        Some(b) => reference.clamp(b.lo, b.hi),
        None => reference,
    }
}

/// The fallback's variance where no recent error of the measured line is known: the step
/// bound squared.
fn default_fallback_var(bounds: Option<Bounds>) -> f64 {
    bounds.map_or(MIN_STEP_V, |b| b.max_step).powi(2)
}

/// The guard point by point (`Predict`: points are independent): each failing point's mean is
/// replaced by its reference (clamped into the bounds) and its variance by the step bound
/// squared. Returns why, per point.
pub fn guard_points(
    bounds: Option<Bounds>,
    mean: &mut [f64],
    var: &mut Vec<f64>,
    reference: &[f64],
) -> Vec<Option<GuardReason>> {
    var.resize(mean.len(), f64::NAN);
    (0..mean.len().min(reference.len()))
        .map(|i| {
            let why = check_against(bounds, &mean[i..=i], &var[i..=i], &reference[i..=i])?;
            mean[i] = fallback_mean(bounds, reference[i]);
            var[i] = default_fallback_var(bounds);
            Some(why)
        })
        .collect()
}

/// The newest stored line at or below `upto` with a valid pixel, as measured, its invalid
/// pixels filled from their neighbours: what the guard holds a prediction against and falls
/// back to.
pub(crate) fn measured_reference(lines: &BTreeMap<u32, ScanLine>, upto: u32) -> Option<Vec<f64>> {
    lines
        .range(..=upto)
        .rev()
        .find_map(|(_, l)| filled(&l.values, &l.valid))
}

/// `values` with every invalid pixel replaced by its nearest valid neighbour in the line (the
/// left one on a tie); `None` if no pixel is valid.
pub fn filled(values: &[f64], valid: &[bool]) -> Option<Vec<f64>> {
    let ok = |i: usize| valid.get(i).copied().unwrap_or(true) && values[i].is_finite();
    let valid_at: Vec<usize> = (0..values.len()).filter(|&i| ok(i)).collect();
    if valid_at.is_empty() {
        return None;
    }
    let mut out = Vec::with_capacity(values.len());
    let mut next = 0; // index into valid_at of the first valid pixel >= i
    for i in 0..values.len() {
        while next < valid_at.len() && valid_at[next] < i {
            next += 1;
        }
        let right = valid_at.get(next).copied();
        let left = next.checked_sub(1).map(|k| valid_at[k]);
        let j = match (left, right) {
            (_, Some(r)) if r == i => r,
            (Some(l), Some(r)) => {
                if i - l <= r - i {
                    l
                } else {
                    r
                }
            }
            (Some(l), None) => l,
            (None, Some(r)) => r,
            (None, None) => unreachable!("valid_at is not empty"),
        };
        out.push(values[j]);
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn measured(lines: &[Vec<f64>]) -> Guard {
        let mut g = Guard::new(GuardLimits::default());
        for (k, l) in lines.iter().enumerate() {
            let prev = k.checked_sub(1).map(|p| (lines[p].as_slice(), &[][..]));
            g.observe(l, &[], prev);
        }
        g
    }

    #[test]
    fn the_derived_envelope_is_the_measured_range_widened_by_its_width_at_least_the_floor() {
        let g = measured(&[vec![1.0, 1.5], vec![1.2, 1.1]]);
        let b = g.bounds().unwrap();
        assert_eq!((b.lo, b.hi), (0.5, 2.0));
        // Narrow range: the floor widens it.
        let g = measured(&[vec![1.0, 1.01]]);
        let b = g.bounds().unwrap();
        assert!(
            (b.lo - 0.9).abs() < 1e-12 && (b.hi - 1.11).abs() < 1e-12,
            "{b:?}"
        );
        // Nothing measured, no limits: no bounds.
        assert_eq!(Guard::new(GuardLimits::default()).bounds(), None);
    }

    #[test]
    fn the_derived_step_is_a_multiple_of_the_largest_line_to_line_change_at_least_the_floor() {
        let g = measured(&[vec![0.0, 0.0], vec![0.05, -0.01], vec![0.0, 0.0]]);
        assert!((g.bounds().unwrap().max_step - 0.15).abs() < 1e-12);
        let g = measured(&[vec![0.0; 3], vec![0.001; 3]]);
        assert_eq!(g.bounds().unwrap().max_step, MIN_STEP_V);
        // Invalid pixels do not count, in either line.
        let mut g = Guard::new(GuardLimits::default());
        g.observe(&[0.0, 0.0], &[], None);
        g.observe(&[5.0, 0.01], &[false, true], Some((&[0.0, 0.0], &[])));
        assert_eq!(g.bounds().unwrap().max_step, MIN_STEP_V);
        assert_eq!((g.lo, g.hi), (0.0, 0.01));
    }

    #[test]
    fn a_non_finite_mean_is_replaced_by_the_measured_line() {
        let mut g = measured(&[vec![1.0, 1.1, 1.2]]);
        let reference = [1.0, 1.1, 1.2];
        let mut mean = vec![1.0, f64::NAN, 1.2];
        let mut var = vec![1e-4; 3];
        let why = g.apply(
            ServedPath::Line,
            &mut mean,
            &mut var,
            &reference,
            Some(4e-4),
        );
        assert_eq!(why, Some(GuardReason::NonFiniteMean));
        assert_eq!(mean, reference);
        assert_eq!(var, vec![4e-4; 3]);
        let mut inf = vec![1.0, f64::INFINITY, 1.2];
        assert_eq!(
            g.check(&inf, &[0.0; 3], &reference),
            Some(GuardReason::NonFiniteMean)
        );
        inf[1] = 1.1;
        assert_eq!(g.check(&inf, &[0.0; 3], &reference), None);
    }

    #[test]
    fn a_negative_or_non_finite_variance_is_replaced() {
        let mut g = measured(&[vec![1.0, 1.1]]);
        let reference = [1.0, 1.1];
        for bad in [-1e-12, f64::NAN, f64::INFINITY] {
            let mut mean = vec![1.0, 1.1];
            let mut var = vec![1e-4, bad];
            let why = g.apply(ServedPath::Pixel, &mut mean, &mut var, &reference, None);
            assert_eq!(why, Some(GuardReason::Variance), "{bad}");
            // No fallback variance known: the step bound squared.
            assert_eq!(var, vec![MIN_STEP_V * MIN_STEP_V; 2]);
        }
        assert_eq!(
            g.check(&[1.0, 1.1], &[1e-4], &reference),
            Some(GuardReason::Variance),
            "one variance per mean"
        );
        assert_eq!(g.replacements()[1], (GuardReason::Variance, 3));
    }

    #[test]
    fn a_mean_outside_the_envelope_is_replaced_and_the_fallback_is_clamped_into_bias_limits() {
        let g = measured(&[vec![1.0, 1.2]]);
        // Envelope [0.8, 1.4]; step 0.1 from the reference.
        assert_eq!(
            g.check(&[1.45, 1.2], &[0.0; 2], &[1.4, 1.2]),
            Some(GuardReason::Envelope)
        );
        assert_eq!(g.check(&[1.35, 1.2], &[0.0; 2], &[1.3, 1.2]), None);
        // 106 V, the failure a mis-stated lag produced: outside any derived envelope.
        assert_eq!(
            g.check(&[106.0, 1.2], &[0.0; 2], &[1.0, 1.2]),
            Some(GuardReason::Envelope)
        );
        // Bias limits replace the derived envelope; a measured line outside them is clamped.
        let mut g = Guard::new(GuardLimits {
            bias: Some((-0.5, 0.5)),
            max_step: Some(10.0),
        });
        assert_eq!(g.bounds().map(|b| (b.lo, b.hi)), Some((-0.5, 0.5)));
        g.observe(&[0.4, 0.7], &[], None);
        let mut mean = vec![0.45, 0.6];
        let mut var = vec![0.0; 2];
        let why = g.apply(ServedPath::Points, &mut mean, &mut var, &[0.4, 0.7], None);
        assert_eq!(why, Some(GuardReason::Envelope));
        assert_eq!(mean, vec![0.4, 0.5]);
        assert_eq!(var, vec![100.0; 2]);
    }

    #[test]
    fn a_mean_that_moves_too_far_from_the_measured_line_is_replaced() {
        let mut g = measured(&[vec![0.0; 4], vec![0.02; 4]]);
        // Range [0, 0.02]: envelope [-0.1, 0.12]; step max(3 * 0.02, 0.1) = 0.1.
        let reference = [0.02, 0.02, -0.05, 0.02];
        let mut mean = vec![0.02, 0.02, 0.06, 0.02];
        let mut var = vec![1e-6; 4];
        assert_eq!(
            g.apply(
                ServedPath::Line,
                &mut mean,
                &mut var,
                &reference,
                Some(1e-5)
            ),
            Some(GuardReason::Step)
        );
        assert_eq!(mean, reference);
        let mut ok = vec![0.02, 0.02, 0.04, 0.02];
        assert_eq!(
            g.apply(ServedPath::Line, &mut ok, &mut var, &reference, None),
            None
        );
        assert_eq!(
            ok,
            vec![0.02, 0.02, 0.04, 0.02],
            "a passing mean is untouched"
        );
        // A configured step bound replaces the derived one.
        let mut tight = Guard::new(GuardLimits {
            bias: None,
            max_step: Some(0.01),
        });
        tight.observe(&[0.0; 4], &[], None);
        assert_eq!(
            tight.check(&[0.015, 0.0, 0.0, 0.0], &[0.0; 4], &[0.0; 4]),
            Some(GuardReason::Step)
        );
    }

    #[test]
    fn replacements_are_counted_by_reason_over_every_path() {
        let mut g = measured(&[vec![1.0, 1.0]]);
        let r = [1.0, 1.0];
        g.apply(
            ServedPath::Line,
            &mut vec![9.0, 1.0],
            &mut vec![0.0; 2],
            &r,
            None,
        );
        g.apply(
            ServedPath::Pixel,
            &mut vec![9.0, 1.0],
            &mut vec![0.0; 2],
            &r,
            None,
        );
        g.apply(
            ServedPath::Line,
            &mut vec![1.0, 1.0],
            &mut vec![0.0; 2],
            &r,
            None,
        );
        let counts = g.replacements();
        assert_eq!(counts.len(), GuardReason::ALL.len());
        assert_eq!(counts[2], (GuardReason::Envelope, 2));
        assert_eq!(counts.iter().map(|(_, n)| n).sum::<u64>(), 2);
    }

    #[test]
    fn invalid_pixels_are_filled_from_their_nearest_valid_neighbour() {
        let v = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert_eq!(
            filled(&v, &[false, true, false, false, true]).unwrap(),
            vec![2.0, 2.0, 2.0, 5.0, 5.0]
        );
        assert_eq!(filled(&v, &[]).unwrap(), v.to_vec());
        assert_eq!(filled(&v, &[false; 5]), None);
        assert_eq!(
            filled(&[f64::NAN, 1.0], &[]).unwrap(),
            vec![1.0, 1.0],
            "a non-finite value counts as invalid"
        );
    }
}
