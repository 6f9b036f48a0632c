//! A chunk in, its prediction out: the chunk stored on the line in progress, pushed into the
//! window pixel by pixel, and the rest of the line and the next one predicted from the tracked
//! set, through the guard.

use std::time::Instant;

use super::super::config::SessionDefaults;
use super::super::error::SessionError;
use super::super::forecast::Predictor;
use super::super::guard::{self, ServedPath, measured_reference};
use super::super::line::LineInput;
use super::{LineInProgress, PixelPrediction, PixelState, PixelsInput, PixelsOutcome, SessionView};

impl PixelState {
    /// Takes a chunk of pixels: checks it, stores it on the line in progress, updates the
    /// incremental posterior pixel by pixel and predicts the rest of the line and the next one.
    /// A bad chunk is `Err` and changes nothing. A stored chunk may still get no prediction:
    /// `NoModel` before the session has hyperparameters (before its first line).
    pub(crate) fn accept(
        &mut self,
        chunk: PixelsInput,
        arrived: Instant,
        defaults: &SessionDefaults,
        view: &mut SessionView<'_>,
    ) -> Result<PixelsOutcome, SessionError> {
        self.check_chunk(view.spec, &chunk)?;
        self.take_chunk_token(arrived, defaults)?;
        let g = view.spec.grid;
        let n = g.pixels_per_line as usize;
        let (index, first) = (chunk.line_index, chunk.first_pixel as usize);
        let valid = if chunk.valid.is_empty() {
            vec![true; chunk.values.len()]
        } else {
            chunk.valid
        };
        let starting = self.line.is_none();
        if starting {
            let with_ff = !chunk.feedforward.is_empty();
            self.line = Some(LineInProgress {
                index,
                values: Vec::with_capacity(n),
                valid: Vec::with_capacity(n),
                feedforward: with_ff.then(|| Vec::with_capacity(n)),
                train: Vec::with_capacity(n),
                corrected: with_ff && view.selector.lag().is_some() && view.has_posterior,
                pixel_dwell_s: chunk.pixel_dwell_s,
            });
        }
        // The incremental model first (built on the pixels before this chunk, refactored if the
        // hyperparameters moved), then the chunk, pixel by pixel. A rescanned line's old pixels
        // leave the window when its first chunk comes (the window is rebuilt without them).
        let mut model = self.sync_incremental(view, false);
        if starting && view.lines.contains_key(&index) && model.is_ok() {
            model = self.rebuild_window(view);
        }
        self.chunks += 1;
        let line = self.line.as_mut().expect("line in progress");
        let lag = view
            .selector
            .lag()
            .map(|l| l.at_dwell((line.pixel_dwell_s > 0.0).then_some(line.pixel_dwell_s)));
        line.values.extend_from_slice(&chunk.values);
        line.valid.extend_from_slice(&valid);
        match (&mut line.feedforward, lag) {
            (Some(ff), Some(lag)) if line.corrected => {
                ff.extend_from_slice(&chunk.feedforward);
                // The undo is causal: the pixels before this chunk come out as they did.
                let undone = lag.undo(&line.values, ff);
                line.train.extend_from_slice(&undone[first..]);
            }
            (ff, _) => {
                if let Some(ff) = ff {
                    ff.extend_from_slice(&chunk.feedforward);
                }
                line.train.extend_from_slice(&chunk.values);
            }
        }
        let filled = line.values.len();
        // What the prior continues the line from: the pixels as the window trains on them.
        let train_so_far = guard::filled(&line.train, &line.valid);
        if model.is_ok()
            && let Some(inc) = self.inc.as_mut()
        {
            for (k, (&v, &ok)) in line.train[first..].iter().zip(&valid).enumerate() {
                if ok {
                    let (x, y) = g.position((first + k) as u32, index);
                    self.pushed += 1;
                    if let Err(e) = inc.push(&[x, y], v) {
                        self.epoch += 1;
                        model = Err(e.into());
                        break;
                    }
                }
            }
        }
        let completed = (filled == n).then(|| {
            let l = self.line.take().expect("line in progress");
            self.completed = Some(l.index);
            if l.corrected {
                self.corrected.insert(l.index, l.train);
                let keep = view.spec.active_lines as usize + 2;
                while self.corrected.len() > keep {
                    self.corrected.pop_first();
                }
                if let Some(ff) = l.feedforward {
                    // SELECT scores the line against its lag undone with what was really used.
                    view.selector.feedforward_used(l.index, ff);
                }
            } else {
                self.corrected.remove(&l.index);
            }
            LineInput {
                index: l.index,
                values: l.values,
                valid: l.valid,
                budget_seconds: chunk.budget_seconds,
                feedforward: Vec::new(),
                pixel_dwell_s: l.pixel_dwell_s,
            }
        });
        let prediction = if chunk.no_prediction {
            None
        } else {
            // The line's pixels so far, for the guard's reference of the next line.
            let so_far = match (&completed, &self.line) {
                (Some(c), _) => guard::filled(&c.values, &c.valid),
                (None, Some(l)) => guard::filled(&l.values, &l.valid),
                (None, None) => None,
            };
            let from = filled as u32;
            let train = train_so_far.unwrap_or_default();
            Some(match model {
                Ok(()) => self
                    .pixel_prediction(view, index, from, so_far)
                    .map(|p| self.with_prior(view, p, &train)),
                // Before the session's first line (no hyperparameters) the prior alone predicts.
                Err(e) => self.prior_only(view, index, &train, so_far).ok_or(e),
            })
        };
        Ok(PixelsOutcome {
            prediction,
            completed,
        })
    }

