//! The squared-exponential kernel `k(a, b) = sf^2 exp(-1/2 (a-b)^T M (a-b))`, `M = ell^-2 I`
//! (isotropic) or `diag(ell)^-2` (ARD), how much jitter its Gram matrices get, and the
//! data-driven initial hyperparameters every method starts from.
//!
//! Kernel matrices are built by direct loops rather than the `|a|^2 + |b|^2 - 2 a.b` GEMM form:
//! for d = 2 the two take the same time (`Kuf` at R2, 333 x 1000: 0.62 ms each, measured in
//! `gp/benches/gp_fitc.rs`; the vectorised `exp` dominates), and the direct form has no
//! cancellation for nearby points (the GEMM form loses the digits of the distance of two points
//! a pixel apart at positions of hundreds of nm).

use faer::reborrow::{Reborrow, ReborrowMut};
use faer::{Mat, MatMut, MatRef};

use super::error::{GpError, Result};
use super::linalg::{col_major, col_mut, col_ref, is_col_major};
use super::types::{Dataset, Hyperparameters, KernelForm};

/// SE kernel at fixed hyperparameters, in the form the loops need.
#[derive(Debug, Clone, PartialEq)]
pub struct SeKernel {
    /// `1 / ell_j^2` per input axis (the isotropic length-scale repeated).
    pub inv_ell2: Vec<f64>,
    /// Signal variance `sf^2`.
    pub sf2: f64,
}

impl SeKernel {
    /// From log length-scales (one, or one per axis) and `log sf`, for inputs of dimension `d`.
    pub fn from_log(log_ell: &[f64], log_sf: f64, d: usize) -> Result<Self> {
        if d == 0 {
            return Err(GpError::InvalidInput("input dimension is 0".into()));
        }
        let inv_ell2: Vec<f64> = match log_ell.len() {
            1 => vec![(-2.0 * log_ell[0]).exp(); d],
            n if n == d => log_ell.iter().map(|l| (-2.0 * l).exp()).collect(),
            n => {
                return Err(GpError::InvalidInput(format!(
                    "{n} length-scales for inputs of dimension {d}"
                )));
            }
        };
        let sf2 = (2.0 * log_sf).exp();
        if !(sf2.is_finite() && sf2 > 0.0 && inv_ell2.iter().all(|v| v.is_finite() && *v > 0.0)) {
            return Err(GpError::NonFinite("kernel hyperparameters"));
        }
        Ok(Self { inv_ell2, sf2 })
    }

    /// Input dimension.
    pub fn dim(&self) -> usize {
        self.inv_ell2.len()
    }

    /// `k(a, a)`, the same for every point.
    pub fn diag(&self) -> f64 {
        self.sf2
    }

    /// Writes the scaled squared distances `(a_i - b_j)^T M (a_i - b_j)` into `out`
    /// (`a.nrows() x b.nrows()`).
    pub fn sqdist_into(&self, a: MatRef<'_, f64>, b: MatRef<'_, f64>, mut out: MatMut<'_, f64>) {
        debug_assert_eq!(a.ncols(), self.dim());
        debug_assert_eq!(b.ncols(), self.dim());
        debug_assert_eq!((out.nrows(), out.ncols()), (a.nrows(), b.nrows()));
        if !is_col_major(out.rb()) {
            let mut tmp = Mat::zeros(out.nrows(), out.ncols());
            self.sqdist_into(a, b, tmp.as_mut());
            out.copy_from(&tmp);
            return;
        }
        let mut owned = None;
        let a = col_major(a, &mut owned);
        let acols: Vec<&[f64]> = (0..a.ncols()).map(|k| col_ref(a, k)).collect();
        for j in 0..b.nrows() {
            let col = col_mut(out.rb_mut(), j);
            col.fill(0.0);
            for (k, &w) in self.inv_ell2.iter().enumerate() {
                let bj = b[(j, k)];
                for (o, ak) in col.iter_mut().zip(acols[k]) {
                    let t = ak - bj;
                    *o += w * t * t;
                }
            }
        }
    }

    /// Writes `K(a, b)` (`a.nrows() x b.nrows()`) into `out`.
    pub fn cross_into(&self, a: MatRef<'_, f64>, b: MatRef<'_, f64>, mut out: MatMut<'_, f64>) {
        self.sqdist_into(a, b, out.rb_mut());
        if !is_col_major(out.rb()) {
            for j in 0..out.ncols() {
                for i in 0..out.nrows() {
                    out[(i, j)] = self.sf2 * (-0.5 * out[(i, j)]).exp();
                }
            }
            return;
        }
        for j in 0..out.ncols() {
            scaled_exp_neg_half(col_mut(out.rb_mut(), j), self.sf2);
        }
    }

