//! Subset of data (SoD): the exact GP ([`super::exact`], ARD SE kernel) on an active set of
//! n_I << n points, chosen by one of the paper's three policies. Cost O(n_I^3) per NLML +
//! gradient instead of O(n^3).
//!
//! - **Sliding window** (Van Vaerenbergh 2006): the n_I most recent points. Data come in
//!   acquisition order, the most recent last.
//! - **Evolving GP** (Kocijan 2016): a new point enters only if its absolute prediction error or
//!   its latent predictive standard deviation under the current GP exceeds a threshold
//!   ([`SodSpec::error_threshold`], [`SodSpec::std_threshold`]); once the set holds n_I points,
//!   each admission evicts the oldest ("for simplification, we just remove the oldest data
//!   point"). While the set is empty the prior (mean `c`, std `sf`) judges. The latent std is
//!   used, not the measurement std: the latter never drops below `sn`, so a threshold below `sn`
//!   would admit every point. Points are judged one at a time, each under the GP that includes
//!   the points admitted before it (so a line's neighbours are not all admitted); each admission
//!   updates the exact GP's Cholesky factor instead of refactoring it (one row appended, and
//!   evicting the oldest is a rank-one update: [`ExactPosterior::updated`]), O(n_I^2), i.e.
//!   O(a n_I^2) for a line with a admissions.
//!   [`EvolvingActiveSet`] is the stateful form a session keeps for the whole scan (fed line by
//!   line; [`fit_active_set`] fits on it as it is); [`SubsetOfData`] with
//!   `Method::SodEvolving` run the same policy from scratch over the data they are given.
//! - **Clustering** (Sigaud 2010): k-means with the covariance as similarity (a point belongs to
//!   the centroid of highest `k(x, c)`, centroids are the members' means, k-means++ seeding with
//!   the kernel-induced distance `|phi(x) - phi(c)|^2 = 2 (sf^2 - k(x, c))`, seeded by
//!   `spec.seed`), one local exact GP per cluster. A test point is predicted by the local GP of
//!   its responsible cluster, the one whose centroid has the highest covariance with it (no
//!   mixing: the paper's local models are disjoint). The hyperparameters are shared: the
//!   objective is the sum of the local NLMLs (the NLML of the block-diagonal model), with the
//!   clusters held fixed during the optimisation.
//!
//! Every policy selects its active set at the given hyperparameters; [`SubsetOfData`]'s `fit`
//! selects at `init`, optimises on that active set with [`super::minimize`], then conditions
//! afresh at the result (so its posterior is exactly what its `condition` returns at the fitted
//! hyperparameters).

use std::collections::VecDeque;
use std::time::Instant;

use faer::{Mat, MatRef};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::error::{GpError, Result};
// The one arrow between methods: SoD is the exact GP on a chosen subset.
use super::exact::{self, ExactPosterior};
use super::kernel::SeKernel;
use super::method::GpMethod;
use super::minimize::{Objective, Optimised, minimize_hyperparameters};
use super::prior::Priors;
use super::spec::{CheckedSpec, SodSpec};
use super::types::{
    Dataset, FitBudget, FitReport, Hyperparameters, Method, ParamLayout, Posterior,
    PosteriorSummary, Predictive,
};

/// Most k-means iterations; Lloyd's algorithm on a few hundred points converges in far fewer.
const KMEANS_MAX_ITER: usize = 100;

/// The active-set size: `spec.active_size`, or two lines' worth (twice the largest number of
/// points sharing one y value, column 1), or all points for 1-D inputs.
pub fn active_size(spec: &SodSpec, data: &Dataset) -> usize {
    if spec.active_size > 0 {
        return spec.active_size;
    }
    if data.dim() < 2 {
        return data.len();
    }
    let mut ys: Vec<f64> = (0..data.len()).map(|i| data.x[(i, 1)]).collect();
    ys.sort_by(f64::total_cmp);
    let mut best = 0;
    let mut run = 0;
    for (i, y) in ys.iter().enumerate() {
        run = if i > 0 && *y == ys[i - 1] { run + 1 } else { 1 };
        best = best.max(run);
    }
    2 * best
}

/// Indices of the sliding window: the `n_active` most recent rows.
pub fn sliding_window(n: usize, n_active: usize) -> std::ops::Range<usize> {
    n.saturating_sub(n_active)..n
}

/// Rows `idx` of `data`.
fn rows(data: &Dataset, idx: &[usize]) -> (Mat<f64>, Vec<f64>) {
    let x = Mat::from_fn(idx.len(), data.dim(), |i, j| data.x[(idx[i], j)]);
    (x, idx.iter().map(|&i| data.y[i]).collect())
}

/// The exact GP on an active set, with the indices (into the conditioning dataset) of its points.
#[derive(Debug, Clone)]
pub struct ActiveSetPosterior {
    exact: ExactPosterior,
    indices: Vec<usize>,
}

