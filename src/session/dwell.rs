//! Adaptive line speed: the pixel dwell recommended for the next line, from the prediction's
//! variance, the predicted line-to-line change and the ESC's tracking margin. Pure arithmetic.
//!
//! The feedforward error the ESC meets on the line is bounded by
//! `E = max_i 3 sqrt(var_i) + |mean_i - last_i|`: the GP's own uncertainty plus what a wrong
//! predictor would leave (the predicted change from the line measured last; under SELECT the
//! mean may be the previous line itself, and then the variance speaks alone). Its change from
//! pixel to pixel is bounded by `G`, the largest step along the line of each term, summed. A
//! first-order ESC of time constant `tau` reset to the feedforward at the line's start pulls in
//! an error it captures, and lags a ramp of `G` volts per pixel at dwell `d` by about
//! `G tau / d` (a first-order low-pass following a ramp). So the dwell is the shortest with
//! `E + G tau / d <= margin`, the margin being what the client says the ESC may be left with
//! (its capture range less the dither, in dip widths). Where `E` alone takes the margin, no
//! dwell is enough: the longest allowed. Within the client's limits.

/// The client's limits and margin (`SessionConfig` min_pixel_dwell_s, max_pixel_dwell_s,
/// dwell_margin_v).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DwellLimits {
    /// Shortest dwell, s (> 0).
    pub min_s: f64,
    /// Longest dwell, s (>= min_s).
    pub max_s: f64,
    /// The feedforward error the ESC may be left with, V (> 0).
    pub margin_v: f64,
}

/// Default of `dwell_margin_v`: one dip width of the usual plant (20 mV).
pub const DEFAULT_DWELL_MARGIN_V: f64 = 0.02;

/// Why a dwell was recommended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DwellReason {
    /// The variance term took most of `E`, and the margin left set the dwell.
    Variance,
    /// The predicted line-to-line change took most of `E`.
    Change,
    /// `E` is small; the ESC's lag on the error's slope set it.
    EscMargin,
    /// Clamped to the shortest dwell.
    MinLimit,
    /// Clamped to the longest dwell (or no dwell would do).
    MaxLimit,
}

/// A recommendation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DwellAdvice {
    /// Pixel dwell, s, within the limits.
    pub pixel_dwell_s: f64,
    /// Why.
    pub reason: DwellReason,
    /// `E`, V.
    pub expected_error_v: f64,
    /// `G`, V per pixel.
    pub error_slope_v: f64,
}

/// Standard deviations of the variance term.
const Z: f64 = 3.0;

