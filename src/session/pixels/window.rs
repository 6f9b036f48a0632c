//! Window sync: the pixel window kept in step with the session's hyperparameters (built on the
//! active lines the first time, refactored when they move) and with the lines the line path
//! takes, and the tracked test set (the line being scanned and the next one).

use faer::Mat;

use super::super::error::SessionError;
use super::super::line::ScanLine;
use super::model::conditioned;
use super::{PixelState, SessionView};
use crate::gp::incremental::IncrementalOptions;
use crate::gp::types::{Hyperparameters, Method};

impl PixelState {
    /// Brings the incremental posterior to the session's hyperparameters: built on the active
    /// lines' valid pixels (plus the line in progress) the first time, refactored when they
    /// changed. `NoModel` before the session has hyperparameters. Unless `force`, a model with a
    /// rebuild on its way stays as it is (the pixel path does not pay for the refactor).
    pub(super) fn sync_incremental(
        &mut self,
        view: &SessionView<'_>,
        force: bool,
    ) -> Result<(), SessionError> {
        if !force && self.rebuild_pending && self.inc.is_some() {
            return Ok(());
        }
        let hyp = view.hyp.cloned().ok_or(SessionError::NoModel)?;
        let z = inducing_of(view, &hyp)?;
        if self.inc_hyp.as_ref() == Some(&hyp) && self.inc.is_some() {
            return Ok(());
        }
        self.rebuild_pending = false;
        self.epoch += 1;
        self.pushed = 0;
        if let Some(inc) = self.inc.as_mut() {
            inc.set_hyperparameters(&hyp, z.as_ref().map(Mat::as_ref))?;
        } else {
            let cap = pixel_capacity(view);
            let (x, y) = self.fresh_window(view, cap);
            let z = z.as_ref().map(Mat::as_ref);
            self.inc = Some(conditioned(view.spec.method, &hyp, z, cap, x.as_ref(), &y)?);
            self.tracked = None;
        }
        self.inc_hyp = Some(hyp);
        Ok(())
    }

    /// The window as a fresh build would have it, oldest first: the valid pixels of the active
    /// lines (their training values) but the one in progress, then the line in progress so far;
    /// at most the last `cap`.
    fn fresh_window(&self, view: &SessionView<'_>, cap: usize) -> (Mat<f64>, Vec<f64>) {
        let g = view.spec.grid;
        let current = self.line.as_ref();
        let mut pts: Vec<([f64; 2], f64)> = Vec::new();
        for &k in &view.active_lines {
            if current.is_some_and(|l| l.index == k) {
                continue;
            }
            let l = &view.lines[&k];
            let values = self.training_values(l, &*view.selector);
            for (i, (&v, &ok)) in values.iter().zip(&l.valid).enumerate() {
                if ok {
                    let (x, y) = g.position(i as u32, k);
                    pts.push(([x, y], v));
                }
            }
        }
        if let Some(l) = current {
            for (i, (&v, &ok)) in l.train.iter().zip(&l.valid).enumerate() {
                if ok {
                    let (x, y) = g.position(i as u32, l.index);
                    pts.push(([x, y], v));
                }
            }
        }
        let skip = pts.len().saturating_sub(cap);
        let x = Mat::from_fn(pts.len() - skip, 2, |i, j| pts[skip + i].0[j]);
        (x, pts[skip..].iter().map(|p| p.1).collect())
    }

    /// Conditions the pixel model afresh on [`Self::fresh_window`] (after a rescan).
    pub(super) fn rebuild_window(&mut self, view: &SessionView<'_>) -> Result<(), SessionError> {
        let Some(cap) = self.inc.as_ref().map(|i| i.capacity()) else {
            return Ok(());
        };
        let (x, y) = self.fresh_window(view, cap);
        let inc = self.inc.as_mut().expect("checked");
        self.epoch += 1;
        self.pushed = 0;
        inc.reset_window(x.as_ref(), &y)?;
        self.tracked = None;
        Ok(())
    }

