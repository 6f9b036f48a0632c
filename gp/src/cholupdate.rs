//! Rank-one and rank-two changes of a lower Cholesky factor in one pass over it: the O(m^2)
//! step of every incremental model's pixel (one point in, the oldest out).
//!
//! The factor (m x m, larger than L2 at m = 333) is read and written once per change: each
//! column takes the rotation of every change in turn (`[L w] Q = [L' 0]`, hyperbolic for a
//! drop), and the same rotations carry `s = L^-1 b` to `L'^-1 (b + W S rho)` (`[s; rho]` is
//! rotated like a row of `[L w]`), so a prediction's mean needs no solve for `b`. The same
//! sweep yields `|L^-1 w|^2` of each change (against the factor the earlier changes left), the
//! quantity a drop must keep below 1.

use faer::linalg::matmul::matmul;
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::reborrow::ReborrowMut;
use faer::{Mat, MatMut, MatRef, Par};

use crate::linalg::{col_mut, col_ref, dot};

/// A tracked test set an incremental model carries through [`rank_change`] by Woodbury, so
/// its predictions need no solve: `t` holds one column per test point (its features, without
/// `A^-1`), `q_j = t_j^T A^-1 t_j` and `mean_j = t_j^T weights`, `weights = A^-1 b`.
pub(crate) struct TrackedChange<'a> {
    pub weights: &'a mut [f64],
    pub t: MatRef<'a, f64>,
    pub q: &'a mut [f64],
    pub mean: &'a mut [f64],
}

/// One rank-one change's rotation of column `k`.
#[derive(Clone, Copy)]
struct Rot {
    /// `L'_kk / L_kk`.
    c: f64,
    /// `x_k / L_kk`.
    sn: f64,
    /// `sign * sn`.
    ssn: f64,
    /// `1 / c`.
    ic: f64,
}

/// The rotation of pivot `lkk` by `x_k` (`sign` +1 adds, -1 drops); `None` if the new pivot
/// would not be positive (or is not finite).
#[inline(always)]
fn rotation(lkk: f64, xk: f64, sign: f64) -> Option<(f64, Rot)> {
    let r2 = lkk * lkk + sign * (xk * xk);
    if !(r2 > 0.0 && r2.is_finite() && lkk > 0.0) {
        return None;
    }
    let r = r2.sqrt();
    let sn = xk / lkk;
    Some((
        r,
        Rot {
            c: r / lkk,
            sn,
            ssn: sign * sn,
            ic: lkk / r,
        },
    ))
}

/// What one change keeps through the sweep: `prod c` so far, `|L^-1 w|^2` so far, and `tau`,
/// the target term `rho` rotated.
#[derive(Clone, Copy)]
struct Carry {
    prod: f64,
    p2: f64,
    tau: f64,
}

impl Carry {
    fn new(rho: f64) -> Self {
        Self {
            prod: 1.0,
            p2: 0.0,
            tau: rho,
        }
    }

    /// Column `k`'s rotation `rot` of this change; `sk` is `s_k`, rotated in place.
    #[inline(always)]
    fn apply(&mut self, rot: Rot, sk: Option<&mut f64>) {
        let p = rot.sn * self.prod;
        self.p2 += p * p;
        self.prod *= rot.c;
        if let Some(sk) = sk {
            let old = *sk;
            *sk = (old + rot.ssn * self.tau) * rot.ic;
            self.tau = (self.tau - rot.sn * old) * rot.ic;
        }
    }
}

/// `L L^T + sum_c sign_c w_c w_c^T` in place for the r = 1 or 2 columns of `w` (applied in
/// order; `w` is clobbered), with `s = L^-1 b` moved to `L'^-1 (b + sum_c sign_c rho_c w_c)`.
/// Returns `|p_c|^2` of each change (`p_c` = `w_c` solved against the factor before it), or
/// `None` if a pivot would not stay positive (`l` is then partly changed).
pub(crate) fn sweep(
    l: MatMut<'_, f64>,
    w: MatMut<'_, f64>,
    sign: &[f64],
    rho: &[f64],
    s: Option<&mut [f64]>,
) -> Option<[f64; 2]> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU supports the features `sweep_avx2` is compiled for.
        return unsafe { sweep_avx2(l, w, sign, rho, s) };
    }
    sweep_body(l, w, sign, rho, s)
}