impl ActiveSetPosterior {
    /// The exact GP on rows `indices` of `data`.
    pub fn new(
        data: &Dataset,
        indices: Vec<usize>,
        hyp: &Hyperparameters,
        priors: &Priors,
    ) -> Result<Self> {
        if indices.is_empty() {
            return Err(GpError::InvalidInput("empty active set".into()));
        }
        let (x, y) = rows(data, &indices);
        let exact = ExactPosterior::new(x.as_ref(), &y, hyp, priors)?;
        Ok(Self { exact, indices })
    }

    /// Rows of the conditioning dataset in the active set, oldest first.
    pub fn indices(&self) -> &[usize] {
        &self.indices
    }
}

impl Posterior for ActiveSetPosterior {
    fn predict(&self, xs: MatRef<'_, f64>) -> Result<Predictive> {
        self.exact.predict(xs)
    }
    /// The exact GP's: it holds exactly the active set's points.
    fn summary(&self) -> &PosteriorSummary {
        self.exact.summary()
    }
}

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

/// The sum of the exact-GP NLMLs of `parts` (one part: the active set; k parts: the clusters,
/// i.e. the block-diagonal model), plus `-log p(theta)` once.
struct SubsetObjective<'a> {
    parts: &'a [Dataset],
    layout: ParamLayout,
    priors: &'a Priors,
    scratch: Vec<f64>,
}

impl Objective for SubsetObjective<'_> {
    fn eval(&mut self, v: &[f64], grad: &mut [f64]) -> Result<f64> {
        let h = Hyperparameters::from_vec(&self.layout, v)?;
        grad.fill(0.0);
        let mut f = 0.0;
        for p in self.parts {
            f += exact::nlml_and_grad(p.x.as_ref(), &p.y, &h, Some(&mut self.scratch))?;
            for (a, b) in grad.iter_mut().zip(&self.scratch) {
                *a += b;
            }
        }
        self.priors.apply(&self.layout, v, &mut f, grad);
        Ok(f)
    }
}

/// Minimises the summed exact-GP NLML (+ priors) of `parts` from `init` within `budget`.
fn fit_exact_on(
    parts: &[Dataset],
    init: &Hyperparameters,
    priors: &Priors,
    budget: &FitBudget,
) -> Result<Optimised> {
    let d = parts.first().map_or(0, Dataset::dim);
    let init = Hyperparameters {
        points: None,
        ..init.clone()
    };
    let layout = init.layout(d);
    let mut obj = SubsetObjective {
        parts,
        layout,
        priors,
        scratch: vec![0.0; layout.len()],
    };
    minimize_hyperparameters(&mut obj, &layout, priors, &init, budget)
}

/// A k-means partition of the rows of `x`.
#[derive(Debug, Clone, PartialEq)]
pub struct Clustering {
    /// Centroids, k x d.
    pub centroids: Mat<f64>,
    /// Cluster of each row.
    pub assignment: Vec<usize>,
}

impl Clustering {
    /// Rows of each cluster, in row order.
    pub fn members(&self) -> Vec<Vec<usize>> {
        let mut m = vec![Vec::new(); self.centroids.nrows()];
        for (i, &c) in self.assignment.iter().enumerate() {
            m[c].push(i);
        }
        m
    }
}

/// Index and value of the largest entry of row `i` of `k` (ties: lowest index).
fn argmax_row(k: &Mat<f64>, i: usize) -> (usize, f64) {
    let mut best = (0, f64::NEG_INFINITY);
    for c in 0..k.ncols() {
        if k[(i, c)] > best.1 {
            best = (c, k[(i, c)]);
        }
    }
    best
}

