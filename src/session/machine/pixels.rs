//! The session's face of the pixel path: what it lends [`PixelState`] (a [`SessionView`] of
//! disjoint borrows) and the calls the service makes.

use std::time::{Instant, SystemTime};

use super::Session;
use crate::gp::incremental::RefactorCounts;
use crate::session::config::SessionDefaults;
use crate::session::error::SessionError;
use crate::session::pixels::{PixelRebuild, PixelState, PixelsInput, PixelsOutcome, SessionView};

impl Session {
    /// The pixel path's state and what it reads of the session (disjoint borrows).
    pub(super) fn pixel_parts(&mut self) -> (&mut PixelState, SessionView<'_>) {
        let active_lines = self.active_lines();
        let view = SessionView {
            spec: &self.spec,
            fixed_inducing: self.checked.fixed_inducing.as_ref(),
            hyp: self.hyp.as_ref(),
            lines: &self.lines,
            active_lines,
            selector: &mut self.selector,
            guard: &mut self.guard,
            has_posterior: self.posterior.is_some(),
            model_version: self.model_version,
            prior: self.prior.as_mut(),
        };
        (&mut self.pixels, view)
    }

    /// Takes a chunk of pixels (see [`PixelState`]'s rules in `pixels`): stored on the line in
    /// progress, pushed into the pixel window, the rest of the line and the next one predicted.
    /// A bad chunk is `Err` and changes nothing.
    pub fn accept_pixels(
        &mut self,
        chunk: PixelsInput,
        arrived: Instant,
        defaults: &SessionDefaults,
    ) -> Result<PixelsOutcome, SessionError> {
        let (pixels, mut view) = self.pixel_parts();
        let outcome = pixels.accept(chunk, arrived, defaults, &mut view)?;
        self.updated_at = SystemTime::now();
        Ok(outcome)
    }

    /// The line in progress on the pixel path: its index and pixels received.
    pub fn line_in_progress(&self) -> Option<(u32, u32)> {
        self.pixels.line_in_progress()
    }

    /// Whether the pixel path is in use (a chunk was received).
    pub fn pixel_path_in_use(&self) -> bool {
        self.pixels.in_use()
    }

    /// Points in the pixel path's window (0 if it is not in use).
    pub fn pixel_window_points(&self) -> usize {
        self.pixels.window_points()
    }

    /// Bytes the pixel path holds: bounded by the window (O(n (m + d) + m^2 + m ns)).
    pub fn pixel_memory_bytes(&self) -> usize {
        self.pixels.memory_bytes()
    }

    /// Refactorisations of the pixel path's model so far (`None` if it is not in use).
    pub fn pixel_refactors(&self) -> Option<RefactorCounts> {
        self.pixels.refactors()
    }

    /// After a fit moved the hyperparameters: a copy of the pixel window to condition afresh
    /// off the lock ([`PixelRebuild::run`]). `None` if the pixel path is not in use or already
    /// at them.
    pub fn pixel_rebuild_job(&mut self) -> Option<PixelRebuild> {
        let (pixels, view) = self.pixel_parts();
        pixels.rebuild_job(&view)
    }

    /// Swaps in a rebuilt pixel model; `false` if the session moved on meanwhile.
    pub fn install_pixel_rebuild(&mut self, rebuilt: PixelRebuild) -> bool {
        self.pixels.install(rebuilt, self.hyp.as_ref())
    }
}
