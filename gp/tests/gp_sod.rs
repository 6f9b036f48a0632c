//! Subset of data: each policy's active set, and that its GP is the exact GP on that set.

use faer::Mat;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sqdm_gp::exact::ExactPosterior;
use sqdm_gp::kernel::SeKernel;
use sqdm_gp::model;
use sqdm_gp::prior::{ParamRef, Prior, Priors};
use sqdm_gp::sod::{
    self, Admission, ClusteredPosterior, EvolvingActiveSet, evolving_active_set, kmeans_covariance,
};
use sqdm_gp::spec::{ModelSpec, SodSpec};
use sqdm_gp::types::{Dataset, FitBudget, Hyperparameters, Method, Posterior};

/// `lines` scan lines of `px` pixels in acquisition order (line-major), a smooth surface.
fn scan(lines: usize, px: usize, seed: u64) -> Dataset {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = lines * px;
    let x = Mat::from_fn(n, 2, |i, c| {
        if c == 0 {
            (i % px) as f64 * 0.4
        } else {
            (i / px) as f64 * 0.6
        }
    });
    let y = (0..n)
        .map(|i| (x[(i, 0)]).sin() + 0.5 * (x[(i, 1)]).cos() + 0.02 * rng.random::<f64>())
        .collect();
    Dataset::new(x, y).unwrap()
}

fn hyp(log_ell: Vec<f64>, sf: f64, sn: f64, mean: f64) -> Hyperparameters {
    Hyperparameters {
        log_ell,
        log_sf: sf.ln(),
        log_sn: sn.ln(),
        mean,
        points: None,
    }
}

fn rows(data: &Dataset, idx: &[usize]) -> (Mat<f64>, Vec<f64>) {
    let x = Mat::from_fn(idx.len(), data.dim(), |i, j| data.x[(idx[i], j)]);
    (x, idx.iter().map(|&i| data.y[i]).collect())
}

fn test_points() -> Mat<f64> {
    Mat::from_fn(6, 2, |i, c| if c == 0 { 0.7 * i as f64 } else { 1.5 })
}

#[test]
fn sliding_window_is_the_exact_gp_on_the_last_two_lines() {
    let data = scan(4, 10, 1);
    let h = hyp(vec![0.8f64.ln(), 1.2f64.ln()], 1.1, 0.1, 0.1);
    let priors = Priors(vec![(
        ParamRef::LogSf,
        Prior::Gaussian {
            mean: 0.0,
            std: 1.0,
        },
    )]);
    let mut spec = ModelSpec::new(Method::SodSlidingWindow);
    spec.priors = priors.clone();
    let spec = spec.check().unwrap();
    assert_eq!(sod::active_size(&spec.sod, &data), 20);
    let post = model::condition(&spec, &data, &h).unwrap();
    let idx: Vec<usize> = (20..40).collect();
    let (x, y) = rows(&data, &idx);
    let exact = ExactPosterior::new(x.as_ref(), &y, &h, &priors).unwrap();
    assert_eq!(post.nlml(), exact.nlml());
    assert_eq!(post.points_used(), 20);
    let xs = test_points();
    assert_eq!(
        post.predict(xs.as_ref()).unwrap(),
        exact.predict(xs.as_ref()).unwrap()
    );
}

#[test]
fn sliding_window_takes_an_explicit_size_and_all_points_when_short() {
    let data = scan(2, 6, 2);
    let h = hyp(vec![0.0], 1.0, 0.1, 0.0);
    let mut spec = ModelSpec::new(Method::SodSlidingWindow);
    spec.kernel = sqdm_gp::types::KernelForm::Isotropic;
    spec.sod = SodSpec {
        active_size: 5,
        ..SodSpec::default()
    };
    let post = model::condition(&spec.clone().check().unwrap(), &data, &h).unwrap();
    let (x, y) = rows(&data, &[7, 8, 9, 10, 11]);
    let exact = ExactPosterior::new(x.as_ref(), &y, &h, &Priors::default()).unwrap();
    assert_eq!(post.nlml(), exact.nlml());
    spec.sod.active_size = 100;
    let post = model::condition(&spec.check().unwrap(), &data, &h).unwrap();
    assert_eq!(post.points_used(), 12);
}