    /// The rest of line `index` from pixel `from` and the next line, from the tracked set.
    ///
    /// Both pass the guard: the rest of this line is held against the line measured before it
    /// (the newest stored one for the scan's first line), the next line against `so_far`, the
    /// pixels of this line measured so far (invalid ones filled), followed by that line.
    fn pixel_prediction(
        &mut self,
        view: &mut SessionView<'_>,
        index: u32,
        from: u32,
        so_far: Option<Vec<f64>>,
    ) -> Result<PixelPrediction, SessionError> {
        let g = view.spec.grid;
        let n = g.pixels_per_line as usize;
        let next = (index + 1 < g.lines).then_some(index + 1);
        let tracked = self.inc.as_ref().and_then(|i| i.tracked_inputs());
        if self.tracked != Some(index) || tracked.is_none() {
            self.track_line(view, index)?;
        }
        let inc = self.inc.as_mut().ok_or(SessionError::NoModel)?;
        let cur = inc.predict_tracked(from as usize..n)?;
        let nxt = match next {
            Some(_) => Some(inc.predict_tracked(n..2 * n)?),
            None => None,
        };
        let points_used = inc.len() as u32;
        let (mut current_mean, mut current_variance) = (cur.mean, cur.var);
        let (mut next_mean, mut next_variance) = nxt.map(|p| (p.mean, p.var)).unwrap_or_default();
        // The guard, as on the line path: the line measured last (before the one in progress)
        // is the reference of the rest of this line; for the next line the pixels of this one
        // measured so far come first.
        let reference = index
            .checked_sub(1)
            .and_then(|k| measured_reference(view.lines, k))
            .or_else(|| measured_reference(view.lines, u32::MAX))
            .ok_or(SessionError::NoValidPixel)?;
        let fallback = view.selector.baseline_mse();
        let current_guard = view.guard.apply(
            ServedPath::Pixel,
            &mut current_mean,
            &mut current_variance,
            &reference[from as usize..],
            fallback,
        );
        let next_guard = match next {
            Some(_) => {
                let mut next_ref = reference.clone();
                if let Some(done) = so_far.filter(|d| d.len() <= next_ref.len()) {
                    next_ref[..done.len()].copy_from_slice(&done);
                }
                view.guard.apply(
                    ServedPath::Pixel,
                    &mut next_mean,
                    &mut next_variance,
                    &next_ref,
                    fallback,
                )
            }
            None => None,
        };
        Ok(PixelPrediction {
            line_index: index,
            first_pixel: from,
            current_mean,
            current_variance,
            next_line: next,
            next_mean,
            next_variance,
            noise_variance: cur.noise_var,
            model_version: view.model_version,
            points_used,
            predictor: if current_guard.is_some() {
                Predictor::MeasuredLine
            } else {
                Predictor::Gp
            },
            current_guard,
            next_guard,
        })
    }

