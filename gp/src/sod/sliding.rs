//! The sliding window (Van Vaerenbergh 2006): the n_I most recent points (data come in
//! acquisition order, the most recent last). Its pixel path is
//! [`crate::exact::IncrementalExact`].

/// Indices of the sliding window: the `n_active` most recent rows.
pub fn sliding_window(n: usize, n_active: usize) -> std::ops::Range<usize> {
    n.saturating_sub(n_active)..n
}
