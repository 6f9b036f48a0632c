//! The evolving GP (Kocijan 2016): a point enters the active set only if the current GP
//! mispredicts it or is unsure of it; a full set evicts its oldest point.

use std::collections::VecDeque;
use std::time::Instant;

use faer::{Mat, MatRef};

use crate::error::{GpError, Result};
// The one arrow between methods: SoD is the exact GP on a chosen subset.
use super::{ActiveSetPosterior, fit_exact_on};
use crate::exact::ExactPosterior;
use crate::kernel::SeKernel;
use crate::prior::Priors;
use crate::spec::SodSpec;
use crate::types::{Dataset, FitBudget, FitReport, Hyperparameters, Posterior};

/// What [`EvolvingActiveSet::offer`] did with a point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admission {
    /// Neither its error nor its std exceeded the thresholds: not added.
    Rejected,
    /// Added; `evicted` is the id of the oldest point it pushed out, if the set was full.
    Admitted {
        /// Id (offer sequence number) of the evicted point.
        evicted: Option<u64>,
    },
}

/// The evolving-GP active set, fed incrementally (points arrive line by line, in acquisition
/// order). Each offered point gets an id, its sequence number from 0.
#[derive(Debug, Clone)]
pub struct EvolvingActiveSet {
    capacity: usize,
    error_threshold: f64,
    std_threshold: f64,
    hyp: Hyperparameters,
    priors: Priors,
    d: usize,
    points: VecDeque<(u64, Vec<f64>, f64)>,
    offered: u64,
    post: Option<ExactPosterior>,
}

impl EvolvingActiveSet {
    /// An empty active set of at most `capacity` points in `d` dimensions.
    pub fn new(
        capacity: usize,
        d: usize,
        sod: &SodSpec,
        hyp: Hyperparameters,
        priors: Priors,
    ) -> Result<Self> {
        if capacity == 0 || d == 0 {
            return Err(GpError::InvalidInput(
                "evolving GP needs capacity >= 1 and d >= 1".into(),
            ));
        }
        if !(sod.error_threshold >= 0.0 && sod.std_threshold >= 0.0) {
            return Err(GpError::InvalidInput(
                "evolving GP thresholds must be >= 0".into(),
            ));
        }
        SeKernel::from_log(&hyp.log_ell, hyp.log_sf, d)?;
        Ok(Self {
            capacity,
            error_threshold: sod.error_threshold,
            std_threshold: sod.std_threshold,
            hyp,
            priors,
            d,
            points: VecDeque::with_capacity(capacity + 1),
            offered: 0,
            post: None,
        })
    }

    /// Judges one point under the current GP; admits it (evicting the oldest if full) if its
    /// absolute error or latent std exceeds its threshold.
    pub fn offer(&mut self, x: &[f64], y: f64) -> Result<Admission> {
        if x.len() != self.d || x.iter().any(|v| !v.is_finite()) || !y.is_finite() {
            return Err(GpError::InvalidInput(format!(
                "offered point must be {} finite coordinates and a finite target",
                self.d
            )));
        }
        let (mean, var) = match &self.post {
            Some(p) => {
                let pr = p.predict(Mat::from_fn(1, self.d, |_, j| x[j]).as_ref())?;
                (pr.mean[0], pr.var[0])
            }
            None => (self.hyp.mean, (2.0 * self.hyp.log_sf).exp()),
        };
        let id = self.offered;
        self.offered += 1;
        if (y - mean).abs() <= self.error_threshold && var.sqrt() <= self.std_threshold {
            return Ok(Admission::Rejected);
        }
        self.points.push_back((id, x.to_vec(), y));
        let evicted = if self.points.len() > self.capacity {
            self.points.pop_front()
        } else {
            None
        };
        // One point in, at most the oldest out: an O(n^2) update of the factor, not a refactor.
        let ys: Vec<f64> = self.points.iter().map(|p| p.2).collect();
        let updated = self
            .post
            .as_ref()
            .and_then(|p| p.updated(x, &ys, evicted.is_some(), &self.priors));
        if let Some(post) = updated {
            self.post = Some(post);
        } else if let Err(e) = self.recondition() {
            // Keep the set consistent with its posterior: undo the admission.
            self.points.pop_back();
            if let Some(p) = evicted {
                self.points.push_front(p);
            }
            return Err(e);
        }
        Ok(Admission::Admitted {
            evicted: evicted.map(|p| p.0),
        })
    }

    /// Admits the rows of `x` in order without judging them (evicting the oldest past capacity),
    /// then reconditions once. For the first data, before any GP exists to judge them. On failure
    /// the set is as before.
    pub fn admit_all(&mut self, x: MatRef<'_, f64>, y: &[f64]) -> Result<()> {
        if x.nrows() != y.len() || x.ncols() != self.d {
            return Err(GpError::InvalidInput(format!(
                "admitted points must be {} coordinates each, one target per point",
                self.d
            )));
        }
        if (0..x.nrows()).any(|i| (0..self.d).any(|j| !x[(i, j)].is_finite()))
            || y.iter().any(|v| !v.is_finite())
        {
            return Err(GpError::InvalidInput(
                "admitted points must be finite".into(),
            ));
        }
        if y.is_empty() {
            return Ok(());
        }
        let saved = self.points.clone();
        for (i, &yi) in y.iter().enumerate() {
            let id = self.offered;
            self.offered += 1;
            self.points
                .push_back((id, (0..self.d).map(|j| x[(i, j)]).collect(), yi));
            if self.points.len() > self.capacity {
                self.points.pop_front();
            }
        }
        if let Err(e) = self.recondition() {
            self.points = saved;
            return Err(e);
        }
        Ok(())
    }