/// [`sweep`] with its loops compiled for AVX2 (no FMA contraction happens implicitly, so both
/// paths round alike).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn sweep_avx2(
    l: MatMut<'_, f64>,
    w: MatMut<'_, f64>,
    sign: &[f64],
    rho: &[f64],
    s: Option<&mut [f64]>,
) -> Option<[f64; 2]> {
    sweep_body(l, w, sign, rho, s)
}

#[inline(always)]
fn sweep_body(
    mut l: MatMut<'_, f64>,
    w: MatMut<'_, f64>,
    sign: &[f64],
    rho: &[f64],
    mut s: Option<&mut [f64]>,
) -> Option<[f64; 2]> {
    let m = l.nrows();
    let r = w.ncols();
    debug_assert!((1..=2).contains(&r) && sign.len() == r && rho.len() == r);
    debug_assert!(w.nrows() == m && l.ncols() == m && s.as_ref().is_none_or(|s| s.len() == m));
    let (w0, w1) = w.split_at_col_mut(1);
    let x0 = col_mut(w0, 0);
    let mut carry = [
        Carry::new(rho[0]),
        Carry::new(rho.get(1).copied().unwrap_or(0.0)),
    ];
    if r == 1 {
        for k in 0..m {
            let col = col_mut(l.rb_mut(), k);
            let (head, tail) = col.split_at_mut(k + 1);
            let (x0k, x0t) = x0[k..].split_first_mut().expect("k < m");
            let (piv, a) = rotation(head[k], *x0k, sign[0])?;
            head[k] = piv;
            carry[0].apply(a, s.as_deref_mut().map(|s| &mut s[k]));
            for (li, xi) in tail.iter_mut().zip(x0t.iter_mut()) {
                let nl = (*li + a.ssn * *xi) * a.ic;
                *li = nl;
                *xi = a.c * *xi - a.sn * nl;
            }
        }
        return Some([carry[0].p2, 0.0]);
    }
    let x1 = col_mut(w1, 0);
    for k in 0..m {
        let col = col_mut(l.rb_mut(), k);
        let (head, tail) = col.split_at_mut(k + 1);
        let (x0k, x0t) = x0[k..].split_first_mut().expect("k < m");
        let (x1k, x1t) = x1[k..].split_first_mut().expect("k < m");
        let (mid, a) = rotation(head[k], *x0k, sign[0])?;
        carry[0].apply(a, s.as_deref_mut().map(|s| &mut s[k]));
        // The second change's pivot entry is the first's rotated one.
        let (piv, b) = rotation(mid, *x1k, sign[1])?;
        carry[1].apply(b, s.as_deref_mut().map(|s| &mut s[k]));
        head[k] = piv;
        for ((li, xi), yi) in tail.iter_mut().zip(x0t.iter_mut()).zip(x1t.iter_mut()) {
            let l1 = (*li + a.ssn * *xi) * a.ic;
            *xi = a.c * *xi - a.sn * l1;
            let l2 = (l1 + b.ssn * *yi) * b.ic;
            *yi = b.c * *yi - b.sn * l2;
            *li = l2;
        }
    }
    Some([carry[0].p2, carry[1].p2])
}

