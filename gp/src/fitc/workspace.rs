//! The preallocated buffers one FITC model reuses across evaluations, so the optimiser's loop
//! does not reallocate.

use faer::Mat;

/// Preallocated buffers of one FITC model: reused across evaluations so the per-line update does
/// not reallocate in the optimiser's loop (they are resized only when n or m change).
#[derive(Debug)]
pub struct FitcWorkspace {
    pub(super) kuu: Mat<f64>,
    pub(super) luu: Mat<f64>,
    pub(super) la: Mat<f64>,
    pub(super) guu: Mat<f64>,
    pub(super) ainv: Mat<f64>,
    pub(super) kuf: Mat<f64>,
    pub(super) v: Mat<f64>,
    pub(super) c: Mat<f64>,
    pub(super) t: Mat<f64>,
    pub(super) g: Vec<f64>,
    pub(super) r: Vec<f64>,
    pub(super) al: Vec<f64>,
    pub(super) u: Vec<f64>,
    /// Under the ESC's lag: the prior diagonal `diag(L Kff L^T)` and `L 1`.
    pub(super) diag: Vec<f64>,
    pub(super) lone: Vec<f64>,
    /// `w = Kuu^-1 Kuf al`, which is also the predictive weight vector `alpha`.
    pub(super) w: Mat<f64>,
    pub(super) s: Mat<f64>,
    pub(super) jitter: f64,
}

impl Default for FitcWorkspace {
    fn default() -> Self {
        let e = || Mat::zeros(0, 0);
        Self {
            kuu: e(),
            luu: e(),
            la: e(),
            guu: e(),
            ainv: e(),
            kuf: e(),
            v: e(),
            c: e(),
            t: e(),
            g: Vec::new(),
            r: Vec::new(),
            al: Vec::new(),
            u: Vec::new(),
            diag: Vec::new(),
            lone: Vec::new(),
            w: e(),
            s: e(),
            jitter: 0.0,
        }
    }
}

pub(super) fn ensure(mat: &mut Mat<f64>, r: usize, c: usize) {
    if mat.nrows() != r || mat.ncols() != c {
        *mat = Mat::zeros(r, c);
    }
}
