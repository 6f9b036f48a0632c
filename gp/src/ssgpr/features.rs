//! The random Fourier features: hyperparameters unpacked into frequencies, and the
//! `[cos sin]` feature matrix at given inputs (with a fast, bounded-error sin/cos).

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};

use crate::error::{GpError, Result};
use crate::types::Hyperparameters;

/// Checks `hyp` against inputs of dimension `d`; returns (ell, sf^2, sn^2, the points s).
pub(super) fn unpack(
    hyp: &Hyperparameters,
    d: usize,
) -> Result<(Vec<f64>, f64, f64, MatRef<'_, f64>)> {
    let s = hyp.points.as_ref().ok_or_else(|| {
        GpError::InvalidInput("SSGPR needs spectral points (hyperparameters.points)".into())
    })?;
    if s.nrows() == 0 || s.ncols() != d {
        return Err(GpError::InvalidInput(format!(
            "SSGPR spectral points are {} x {}, need m x {d} with m >= 1",
            s.nrows(),
            s.ncols()
        )));
    }
    if hyp.log_ell.len() != 1 && hyp.log_ell.len() != d {
        return Err(GpError::InvalidInput(format!(
            "{} length-scales for inputs of dimension {d}",
            hyp.log_ell.len()
        )));
    }
    if hyp.to_vec().iter().any(|v| !v.is_finite()) {
        return Err(GpError::InvalidInput(
            "non-finite SSGPR hyperparameter".into(),
        ));
    }
    let ell: Vec<f64> = (0..d)
        .map(|k| hyp.log_ell[k.min(hyp.log_ell.len() - 1)].exp())
        .collect();
    let sf2 = (2.0 * hyp.log_sf).exp();
    let sn2 = (2.0 * hyp.log_sn).exp();
    let ok = |v: f64| v.is_finite() && v > 0.0;
    if !(ell.iter().all(|&l| ok(l)) && ok(sf2) && ok(sn2)) {
        return Err(GpError::NonFinite(
            "SSGPR ell, sf^2 or sn^2 (log parameter out of range)",
        ));
    }
    Ok((ell, sf2, sn2, s.as_ref()))
}

/// Angular frequencies `W = s ./ ell` (m x d).
pub(super) fn frequencies(s: MatRef<'_, f64>, ell: &[f64]) -> Mat<f64> {
    Mat::from_fn(s.nrows(), s.ncols(), |r, k| s[(r, k)] / ell[k])
}

/// Above this |x| the Cody-Waite reduction of [`sin_cos`] loses bits: defer to libm.
const SINCOS_FAST_MAX: f64 = 1.0e5;

/// sin and cos of `x` to within a few ulp: fdlibm's medium-range reduction by pi/2 (a 33-bit
/// leading part of pi/2, so `k * PIO2_1` is exact for |k| < 2^20) and its kernel polynomials on
/// [-pi/4, pi/4]. About 5x faster than `f64::sin_cos` here, where the features dominated the
/// NLML cost (n m sin_cos per evaluation).
#[inline]
#[allow(clippy::excessive_precision)] // fdlibm's constants, as published
fn sin_cos(x: f64) -> (f64, f64) {
    const PIO2_1: f64 = 1.570_796_326_734_125_614_17e0;
    const PIO2_1T: f64 = 6.077_100_506_506_192_249_32e-11;
    const S: [f64; 6] = [
        -1.666_666_666_666_663_243_48e-1,
        8.333_333_333_322_489_461_24e-3,
        -1.984_126_982_985_794_931_34e-4,
        2.755_731_370_707_006_767_89e-6,
        -2.505_076_025_340_686_341_95e-8,
        1.589_690_995_211_550_102_21e-10,
    ];
    const C: [f64; 6] = [
        4.166_666_666_666_660_190_37e-2,
        -1.388_888_888_887_410_957_49e-3,
        2.480_158_728_947_672_941_78e-5,
        -2.755_731_435_139_066_330_35e-7,
        2.087_572_321_298_174_827_90e-9,
        -1.135_964_755_778_819_482_65e-11,
    ];
    if x.is_nan() || x.abs() > SINCOS_FAST_MAX {
        return x.sin_cos();
    }
    let k = (x * std::f64::consts::FRAC_2_PI).round();
    let r = (x - k * PIO2_1) - k * PIO2_1T;
    let z = r * r;
    let sp = S[1] + z * (S[2] + z * (S[3] + z * (S[4] + z * S[5])));
    let sn = r + r * z * (S[0] + z * sp);
    let cp = C[0] + z * (C[1] + z * (C[2] + z * (C[3] + z * (C[4] + z * C[5]))));
    let cs = 1.0 - 0.5 * z + z * z * cp;
    match (k as i64) & 3 {
        0 => (sn, cs),
        1 => (cs, -sn),
        2 => (-sn, -cs),
        _ => (-cs, sn),
    }
}

/// `Phi = [cos(X W^T) sin(X W^T)]`, n x 2m.
pub(super) fn features(x: MatRef<'_, f64>, w: MatRef<'_, f64>) -> Mat<f64> {
    let (n, m) = (x.nrows(), w.nrows());
    let mut z = Mat::<f64>::zeros(n, m);
    matmul(z.as_mut(), Accum::Replace, x, w.transpose(), 1.0, Par::Seq);
    let mut phi = Mat::<f64>::zeros(n, 2 * m);
    for r in 0..m {
        for i in 0..n {
            let (sin, cos) = sin_cos(z[(i, r)]);
            phi[(i, r)] = cos;
            phi[(i, m + r)] = sin;
        }
    }
    phi
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn fast_sin_cos_matches_libm() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut worst: f64 = 0.0;
        for i in 0..200_000 {
            let scale = [1.0, 10.0, 1e3, 1e5, 1e7][i % 5];
            let x: f64 = rng.random_range(-scale..scale);
            let (s, c) = sin_cos(x);
            let (s0, c0) = x.sin_cos();
            worst = worst.max((s - s0).abs()).max((c - c0).abs());
        }
        for x in [0.0, -0.0, std::f64::consts::FRAC_PI_4, 1e5, -1e5, 1e5 + 1.0] {
            let (s, c) = sin_cos(x);
            let (s0, c0) = x.sin_cos();
            worst = worst.max((s - s0).abs()).max((c - c0).abs());
        }
        assert!(worst < 1e-15, "worst abs error {worst:e}");
        let (s, c) = sin_cos(f64::NAN);
        assert!(s.is_nan() && c.is_nan());
    }
}