    /// Removes the points whose id fails `keep` (e.g. a rescanned line's old points) and
    /// reconditions. If the reconditioning fails the points stay removed and the set has no GP
    /// (the prior judges) until the next admission.
    pub fn retain(&mut self, mut keep: impl FnMut(u64) -> bool) -> Result<usize> {
        let before = self.points.len();
        self.points.retain(|p| keep(p.0));
        let removed = before - self.points.len();
        if removed > 0 {
            if self.points.is_empty() {
                self.post = None;
            } else if let Err(e) = self.recondition() {
                self.post = None;
                return Err(e);
            }
        }
        Ok(removed)
    }

    /// Points offered or admitted so far: the id the next point will get.
    pub fn next_id(&self) -> u64 {
        self.offered
    }

    /// Points in the set.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether the set holds no point.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Most points the set holds, n_I.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Offers the rows of `x` in order; returns how many were admitted.
    pub fn offer_all(&mut self, x: MatRef<'_, f64>, y: &[f64]) -> Result<usize> {
        if x.nrows() != y.len() {
            return Err(GpError::InvalidInput("x and y lengths differ".into()));
        }
        let mut admitted = 0;
        let mut row = vec![0.0; x.ncols()];
        for (i, &yi) in y.iter().enumerate() {
            for (j, r) in row.iter_mut().enumerate() {
                *r = x[(i, j)];
            }
            if matches!(self.offer(&row, yi)?, Admission::Admitted { .. }) {
                admitted += 1;
            }
        }
        Ok(admitted)
    }

    fn recondition(&mut self) -> Result<()> {
        let data = self.active()?;
        self.post = Some(ExactPosterior::new(
            data.x.as_ref(),
            &data.y,
            &self.hyp,
            &self.priors,
        )?);
        Ok(())
    }

    /// The active points, oldest first.
    pub fn active(&self) -> Result<Dataset> {
        let x = Mat::from_fn(self.points.len(), self.d, |i, j| self.points[i].1[j]);
        Dataset::new(x, self.points.iter().map(|p| p.2).collect())
    }

    /// Ids of the active points, oldest first.
    pub fn ids(&self) -> Vec<u64> {
        self.points.iter().map(|p| p.0).collect()
    }

    /// The exact GP on the active set (`None` while it is empty).
    pub fn posterior(&self) -> Option<&ExactPosterior> {
        self.post.as_ref()
    }

    /// The hyperparameters that judge new points.
    pub fn hyperparameters(&self) -> &Hyperparameters {
        &self.hyp
    }

    /// Replaces the hyperparameters (e.g. after a fit) and reconditions the active set.
    pub fn set_hyperparameters(&mut self, hyp: Hyperparameters) -> Result<()> {
        SeKernel::from_log(&hyp.log_ell, hyp.log_sf, self.d)?;
        let old = std::mem::replace(&mut self.hyp, hyp);
        if !self.points.is_empty()
            && let Err(e) = self.recondition()
        {
            self.hyp = old;
            return Err(e);
        }
        Ok(())
    }

    /// Optimises the hyperparameters on the active set within `budget` and adopts them.
    pub fn fit(&mut self, budget: &FitBudget) -> Result<FitReport> {
        let data = self.active()?;
        let start = Instant::now();
        let out = fit_exact_on(&[data], &self.hyp, &self.priors, budget)?;
        self.set_hyperparameters(out.hyp.clone())?;
        let nlml = self.post.as_ref().map_or(f64::NAN, |p| p.nlml());
        Ok(out.report(nlml, start))
    }
}

/// Optimises the exact-GP hyperparameters on all of `data` (an active set already chosen, e.g.
/// by a session's [`EvolvingActiveSet`]) from `init` within `budget`, then conditions on it.
pub fn fit_active_set(
    data: &Dataset,
    init: &Hyperparameters,
    priors: &Priors,
    budget: &FitBudget,
) -> Result<(ActiveSetPosterior, FitReport)> {
    let start = Instant::now();
    let out = fit_exact_on(std::slice::from_ref(data), init, priors, budget)?;
    let post = ActiveSetPosterior::new(data, (0..data.len()).collect(), &out.hyp, priors)?;
    let report = out.report(post.nlml(), start);
    Ok((post, report))
}

/// The evolving-GP active set of `data` (rows in acquisition order) at fixed `hyp`: the rows
/// still in the set after offering every row in order to an empty [`EvolvingActiveSet`].
pub fn evolving_active_set(
    data: &Dataset,
    capacity: usize,
    sod: &SodSpec,
    hyp: &Hyperparameters,
    priors: &Priors,
) -> Result<Vec<usize>> {
    let mut set = EvolvingActiveSet::new(capacity, data.dim(), sod, hyp.clone(), priors.clone())?;
    set.offer_all(data.x.as_ref(), &data.y)?;
    Ok(set.ids().into_iter().map(|id| id as usize).collect())
}