/// Points whose fate is known under sf = 1, sn = 0.01, ell = 1, mean 0, thresholds 0.1 / 0.5.
fn evolving_data() -> Dataset {
    let pts = [
        ((0.0, 0.0), 0.0),  // 0: empty set, prior std 1 > 0.5: admitted
        ((0.01, 0.0), 0.0), // 1: next to 0, error ~0, std ~0.01: rejected
        ((0.01, 0.0), 1.0), // 2: same place, error ~1 > 0.1: admitted by error
        ((10.0, 0.0), 0.0), // 3: far, error 0, std ~1 > 0.5: admitted by std
        ((20.0, 0.0), 0.0), // 4: far, admitted; the set (capacity 3) is full: evicts 0
        ((20.0, 0.3), 0.0), // 5: near 4, error ~0, std ~0.3 < 0.5: rejected
    ];
    let x = Mat::from_fn(
        pts.len(),
        2,
        |i, c| if c == 0 { pts[i].0.0 } else { pts[i].0.1 },
    );
    Dataset::new(x, pts.iter().map(|p| p.1).collect()).unwrap()
}

fn evolving_spec() -> SodSpec {
    SodSpec {
        error_threshold: 0.1,
        std_threshold: 0.5,
        active_size: 3,
        ..SodSpec::default()
    }
}

#[test]
fn evolving_gp_admits_on_error_or_std_and_evicts_the_oldest() {
    let data = evolving_data();
    let h = hyp(vec![0.0], 1.0, 0.01, 0.0);
    let mut set =
        EvolvingActiveSet::new(3, 2, &evolving_spec(), h.clone(), Priors::default()).unwrap();
    let mut got = Vec::new();
    for i in 0..data.len() {
        got.push(
            set.offer(&[data.x[(i, 0)], data.x[(i, 1)]], data.y[i])
                .unwrap(),
        );
    }
    use Admission::*;
    assert_eq!(
        got,
        vec![
            Admitted { evicted: None },
            Rejected,
            Admitted { evicted: None },
            Admitted { evicted: None },
            Admitted { evicted: Some(0) },
            Rejected,
        ]
    );
    assert_eq!(set.ids(), vec![2, 3, 4]);
    // The pure form and model::condition agree, and the GP is the exact GP on rows 2, 3, 4.
    let idx = evolving_active_set(&data, 3, &evolving_spec(), &h, &Priors::default()).unwrap();
    assert_eq!(idx, vec![2, 3, 4]);
    let mut spec = ModelSpec::new(Method::SodEvolving);
    spec.kernel = sqdm_gp::types::KernelForm::Isotropic;
    spec.sod = evolving_spec();
    let post = model::condition(&spec.check().unwrap(), &data, &h).unwrap();
    let (x, y) = rows(&data, &idx);
    let exact = ExactPosterior::new(x.as_ref(), &y, &h, &Priors::default()).unwrap();
    assert_eq!(post.nlml(), exact.nlml());
    // The set updates its factor in O(n^2) per admission: equal to rounding.
    let set_nlml = set.posterior().unwrap().nlml();
    assert!(
        (set_nlml - exact.nlml()).abs() < 1e-12 * exact.nlml().abs(),
        "{set_nlml}"
    );
    let xs = test_points();
    assert_eq!(
        post.predict(xs.as_ref()).unwrap(),
        exact.predict(xs.as_ref()).unwrap()
    );
}

#[test]
fn evolving_gp_thresholds_decide_admission() {
    let data = evolving_data();
    let h = hyp(vec![0.0], 1.0, 0.01, 0.0);
    // Thresholds above every error and std (even the prior's std 1 for the first point):
    // nothing enters.
    let high = SodSpec {
        error_threshold: 2.0,
        std_threshold: 2.0,
        active_size: 3,
        ..SodSpec::default()
    };
    let mut set = EvolvingActiveSet::new(3, 2, &high, h.clone(), Priors::default()).unwrap();
    assert_eq!(set.offer_all(data.x.as_ref(), &data.y).unwrap(), 0);
    assert!(set.posterior().is_none());
    // Zero thresholds: every point is admitted, the last three stay.
    let zero = SodSpec {
        error_threshold: 0.0,
        std_threshold: 0.0,
        active_size: 3,
        ..SodSpec::default()
    };
    let idx = evolving_active_set(&data, 3, &zero, &h, &Priors::default()).unwrap();
    assert_eq!(idx, vec![3, 4, 5]);
}