/// `L L^T += W S W^T` for one or two columns `w` with signs `sign` (+1 adds a point, -1 drops
/// one), in one pass over `l` ([`sweep`]), where `rho` is each column's target term
/// (`b += W S rho`, which the caller applies; `s = L^-1 b`, if given, moves with it). With
/// `tracked`, its weights, `q` and means move to the new `A` and `b` in O(m ns). `false` if the
/// result would not be positive definite by `tol` (a lone drop needs `1 - w^T A^-1 w > tol`; a
/// drop after an add, the same against the added-to `A`) or a pivot would not stay positive:
/// the caller refactors (`l` and `s` may then be clobbered). The pivots' floor is the model's.
#[allow(clippy::needless_range_loop)] // 2 x 2 algebra reads best by index
pub(crate) fn rank_change(
    l: MatMut<'_, f64>,
    w: MatMut<'_, f64>,
    sign: &[f64],
    rho: &[f64],
    tol: f64,
    s: Option<&mut [f64]>,
    tracked: Option<TrackedChange<'_>>,
) -> bool {
    let r = w.ncols();
    debug_assert!((1..=2).contains(&r) && sign.len() == r && rho.len() == r);
    let drops = sign.iter().any(|s| *s < 0.0);
    // A drop's margin: 1 - w_drop^T A^-1 w_drop, the add (if any) applied first.
    let margin = |g00: f64, g01: f64, g11: f64| match (r, sign[0] < 0.0) {
        (1, true) => 1.0 - g00,
        (1, false) => 1.0 + g00,
        _ => 1.0 - (g11 - g01 * g01 / (1.0 + g00)),
    };
    if let Some(tr) = tracked {
        // The Woodbury step needs H = A^-1 W of the factor before the change: P = L^-1 W, its
        // Gram matrix G = W^T A^-1 W, then H = L^-T P.
        let mut p = w.to_owned();
        solve_lower_triangular_in_place(l.as_ref(), p.as_mut(), Par::Seq);
        let mut g = [[0.0; 2]; 2];
        for a in 0..r {
            for b in 0..r {
                g[a][b] = dot(col_ref(p.as_ref(), a), col_ref(p.as_ref(), b));
            }
        }
        let den = margin(g[0][0], g[0][1], g[1][1]);
        if !(den.is_finite() && den > tol) {
            return false;
        }
        if !woodbury(l.as_ref(), p, &g, w.as_ref(), sign, rho, tr) {
            return false;
        }
        return sweep(l, w, sign, rho, s).is_some();
    }
    let Some(p2) = sweep(l, w, sign, rho, s) else {
        return false;
    };
    if !drops {
        return true;
    }
    // The sweep's second |p|^2 is already against the added-to factor.
    let den = match r {
        1 => 1.0 - p2[0],
        _ => 1.0 - p2[1],
    };
    den.is_finite() && den > tol
}