/// The dwell for a line predicted as `mean` with latent `variance` after the measured line
/// `last` (same lengths; non-finite entries are ignored), for an ESC of time constant `tau_s`.
pub fn recommend(
    mean: &[f64],
    variance: &[f64],
    last: &[f64],
    tau_s: f64,
    limits: DwellLimits,
) -> DwellAdvice {
    let n = mean.len().min(variance.len()).min(last.len());
    let (mut sd_max, mut change_max) = (0.0_f64, 0.0_f64);
    let mut terms = Vec::with_capacity(n);
    for i in 0..n {
        let sd = Z * variance[i].max(0.0).sqrt();
        let change = (mean[i] - last[i]).abs();
        if sd.is_finite() && change.is_finite() {
            sd_max = sd_max.max(sd);
            change_max = change_max.max(change);
            terms.push((sd, change));
        }
    }
    let e = terms.iter().map(|(s, c)| s + c).fold(0.0, f64::max);
    let step = |f: &dyn Fn(&(f64, f64)) -> f64| {
        terms
            .windows(2)
            .map(|w| (f(&w[1]) - f(&w[0])).abs())
            .fold(0.0, f64::max)
    };
    // Each term's largest step, summed: both grow with the variance, so the dwell does.
    let g = step(&|t| t.0) + step(&|t| t.1);
    let left = limits.margin_v - e;
    let (raw, reason) = if !(left > 0.0) || !(tau_s > 0.0) {
        (f64::INFINITY, DwellReason::MaxLimit)
    } else {
        let d = g * tau_s / left;
        let why = if e < 0.5 * limits.margin_v {
            DwellReason::EscMargin
        } else if sd_max >= change_max {
            DwellReason::Variance
        } else {
            DwellReason::Change
        };
        (d, why)
    };
    let (pixel_dwell_s, reason) = if raw <= limits.min_s {
        (limits.min_s, DwellReason::MinLimit)
    } else if raw >= limits.max_s {
        (limits.max_s, DwellReason::MaxLimit)
    } else {
        (raw, reason)
    };
    DwellAdvice {
        pixel_dwell_s,
        reason,
        expected_error_v: e,
        error_slope_v: g,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIMITS: DwellLimits = DwellLimits {
        min_s: 0.002,
        max_s: 0.2,
        margin_v: 0.02,
    };

    /// A bump of height `h` V on a flat line, the predicted mean, and variance `v` over the bump.
    fn case(v: f64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let n = 48;
        let last: Vec<f64> = vec![0.5; n];
        let mean: Vec<f64> = (0..n)
            .map(|i| 0.5 + 0.004 * (-((i as f64 - 24.0) / 4.0).powi(2)).exp())
            .collect();
        let var: Vec<f64> = (0..n)
            .map(|i| 1e-8 + v * (-((i as f64 - 24.0) / 6.0).powi(2)).exp())
            .collect();
        (mean, var, last)
    }

    #[test]
    fn the_recommendation_is_finite_within_the_limits_and_monotone_in_the_variance() {
        let mut last_dwell = 0.0;
        let mut reasons = Vec::new();
        for k in 0..40 {
            let v = 1e-9 * 1.5f64.powi(k);
            let (m, var, l) = case(v);
            let a = recommend(&m, &var, &l, 0.04, LIMITS);
            assert!(a.pixel_dwell_s.is_finite(), "{a:?}");
            assert!(
                a.pixel_dwell_s >= LIMITS.min_s && a.pixel_dwell_s <= LIMITS.max_s,
                "{a:?}"
            );
            assert!(
                a.pixel_dwell_s >= last_dwell,
                "variance {v}: {a:?} < {last_dwell}"
            );
            last_dwell = a.pixel_dwell_s;
            reasons.push(a.reason);
        }
        // Up to the longest dwell (a line the margin cannot hold).
        assert_eq!(reasons.last(), Some(&DwellReason::MaxLimit));
        assert!(reasons.contains(&DwellReason::Variance), "{reasons:?}");
    }

    #[test]
    fn between_the_limits_the_dwell_holds_the_margin_exactly() {
        let (m, var, l) = case(1e-6);
        let a = recommend(&m, &var, &l, 0.04, LIMITS);
        assert!(
            a.pixel_dwell_s > LIMITS.min_s && a.pixel_dwell_s < LIMITS.max_s,
            "{a:?}"
        );
        let held = a.expected_error_v + a.error_slope_v * 0.04 / a.pixel_dwell_s;
        assert!((held - LIMITS.margin_v).abs() < 1e-12, "{held}");
    }

    #[test]
    fn a_change_without_variance_is_the_reason_and_bad_values_are_ignored() {
        let (m, _, l) = case(0.0);
        let big: Vec<f64> = m.iter().map(|x| 0.5 + (x - 0.5) * 3.0).collect();
        let mut var = vec![0.0; m.len()];
        var[3] = f64::NAN;
        let a = recommend(&big, &var, &l, 0.04, LIMITS);
        assert!(a.pixel_dwell_s.is_finite());
        assert!(
            matches!(a.reason, DwellReason::Change | DwellReason::EscMargin),
            "{a:?}"
        );
        // No time constant: nothing to base it on, the longest.
        let b = recommend(&big, &var, &l, 0.0, LIMITS);
        assert_eq!(
            (b.pixel_dwell_s, b.reason),
            (LIMITS.max_s, DwellReason::MaxLimit)
        );
    }
}