    /// `K(a, b)`, allocated.
    pub fn cross(&self, a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
        let mut out = Mat::zeros(a.nrows(), b.nrows());
        self.cross_into(a, b, out.as_mut());
        out
    }
}

/// The SE kernel and the noise variance `sn^2` of `hyp` for inputs of dimension `d`; refuses a
/// non-finite or zero `sn^2` and a non-finite mean (the exact GP and FITC check alike).
pub(crate) fn se_and_noise(hyp: &Hyperparameters, d: usize) -> Result<(SeKernel, f64)> {
    let kern = SeKernel::from_log(&hyp.log_ell, hyp.log_sf, d)?;
    let sn2 = (2.0 * hyp.log_sn).exp();
    if !(sn2.is_finite() && sn2 > 0.0 && hyp.mean.is_finite()) {
        return Err(GpError::NonFinite("noise or mean hyperparameter"));
    }
    Ok((kern, sn2))
}

/// `v <- scale * exp(-v / 2)` for `v >= 0` (squared distances), vectorised.
///
/// libm's scalar `exp` was ~9% of a FITC evaluation at R2 (n m + m^2 calls); this is a
/// Cody-Waite reduction `x = k ln2 + r`, `|r| <= ln2/2`, a degree-13 Taylor polynomial for
/// `exp(r)` (truncation < 1e-17 relative) and `2^k` built from the exponent bits, all
/// branch-free so LLVM vectorises it; with AVX2 + FMA (detected at run time) it runs 4 wide.
/// Accuracy: within a few ulp of libm; `exp(x) < 2^-1022` (x < -708) is flushed to 0.
pub fn scaled_exp_neg_half(v: &mut [f64], scale: f64) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports the features the function is compiled for.
            unsafe { scaled_exp_neg_half_avx2(v, scale) };
            return;
        }
    }
    for x in v.iter_mut() {
        *x = scale * exp_nonpositive::<false>(-0.5 * *x);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn scaled_exp_neg_half_avx2(v: &mut [f64], scale: f64) {
    for x in v.iter_mut() {
        *x = scale * exp_nonpositive::<true>(-0.5 * *x);
    }
}

/// `exp(x)` for `x <= 0` (NaN stays NaN), branch-free. `FMA` selects fused multiply-adds (only
/// where the CPU has them: without hardware FMA `mul_add` is a slow library call).
#[inline(always)]
fn exp_nonpositive<const FMA: bool>(x: f64) -> f64 {
    const LOG2E: f64 = std::f64::consts::LOG2_E;
    // fdlibm's split of ln 2: k * LN2_HI is exact for |k| < 2^20.
    const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
    const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
    // 1.5 * 2^52: adding it rounds to an integer held in the low mantissa bits.
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    #[inline(always)]
    fn fma<const F: bool>(a: f64, b: f64, c: f64) -> f64 {
        if F { a.mul_add(b, c) } else { a * b + c }
    }
    let xc = x.max(-708.0);
    let t = xc * LOG2E + MAGIC;
    let k = t - MAGIC;
    let r = fma::<FMA>(-k, LN2_LO, fma::<FMA>(-k, LN2_HI, xc));
    // Taylor coefficients 1/j!, j = 13 .. 0.
    const C: [f64; 14] = [
        1.0 / 6_227_020_800.0,
        1.0 / 479_001_600.0,
        1.0 / 39_916_800.0,
        1.0 / 3_628_800.0,
        1.0 / 362_880.0,
        1.0 / 40_320.0,
        1.0 / 5_040.0,
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
        1.0,
    ];
    let mut p = C[0];
    for c in &C[1..] {
        p = fma::<FMA>(p, r, *c);
    }
    let ki = (t.to_bits() as i64).wrapping_sub(MAGIC.to_bits() as i64);
    let two_k = f64::from_bits(((ki + 1023) as u64) << 52);
    let y = p * two_k;
    #[allow(clippy::eq_op)]
    let y = if x == x { y } else { x };
    if x < -708.0 { 0.0 } else { y }
}

/// How much jitter to add to a kernel matrix before its Cholesky factorisation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Jitter {
    /// `value * sf^2`: scale-free, and equal to GPML 4's `value * trace(K)/m` for the SE kernel
    /// (whose diagonal is `sf^2`). Because it scales with `sf^2` like `K` itself, the gradient
    /// w.r.t. `log sf` stays exact.
    Relative(f64),
    /// A fixed value (GPy adds an absolute `1e-6` to `Kmm`).
    Absolute(f64),
}

