//! The evolving GP's (`Method::SodEvolving`) scan-long active set: a
//! [`EvolvingActiveSet`] that lives for the whole scan, so it can keep points from lines long
//! past while they still carry information, and where each of its points was measured.

use std::collections::{BTreeMap, BTreeSet};

use faer::Mat;

use super::conditioning::Conditioned;
use super::error::SessionError;
use super::line::ScanLine;
use super::spec::SessionSpec;
use crate::gp::sod::EvolvingActiveSet;
use crate::gp::spec::CheckedSpec;
use crate::gp::types::{Dataset, Hyperparameters};

/// The evolving GP's active set over the whole scan, and where each of its points was measured.
#[derive(Debug, Clone)]
pub(super) struct EvolvingState {
    set: EvolvingActiveSet,
    /// `(line, pixel)` of every point in the set, by point id.
    origin: BTreeMap<u64, (u32, u32)>,
}

impl EvolvingState {
    /// Forgets the origins of evicted points.
    fn sync_origin(&mut self) {
        let ids: BTreeSet<u64> = self.set.ids().into_iter().collect();
        self.origin.retain(|id, _| ids.contains(id));
    }

    /// Lines the set's points come from, ascending.
    pub(super) fn lines(&self) -> Vec<u32> {
        let v: BTreeSet<u32> = self.origin.values().map(|&(l, _)| l).collect();
        v.into_iter().collect()
    }

    /// Points in the set.
    pub(super) fn len(&self) -> usize {
        self.set.len()
    }

    /// The hyperparameters the set judges points under.
    #[cfg(test)]
    pub(super) fn hyperparameters(&self) -> &Hyperparameters {
        self.set.hyperparameters()
    }

    /// Points of the set measured on line `k`.
    #[cfg(test)]
    pub(super) fn points_from(&self, k: u32) -> usize {
        self.origin.values().filter(|o| o.0 == k).count()
    }

    /// The set as training data (oldest first); `None` while it is empty.
    pub(super) fn dataset(&self) -> Option<Dataset> {
        if self.set.is_empty() {
            None
        } else {
            self.set.active().ok()
        }
    }

    /// The set's GP as the model, for the active set whose lowest line is `anchor`; `None` before
    /// the set has a GP.
    pub(super) fn conditioned(&self, anchor: u32) -> Option<Conditioned> {
        let p = self.set.posterior()?;
        Some(Conditioned {
            posterior: Box::new(p.clone()),
            reused: false,
            hyperparameters: self.set.hyperparameters().clone(),
            anchor,
            points_n: self.set.len(),
        })
    }

    /// Offers the valid pixels of `line` (just stored; `rescan`: its index was stored before) to
    /// the scan-long active set in `state` (made here for the first line with valid pixels),
    /// judged under `h` (the session's hyperparameters: a fit's result takes over here, at the
    /// next line). Capacity n_I is `sod.active_size`, or `active_lines x pixels_per_line` (the
    /// paper's two lines). While the set has no GP yet (the first line with valid pixels, or
    /// after a rescan emptied it) every point is admitted unjudged: there is no model to judge
    /// by. A rescanned line first takes its old points out of the set (they describe the surface
    /// as it was before), then its new pixels are offered like any new line's and count as the
    /// newest. On a GP failure midway the points handled so far stay admitted and the error is
    /// returned. Returns the set's posterior with the hyperparameters it used, for the active
    /// set whose lowest line is `anchor`.
    pub(super) fn offer_line(
        state: &mut Option<Self>,
        spec: &SessionSpec,
        checked: &CheckedSpec,
        line: &ScanLine,
        h: Hyperparameters,
        rescan: bool,
        anchor: u32,
    ) -> Result<Conditioned, SessionError> {
        let g = spec.grid;
        let index = line.index;
        let pixels: Vec<u32> = (0..g.pixels_per_line)
            .filter(|&i| line.valid[i as usize])
            .collect();
        let ys: Vec<f64> = pixels.iter().map(|&i| line.values[i as usize]).collect();
        let x = Mat::from_fn(pixels.len(), 2, |r, c| {
            let (px, py) = g.position(pixels[r], index);
            if c == 0 { px } else { py }
        });
        let ev = match state {
            Some(ev) => ev,
            none => {
                if pixels.is_empty() {
                    return Err(SessionError::NoValidPixel);
                }
                let set = EvolvingActiveSet::new(
                    spec.sod_capacity(),
                    2,
                    &spec.sod,
                    h.clone(),
                    checked.priors.clone(),
                )?;
                none.insert(EvolvingState {
                    set,
                    origin: BTreeMap::new(),
                })
            }
        };
        if ev.set.hyperparameters() != &h {
            ev.set.set_hyperparameters(h.clone())?;
        }
        let mut result = Ok(());
        if rescan {
            let origin = &ev.origin;
            result = ev
                .set
                .retain(|id| origin.get(&id).is_none_or(|&(l, _)| l != index))
                .map(|_| ());
            ev.sync_origin();
        }
        // Point k of this line gets id first + k, admitted or not.
        let first = ev.set.next_id();
        if result.is_ok() && !pixels.is_empty() {
            result = if ev.set.posterior().is_none() {
                ev.set.admit_all(x.as_ref(), &ys)
            } else {
                (0..pixels.len())
                    .try_for_each(|k| ev.set.offer(&[x[(k, 0)], x[(k, 1)]], ys[k]).map(|_| ()))
            };
        }
        let handled = (ev.set.next_id() - first) as usize;
        for (id, &pixel) in (first..).zip(&pixels[..handled]) {
            ev.origin.insert(id, (index, pixel));
        }
        ev.sync_origin();
        result?;
        let post = ev
            .set
            .posterior()
            .ok_or(SessionError::EmptyActiveSet)?
            .clone();
        Ok(Conditioned {
            posterior: Box::new(post),
            reused: false,
            hyperparameters: h,
            anchor,
            points_n: ev.set.len(),
        })
    }
}
