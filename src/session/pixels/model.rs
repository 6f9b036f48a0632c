//! Model dispatch: the pixel path's incremental posterior by the session's method, one
//! [`IncrementalModel`] behind a box.

use faer::MatRef;

use super::super::error::{SessionError, invalid};
use super::super::spec::method_name;
use crate::gp::exact::IncrementalExact;
use crate::gp::fitc::IncrementalFitc;
use crate::gp::incremental::{IncrementalModel, IncrementalOptions};
use crate::gp::ssgpr::IncrementalSsgpr;
use crate::gp::types::{Hyperparameters, Method};

/// The methods with a pixel path (named by the error that refuses the rest).
const PIXEL_METHODS: [Method; 3] = [Method::Fitc, Method::Ssgpr, Method::SodSlidingWindow];

/// The pixel path's incremental posterior: FITC at fixed inducing inputs, SSGPR at fixed
/// spectral points, or the exact GP on the sliding window (SoD).
pub(crate) type PixelModel = Box<dyn IncrementalModel>;

/// Whether `m` has a pixel path: the methods of [`PIXEL_METHODS`], one model each.
pub(super) fn has_pixel_path(m: Method) -> bool {
    matches!(m, Method::Fitc | Method::Ssgpr | Method::SodSlidingWindow)
}

/// The error for a chunk on a session whose method has no pixel path.
pub(super) fn no_pixel_path(m: Method) -> SessionError {
    let [first @ .., last] = PIXEL_METHODS.map(method_name);
    invalid(format!(
        "pixels: the pixel path needs config.method {} or {last} (an incremental posterior \
         over a sliding window), this session uses {}",
        first.join(", "),
        method_name(m)
    ))
}

/// An empty model of `method` at `hyp` with a window of `cap` (`z`: FITC's inducing inputs).
/// `Invalid` for a method without a pixel path.
fn empty(
    method: Method,
    hyp: &Hyperparameters,
    z: Option<MatRef<'_, f64>>,
    cap: usize,
) -> Result<PixelModel, SessionError> {
    let opts = IncrementalOptions::default();
    Ok(match (method, z) {
        (Method::Fitc, Some(z)) => Box::new(IncrementalFitc::new(hyp, z, cap, opts)?),
        (Method::Fitc, None) => return Err(SessionError::NoModel),
        (Method::Ssgpr, _) => Box::new(IncrementalSsgpr::new(hyp, cap, opts)?),
        (Method::SodSlidingWindow, _) => Box::new(IncrementalExact::new(hyp, 2, cap, opts)?),
        (m, _) => return Err(no_pixel_path(m)),
    })
}

/// A pixel model of `method` at `hyp` (and FITC's `z`) with a window of `cap`, conditioned on
/// `(x, y)`.
pub(super) fn conditioned(
    method: Method,
    hyp: &Hyperparameters,
    z: Option<MatRef<'_, f64>>,
    cap: usize,
    x: MatRef<'_, f64>,
    y: &[f64],
) -> Result<PixelModel, SessionError> {
    let mut inc = empty(method, hyp, z, cap)?;
    inc.reset_window(x, y)?;
    Ok(inc)
}