#[test]
fn evolving_set_admits_unjudged_removes_by_id_and_fits_a_given_set() {
    let data = evolving_data();
    let h = hyp(vec![0.0], 1.0, 0.01, 0.0);
    // Thresholds nothing exceeds: offers are all rejected, admit_all takes them anyway.
    let high = SodSpec {
        error_threshold: 2.0,
        std_threshold: 2.0,
        ..SodSpec::default()
    };
    let mut set = EvolvingActiveSet::new(4, 2, &high, h.clone(), Priors::default()).unwrap();
    set.admit_all(data.x.as_ref(), &data.y).unwrap();
    // Six admitted in order into capacity 4: ids 2..=5 stay.
    assert_eq!(set.ids(), vec![2, 3, 4, 5]);
    assert_eq!((set.len(), set.next_id(), set.capacity()), (4, 6, 4));
    let (x, y) = rows(&data, &[2, 3, 4, 5]);
    let exact = ExactPosterior::new(x.as_ref(), &y, &h, &Priors::default()).unwrap();
    assert_eq!(set.posterior().unwrap().nlml(), exact.nlml());
    // A bad point leaves the set as it was.
    let bad = Mat::from_fn(1, 2, |_, _| f64::NAN);
    assert!(set.admit_all(bad.as_ref(), &[0.0]).is_err());
    assert_eq!(set.ids(), vec![2, 3, 4, 5]);

    assert_eq!(set.retain(|id| id % 2 == 0).unwrap(), 2);
    assert_eq!(set.ids(), vec![2, 4]);
    let (x, y) = rows(&data, &[2, 4]);
    let exact = ExactPosterior::new(x.as_ref(), &y, &h, &Priors::default()).unwrap();
    assert_eq!(set.posterior().unwrap().nlml(), exact.nlml());
    assert_eq!(set.retain(|_| false).unwrap(), 2);
    assert!(set.is_empty() && set.posterior().is_none());

    // fit_active_set fits on every given point: it selects nothing.
    let d = scan(3, 8, 5);
    let h0 = hyp(vec![0.0, 0.0], 1.0, 0.3, 0.0);
    let budget = FitBudget {
        max_evals: 20,
        deadline: None,
    };
    let (post, report) = sod::fit_active_set(&d, &h0, &Priors::default(), &budget).unwrap();
    assert_eq!(post.points_used(), d.len());
    let at = ExactPosterior::new(
        d.x.as_ref(),
        &d.y,
        &report.hyperparameters,
        &Priors::default(),
    )
    .unwrap();
    assert_eq!(post.nlml(), at.nlml());
    assert!(
        report.nlml
            < ExactPosterior::new(d.x.as_ref(), &d.y, &h0, &Priors::default())
                .unwrap()
                .nlml()
    );
}

#[test]
fn evolving_set_fit_adopts_better_hyperparameters() {
    let data = scan(3, 12, 3);
    let h0 = hyp(vec![0.0, 0.0], 1.0, 0.3, 0.0);
    let spec = SodSpec {
        error_threshold: 0.05,
        std_threshold: 0.05,
        ..SodSpec::default()
    };
    let mut set = EvolvingActiveSet::new(24, 2, &spec, h0, Priors::default()).unwrap();
    let admitted = set.offer_all(data.x.as_ref(), &data.y).unwrap();
    assert!(admitted >= 24, "admitted {admitted}");
    let before = set.posterior().unwrap().nlml();
    let report = set
        .fit(&FitBudget {
            max_evals: 30,
            deadline: None,
        })
        .unwrap();
    assert!(report.nlml < before, "{} vs {before}", report.nlml);
    assert_eq!(set.hyperparameters(), &report.hyperparameters);
    assert_eq!(set.posterior().unwrap().nlml(), report.nlml);
}

/// Three blobs of 15 points, far apart, each with its own level.
fn blobs(seed: u64) -> (Dataset, Vec<usize>) {
    let centres = [(0.0, 0.0), (10.0, 0.0), (0.0, 10.0)];
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = 45;
    let mut x = Mat::zeros(n, 2);
    let mut y = Vec::new();
    let mut truth = Vec::new();
    // Interleave blobs so that row order says nothing about membership.
    for i in 0..n {
        let b = (i * 7) % 3;
        x[(i, 0)] = centres[b].0 + 0.6 * (rng.random::<f64>() - 0.5);
        x[(i, 1)] = centres[b].1 + 0.6 * (rng.random::<f64>() - 0.5);
        y.push(b as f64 + 0.1 * x[(i, 0)].sin());
        truth.push(b);
    }
    (Dataset::new(x, y).unwrap(), truth)
}

