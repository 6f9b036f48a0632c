//! Observations through the ESC's first-order lag: a known causal linear filter of the latent
//! function along each scan line, `y = ff + L (f - ff) + noise`, with `ff` the feedforward the
//! line was scanned with. A GP observed through a linear operator is still a GP, so the methods
//! condition on `y` as measured (`z = y - ff + L ff = L f + noise`) instead of undoing the lag
//! first, which divides the noise by `1 - c`.
//!
//! # The filter
//! Near the dip the ESC is first order: within a line its integrator `u` starts at 0 (reset to
//! the feedforward) and relaxes towards `e = f - ff` with time constant `tau`; a pixel's value is
//! `ff + mean(u)` over the second half of its dwell. With `r = dwell / tau`, `a = exp(-r)` and
//! `c = (2 / r) (exp(-r/2) - exp(-r))`, per pixel `i` of a line
//! ```text
//! (L e)_i = (1 - c) e_i + c u_i,      u_{i+1} = (1 - a) e_i + a u_i,      u_0 = 0,
//! ```
//! so `L` is lower triangular per line: `L_ii = 1 - c`, `L_il = c (1 - a) a^(i-1-l)` for `l < i`.
//! Every product with `L`, `L^T` or `dL/d log tau` below is this recursion, O(n) per vector and
//! O(n m) for the rows of an `m x n` matrix. Each line has its own dwell; `tau` is shared.

use faer::{Mat, MatMut, MatRef};

use super::error::{GpError, Result};
use super::kernel::SeKernel;
use super::linalg::{col_mut, col_ref};

/// One scan line of a lagged dataset: `len` consecutive rows (pixels in scan order) measured
/// with dwell `pixel_dwell_s` per pixel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LagLine {
    /// Pixels (rows of the dataset) in the line.
    pub len: usize,
    /// Dwell per pixel, s (> 0); infinite for a line observed without lag ([`Self::unlagged`]).
    pub pixel_dwell_s: f64,
}

impl LagLine {
    /// A line whose rows are observations of `f` itself (`L = I`): one measured beyond the
    /// first-order model, or already corrected, in a dataset whose other lines are lagged.
    pub fn unlagged(len: usize) -> Self {
        Self {
            len,
            pixel_dwell_s: f64::INFINITY,
        }
    }
}

fn dwell_ok(d: f64) -> bool {
    d > 0.0 && !d.is_nan()
}

/// What a lagged dataset adds to its inputs and targets: how its rows form lines and the
/// feedforward each row was scanned with.
#[derive(Debug, Clone, PartialEq)]
pub struct LagData {
    /// The lines, in row order; their lengths sum to the number of rows.
    pub lines: Vec<LagLine>,
    /// The feedforward per row.
    pub feedforward: Vec<f64>,
}

impl LagData {
    /// Checks the lines cover `n` rows with valid dwells and a finite feedforward per row.
    pub fn check(&self, n: usize) -> Result<()> {
        let total: usize = self.lines.iter().map(|l| l.len).sum();
        if total != n || self.feedforward.len() != n {
            return Err(GpError::InvalidInput(format!(
                "lag lines cover {total} rows and the feedforward {}, the data has {n}",
                self.feedforward.len()
            )));
        }
        if let Some(l) = self.lines.iter().find(|l| !dwell_ok(l.pixel_dwell_s)) {
            return Err(GpError::InvalidInput(format!(
                "lag line dwell {} s is not positive",
                l.pixel_dwell_s
            )));
        }
        if self.feedforward.iter().any(|v| !v.is_finite()) {
            return Err(GpError::InvalidInput("non-finite feedforward".into()));
        }
        Ok(())
    }
}

/// `(a, c)` of one line and their derivatives w.r.t. `log tau`, for `r = dwell / tau`.
///
/// `da/d log tau = a r`, `dc/d log tau = c - 2 a + exp(-r/2)`. For small `r` the difference of
/// exponentials in `c` cancels, so there its series is used (exact to 1e-13 below 1e-4). An
/// infinite `r` is no lag: all four are 0.
pub fn lag_coefficients(r: f64) -> (f64, f64, f64, f64) {
    if r == f64::INFINITY {
        return (0.0, 0.0, 0.0, 0.0);
    }
    let a = (-r).exp();
    let (c, dc) = if r < 1e-4 {
        (
            1.0 - 0.75 * r + 7.0 / 24.0 * r * r,
            0.75 * r - 7.0 / 12.0 * r * r,
        )
    } else {
        let c = (2.0 / r) * ((-r / 2.0).exp() - a);
        (c, c - 2.0 * a + (-r / 2.0).exp())
    };
    (a, c, a * r, dc)
}