    /// The prior's line `index` before the previous one, as the pixel path trains on it.
    fn previous_train<'a>(&'a self, view: &'a SessionView<'_>, index: u32) -> Option<&'a [f64]> {
        let prev = view.lines.get(&index.checked_sub(1)?)?;
        Some(self.training_values(prev, view.selector))
    }

    /// `p` with the prior's rest of the line and next line in place of the GP's, while the line
    /// path chose the prior (its recent one-line-ahead error is the best); the GP's variances
    /// stay. Through the guard, as the GP's were.
    fn with_prior(
        &self,
        view: &mut SessionView<'_>,
        mut p: PixelPrediction,
        train: &[f64],
    ) -> PixelPrediction {
        if view.selector.last_choice() != Some(Predictor::Prior)
            || p.current_guard.is_some()
            || p.next_guard.is_some()
        {
            return p;
        }
        let Some(prior) = view.prior.as_deref() else {
            return p;
        };
        let previous = self.previous_train(view, p.line_index);
        let Some(rest) = prior.predict_rest(p.line_index, train, previous) else {
            return p;
        };
        let next = p.next_line.and_then(|l| {
            let whole: Vec<f64> = train.iter().chain(&rest).copied().collect();
            prior.predict_line(l, &whole)
        });
        let (Some(reference), true) = (
            p.line_index
                .checked_sub(1)
                .and_then(|k| measured_reference(view.lines, k))
                .or_else(|| measured_reference(view.lines, u32::MAX)),
            rest.len() == p.current_mean.len(),
        ) else {
            return p;
        };
        let bounds = view.guard.bounds();
        let from = p.first_pixel as usize;
        if guard::check_against(bounds, &rest, &p.current_variance, &reference[from..]).is_some() {
            return p;
        }
        if let Some(nm) = &next {
            let mut next_ref = reference.clone();
            let n = train.len().min(next_ref.len());
            next_ref[..n].copy_from_slice(&train[..n]);
            if nm.len() != p.next_mean.len()
                || guard::check_against(bounds, nm, &p.next_variance, &next_ref).is_some()
            {
                return p;
            }
        }
        p.current_mean = rest;
        if let Some(nm) = next {
            p.next_mean = nm;
        }
        p.predictor = Predictor::Prior;
        if let Some(prior) = view.prior.as_deref_mut() {
            prior.served();
        }
        p
    }

    /// The prior's prediction when there is no model yet (the scan's first line, before the
    /// session's first line): the rest of the line from the pixels so far, the next line from
    /// that. Its variance is the guard's fallback's. Through the guard against the pixels so far
    /// (there is no measured line yet). `None` without a usable prior.
    fn prior_only(
        &self,
        view: &mut SessionView<'_>,
        index: u32,
        train: &[f64],
        so_far: Option<Vec<f64>>,
    ) -> Option<PixelPrediction> {
        let n = view.spec.grid.pixels_per_line as usize;
        let previous = self.previous_train(view, index);
        let fitted;
        let prior = match previous {
            Some(_) => view.prior.as_deref()?,
            None => {
                fitted = view.prior.as_deref()?.with_line_in_progress(index, train);
                &fitted
            }
        };
        let mut current_mean = prior.predict_rest(index, train, previous)?;
        let next = (index + 1 < view.spec.grid.lines).then_some(index + 1);
        let whole: Vec<f64> = train.iter().chain(&current_mean).copied().collect();
        let mut next_mean = match next {
            Some(l) => prior.predict_line(l, &whole)?,
            None => Vec::new(),
        };
        let fallback = view.selector.baseline_mse();
        let var = fallback.unwrap_or(guard::MIN_STEP_V * guard::MIN_STEP_V);
        let mut current_variance = vec![var; current_mean.len()];
        let mut next_variance = vec![var; next_mean.len()];
        let mut reference = so_far.unwrap_or_else(|| train.to_vec());
        let last = *reference.last()?;
        reference.resize(n, last);
        let from = train.len().min(n);
        let current_guard = view.guard.apply(
            ServedPath::Pixel,
            &mut current_mean,
            &mut current_variance,
            &reference[from..],
            fallback,
        );
        let next_guard = match next {
            Some(_) => view.guard.apply(
                ServedPath::Pixel,
                &mut next_mean,
                &mut next_variance,
                &reference,
                fallback,
            ),
            None => None,
        };
        let predictor = if current_guard.is_some() || next_guard.is_some() {
            Predictor::MeasuredLine
        } else {
            if let Some(p) = view.prior.as_deref_mut() {
                p.served();
            }
            Predictor::Prior
        };
        Some(PixelPrediction {
            line_index: index,
            first_pixel: from as u32,
            current_mean,
            current_variance,
            next_line: next,
            next_mean,
            next_variance,
            noise_variance: 0.0,
            model_version: view.model_version,
            points_used: 0,
            current_guard,
            next_guard,
            predictor,
        })
    }
}