#[test]
fn clustering_recovers_blobs_and_predicts_from_the_right_local_gp() {
    let (data, truth) = blobs(4);
    let h = hyp(vec![0.0, 0.0], 1.0, 0.05, 1.0);
    let kern = SeKernel::from_log(&h.log_ell, h.log_sf, 2).unwrap();
    for seed in 0..5 {
        let c = kmeans_covariance(data.x.as_ref(), 3, &kern, seed).unwrap();
        // Same partition as the truth up to a relabelling.
        for i in 0..data.len() {
            for j in 0..data.len() {
                assert_eq!(
                    c.assignment[i] == c.assignment[j],
                    truth[i] == truth[j],
                    "seed {seed}: rows {i}, {j}"
                );
            }
        }
    }
    let mut spec = ModelSpec::new(Method::SodClustered);
    spec.sod.clusters = 3;
    spec.seed = 9;
    let spec = spec.check().unwrap();
    let post = model::condition(&spec, &data, &h).unwrap();
    let direct = ClusteredPosterior::new(&data, 3, 9, &h, &Priors::default()).unwrap();
    let xs = Mat::from_fn(3, 2, |i, c| match (i, c) {
        (1, 0) | (2, 1) => 10.2,
        _ => 0.1,
    });
    let pred = post.predict(xs.as_ref()).unwrap();
    let resp = direct.responsible(xs.as_ref());
    let members = direct.clustering().members();
    let mut nlml = 0.0;
    for (t, blob) in [0usize, 1, 2].into_iter().enumerate() {
        // The responsible cluster is this blob, and the prediction is its local exact GP's.
        let idx = &members[resp[t]];
        assert!(idx.iter().all(|&i| truth[i] == blob));
        assert_eq!(idx.len(), 15);
        let (x, y) = rows(&data, idx);
        let local = ExactPosterior::new(x.as_ref(), &y, &h, &Priors::default()).unwrap();
        let p = local.predict(xs.as_ref().subrows(t, 1)).unwrap();
        assert_eq!(pred.mean[t], p.mean[0]);
        assert_eq!(pred.var[t], p.var[0]);
        assert!((pred.mean[t] - blob as f64).abs() < 0.2);
    }
    for idx in &members {
        let (x, y) = rows(&data, idx);
        nlml += ExactPosterior::new(x.as_ref(), &y, &h, &Priors::default())
            .unwrap()
            .nlml();
    }
    assert!((post.nlml() - nlml).abs() <= 1e-12 * nlml.abs());
    // Deterministic for a seed.
    let again = model::condition(&spec, &data, &h).unwrap();
    assert_eq!(again.predict(xs.as_ref()).unwrap(), pred);
}

#[test]
fn kmeans_handles_more_clusters_than_structure() {
    // A grid (the paper's case): k-means still returns k non-empty clusters, deterministically.
    let data = scan(2, 15, 5);
    let kern = SeKernel::from_log(&[0.0, 0.0], 0.0, 2).unwrap();
    let a = kmeans_covariance(data.x.as_ref(), 4, &kern, 11).unwrap();
    let b = kmeans_covariance(data.x.as_ref(), 4, &kern, 11).unwrap();
    assert_eq!(a, b);
    assert!(a.members().iter().all(|m| !m.is_empty()));
    // k above n is capped at n: one point per cluster.
    let small = scan(1, 3, 6);
    let c = kmeans_covariance(small.x.as_ref(), 10, &kern, 0).unwrap();
    assert_eq!(c.centroids.nrows(), 3);
    assert!(c.members().iter().all(|m| m.len() == 1));
}