/// One line's segment of the operator.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Segment {
    start: usize,
    len: usize,
    a: f64,
    c: f64,
    da: f64,
    dc: f64,
}

/// The lag operator `L` of a dataset at one `tau`.
#[derive(Debug, Clone, PartialEq)]
pub struct LagOperator {
    segments: Vec<Segment>,
    n: usize,
    log_tau: f64,
}

impl LagOperator {
    /// `L` for `lines` at time constant `exp(log_tau)` s.
    pub fn new(lines: &[LagLine], log_tau: f64) -> Result<Self> {
        let tau = log_tau.exp();
        if !(tau.is_finite() && tau > 0.0) {
            return Err(GpError::NonFinite("ESC time constant"));
        }
        let mut start = 0;
        let mut segments = Vec::with_capacity(lines.len());
        for l in lines {
            if !dwell_ok(l.pixel_dwell_s) {
                return Err(GpError::InvalidInput(format!(
                    "lag line dwell {} s is not positive",
                    l.pixel_dwell_s
                )));
            }
            let (a, c, da, dc) = lag_coefficients(l.pixel_dwell_s / tau);
            if ![a, c, da, dc].iter().all(|v| v.is_finite()) {
                return Err(GpError::NonFinite("lag coefficients"));
            }
            segments.push(Segment {
                start,
                len: l.len,
                a,
                c,
                da,
                dc,
            });
            start += l.len;
        }
        Ok(Self {
            segments,
            n: start,
            log_tau,
        })
    }

    /// Rows it acts on.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether it acts on no rows.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The `log tau` it was built at.
    pub fn log_tau(&self) -> f64 {
        self.log_tau
    }

    /// `v <- L v`.
    pub fn apply(&self, v: &mut [f64]) {
        debug_assert_eq!(v.len(), self.n);
        for s in &self.segments {
            let mut u = 0.0;
            for e in &mut v[s.start..s.start + s.len] {
                let x = *e;
                *e = (1.0 - s.c) * x + s.c * u;
                u = (1.0 - s.a) * x + s.a * u;
            }
        }
    }

    /// `v <- L^T v`: `(L^T v)_l = (1 - c) v_l + c (1 - a) sum_{i > l} a^(i-1-l) v_i`, run
    /// backwards along the line.
    pub fn apply_transpose(&self, v: &mut [f64]) {
        debug_assert_eq!(v.len(), self.n);
        for s in &self.segments {
            let mut acc = 0.0;
            for e in v[s.start..s.start + s.len].iter_mut().rev() {
                let x = *e;
                *e = (1.0 - s.c) * x + s.c * (1.0 - s.a) * acc;
                acc = x + s.a * acc;
            }
        }
    }

    /// `(dL / d log tau) v`: the recursion's tangent.
    pub fn tangent(&self, v: &[f64]) -> Vec<f64> {
        debug_assert_eq!(v.len(), self.n);
        let mut out = vec![0.0; self.n];
        for s in &self.segments {
            let (mut u, mut du) = (0.0, 0.0);
            for i in s.start..s.start + s.len {
                let x = v[i];
                out[i] = -s.dc * x + s.dc * u + s.c * du;
                du = -s.da * x + s.da * u + s.a * du;
                u = (1.0 - s.a) * x + s.a * u;
            }
        }
        out
    }

    /// `M <- M L^T` for `M` with one column per row of the data (column-major): every row of
    /// `M` filtered along the line, O(rows) per column.
    pub fn filter_columns(&self, mut m: MatMut<'_, f64>) {
        debug_assert_eq!(m.ncols(), self.n);
        let mut u = vec![0.0; m.nrows()];
        for s in &self.segments {
            u.fill(0.0);
            for i in s.start..s.start + s.len {
                for (x, uk) in col_mut(m.as_mut(), i).iter_mut().zip(u.iter_mut()) {
                    let e = *x;
                    *x = (1.0 - s.c) * e + s.c * *uk;
                    *uk = (1.0 - s.a) * e + s.a * *uk;
                }
            }
        }
    }