/// K-means with the covariance `kern` as similarity: k-means++ seeding (seeded), then Lloyd
/// iterations until no assignment changes. `k` is capped at the number of rows; an empty
/// cluster is re-seeded at the point least similar to its own centroid, so every cluster of the
/// result has members.
pub fn kmeans_covariance(
    x: MatRef<'_, f64>,
    k: usize,
    kern: &SeKernel,
    seed: u64,
) -> Result<Clustering> {
    let n = x.nrows();
    let d = x.ncols();
    if n == 0 || k == 0 || d != kern.dim() {
        return Err(GpError::InvalidInput(format!(
            "k-means needs points of dimension {} and k >= 1",
            kern.dim()
        )));
    }
    let k = k.min(n);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut centroids = Mat::<f64>::zeros(k, d);
    let first = rng.random_range(0..n);
    for j in 0..d {
        centroids[(0, j)] = x[(first, j)];
    }
    // k-means++: D(x)^2 = 2 (sf^2 - max_c k(x, c)).
    let mut best_k = vec![f64::NEG_INFINITY; n];
    for c in 1..k {
        let kc = kern.cross(x, centroids.as_ref().subrows(c - 1, 1));
        for i in 0..n {
            best_k[i] = best_k[i].max(kc[(i, 0)]);
        }
        let w: Vec<f64> = best_k
            .iter()
            .map(|&v| (2.0 * (kern.sf2 - v)).max(0.0))
            .collect();
        let total: f64 = w.iter().sum();
        let pick = if total > 0.0 {
            let mut u = rng.random::<f64>() * total;
            let mut p = n - 1;
            for (i, wi) in w.iter().enumerate() {
                if u < *wi {
                    p = i;
                    break;
                }
                u -= wi;
            }
            p
        } else {
            rng.random_range(0..n)
        };
        for j in 0..d {
            centroids[(c, j)] = x[(pick, j)];
        }
    }

    let mut assignment = vec![usize::MAX; n];
    for _ in 0..KMEANS_MAX_ITER {
        let kc = kern.cross(x, centroids.as_ref());
        let mut changed = false;
        let mut sim = vec![0.0; n];
        for i in 0..n {
            let (c, v) = argmax_row(&kc, i);
            sim[i] = v;
            if assignment[i] != c {
                assignment[i] = c;
                changed = true;
            }
        }
        // Re-seed empty clusters at the worst-served points.
        let mut counts = vec![0usize; k];
        for &c in &assignment {
            counts[c] += 1;
        }
        for c in 0..k {
            if counts[c] == 0 {
                let worst = (0..n)
                    .filter(|&i| counts[assignment[i]] > 1)
                    .min_by(|&a, &b| sim[a].total_cmp(&sim[b]).then(a.cmp(&b)));
                if let Some(i) = worst {
                    counts[assignment[i]] -= 1;
                    assignment[i] = c;
                    counts[c] = 1;
                    sim[i] = kern.sf2;
                    changed = true;
                }
            }
        }
        let mut sums = Mat::<f64>::zeros(k, d);
        for (i, &c) in assignment.iter().enumerate() {
            for j in 0..d {
                sums[(c, j)] += x[(i, j)];
            }
        }
        for c in 0..k {
            for j in 0..d {
                centroids[(c, j)] = sums[(c, j)] / counts[c] as f64;
            }
        }
        if !changed {
            break;
        }
    }
    Ok(Clustering {
        centroids,
        assignment,
    })
}

/// One local exact GP per k-means cluster, shared hyperparameters.
#[derive(Debug, Clone)]
pub struct ClusteredPosterior {
    kern: SeKernel,
    clustering: Clustering,
    locals: Vec<ExactPosterior>,
    summary: PosteriorSummary,
}

impl ClusteredPosterior {
    /// Clusters `data` at `hyp`'s kernel (k-means, `clusters`, `seed`) and conditions each
    /// cluster's GP.
    pub fn new(
        data: &Dataset,
        clusters: usize,
        seed: u64,
        hyp: &Hyperparameters,
        priors: &Priors,
    ) -> Result<Self> {
        let kern = SeKernel::from_log(&hyp.log_ell, hyp.log_sf, data.dim())?;
        let clustering = kmeans_covariance(data.x.as_ref(), clusters, &kern, seed)?;
        Self::with_clustering(data, clustering, hyp, priors)
    }

    /// Conditions one GP per cluster of a given partition. The NLML is the sum of the local
    /// NLMLs plus `-log p(hyp)` once.
    pub fn with_clustering(
        data: &Dataset,
        clustering: Clustering,
        hyp: &Hyperparameters,
        priors: &Priors,
    ) -> Result<Self> {
        let kern = SeKernel::from_log(&hyp.log_ell, hyp.log_sf, data.dim())?;
        if clustering.assignment.len() != data.len() {
            return Err(GpError::InvalidInput(
                "clustering does not match the data".into(),
            ));
        }
        let mut locals = Vec::new();
        let mut nlml = 0.0;
        for idx in clustering.members() {
            if idx.is_empty() {
                return Err(GpError::InvalidInput("empty cluster".into()));
            }
            let (x, y) = rows(data, &idx);
            let p = ExactPosterior::new(x.as_ref(), &y, hyp, &Priors::default())?;
            nlml += p.nlml();
            locals.push(p);
        }
        priors.add_nlml(&hyp.layout(data.dim()), &hyp.to_vec(), &mut nlml);
        Ok(Self {
            kern,
            clustering,
            locals,
            summary: PosteriorSummary {
                hyperparameters: hyp.clone(),
                nlml,
                points_used: data.len(),
            },
        })
    }

    /// The partition.
    pub fn clustering(&self) -> &Clustering {
        &self.clustering
    }

    /// The responsible cluster of each test point: highest covariance with its centroid.
    pub fn responsible(&self, xs: MatRef<'_, f64>) -> Vec<usize> {
        let kc = self.kern.cross(xs, self.clustering.centroids.as_ref());
        (0..xs.nrows()).map(|i| argmax_row(&kc, i).0).collect()
    }

