//! The one interface of an incremental posterior over a sliding window of points at fixed
//! hyperparameters (the pixel path of a scan: one point in, the oldest out, per pixel), and the
//! window bookkeeping every such model shares.
//!
//! Compare linfa's `Fit` and `IncrementalFit`: [`GpMethod`](crate::method::GpMethod) conditions
//! or fits a dataset at once; an [`IncrementalModel`] keeps its factors current point by point.
//! A model supplies only its maths ([`WindowFactors`]: condition the window afresh, update the
//! factors for a point in or out, and [`WindowPosterior`]: predict); [`IncrementalModel`] is
//! implemented once for all of them on top: the capacity, the trimming, when a failed or
//! too-long-running update refactors and how that is counted, the generation.
//!
//! FITC ([`crate::fitc::IncrementalFitc`]), SSGPR ([`crate::ssgpr::IncrementalSsgpr`]) and the
//! exact GP of the sliding-window subset of data ([`crate::exact::IncrementalExact`]) implement it.

use std::collections::VecDeque;
use std::fmt::Debug;
use std::ops::Range;

use faer::{Mat, MatRef};

use crate::error::Result;
use crate::linalg::{check_data, check_point};
use crate::types::{Hyperparameters, Predictive};
pub use crate::types::{IncrementalOptions, RefactorCounts};

/// One point of a window, with what its model keeps of it (`E`: FITC's projection and
/// diagonal; nothing for the other models).
#[derive(Debug, Clone, Default)]
pub struct Entry<E> {
    /// The input (`d` values).
    pub x: Vec<f64>,
    /// The target.
    pub y: f64,
    /// The model's own quantities of the point.
    pub extra: E,
}

/// The points of a sliding window (oldest first) and its bookkeeping: capacity, rank-one changes
/// since the last refactorisation, refactorisations by cause, generation.
#[derive(Debug, Clone)]
pub struct Window<E = ()> {
    points: VecDeque<Entry<E>>,
    capacity: usize,
    dim: usize,
    opts: IncrementalOptions,
    updates: usize,
    generation: u64,
    counts: RefactorCounts,
}

impl<E: Default> Window<E> {
    /// An empty window of at most `capacity` points of dimension `dim`.
    pub fn new(capacity: usize, dim: usize, opts: IncrementalOptions) -> Self {
        Self {
            points: VecDeque::with_capacity(capacity + 1),
            capacity,
            dim,
            opts,
            updates: 0,
            generation: 0,
            counts: RefactorCounts::default(),
        }
    }

    /// Points in the window.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether the window is empty.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The most points the window holds.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// The input dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The options of the incremental updates.
    pub fn options(&self) -> IncrementalOptions {
        self.opts
    }

    /// Rank-one changes since the last refactorisation.
    pub fn updates(&self) -> usize {
        self.updates
    }

    /// Increments on every refactorisation.
    pub fn generation(&self) -> u64 {
        self.generation
    }

    /// Refactorisations so far, by cause.
    pub fn refactors(&self) -> RefactorCounts {
        self.counts
    }

    /// The points, oldest first.
    pub fn iter(&self) -> impl ExactSizeIterator<Item = &Entry<E>> {
        self.points.iter()
    }

    /// The points, oldest first, for a model to refresh its quantities of them.
    pub fn iter_mut(&mut self) -> impl ExactSizeIterator<Item = &mut Entry<E>> {
        self.points.iter_mut()
    }

    /// The window's points (oldest first) as `(x, y)`: what a fresh conditioning would use.
    pub fn points(&self) -> (Mat<f64>, Vec<f64>) {
        let x = Mat::from_fn(self.points.len(), self.dim, |i, j| self.points[i].x[j]);
        (x, self.points.iter().map(|p| p.y).collect())
    }

    /// Appends a point with the model's quantities of it.
    pub fn push_entry(&mut self, entry: Entry<E>) {
        self.points.push_back(entry);
    }

    /// Appends `(x, y)`, its model quantities still to compute.
    pub fn push(&mut self, x: &[f64], y: f64) {
        self.push_entry(Entry {
            x: x.to_vec(),
            y,
            extra: E::default(),
        });
    }

    /// Drops the oldest point, if any, and returns it (a model may reuse its buffers).
    pub fn pop_front(&mut self) -> Option<Entry<E>> {
        self.points.pop_front()
    }

    /// Counts `r` rank-one changes of the factors.
    pub fn count_updates(&mut self, r: usize) {
        self.updates += r;
    }

    /// Drops the oldest points beyond capacity.
    fn trim(&mut self) {
        while self.points.len() > self.capacity {
            self.points.pop_front();
        }
    }