    /// `M <- M L` (the adjoint of [`Self::filter_columns`]).
    pub fn filter_columns_transpose(&self, mut m: MatMut<'_, f64>) {
        debug_assert_eq!(m.ncols(), self.n);
        let mut acc = vec![0.0; m.nrows()];
        for s in &self.segments {
            acc.fill(0.0);
            let k = s.c * (1.0 - s.a);
            for i in (s.start..s.start + s.len).rev() {
                for (x, ak) in col_mut(m.as_mut(), i).iter_mut().zip(acc.iter_mut()) {
                    let e = *x;
                    *x = (1.0 - s.c) * e + k * *ak;
                    *ak = e + s.a * *ak;
                }
            }
        }
    }

    /// `<G, M dL^T>` (the sum of the elementwise product) for `G`, `M` with one column per row
    /// of the data: what `d log tau` changes in a term linear in `M L^T`.
    pub fn tangent_columns_dot(&self, g: MatRef<'_, f64>, m: MatRef<'_, f64>) -> f64 {
        debug_assert_eq!((g.nrows(), g.ncols()), (m.nrows(), m.ncols()));
        let rows = m.nrows();
        let (mut u, mut du) = (vec![0.0; rows], vec![0.0; rows]);
        let mut acc = vec![0.0; rows];
        for s in &self.segments {
            u.fill(0.0);
            du.fill(0.0);
            for i in s.start..s.start + s.len {
                let (mi, gi) = (col_ref(m, i), col_ref(g, i));
                for k in 0..rows {
                    let x = mi[k];
                    acc[k] += gi[k] * (-s.dc * x + s.dc * u[k] + s.c * du[k]);
                    du[k] = -s.da * x + s.da * u[k] + s.a * du[k];
                    u[k] = (1.0 - s.a) * x + s.a * u[k];
                }
            }
        }
        acc.iter().sum()
    }

    /// `L` written out (n x n): for the dense references of the tests.
    pub fn dense(&self) -> Mat<f64> {
        let mut out = Mat::zeros(self.n, self.n);
        for s in &self.segments {
            for i in 0..s.len {
                for (l, v) in segment_row(s, i).into_iter().enumerate() {
                    out[(s.start + i, s.start + l)] = v;
                }
            }
        }
        out
    }

    /// `dL / d log tau` written out (n x n).
    pub fn dense_tangent(&self) -> Mat<f64> {
        let mut out = Mat::zeros(self.n, self.n);
        for s in &self.segments {
            for i in 0..s.len {
                for (l, v) in segment_tangent_row(s, i).into_iter().enumerate() {
                    out[(s.start + i, s.start + l)] = v;
                }
            }
        }
        out
    }
}

/// Row `i` of a segment's `L`, entries `0..=i`.
fn segment_row(s: &Segment, i: usize) -> Vec<f64> {
    let mut row = vec![0.0; i + 1];
    row[i] = 1.0 - s.c;
    let mut p = s.c * (1.0 - s.a);
    for l in (0..i).rev() {
        row[l] = p;
        p *= s.a;
    }
    row
}

/// Row `i` of a segment's `dL / d log tau`: with `p = i - 1 - l`,
/// `a^p [dc (1 - a) - c da + c (1 - a) p r]` below the diagonal (`da = a r`), `-dc` on it.
fn segment_tangent_row(s: &Segment, i: usize) -> Vec<f64> {
    let mut row = vec![0.0; i + 1];
    row[i] = -s.dc;
    let r = if s.a > 0.0 { s.da / s.a } else { 0.0 };
    let mut ap = 1.0;
    for (p, l) in (0..i).rev().enumerate() {
        let p = p as f64;
        row[l] = ap * (s.dc * (1.0 - s.a) - s.c * s.da + s.c * (1.0 - s.a) * p * r);
        ap *= s.a;
    }
    row
}

/// The prior covariance's diagonal under the lag, `diag(L K L^T)`, and the gradient of
/// `sum_i gd_i diag(L K L^T)_i` w.r.t. the kernel's parameters and `log tau`. Only pairs within
/// a line meet: O(len^2) per line (kernel block, its filtered columns, explicit rows of `L`),
/// recomputed per call so no line-sized block is kept.
pub(crate) struct FilteredDiagonal;