    /// The local GP of cluster `c`.
    pub fn local(&self, c: usize) -> Option<&ExactPosterior> {
        self.locals.get(c)
    }
}

impl Posterior for ClusteredPosterior {
    fn predict(&self, xs: MatRef<'_, f64>) -> Result<Predictive> {
        if xs.ncols() != self.kern.dim() {
            return Err(GpError::InvalidInput(format!(
                "test points have {} columns, the model {}",
                xs.ncols(),
                self.kern.dim()
            )));
        }
        if (0..xs.nrows()).any(|i| (0..xs.ncols()).any(|j| !xs[(i, j)].is_finite())) {
            return Err(GpError::InvalidInput("non-finite test point".into()));
        }
        let resp = self.responsible(xs);
        let mut mean = vec![0.0; xs.nrows()];
        let mut var = vec![0.0; xs.nrows()];
        let mut noise_var = (2.0 * self.summary.hyperparameters.log_sn).exp();
        for (c, local) in self.locals.iter().enumerate() {
            let idx: Vec<usize> = (0..xs.nrows()).filter(|&i| resp[i] == c).collect();
            if idx.is_empty() {
                continue;
            }
            let sub = Mat::from_fn(idx.len(), xs.ncols(), |i, j| xs[(idx[i], j)]);
            let p = local.predict(sub.as_ref())?;
            for (k, &i) in idx.iter().enumerate() {
                mean[i] = p.mean[k];
                var[i] = p.var[k];
            }
            noise_var = p.noise_var;
        }
        Ok(Predictive {
            mean,
            var,
            noise_var,
        })
    }
    fn summary(&self) -> &PosteriorSummary {
        &self.summary
    }
}

/// The three subset-of-data policies; `spec.method` picks one.
#[derive(Debug, Clone, Copy, Default)]
pub struct SubsetOfData;

impl GpMethod for SubsetOfData {
    /// The SoD posterior of `spec.method` on `data` (acquisition order) at `hyp`.
    fn condition(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        hyp: &Hyperparameters,
    ) -> Result<Box<dyn Posterior>> {
        let (sod, priors) = (&spec.sod, &spec.priors);
        match spec.method {
            Method::SodSlidingWindow => {
                let idx = sliding_window(data.len(), active_size(sod, data)).collect();
                Ok(Box::new(ActiveSetPosterior::new(data, idx, hyp, priors)?))
            }
            Method::SodEvolving => {
                let idx = evolving_active_set(data, active_size(sod, data), sod, hyp, priors)?;
                Ok(Box::new(ActiveSetPosterior::new(data, idx, hyp, priors)?))
            }
            Method::SodClustered => Ok(Box::new(ClusteredPosterior::new(
                data,
                sod.clusters,
                spec.seed,
                hyp,
                priors,
            )?)),
            other => Err(GpError::Unsupported(format!(
                "{other:?} is not a subset-of-data method"
            ))),
        }
    }

    /// Selects the active set (or clusters) at `init`, optimises the hyperparameters on it within
    /// `budget`, then conditions at the result with [`Self::condition`].
    fn fit(
        &self,
        spec: &CheckedSpec,
        data: &Dataset,
        init: &Hyperparameters,
        budget: &FitBudget,
    ) -> Result<(Box<dyn Posterior>, FitReport)> {
        let start = Instant::now();
        let (method, sod, priors) = (spec.method, &spec.sod, &spec.priors);
        let out = match method {
            Method::SodSlidingWindow | Method::SodEvolving => {
                let idx: Vec<usize> = if method == Method::SodSlidingWindow {
                    sliding_window(data.len(), active_size(sod, data)).collect()
                } else {
                    evolving_active_set(data, active_size(sod, data), sod, init, priors)?
                };
                let (x, y) = rows(data, &idx);
                fit_exact_on(&[Dataset::new(x, y)?], init, priors, budget)?
            }
            Method::SodClustered => {
                let d = data.dim();
                let kern = SeKernel::from_log(&init.log_ell, init.log_sf, d)?;
                let parts: Vec<Dataset> =
                    kmeans_covariance(data.x.as_ref(), sod.clusters, &kern, spec.seed)?
                        .members()
                        .iter()
                        .map(|idx| {
                            let (x, y) = rows(data, idx);
                            Dataset::new(x, y)
                        })
                        .collect::<Result<_>>()?;
                fit_exact_on(&parts, init, priors, budget)?
            }
            other => {
                return Err(GpError::Unsupported(format!(
                    "{other:?} is not a subset-of-data method"
                )));
            }
        };
        let post = self.condition(spec, data, &out.hyp)?;
        let report = out.report(post.nlml(), start);
        Ok((post, report))
    }
}