    /// Replaces the points by the last `capacity` rows of `(x, y)` (checked by the caller).
    fn replace(&mut self, x: MatRef<'_, f64>, y: &[f64]) {
        let skip = y.len().saturating_sub(self.capacity);
        self.points = (skip..y.len())
            .map(|i| Entry {
                x: (0..self.dim).map(|j| x[(i, j)]).collect(),
                y: y[i],
                extra: E::default(),
            })
            .collect();
    }

    /// A refactorisation starts: a new generation, no rank-one change since.
    pub fn start_refactor(&mut self) {
        self.generation += 1;
        self.updates = 0;
    }
}

impl<E> std::ops::Index<usize> for Window<E> {
    type Output = Entry<E>;

    fn index(&self, i: usize) -> &Entry<E> {
        &self.points[i]
    }
}

/// What the posterior of a window answers: predictions anywhere, and a *tracked* test set kept
/// current by every change so that its predictions cost no solve.
pub trait WindowPosterior {
    /// The hyperparameters in use.
    fn hyperparameters(&self) -> &Hyperparameters;

    /// Bytes held by the window, the factors and the tracked set (the per-session memory bound).
    fn memory_bytes(&self) -> usize;

    /// Mean and latent variance at `xs` (ns x d) from the current factors. The prior while
    /// nothing is factored.
    fn predict(&self, xs: MatRef<'_, f64>) -> Result<Predictive>;

    /// Tracks `xs` (ns x d): [`Self::predict_tracked`] then answers for any range of its rows
    /// without a solve. Replaces the previous set.
    fn track(&mut self, xs: MatRef<'_, f64>) -> Result<()>;

    /// The tracked test inputs, if any.
    fn tracked_inputs(&self) -> Option<MatRef<'_, f64>>;

    /// Mean and latent variance at rows `range` of the tracked set.
    fn predict_tracked(&self, range: Range<usize>) -> Result<Predictive>;

    /// Stops tracking (a set no one asks for is not updated on the way to the next `track`).
    fn untrack(&mut self);
}

/// The maths a model supplies to be an [`IncrementalModel`]: its factors of the window, afresh
/// and by updates. The window itself ([`Window`]) and when to refactor are not its business.
pub trait WindowFactors: WindowPosterior + Clone + Debug + Send + Sync + 'static {
    /// What the model keeps of each point.
    type Extra: Default + Clone + Debug + Send + Sync;

    /// The window.
    fn window_state(&self) -> &Window<Self::Extra>;

    /// The window, to change.
    fn window_state_mut(&mut self) -> &mut Window<Self::Extra>;

    /// An empty model like this one (capacity, options) at `hyp`; `inducing`: inducing inputs
    /// fixed apart from `hyp` (FITC's; `None`: `hyp.points`; the other models ignore it).
    fn at(&self, hyp: &Hyperparameters, inducing: Option<MatRef<'_, f64>>) -> Result<Self>;

    /// Whether the window is factored (a push or a drop can update the factors).
    fn factored(&self) -> bool;

    /// Factors the non-empty window afresh (the model's fresh-conditioning code path) and
    /// refills the tracked set. On error the caller drops the factors.
    fn condition(&mut self) -> Result<()>;

    /// Drops the factors and empties the tracked set's (predictions are the prior).
    fn unfactor(&mut self);

    /// Appends `(x, y)` (checked) to the window and the factors; if the window is then over
    /// capacity, also drops its oldest point from the factors (the window's trimming is not its
    /// business). `false` if an update would lose definiteness: the window is then refactored.
    fn push_update(&mut self, x: &[f64], y: f64) -> bool;

    /// Drops the oldest point of a factored window from the factors and the window. `false` if
    /// the update would lose definiteness (nothing dropped): the point is then dropped and the
    /// window refactored.
    fn pop_update(&mut self) -> bool;
}

/// An incremental posterior over a sliding window of points, updated one point at a time.
/// Implemented for every [`WindowFactors`].
pub trait IncrementalModel: WindowPosterior + Debug + Send + Sync {
    /// Points in the window.
    fn len(&self) -> usize;

    /// Whether the window is empty.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The most points the window holds.
    fn capacity(&self) -> usize;

    /// Rank-one changes since the last refactorisation.
    fn updates_since_refactor(&self) -> usize;

    /// Refactorisations so far (each also increments [`Self::generation`]), by cause.
    fn refactors(&self) -> RefactorCounts;

    /// Increments on every refactorisation.
    fn generation(&self) -> u64;

    /// The window's points (oldest first) as `(x, y)`: what a fresh conditioning would use.
    fn window(&self) -> (Mat<f64>, Vec<f64>);

    /// New hyperparameters after a fit (`inducing`: FITC's inducing inputs when fixed apart
    /// from `hyp`, else `hyp.points`): the window is conditioned afresh. On error nothing
    /// changes.
    fn set_hyperparameters(
        &mut self,
        hyp: &Hyperparameters,
        inducing: Option<MatRef<'_, f64>>,
    ) -> Result<()>;

    /// Replaces the window by the last `capacity` rows of `(x, y)` and conditions it afresh (one
    /// factorisation instead of n updates). On error the window is empty.
    fn reset_window(&mut self, x: MatRef<'_, f64>, y: &[f64]) -> Result<()>;

    /// Conditions the window afresh (same hyperparameters).
    fn refactor(&mut self) -> Result<()>;

    /// Adds `(x, y)` and, if the window is then over capacity, drops its oldest point. Refuses a
    /// non-finite value or a wrong dimension without changing anything.
    fn push(&mut self, x: &[f64], y: f64) -> Result<()>;

    /// Drops the oldest point (no-op on an empty window).
    fn pop_oldest(&mut self) -> Result<()>;

    /// Takes over `old`'s refactorisation counts and generation, plus one requested
    /// refactorisation (this model was conditioned afresh in its place).
    fn carry_counts(&mut self, old: &dyn IncrementalModel);
}

/// A refactorisation: a new generation, and the factors afresh (none for an empty window).
fn rebuild<M: WindowFactors>(m: &mut M) -> Result<()> {
    m.window_state_mut().start_refactor();
    if m.window_state().is_empty() {
        m.unfactor();
        return Ok(());
    }
    let r = m.condition();
    if r.is_err() {
        m.unfactor();
    }
    r
}

impl<M: WindowFactors> IncrementalModel for M {
    fn len(&self) -> usize {
        self.window_state().len()
    }

    fn capacity(&self) -> usize {
        self.window_state().capacity()
    }

    fn updates_since_refactor(&self) -> usize {
        self.window_state().updates()
    }

    fn refactors(&self) -> RefactorCounts {
        self.window_state().refactors()
    }

    fn generation(&self) -> u64 {
        self.window_state().generation()
    }

    fn window(&self) -> (Mat<f64>, Vec<f64>) {
        self.window_state().points()
    }

    fn set_hyperparameters(
        &mut self,
        hyp: &Hyperparameters,
        inducing: Option<MatRef<'_, f64>>,
    ) -> Result<()> {
        let mut next = self.at(hyp, inducing)?;
        if let Some(xs) = self.tracked_inputs() {
            // Nothing factored yet: the set is filled by the rebuild.
            next.track(xs)?;
        }
        let (old, new) = (self.window_state(), next.window_state_mut());
        new.points = old.points.clone();
        new.generation = old.generation;
        new.counts = old.counts;
        rebuild(&mut next)?;
        next.window_state_mut().counts.requested += 1;
        *self = next;
        Ok(())
    }

    fn reset_window(&mut self, x: MatRef<'_, f64>, y: &[f64]) -> Result<()> {
        check_data(x, y, self.window_state().dim())?;
        self.window_state_mut().replace(x, y);
        let r = rebuild(self);
        if r.is_err() {
            self.window_state_mut().points.clear();
            self.unfactor();
        }
        self.window_state_mut().counts.requested += 1;
        r
    }

    fn refactor(&mut self) -> Result<()> {
        rebuild(self)?;
        self.window_state_mut().counts.requested += 1;
        Ok(())
    }

    fn push(&mut self, x: &[f64], y: f64) -> Result<()> {
        check_point(x, y, self.window_state().dim())?;
        if !self.factored() {
            self.window_state_mut().push(x, y);
            self.window_state_mut().trim();
            return rebuild(self);
        }
        let ok = self.push_update(x, y);
        let w = self.window_state_mut();
        w.trim();
        if !ok {
            w.counts.fallback += 1;
            return rebuild(self);
        }
        if w.updates >= w.opts.max_updates {
            w.counts.stability += 1;
            return rebuild(self);
        }
        Ok(())
    }

    fn pop_oldest(&mut self) -> Result<()> {
        if self.window_state().is_empty() {
            return Ok(());
        }
        let factored = self.factored();
        if factored && self.pop_update() {
            return Ok(());
        }
        let w = self.window_state_mut();
        w.pop_front();
        if factored {
            w.counts.fallback += 1;
        }
        rebuild(self)
    }

    fn carry_counts(&mut self, old: &dyn IncrementalModel) {
        let w = self.window_state_mut();
        w.counts = old.refactors();
        w.counts.requested += 1;
        w.generation = old.generation() + 1;
    }
}