impl FilteredDiagonal {
    /// `diag(L K(x, x) L^T)`.
    pub(crate) fn diag(op: &LagOperator, kern: &SeKernel, x: MatRef<'_, f64>) -> Vec<f64> {
        let mut out = vec![0.0; op.n];
        for s in &op.segments {
            let (_, lk) = block(op, s, kern, x);
            for i in 0..s.len {
                let row = segment_row(s, i);
                out[s.start + i] = row.iter().enumerate().map(|(l, v)| v * lk[(i, l)]).sum();
            }
        }
        out
    }

    /// `(d/d log ell_j per axis, d/d log sf, d/d log tau)` of `sum_i gd_i diag(L K L^T)_i`.
    ///
    /// `d K_kl / d log ell_j = K_kl (x_kj - x_lj)^2 / ell_j^2` enters as `<L^T diag(gd) L, dK>`;
    /// `diag` is proportional to `sf^2`; `tau` as `2 diag(dL K L^T) = 2 sum_l dL_il (L K)_il`.
    pub(crate) fn gradient(
        op: &LagOperator,
        kern: &SeKernel,
        x: MatRef<'_, f64>,
        gd: &[f64],
        diag: &[f64],
    ) -> (Vec<f64>, f64, f64) {
        let d = x.ncols();
        let mut ell = vec![0.0; d];
        let mut tau = 0.0;
        let sf: f64 = 2.0 * gd.iter().zip(diag).map(|(g, v)| g * v).sum::<f64>();
        for s in &op.segments {
            let (k, lk) = block(op, s, kern, x);
            // W = L^T diag(gd) L: rows of diag(gd) L, then L^T down each column.
            let mut w = Mat::<f64>::zeros(s.len, s.len);
            for i in 0..s.len {
                let gi = gd[s.start + i];
                for (l, v) in segment_row(s, i).into_iter().enumerate() {
                    w[(i, l)] = gi * v;
                }
                let trow = segment_tangent_row(s, i);
                tau += 2.0
                    * gi
                    * trow
                        .iter()
                        .enumerate()
                        .map(|(l, v)| v * lk[(i, l)])
                        .sum::<f64>();
            }
            for l in 0..s.len {
                let col = col_mut(w.as_mut(), l);
                let mut acc = 0.0;
                for e in col.iter_mut().rev() {
                    let v = *e;
                    *e = (1.0 - s.c) * v + s.c * (1.0 - s.a) * acc;
                    acc = v + s.a * acc;
                }
            }
            for (j, e) in ell.iter_mut().enumerate() {
                let xj = col_ref(x, j);
                let xs = &xj[s.start..s.start + s.len];
                let mut acc = 0.0;
                for l in 0..s.len {
                    let (wl, kl) = (col_ref(w.as_ref(), l), col_ref(k.as_ref(), l));
                    for kk in 0..s.len {
                        let t = xs[kk] - xs[l];
                        acc += wl[kk] * kl[kk] * t * t;
                    }
                }
                *e += acc * kern.inv_ell2[j];
            }
        }
        (ell, sf, tau)
    }
}

