//! Clustering (Sigaud 2010): k-means with the covariance as similarity, one local exact GP per
//! cluster.

use faer::{Mat, MatRef};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{GpError, Result};
// The one arrow between methods: SoD is the exact GP on a chosen subset.
use super::rows;
use crate::exact::ExactPosterior;
use crate::kernel::SeKernel;
use crate::prior::Priors;
use crate::types::{Dataset, Hyperparameters, Posterior, PosteriorSummary, Predictive};

/// Most k-means iterations; Lloyd's algorithm on a few hundred points converges in far fewer.
const KMEANS_MAX_ITER: usize = 100;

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
