//! Off-lock rebuilds: after a fit moved the hyperparameters, the pixel model is conditioned
//! afresh on a copy of its window without the session's lock (the O(n m^2) factorisation), then
//! swapped in with the points pushed meanwhile replayed on it.

use faer::Mat;

use super::super::error::SessionError;
use super::model::{PixelModel, conditioned};
use super::window::inducing_of;
use super::{PixelState, SessionView};
use crate::gp::types::{Hyperparameters, Method};

/// The pixel model conditioned afresh at new hyperparameters (after a fit), made from a copy of
/// the window so the factorisation runs without the session's lock (the session's
/// `pixel_rebuild_job`, [`PixelRebuild::run`], the session's `install_pixel_rebuild`).
#[derive(Debug)]
pub struct PixelRebuild {
    hyp: Hyperparameters,
    epoch: u64,
    pushed: u64,
    tracked: Option<u32>,
    inc: Result<PixelModel, SessionError>,
    /// Inputs of the rebuild, consumed by `run`.
    input: Option<RebuildInput>,
}

#[derive(Debug)]
struct RebuildInput {
    method: Method,
    /// FITC's inducing inputs.
    z: Option<Mat<f64>>,
    x: Mat<f64>,
    y: Vec<f64>,
    tracked_xs: Option<Mat<f64>>,
    cap: usize,
}

impl PixelRebuild {
    /// Conditions the copied window at the new hyperparameters (and tracks the copied test
    /// set): CPU-bound, call it off the session's lock.
    pub fn run(mut self) -> Self {
        if let Some(i) = self.input.take() {
            self.inc = (|| {
                let z = i.z.as_ref().map(Mat::as_ref);
                let mut inc = conditioned(i.method, &self.hyp, z, i.cap, i.x.as_ref(), &i.y)?;
                if let Some(xs) = &i.tracked_xs {
                    inc.track(xs.as_ref())?;
                }
                Ok(inc)
            })();
        }
        self
    }
}

impl PixelState {
    /// After a fit moved the hyperparameters: a copy of the pixel window to condition afresh
    /// at them off the lock ([`PixelRebuild::run`]), so that no chunk pays for it. `None` if the
    /// pixel path is not in use or already at them. Chunks meanwhile use the model they have.
    pub(crate) fn rebuild_job(&mut self, view: &SessionView<'_>) -> Option<PixelRebuild> {
        let inc = self.inc.as_ref()?;
        let hyp = view.hyp?.clone();
        if self.inc_hyp.as_ref() == Some(&hyp) {
            return None;
        }
        let z = inducing_of(view, &hyp).ok()?;
        let (x, y) = inc.window();
        self.rebuild_pending = true;
        Some(PixelRebuild {
            hyp,
            epoch: self.epoch,
            pushed: self.pushed,
            tracked: self.tracked,
            inc: Err(SessionError::NoModel),
            input: Some(RebuildInput {
                method: view.spec.method,
                z,
                x,
                y,
                tracked_xs: inc.tracked_inputs().map(|t| t.to_owned()),
                cap: inc.capacity(),
            }),
        })
    }

    /// Swaps in a rebuilt pixel model (`hyp`: the session's hyperparameters now): the points
    /// pushed since its copy are replayed on it (O(m^2) each). Discarded (`false`) if the
    /// session moved on meanwhile (other hyperparameters, a replaced window, a refactor the
    /// line path did); a later chunk or line then refactors as before.
    pub(crate) fn install(&mut self, rebuilt: PixelRebuild, hyp: Option<&Hyperparameters>) -> bool {
        let current = self.inc.as_ref();
        let fits = hyp == Some(&rebuilt.hyp)
            && self.inc_hyp.as_ref() != Some(&rebuilt.hyp)
            && self.epoch == rebuilt.epoch
            && current.is_some_and(|c| {
                (self.pushed - rebuilt.pushed) as usize <= c.len().min(c.capacity())
            });
        let Some(mut inc) = rebuilt.inc.ok().filter(|_| fits) else {
            self.rebuild_pending = false;
            return false;
        };
        let old = self.inc.as_ref().expect("checked");
        let (x, y) = old.window();
        let replay = (self.pushed - rebuilt.pushed) as usize;
        for i in y.len() - replay..y.len() {
            if inc.push(&[x[(i, 0)], x[(i, 1)]], y[i]).is_err() {
                self.rebuild_pending = false;
                return false;
            }
        }
        if self.tracked != rebuilt.tracked {
            inc.untrack();
        }
        inc.carry_counts(old.as_ref());
        self.inc = Some(inc);
        if self.tracked != rebuilt.tracked {
            self.tracked = None;
        }
        self.inc_hyp = Some(rebuilt.hyp);
        self.rebuild_pending = false;
        true
    }
}