/// A segment's kernel block `K` and `L K` (its columns filtered).
fn block(
    op: &LagOperator,
    s: &Segment,
    kern: &SeKernel,
    x: MatRef<'_, f64>,
) -> (Mat<f64>, Mat<f64>) {
    let _ = op;
    let xs = x.subrows(s.start, s.len);
    let k = kern.cross(xs, xs);
    let mut lk = k.clone();
    for l in 0..s.len {
        let col = col_mut(lk.as_mut(), l);
        let mut u = 0.0;
        for e in col.iter_mut() {
            let v = *e;
            *e = (1.0 - s.c) * v + s.c * u;
            u = (1.0 - s.a) * v + s.a * u;
        }
    }
    (k, lk)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn op() -> LagOperator {
        let lines = [
            LagLine {
                len: 5,
                pixel_dwell_s: 0.004,
            },
            LagLine {
                len: 4,
                pixel_dwell_s: 0.02,
            },
            LagLine {
                len: 3,
                pixel_dwell_s: 1e-7,
            },
        ];
        LagOperator::new(&lines, 0.04f64.ln()).unwrap()
    }

    fn vecs(n: usize) -> Vec<f64> {
        (0..n)
            .map(|i| ((i * 7 + 3) % 11) as f64 * 0.3 - 1.2)
            .collect()
    }

    #[test]
    fn recursions_match_the_dense_operator() {
        let op = op();
        let (l, dl) = (op.dense(), op.dense_tangent());
        let v = vecs(op.len());
        let mut lv = v.clone();
        op.apply(&mut lv);
        let mut ltv = v.clone();
        op.apply_transpose(&mut ltv);
        let dlv = op.tangent(&v);
        for i in 0..op.len() {
            let (mut a, mut b, mut c) = (0.0, 0.0, 0.0);
            for k in 0..op.len() {
                a += l[(i, k)] * v[k];
                b += l[(k, i)] * v[k];
                c += dl[(i, k)] * v[k];
            }
            assert!((a - lv[i]).abs() < 1e-14, "L v row {i}");
            assert!((b - ltv[i]).abs() < 1e-14, "L^T v row {i}");
            assert!((c - dlv[i]).abs() < 1e-13, "dL v row {i}");
        }
        // Rows of a matrix: M L^T, M L and <G, M dL^T>.
        let m = Mat::from_fn(3, op.len(), |r, i| v[(i + r) % op.len()]);
        let g = Mat::from_fn(3, op.len(), |r, i| v[(2 * i + r) % op.len()]);
        let mut ml = m.clone();
        op.filter_columns(ml.as_mut());
        let mut mlt = m.clone();
        op.filter_columns_transpose(mlt.as_mut());
        let want = &m * l.transpose();
        let want_t = &m * &l;
        let want_dot: f64 = {
            let p = &m * dl.transpose();
            (0..3)
                .map(|r| (0..op.len()).map(|i| p[(r, i)] * g[(r, i)]).sum::<f64>())
                .sum()
        };
        for r in 0..3 {
            for i in 0..op.len() {
                assert!((ml[(r, i)] - want[(r, i)]).abs() < 1e-14);
                assert!((mlt[(r, i)] - want_t[(r, i)]).abs() < 1e-14);
            }
        }
        assert!((op.tangent_columns_dot(g.as_ref(), m.as_ref()) - want_dot).abs() < 1e-12);
    }

    #[test]
    fn the_tangent_is_the_derivative_of_the_operator() {
        let lines = op().segments.iter().map(|s| s.len).collect::<Vec<_>>();
        let dwells = [0.004, 0.02, 1e-7];
        let lines: Vec<LagLine> = lines
            .iter()
            .zip(dwells)
            .map(|(&len, pixel_dwell_s)| LagLine { len, pixel_dwell_s })
            .collect();
        let t0 = 0.04f64.ln();
        let h = 1e-6;
        let lp = LagOperator::new(&lines, t0 + h).unwrap().dense();
        let lm = LagOperator::new(&lines, t0 - h).unwrap().dense();
        let dl = LagOperator::new(&lines, t0).unwrap().dense_tangent();
        for i in 0..dl.nrows() {
            for k in 0..dl.ncols() {
                let fd = (lp[(i, k)] - lm[(i, k)]) / (2.0 * h);
                assert!(
                    (fd - dl[(i, k)]).abs() < 1e-8,
                    "({i}, {k}): {fd} vs {}",
                    dl[(i, k)]
                );
            }
        }
    }

    #[test]
    fn the_series_and_the_closed_form_meet_at_the_switch() {
        let (a0, c0, da0, dc0) = lag_coefficients(1e-4 * (1.0 - 1e-12));
        let (a1, c1, da1, dc1) = lag_coefficients(1e-4);
        assert!((a0 - a1).abs() < 1e-15 && (da0 - da1).abs() < 1e-15);
        assert!((c0 - c1).abs() < 1e-12, "{c0} vs {c1}");
        assert!((dc0 - dc1).abs() < 1e-11, "{dc0} vs {dc1}");
    }

    #[test]
    fn bad_lines_are_errors() {
        let bad = [LagLine {
            len: 2,
            pixel_dwell_s: 0.0,
        }];
        assert!(LagOperator::new(&bad, 0.0).is_err());
        assert!(LagOperator::new(&[], f64::INFINITY).is_err());
        let data = LagData {
            lines: vec![LagLine {
                len: 2,
                pixel_dwell_s: 0.01,
            }],
            feedforward: vec![0.0; 3],
        };
        assert!(data.check(2).is_err());
    }
}