#[test]
fn fits_lower_the_nlml_and_match_condition_at_the_result() {
    let budget = FitBudget {
        max_evals: 25,
        deadline: None,
    };
    let (blob_data, _) = blobs(7);
    for (method, data) in [
        (Method::SodSlidingWindow, scan(3, 12, 8)),
        (Method::SodClustered, blob_data),
        (Method::SodEvolving, scan(3, 12, 9)),
    ] {
        let mut spec = ModelSpec::new(method);
        spec.sod.clusters = 3;
        spec.sod.error_threshold = 0.05;
        spec.sod.std_threshold = 0.05;
        let spec = spec.check().unwrap();
        let h0 = model::initial_hyperparameters(&spec, &data).unwrap();
        let start = model::condition(&spec, &data, &h0).unwrap();
        let (post, report) = model::fit(&spec, &data, &h0, &budget).unwrap();
        assert!(report.evals > 0 && report.evals <= 25);
        assert_eq!(report.nlml, post.nlml());
        let again = model::condition(&spec, &data, &report.hyperparameters).unwrap();
        assert_eq!(again.nlml(), report.nlml, "{method:?}");
        if method != Method::SodEvolving {
            // Same active set before and after: the optimiser must have improved it.
            assert!(
                report.nlml < start.nlml(),
                "{method:?}: {} vs {}",
                report.nlml,
                start.nlml()
            );
        }
    }
}

/// The evolving set's O(n^2) factor update (append a point, drop the oldest) is the exact GP on
/// the new set: NLML, mean and variance to 1e-9 after each of 300 updates at capacity 40 (no
/// drift), and it declines (so the caller refactors) a duplicate input at a tiny noise level.
#[test]
fn factor_update_equals_refactoring_over_many_slides() {
    let data = scan(20, 17, 9);
    let h = hyp(vec![0.9f64.ln(), 1.3f64.ln()], 0.8, 0.03, 0.1);
    let priors = Priors(vec![(
        ParamRef::LogSn,
        Prior::Gaussian {
            mean: -3.0,
            std: 0.5,
        },
    )]);
    let cap = 40;
    let row = |i: usize| vec![data.x[(i, 0)], data.x[(i, 1)]];
    let mut first = 0;
    let mut post = ExactPosterior::new(
        Mat::from_fn(10, 2, |i, j| data.x[(i, j)]).as_ref(),
        &data.y[..10],
        &h,
        &priors,
    )
    .unwrap();
    let probe = Mat::from_fn(5, 2, |i, j| if j == 0 { 0.7 * i as f64 } else { 4.1 });
    for next in 10..310 {
        let drop = next - first + 1 > cap;
        if drop {
            first += 1;
        }
        let ys = &data.y[first..=next];
        post = post
            .updated(&row(next), ys, drop, &priors)
            .unwrap_or_else(|| panic!("update {next} declined"));
        let fresh = ExactPosterior::new(
            Mat::from_fn(next + 1 - first, 2, |i, j| data.x[(first + i, j)]).as_ref(),
            ys,
            &h,
            &priors,
        )
        .unwrap();
        assert_eq!(post.points_used(), fresh.points_used());
        assert!(
            (post.nlml() - fresh.nlml()).abs() < 1e-9 * fresh.nlml().abs().max(1.0),
            "update {next}: nlml {} vs {}",
            post.nlml(),
            fresh.nlml()
        );
        let (a, b) = (
            post.predict(probe.as_ref()).unwrap(),
            fresh.predict(probe.as_ref()).unwrap(),
        );
        for k in 0..5 {
            assert!(
                (a.mean[k] - b.mean[k]).abs() < 1e-9,
                "update {next}: mean {k}"
            );
            assert!((a.var[k] - b.var[k]).abs() < 1e-9, "update {next}: var {k}");
        }
    }
    assert_eq!(post.points_used(), cap);
    // A duplicate of a training input at sn = 1e-7: the new pivot is rounding.
    let tiny = hyp(vec![0.9f64.ln(), 1.3f64.ln()], 0.8, 1e-7, 0.1);
    let p = ExactPosterior::new(
        Mat::from_fn(10, 2, |i, j| data.x[(i, j)]).as_ref(),
        &data.y[..10],
        &tiny,
        &Priors::default(),
    )
    .unwrap();
    let mut ys = data.y[..10].to_vec();
    ys.push(data.y[3]);
    assert!(p.updated(&row(3), &ys, false, &Priors::default()).is_none());
    // Wrong target count.
    assert!(
        p.updated(&row(11), &data.y[..10], false, &Priors::default())
            .is_none()
    );
}
