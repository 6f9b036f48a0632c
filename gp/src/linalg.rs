//! Dense linear-algebra helpers every GP method shares: the one Cholesky with jitter
//! escalation, half log-determinants, `log 2 pi`, and column-slice access to faer matrices (the
//! elementwise loops work on contiguous columns so LLVM vectorises them).

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::{
    LltRegularization, cholesky_in_place, cholesky_in_place_scratch,
};
use faer::reborrow::ReborrowMut;
use faer::{Mat, MatMut, MatRef, Par};

use super::error::{GpError, Result};

/// `log(2 pi)`.
pub(crate) const LN_2PI: f64 = 1.837_877_066_409_345_5;

/// Whether every column of `m` is contiguous.
pub(crate) fn is_col_major(m: MatRef<'_, f64>) -> bool {
    m.row_stride() == 1 || m.nrows() <= 1
}

/// `m` itself if its columns are contiguous, else a column-major copy held in `store`. Views
/// that are not (a transpose, a row selection) are copied once, so the loops can use slices.
pub(crate) fn col_major<'a>(
    m: MatRef<'a, f64>,
    store: &'a mut Option<Mat<f64>>,
) -> MatRef<'a, f64> {
    if is_col_major(m) {
        m
    } else {
        store.insert(m.to_owned()).as_ref()
    }
}

/// Column `j` of a column-major view as a slice (every matrix here is column-major).
pub(crate) fn col_mut(m: MatMut<'_, f64>, j: usize) -> &mut [f64] {
    m.col_mut(j)
        .try_as_col_major_mut()
        .expect("column-major matrix")
        .as_slice_mut()
}

/// Column `j` of a column-major view as a slice.
pub(crate) fn col_ref(m: MatRef<'_, f64>, j: usize) -> &[f64] {
    m.col(j)
        .try_as_col_major()
        .expect("column-major matrix")
        .as_slice()
}

/// Checks training data: `x` is `y.len() x d` with finite entries, and `y` is finite (emptiness
/// is the caller's to judge).
pub(crate) fn check_data(x: MatRef<'_, f64>, y: &[f64], d: usize) -> Result<()> {
    if x.nrows() != y.len() {
        return Err(GpError::InvalidInput(format!(
            "x has {} rows, y has {} values",
            x.nrows(),
            y.len()
        )));
    }
    check_inputs(x, d, "x")?;
    if y.iter().any(|v| !v.is_finite()) {
        return Err(GpError::InvalidInput("non-finite target".into()));
    }
    Ok(())
}

/// Checks that `x` is `n x d` with finite entries.
pub(crate) fn check_inputs(x: MatRef<'_, f64>, d: usize, what: &str) -> Result<()> {
    if x.ncols() != d {
        return Err(GpError::InvalidInput(format!(
            "{what} has {} columns, expected {d}",
            x.ncols()
        )));
    }
    for j in 0..x.ncols() {
        for i in 0..x.nrows() {
            if !x[(i, j)].is_finite() {
                return Err(GpError::InvalidInput(format!("non-finite entry in {what}")));
            }
        }
    }
    Ok(())
}

/// Factor `a` (symmetric; the lower triangle is read) in place into its lower Cholesky factor
/// (the strict upper triangle is left as it was). `Err(pivot)` if `a` is not positive definite.
pub(crate) fn cholesky_lower_in_place(
    a: MatMut<'_, f64>,
    par: Par,
) -> std::result::Result<(), usize> {
    let n = a.nrows();
    let mut buf = MemBuffer::new(cholesky_in_place_scratch::<f64>(n, par, Default::default()));
    let stack = MemStack::new(&mut buf);
    match cholesky_in_place(
        a,
        LltRegularization::default(),
        par,
        stack,
        Default::default(),
    ) {
        Ok(_) => Ok(()),
        Err(faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index }) => {
            Err(index)
        }
    }
}

/// The jitters [`cholesky_with_jitter`] tries for a kernel matrix: `start`, then tenfold while
/// at most `max` (from 0 the first step is `max * 1e-6`). The first is tried even if above `max`.
pub(crate) fn tenfold_jitters(start: f64, max: f64) -> impl Iterator<Item = f64> {
    std::iter::successors(Some(start), move |&jit| {
        let next = if jit > 0.0 { jit * 10.0 } else { max * 1e-6 };
        (!(next.is_nan() || next > max || jit >= max)).then_some(next)
    })
}