    /// Called by the line path for every accepted line (already stored): a line that did not
    /// come in as chunks (a `line` message) joins the pixel window too, and replaces a partial
    /// line of its index. After a rescan (`rescan`: the index was stored before) the window is
    /// rebuilt from the active lines, so the line's old pixels are not in it twice.
    pub(crate) fn after_line(&mut self, line: &ScanLine, rescan: bool, view: &SessionView<'_>) {
        let by_chunks = self.completed.take() == Some(line.index);
        if !by_chunks {
            // Measured values: a correction from an earlier scan of the line no longer holds.
            self.corrected.remove(&line.index);
        }
        if self.line.as_ref().is_some_and(|l| l.index == line.index) {
            self.line = None;
        }
        // The tracked set (this line's rest and the next line) is done with: not refreshed by
        // the refactor below, and the next line's is made here, off the pixel path.
        if let Some(inc) = self.inc.as_mut() {
            inc.untrack();
        }
        self.tracked = None;
        let had = self.inc.is_some();
        let synced = self.sync_incremental(view, true);
        if had && rescan && synced.is_ok() {
            // A GP failure here leaves the window as it was; the next chunk resyncs.
            let _ = self.rebuild_window(view);
        } else if had && !by_chunks && !rescan {
            self.push_line(line, view);
        }
        // Its pixels are in the window already (by chunks, or built just now); only the
        // hyperparameters may have moved. If the next line would reach the stability bound on
        // the pixel path (fixed inducing inputs: nothing else refactors), refactor here.
        let per_line = 2 * view.spec.grid.pixels_per_line as usize;
        if let Some(inc) = self.inc.as_mut()
            && inc.updates_since_refactor() + per_line >= IncrementalOptions::default().max_updates
        {
            let _ = inc.refactor();
        }
        let next = line.index + 1;
        if next < view.spec.grid.lines && self.inc.is_some() {
            let _ = self.track_line(view, next);
        }
    }

    /// A `line` message's valid pixels into the window.
    fn push_line(&mut self, line: &ScanLine, view: &SessionView<'_>) {
        let g = view.spec.grid;
        let values = match view.lines.get(&line.index) {
            Some(stored) => self.training_values(stored, &*view.selector).to_vec(),
            None => line.values.clone(),
        };
        if let Some(inc) = self.inc.as_mut() {
            for (k, (&v, &ok)) in values.iter().zip(&line.valid).enumerate() {
                if ok {
                    let (x, y) = g.position(k as u32, line.index);
                    self.pushed += 1;
                    // A GP failure here leaves the previous window; the next chunk resyncs.
                    if inc.push(&[x, y], v).is_err() {
                        self.epoch += 1;
                    }
                }
            }
        }
    }

    /// Tracks line `index` and the next one (the pixel path's test set while `index` is
    /// scanned): O(m^2 ns), done by the line path when the line before ends.
    pub(super) fn track_line(
        &mut self,
        view: &SessionView<'_>,
        index: u32,
    ) -> Result<(), SessionError> {
        let g = view.spec.grid;
        let n = g.pixels_per_line as usize;
        let inc = self.inc.as_mut().ok_or(SessionError::NoModel)?;
        let rows = if index + 1 < g.lines { 2 * n } else { n };
        let xs = Mat::from_fn(rows, 2, |r, j| {
            let (x, y) = g.position((r % n) as u32, index + (r / n) as u32);
            if j == 0 { x } else { y }
        });
        inc.track(xs.as_ref())?;
        self.tracked = Some(index);
        Ok(())
    }
}

/// FITC's inducing inputs at `hyp`: the session's fixed ones, or the learned (`NoModel`
/// without either). `None` for the other methods (SSGPR's spectral points are in `hyp`).
pub(super) fn inducing_of(
    view: &SessionView<'_>,
    hyp: &Hyperparameters,
) -> Result<Option<Mat<f64>>, SessionError> {
    if view.spec.method != Method::Fitc {
        return Ok(None);
    }
    view.fixed_inducing
        .or(hyp.points.as_ref())
        .cloned()
        .map(Some)
        .ok_or(SessionError::NoModel)
}

/// Points in the pixel window: for the sliding-window SoD its set's capacity (as the evolving
/// GP's), else `active_lines` lines' worth.
fn pixel_capacity(view: &SessionView<'_>) -> usize {
    let spec = view.spec;
    if spec.method == Method::SodSlidingWindow {
        spec.sod_capacity()
    } else {
        (spec.active_lines * spec.grid.pixels_per_line) as usize
    }
}