/// The tracked set's weights, `q` and means moved to `A' = A + W S W^T` and `b' = b + W S rho`,
/// from `P = L^-1 W` and its Gram matrix `g`. `false` if the 2 x 2 capacitance is singular.
#[allow(clippy::needless_range_loop)]
fn woodbury(
    l: MatRef<'_, f64>,
    p: Mat<f64>,
    g: &[[f64; 2]; 2],
    w: MatRef<'_, f64>,
    sign: &[f64],
    rho: &[f64],
    tr: TrackedChange<'_>,
) -> bool {
    let r = w.ncols();
    // H = A^-1 W; C = S + G (S = diag(sign) = S^-1); A'^-1 = A^-1 - H C^-1 H^T.
    let mut h = p;
    solve_upper_triangular_in_place(l.transpose(), h.as_mut(), Par::Seq);
    let mut c = [[0.0, 0.0], [0.0, 1.0]];
    for a in 0..r {
        for b in 0..r {
            c[a][b] = g[a][b] + if a == b { sign[a] } else { 0.0 };
        }
    }
    let det = c[0][0] * c[1][1] - c[0][1] * c[1][0];
    if !(det.is_finite() && det != 0.0) {
        return false;
    }
    let ci = [
        [c[1][1] / det, -c[0][1] / det],
        [-c[1][0] / det, c[0][0] / det],
    ];
    // weights' = weights + H kappa, kappa = S rho - C^-1 (W^T weights + G S rho).
    let mut srho = [0.0; 2];
    for a in 0..r {
        srho[a] = sign[a] * rho[a];
    }
    let mut u = [0.0; 2];
    for a in 0..r {
        u[a] = dot(col_ref(w, a), tr.weights);
        for b in 0..r {
            u[a] += g[a][b] * srho[b];
        }
    }
    let mut kappa = [0.0; 2];
    for a in 0..r {
        kappa[a] = srho[a] - (0..r).map(|b| ci[a][b] * u[b]).sum::<f64>();
    }
    for (k, wk) in tr.weights.iter_mut().enumerate() {
        *wk += (0..r).map(|a| h[(k, a)] * kappa[a]).sum::<f64>();
    }
    // E = T^T H (ns x r): the means move by E kappa, q by E C^-1 E^T.
    let mut e = Mat::zeros(tr.t.ncols(), r);
    matmul(
        e.as_mut(),
        faer::Accum::Replace,
        tr.t.transpose(),
        h.as_ref(),
        1.0,
        Par::Seq,
    );
    for j in 0..tr.q.len() {
        let mut ej = [0.0; 2];
        for a in 0..r {
            ej[a] = e[(j, a)];
        }
        let mut quad = 0.0;
        for a in 0..r {
            for b in 0..r {
                quad += ej[a] * ci[a][b] * ej[b];
            }
        }
        tr.q[j] -= quad;
        tr.mean[j] += (0..r).map(|a| ej[a] * kappa[a]).sum::<f64>();
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linalg::cholesky_lower_in_place;

    fn chol(a: &Mat<f64>) -> Mat<f64> {
        let mut l = a.clone();
        cholesky_lower_in_place(l.as_mut(), Par::Seq).unwrap();
        for j in 1..l.ncols() {
            for i in 0..j {
                l[(i, j)] = 0.0;
            }
        }
        l
    }

    /// A rank-two change (add then drop) in one sweep equals the Cholesky of the changed
    /// matrix, `s` equals `L'^-1 b'` and the second `|p|^2` is against the added-to matrix.
    #[test]
    fn one_sweep_matches_the_refactored_matrix() {
        let m = 13;
        let v = |i: usize, k: usize| ((i * 7 + k * 3) as f64 * 0.37).sin();
        let b0: Vec<f64> = (0..m).map(|i| (i as f64 * 0.9).cos()).collect();
        let mut a = Mat::from_fn(m, m, |i, j| if i == j { 1.0 } else { 0.0 });
        for k in 0..20 {
            for i in 0..m {
                for j in 0..m {
                    a[(i, j)] += 0.2 * v(i, k) * v(j, k);
                }
            }
        }
        let w = Mat::from_fn(m, 2, |i, c| {
            0.3 * v(i, 30 + c) + if c == 1 { 0.2 * v(i, 0) } else { 0.0 }
        });
        // Drop a column that is in `a` (so A - w w^T stays >= I).
        let w = Mat::from_fn(m, 2, |i, c| {
            if c == 0 {
                w[(i, 0)]
            } else {
                0.2f64.sqrt() * v(i, 0)
            }
        });
        let (sign, rho) = ([1.0, -1.0], [0.7, -0.4]);
        let mut l = chol(&a);
        let mut s = b0.clone();
        solve_lower_triangular_in_place(
            l.as_ref(),
            faer::ColMut::from_slice_mut(&mut s).as_mat_mut(),
            Par::Seq,
        );
        let mut wc = w.clone();
        let p2 = sweep(l.as_mut(), wc.as_mut(), &sign, &rho, Some(&mut s)).unwrap();
        let mut a2 = a.clone();
        let mut b2 = b0.clone();
        for c in 0..2 {
            for i in 0..m {
                b2[i] += sign[c] * rho[c] * w[(i, c)];
                for j in 0..m {
                    a2[(i, j)] += sign[c] * w[(i, c)] * w[(j, c)];
                }
            }
        }
        let l2 = chol(&a2);
        let mut s2 = b2.clone();
        solve_lower_triangular_in_place(
            l2.as_ref(),
            faer::ColMut::from_slice_mut(&mut s2).as_mat_mut(),
            Par::Seq,
        );
        for j in 0..m {
            for i in j..m {
                assert!((l[(i, j)] - l2[(i, j)]).abs() < 1e-12, "L[{i},{j}]");
            }
            assert!((s[j] - s2[j]).abs() < 1e-12, "s[{j}]");
        }
        // |p_0|^2 = w0^T A^-1 w0; |p_1|^2 = w1^T (A + w0 w0^T)^-1 w1.
        let quad = |l: &Mat<f64>, c: usize, w: &Mat<f64>| {
            let mut p = w.as_ref().subcols(c, 1).to_owned();
            solve_lower_triangular_in_place(l.as_ref(), p.as_mut(), Par::Seq);
            (0..m).map(|i| p[(i, 0)] * p[(i, 0)]).sum::<f64>()
        };
        let mut a1 = a.clone();
        for i in 0..m {
            for j in 0..m {
                a1[(i, j)] += w[(i, 0)] * w[(j, 0)];
            }
        }
        assert!((p2[0] - quad(&chol(&a), 0, &w)).abs() < 1e-12);
        assert!((p2[1] - quad(&chol(&a1), 1, &w)).abs() < 1e-12);
    }

    #[test]
    fn a_drop_past_definiteness_fails() {
        let m = 4;
        let mut l = Mat::from_fn(m, m, |i, j| if i == j { 1.0 } else { 0.0 });
        let mut w = Mat::from_fn(m, 1, |i, _| if i == 2 { 1.5 } else { 0.0 });
        assert!(sweep(l.as_mut(), w.as_mut(), &[-1.0], &[0.0], None).is_none());
    }
}