/// Cholesky of `k + jitter I` into `l` (overwritten, lower triangle valid, upper zeroed), trying
/// each jitter of `jitters` in turn until one factors (e.g. [`tenfold_jitters`]). Returns the
/// jitter used; `NotPositiveDefinite` with the last one tried if none factors, `NonFinite` if
/// the factor has a non-finite or non-positive pivot (a NaN in `k` passes the factorisation
/// silently, and more jitter does not remove it). The one Cholesky-with-jitter of the crate.
pub(crate) fn cholesky_with_jitter(
    k: MatRef<'_, f64>,
    mut l: MatMut<'_, f64>,
    jitters: impl IntoIterator<Item = f64>,
    matrix: &'static str,
    par: Par,
) -> Result<f64> {
    let n = k.nrows();
    let mut last = (0, 0.0);
    for jit in jitters {
        l.copy_from(k);
        for i in 0..n {
            l[(i, i)] += jit;
        }
        match cholesky_lower_in_place(l.rb_mut(), par) {
            Ok(()) => {
                for j in 1..n {
                    for i in 0..j {
                        l[(i, j)] = 0.0;
                    }
                }
                if (0..n).all(|i| l[(i, i)].is_finite() && l[(i, i)] > 0.0) {
                    return Ok(jit);
                }
                return Err(GpError::NonFinite(matrix));
            }
            Err(index) => last = (index, jit),
        }
    }
    Err(GpError::NotPositiveDefinite {
        matrix,
        index: last.0,
        jitter: last.1,
    })
}

/// `sum log diag(l)`, half the log-determinant of `l l^T`.
pub(crate) fn half_logdet(l: MatRef<'_, f64>) -> f64 {
    (0..l.nrows()).map(|i| l[(i, i)].ln()).sum()
}

/// One point `(x, y)` of `d` coordinates, finite (what every incremental model's `push`
/// takes), or the error saying which it is not.
pub(crate) fn check_point(x: &[f64], y: f64, d: usize) -> Result<()> {
    if x.len() != d {
        return Err(GpError::InvalidInput(format!(
            "point has {} coordinates, expected {d}",
            x.len()
        )));
    }
    if !y.is_finite() || x.iter().any(|v| !v.is_finite()) {
        return Err(GpError::InvalidInput("non-finite point".into()));
    }
    Ok(())
}

/// `range` as rows of a tracked test set of `rows` (what every incremental model's
/// `predict_tracked` takes), or the error naming both.
pub(crate) fn check_tracked_range(range: &std::ops::Range<usize>, rows: usize) -> Result<()> {
    if range.start > range.end || range.end > rows {
        return Err(GpError::InvalidInput(format!(
            "rows {range:?} of a tracked set of {rows}"
        )));
    }
    Ok(())
}

/// `a . b`.
pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jitter_escalates_then_fails() {
        // Rank-1 matrix: needs jitter.
        let k = Mat::from_fn(4, 4, |_, _| 1.0);
        let mut l = Mat::zeros(4, 4);
        let j = cholesky_with_jitter(
            k.as_ref(),
            l.as_mut(),
            tenfold_jitters(0.0, 1e-2),
            "K",
            Par::Seq,
        )
        .unwrap();
        assert!(j > 0.0 && j <= 1e-2);
        // Indefinite beyond any allowed jitter.
        let k = Mat::from_fn(2, 2, |i, j| if i == j { 1.0 } else { 2.0 });
        let e = cholesky_with_jitter(
            k.as_ref(),
            l.as_mut().submatrix_mut(0, 0, 2, 2),
            tenfold_jitters(1e-6, 1e-2),
            "K",
            Par::Seq,
        );
        assert!(matches!(e, Err(GpError::NotPositiveDefinite { .. })));
    }

    #[test]
    fn tenfold_jitters_start_where_asked_and_stop_at_the_cap() {
        let from_zero: Vec<f64> = tenfold_jitters(0.0, 1e-4).collect();
        assert_eq!(&from_zero[..2], &[0.0, 1e-4 * 1e-6]);
        assert!(from_zero.iter().all(|&j| j <= 1e-4));
        assert!(from_zero.last().unwrap() * 10.0 > 1e-4);
        let above: Vec<f64> = tenfold_jitters(1.0, 1e-2).collect();
        assert_eq!(above, vec![1.0]);
    }
}
