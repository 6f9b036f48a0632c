//! The evolving GP's (`Method::SodEvolving`) scan-long active set: a
//! [`EvolvingActiveSet`] that lives for the whole scan, so it can keep points from lines long
//! past while they still carry information, and where each of its points was measured.

use std::collections::{BTreeMap, BTreeSet};

use faer::Mat;

use super::error::SessionError;
use super::machine::{Conditioned, Session};
use crate::gp::sod::EvolvingActiveSet;

/// The evolving GP's active set over the whole scan, and where each of its points was measured.
#[derive(Debug, Clone)]
pub(super) struct EvolvingState {
    pub(super) set: EvolvingActiveSet,
    /// `(line, pixel)` of every point in the set, by point id.
    pub(super) origin: BTreeMap<u64, (u32, u32)>,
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
}

impl Session {
    /// Evolving GP: offers the valid pixels of line `index` (just stored) to the scan-long active
    /// set, judged under the current hyperparameters (a fit's result takes over here, at the next
    /// line). Capacity n_I is `sod.active_size`, or `active_lines x pixels_per_line` (the paper's
    /// two lines). While the set has no GP yet (the first line with valid pixels, or after a
    /// rescan emptied it) every point is admitted unjudged: there is no model to judge by. A
    /// rescanned line first takes its old points out of the set (they describe the surface as it
    /// was before), then its new pixels are offered like any new line's and count as the newest.
    /// On a GP failure midway the points handled so far stay admitted and the error is returned.
    /// Returns the set's posterior with the hyperparameters it used.
    pub(super) fn evolve(&mut self, index: u32, rescan: bool) -> Result<Conditioned, SessionError> {
        let anchor = self.active_lines().first().copied().unwrap_or(0);
        let g = self.spec.grid;
        let line = &self.lines[&index];
        let pixels: Vec<u32> = (0..g.pixels_per_line)
            .filter(|&i| line.valid[i as usize])
            .collect();
        let ys: Vec<f64> = pixels.iter().map(|&i| line.values[i as usize]).collect();
        let x = Mat::from_fn(pixels.len(), 2, |r, c| {
            let (px, py) = g.position(pixels[r], index);
            if c == 0 { px } else { py }
        });
        let h = match &self.hyp {
            Some(h) => h.clone(),
            None => match self.active_dataset() {
                Some(d) => self.hyperparameters_for(&d)?.0,
                None => return Err(SessionError::NoValidPixel),
            },
        };
        let ev = match &mut self.evolving {
            Some(ev) => ev,
            none => {
                if pixels.is_empty() {
                    return Err(SessionError::NoValidPixel);
                }
                let capacity = self.spec.sod_capacity();
                let set = EvolvingActiveSet::new(
                    capacity,
                    2,
                    &self.spec.sod,
                    h.clone(),
                    self.checked.priors.clone(),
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
