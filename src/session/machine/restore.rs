//! A session restored from the store: its lines replayed, then its model rebuilt at once.

use super::Session;
use crate::gp::model;
use crate::gp::types::{Hyperparameters, Method};
use crate::session::conditioning::Conditioned;
use crate::session::error::SessionError;
use crate::session::line::ScanLine;
use crate::session::spec::SessionSpec;

impl Session {
    /// Restores a session from the store: its lines (in commit order) and latest
    /// hyperparameters. The posterior is rebuilt by [`Self::resume`].
    ///
    /// The evolving GP's active set is not stored: it is rebuilt deterministically by replaying
    /// the lines in commit order through `evolve` (rescans included) under the stored
    /// hyperparameters, so the same store always gives the same set. It equals the set before
    /// the restart when the hyperparameters did not change during the scan (`optimize` false);
    /// after refits it can differ, since the original set judged early lines under earlier
    /// hyperparameters, which the store does not keep. Cost: one offer per stored valid pixel,
    /// O(n_I^2) per admission.
    pub fn restore(
        spec: SessionSpec,
        lines: Vec<ScanLine>,
        hyp: Option<Hyperparameters>,
    ) -> Result<Self, SessionError> {
        let mut s = Self::new(spec)?;
        if let Some(h) = &hyp {
            s.fit.restored(h);
        }
        s.hyp = hyp;
        for l in lines {
            let index = l.index;
            s.observe_guard(&l);
            let rescan = s.lines.insert(index, l).is_some();
            s.newest = Some(index);
            s.data_version += 1;
            if s.spec.method == Method::SodEvolving {
                match s.evolve(index, rescan) {
                    // As in accept_line: the first model's guess becomes the hyperparameters.
                    Ok(c) => {
                        s.hyp.get_or_insert(c.hyperparameters);
                    }
                    Err(e) => {
                        let e = SessionError::Replay {
                            line: index,
                            source: Box::new(e),
                        };
                        s.fit.fail(e.to_string());
                        s.replay_failure = Some(e);
                    }
                }
            }
        }
        s.points_anchor = s.active_lines().first().copied();
        s.refit_prior();
        Ok(s)
    }

    /// After [`Self::restore`]: takes the stored model version and point anchor and conditions
    /// the active set at the stored hyperparameters (or the initial ones if none were saved) at
    /// once, so a restarted server predicts before the next line arrives. The new model's version
    /// is above `version`, which bounds every version the session had before the restart.
    pub fn resume(&mut self, version: u64, points_anchor: Option<u32>) -> Result<(), SessionError> {
        self.model_version = self.model_version.max(version);
        if self.hyp.is_some() && points_anchor.is_some() {
            self.points_anchor = points_anchor;
        }
        let c = if let Some(ev) = &self.evolving {
            // Already replayed by restore: the set's GP is the model.
            let anchor = self.active_lines().first().copied().unwrap_or(0);
            let Some(c) = ev.conditioned(anchor) else {
                return match self.replay_failure.clone() {
                    None => Ok(()),
                    Some(e) => Err(e),
                };
            };
            c
        } else {
            let Some(data) = self.active_dataset() else {
                return Ok(());
            };
            let (h, anchor) = self.hyperparameters_for(&data)?;
            Conditioned {
                posterior: model::condition(&self.checked, &data, &h)?,
                reused: false,
                hyperparameters: h,
                anchor,
                points_n: data.len(),
            }
        };
        self.install(c, false);
        Ok(())
    }
}