impl Jitter {
    /// The jitter in absolute terms for signal variance `sf2`.
    pub fn absolute(&self, sf2: f64) -> f64 {
        match *self {
            Jitter::Relative(v) => v * sf2,
            Jitter::Absolute(v) => v,
        }
    }
}

/// The data-driven start of an SE model: `ell` a tenth of the largest input extent but at least
/// two typical point spacings (so a few pixel pitches on a scan), the same on every axis for ARD;
/// `sf = std(y)` (floored at 1e-6, so a flat start does not give `log 0`); `sn = sf / 10`;
/// `mean = mean(y)`. No points.
pub fn initial_se(form: KernelForm, data: &Dataset) -> Hyperparameters {
    let (n, d) = (data.len(), data.dim());
    let mut extents = Vec::with_capacity(d);
    for j in 0..d {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for i in 0..n {
            lo = lo.min(data.x[(i, j)]);
            hi = hi.max(data.x[(i, j)]);
        }
        extents.push(hi - lo);
    }
    let max_ext = extents.iter().cloned().fold(0.0, f64::max);
    let ell = if max_ext > 0.0 {
        // Typical spacing: the volume spanned by the non-degenerate axes per point.
        let live: Vec<f64> = extents
            .iter()
            .cloned()
            .filter(|e| *e > 1e-9 * max_ext)
            .collect();
        let vol: f64 = live.iter().product();
        let spacing = (vol / n as f64).powf(1.0 / live.len() as f64);
        (0.1 * max_ext).max(2.0 * spacing).min(max_ext)
    } else {
        1.0
    };
    let mean = data.y.iter().sum::<f64>() / n as f64;
    let var = data.y.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
    let sf = var.sqrt().max(1e-6);
    let n_ell = match form {
        KernelForm::Isotropic => 1,
        KernelForm::Ard => d,
    };
    Hyperparameters {
        log_ell: vec![ell.ln(); n_ell],
        log_sf: sf.ln(),
        log_sn: (0.1 * sf).ln(),
        mean,
        points: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn se_values_iso_and_ard() {
        let a = Mat::from_fn(3, 2, |i, j| (i * 2 + j) as f64 * 0.3);
        let b = Mat::from_fn(2, 2, |i, j| 1.0 - (i + j) as f64 * 0.7);
        let k = SeKernel::from_log(&[0.2_f64.ln(), 0.5_f64.ln()], 1.5_f64.ln(), 2).unwrap();
        let m = k.cross(a.as_ref(), b.as_ref());
        for i in 0..3 {
            for j in 0..2 {
                let dx = a[(i, 0)] - b[(j, 0)];
                let dy = a[(i, 1)] - b[(j, 1)];
                let want = 2.25 * (-0.5 * (dx * dx / 0.04 + dy * dy / 0.25)).exp();
                assert!(
                    (m[(i, j)] - want).abs() < 1e-14 * want.max(1e-300),
                    "{i} {j}"
                );
            }
        }
        let iso = SeKernel::from_log(&[0.4], 0.0, 2).unwrap();
        assert_eq!(iso.inv_ell2.len(), 2);
        assert!((iso.inv_ell2[1] - (-0.8f64).exp()).abs() < 1e-15);
    }

    #[test]
    fn vectorised_exp_matches_libm() {
        let mut v: Vec<f64> = (0..20_000).map(|i| i as f64 * 0.075).collect();
        v.extend([0.0, 1e-300, 1e-12, 1416.0, 1417.0, 1e4, f64::INFINITY]);
        let want: Vec<f64> = v.iter().map(|x| 1.7 * (-0.5 * x).exp()).collect();
        let mut got = v.clone();
        scaled_exp_neg_half(&mut got, 1.7);
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            let tol = 4.0 * f64::EPSILON * w + 1.7 * 1e-307;
            assert!((g - w).abs() <= tol, "x = {}: {g:e} vs {w:e}", v[i]);
        }
        let mut nan = [f64::NAN];
        scaled_exp_neg_half(&mut nan, 1.0);
        assert!(nan[0].is_nan());
        let mut scalar: Vec<f64> = v.clone();
        for x in scalar.iter_mut() {
            *x = 1.7 * exp_nonpositive::<false>(-0.5 * *x);
        }
        for (a, b) in scalar.iter().zip(&want) {
            assert!((a - b).abs() <= 4.0 * f64::EPSILON * b + 1.7 * 1e-307);
        }
    }

    #[test]
    fn bad_kernel_parameters_are_errors() {
        assert!(SeKernel::from_log(&[0.0, 0.0, 0.0], 0.0, 2).is_err());
        assert!(SeKernel::from_log(&[f64::NAN], 0.0, 2).is_err());
        assert!(SeKernel::from_log(&[0.0], 1e6, 2).is_err());
    }
}
