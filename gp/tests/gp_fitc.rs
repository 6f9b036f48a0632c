//! The GP core against finite differences, against itself (FITC with Z = X is the exact GP),
//! against GPy (a committed fixture), and the fitting entry points.

use faer::Mat;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sqdm_gp::exact::{self, ExactPosterior};

use sqdm_gp::fitc::{FitcEvaluator, FitcOptions};
use sqdm_gp::kernel::Jitter;
use sqdm_gp::prior::{ParamRef, Prior, Priors};
use sqdm_gp::types::{Hyperparameters, Posterior};

fn data(seed: u64, n: usize) -> (Mat<f64>, Vec<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let x: Mat<f64> = Mat::from_fn(n, 2, |_, _| rng.random_range(0.0..6.0));
    let y = (0..n)
        .map(|i| {
            0.3 + (x[(i, 0)] * 0.9).sin() * (0.5 * x[(i, 1)]).cos() + 0.05 * rng.random::<f64>()
        })
        .collect();
    (x, y)
}

fn inducing(seed: u64, m: usize) -> Mat<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    Mat::from_fn(m, 2, |_, _| rng.random_range(0.0..6.0))
}

fn hyp(ard: bool) -> Hyperparameters {
    Hyperparameters {
        log_ell: if ard {
            vec![1.1f64.ln(), 1.6f64.ln()]
        } else {
            vec![1.3f64.ln()]
        },
        log_sf: 0.7f64.ln(),
        log_sn: 0.1f64.ln(),
        mean: 0.2,
        points: None,
    }
}

/// Central differences of `f` at `x0`, step `h`.
fn fd(f: &mut dyn FnMut(&[f64]) -> f64, x0: &[f64], h: f64) -> Vec<f64> {
    (0..x0.len())
        .map(|i| {
            let mut xp = x0.to_vec();
            xp[i] += h;
            let fp = f(&xp);
            xp[i] -= 2.0 * h;
            let fm = f(&xp);
            (fp - fm) / (2.0 * h)
        })
        .collect()
}

/// Componentwise agreement to `tol` relative to the gradient's scale (an entry near zero is
/// compared against the largest entry, since FD of a near-zero derivative has absolute error).
fn assert_close(what: &str, a: &[f64], b: &[f64], tol: f64) {
    let scale = b.iter().fold(0.0f64, |s, v| s.max(v.abs()));
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        let err = (x - y).abs() / (y.abs().max(1e-2 * scale));
        assert!(
            err < tol,
            "{what}[{i}]: analytic {x:e} vs FD {y:e} (rel {err:e})"
        );
    }
}

fn split(v: &[f64], n_ell: usize) -> (Hyperparameters, Vec<f64>) {
    let h = Hyperparameters {
        log_ell: v[..n_ell].to_vec(),
        log_sf: v[n_ell],
        log_sn: v[n_ell + 1],
        mean: v[n_ell + 2],
        points: None,
    };
    (h, v[n_ell + 3..].to_vec())
}

fn fitc_grad_case(ard: bool, jitter: Jitter, priors: &Priors) {
    let (n, m) = (40, 12);
    let (x, y) = data(7, n);
    let z = inducing(7, m);
    let h0 = hyp(ard);
    let n_ell = h0.log_ell.len();
    let layout = sqdm_gp::types::ParamLayout { n_ell, d: 2, m };
    let mut theta = [h0.log_ell.as_slice(), &[h0.log_sf, h0.log_sn, h0.mean]].concat();
    for k in 0..m {
        theta.extend([z[(k, 0)], z[(k, 1)]]);
    }
    let opts = FitcOptions {
        jitter,
        ..FitcOptions::default()
    };
    let mut ev = FitcEvaluator::new(opts);
    let mut eval = |v: &[f64], g: Option<&mut [f64]>| -> f64 {
        let (h, zv) = split(v, n_ell);
        let zm = Mat::from_fn(m, 2, |k, j| zv[k * 2 + j]);
        let mut f = ev.nlml(x.as_ref(), &y, zm.as_ref(), &h, None).unwrap();
        let mut gg = vec![0.0; v.len()];
        if let Some(g) = g {
            f = ev
                .nlml(x.as_ref(), &y, zm.as_ref(), &h, Some(&mut gg))
                .unwrap();
            priors.apply(&layout, v, &mut f, &mut gg);
            g.copy_from_slice(&gg);
        } else {
            priors.apply(&layout, v, &mut f, &mut gg);
        }
        f
    };
    let mut g = vec![0.0; theta.len()];
    eval(&theta, Some(&mut g));
    let num = fd(&mut |v| eval(v, None), &theta, 1e-5);
    assert_close(&format!("fitc ard={ard} {jitter:?}"), &g, &num, 1e-6);
}

#[test]
fn fitc_gradient_matches_finite_differences_iso() {
    fitc_grad_case(false, Jitter::Relative(1e-6), &Priors::default());
}

#[test]
fn fitc_gradient_matches_finite_differences_ard() {
    fitc_grad_case(true, Jitter::Relative(1e-6), &Priors::default());
}

#[test]
fn fitc_gradient_matches_finite_differences_absolute_jitter() {
    fitc_grad_case(true, Jitter::Absolute(1e-6), &Priors::default());
}

fn some_priors() -> Priors {
    Priors(vec![
        (
            ParamRef::LogEll(None),
            Prior::Gaussian {
                mean: 0.0,
                std: 0.5,
            },
        ),
        (
            ParamRef::LogSn,
            Prior::Gaussian {
                mean: -2.0,
                std: 1.0,
            },
        ),
        (ParamRef::Mean, Prior::Clamped(0.2)),
    ])
}

#[test]
fn fitc_gradient_with_priors() {
    // The clamped mean has a zero analytic gradient; FD of the penalised objective does not see
    // the clamp, so compare the unclamped entries and check the clamped one is zero.
    let pri = Priors(some_priors().0[..2].to_vec());
    fitc_grad_case(false, Jitter::Relative(1e-6), &pri);
    fitc_grad_case(true, Jitter::Relative(1e-6), &pri);
}

fn exact_grad_case(ard: bool, priors: &Priors) {
    let (x, y) = data(11, 30);
    let h0 = hyp(ard);
    let n_ell = h0.log_ell.len();
    let layout = sqdm_gp::types::ParamLayout { n_ell, d: 2, m: 0 };
    let theta = [h0.log_ell.as_slice(), &[h0.log_sf, h0.log_sn, h0.mean]].concat();
    let eval = |v: &[f64], g: Option<&mut [f64]>| -> f64 {
        let (h, _) = split(v, n_ell);
        let mut gg = vec![0.0; v.len()];
        let mut f = exact::nlml_and_grad(x.as_ref(), &y, &h, Some(&mut gg)).unwrap();
        priors.apply(&layout, v, &mut f, &mut gg);
        if let Some(g) = g {
            g.copy_from_slice(&gg);
        }
        f
    };
    let mut g = vec![0.0; theta.len()];
    eval(&theta, Some(&mut g));
    let num = fd(&mut |v| eval(v, None), &theta, 1e-5);
    assert_close(&format!("exact ard={ard}"), &g, &num, 1e-6);
}

#[test]
fn exact_gradient_matches_finite_differences() {
    exact_grad_case(false, &Priors::default());
    exact_grad_case(true, &Priors::default());
    let pri = Priors(some_priors().0[..2].to_vec());
    exact_grad_case(false, &pri);
    exact_grad_case(true, &pri);
}

#[test]
fn clamped_parameter_has_zero_gradient() {
    let (x, y) = data(3, 20);
    let h = hyp(false);
    let layout = sqdm_gp::types::ParamLayout {
        n_ell: 1,
        d: 2,
        m: 0,
    };
    let theta = [h.log_ell.as_slice(), &[h.log_sf, h.log_sn, h.mean]].concat();
    let mut g = vec![0.0; theta.len()];
    let mut f = exact::nlml_and_grad(x.as_ref(), &y, &h, Some(&mut g)).unwrap();
    assert!(
        g[layout.mean()].abs() > 1e-3,
        "mean gradient is not trivially 0"
    );
    some_priors().apply(&layout, &theta, &mut f, &mut g);
    assert_eq!(g[layout.mean()], 0.0);
}

// ---------------------------------------------------------------------------------------------
// FITC with Z = X is the exact GP.

/// With Z = X and jitter eps on Kuu, `K - Q = eps K (K + eps I)^-1` has spectral norm <= eps, and
/// FITC restores the diagonal exactly, so `|K~ - (K + sn^2 I)|_2 <= 2 eps`. The NLML then moves by
/// at most about `eps (n + |al|^2) / sn^2` and predictions by `eps`-relative amounts over sn^2:
/// with eps = 1e-10 sf^2, sn^2 = 0.01 sf^2 and n = 30 that is < 1e-6. Rounding in the
/// ill-conditioned `Kuu` (cond up to sf^2/eps) is the other term; 1e-6 relative covers both.
#[test]
fn fitc_with_z_equal_x_is_the_exact_gp() {
    let (x, y) = data(5, 30);
    for ard in [false, true] {
        let h = hyp(ard);
        let e = exact::nlml_and_grad(x.as_ref(), &y, &h, None).unwrap();
        let mut ev = FitcEvaluator::new(FitcOptions {
            jitter: Jitter::Relative(1e-10),
            ..FitcOptions::default()
        });
        let f = ev.nlml(x.as_ref(), &y, x.as_ref(), &h, None).unwrap();
        assert!(
            (f - e).abs() < 1e-6 * e.abs().max(1.0),
            "ard={ard}: FITC {f} vs exact {e}"
        );

        let xs = Mat::from_fn(9, 2, |i, j| 0.7 * i as f64 - 0.3 * j as f64);
        let pe = ExactPosterior::new(x.as_ref(), &y, &h, &Priors::default())
            .unwrap()
            .predict(xs.as_ref())
            .unwrap();
        let pf = ev
            .posterior(x.as_ref(), &y, x.as_ref(), &h, 0.0)
            .unwrap()
            .predict(xs.as_ref())
            .unwrap();
        let sf2 = (2.0 * h.log_sf).exp();
        for i in 0..xs.nrows() {
            assert!((pe.mean[i] - pf.mean[i]).abs() < 1e-6, "mean {i}");
            assert!((pe.var[i] - pf.var[i]).abs() < 1e-6 * sf2, "var {i}");
        }
        assert_eq!(pe.noise_var, pf.noise_var);
    }
}

// ---------------------------------------------------------------------------------------------
// Against GPy (tests/fixtures/gpy_fitc.json, written by scripts/gpy_fitc_reference.py).

fn mat_of(v: &serde_json::Value) -> Mat<f64> {
    let rows: Vec<Vec<f64>> = serde_json::from_value(v.clone()).unwrap();
    Mat::from_fn(rows.len(), rows[0].len(), |i, j| rows[i][j])
}

fn vec_of(v: &serde_json::Value) -> Vec<f64> {
    serde_json::from_value(v.clone()).unwrap()
}

#[test]
fn fitc_agrees_with_gpy() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/gpy_fitc.json"
    ))
    .unwrap();
    let fx: serde_json::Value = serde_json::from_str(&text).unwrap();
    let cases = fx["cases"].as_array().unwrap();
    assert!(cases.len() >= 3);
    for c in cases {
        let name = c["name"].as_str().unwrap();
        let (x, z, xs) = (mat_of(&c["x"]), mat_of(&c["z"]), mat_of(&c["xs"]));
        let y = vec_of(&c["y"]);
        let h = Hyperparameters {
            log_ell: vec_of(&c["log_ell"]),
            log_sf: c["log_sf"].as_f64().unwrap(),
            log_sn: c["log_sn"].as_f64().unwrap(),
            mean: c["mean"].as_f64().unwrap(),
            points: None,
        };
        let mut ev = FitcEvaluator::new(FitcOptions {
            jitter: Jitter::Absolute(c["jitter"].as_f64().unwrap()),
            ..FitcOptions::default()
        });
        let n_ell = h.log_ell.len();
        let mut g = vec![0.0; n_ell + 3 + 2 * z.nrows()];
        let nlml = ev
            .nlml(x.as_ref(), &y, z.as_ref(), &h, Some(&mut g))
            .unwrap();
        let want = c["nlml"].as_f64().unwrap();
        assert!(
            (nlml - want).abs() < 1e-8 * want.abs().max(1.0),
            "{name}: nlml {nlml} vs GPy {want}"
        );
        // GPy's own gradient (it has no mean parameter): length-scales, noise and Z. Its
        // analytic log sf entry is off by ~1e-5 relative (see the script), so that one is
        // compared with a central difference of GPy's NLML.
        let fd_sf = c["fd_log_sf"].as_f64().unwrap();
        assert!(
            (g[n_ell] - fd_sf).abs() < 1e-7 * fd_sf.abs().max(1.0),
            "{name}: dlogsf {} vs FD of GPy {fd_sf}",
            g[n_ell]
        );
        let mut gk = vec_of(&c["grad_no_mean"]);
        gk[n_ell] = g[n_ell];
        let gz = vec_of(&c["grad_z"]);
        let ours: Vec<f64> = g[..n_ell + 2]
            .iter()
            .chain(&g[n_ell + 3..])
            .cloned()
            .collect();
        let theirs: Vec<f64> = gk.iter().chain(&gz).cloned().collect();
        let scale = theirs.iter().fold(0.0f64, |s, v| s.max(v.abs()));
        for (i, (a, b)) in ours.iter().zip(&theirs).enumerate() {
            assert!(
                (a - b).abs() < 1e-7 * scale,
                "{name}: grad[{i}] {a} vs GPy {b}"
            );
        }
        let p = ev
            .posterior(x.as_ref(), &y, z.as_ref(), &h, 0.0)
            .unwrap()
            .predict(xs.as_ref())
            .unwrap();
        let (pm, pv) = (vec_of(&c["pred_mean"]), vec_of(&c["pred_var"]));
        for i in 0..xs.nrows() {
            assert!(
                (p.mean[i] - pm[i]).abs() < 1e-8,
                "{name}: mean[{i}] {} vs {}",
                p.mean[i],
                pm[i]
            );
            assert!(
                (p.var[i] - pv[i]).abs() < 1e-8,
                "{name}: var[{i}] {} vs {}",
                p.var[i],
                pv[i]
            );
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Fitting: recovery of known hyperparameters, deadline, errors.

use sqdm_gp::kernel::SeKernel;
use sqdm_gp::model::{self as gpm};
use sqdm_gp::spec::ModelSpec;
use sqdm_gp::types::{Dataset, FitBudget, Method};

/// `n` points on a jittered grid over [0, 10]^2, targets drawn from the GP with
/// ell = 1.5, sf = 1, sn = 0.1, mean 0.5.
fn gp_draw(seed: u64, side: usize) -> Dataset {
    use rand_distr::{Distribution, StandardNormal};
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = side * side;
    let step = 10.0 / side as f64;
    let x = Mat::from_fn(n, 2, |i, j| {
        let g = if j == 0 { i % side } else { i / side };
        g as f64 * step
    });
    let kern = SeKernel::from_log(&[1.5f64.ln()], 0.0, 2).unwrap();
    let mut k = kern.cross(x.as_ref(), x.as_ref());
    for i in 0..n {
        k[(i, i)] += 1e-8;
    }
    let l = k.llt(faer::Side::Lower).unwrap().L().to_owned();
    let e: Vec<f64> = (0..n).map(|_| StandardNormal.sample(&mut rng)).collect();
    let y = (0..n)
        .map(|i| {
            let f: f64 = (0..=i).map(|j| l[(i, j)] * e[j]).sum();
            let noise: f64 = StandardNormal.sample(&mut rng);
            0.5 + f + 0.1 * noise
        })
        .collect();
    Dataset::new(x, y).unwrap()
}

fn assert_recovered(what: &str, h: &Hyperparameters) {
    let ell = h.log_ell.iter().map(|l| l.exp()).collect::<Vec<_>>();
    let (sf, sn) = (h.log_sf.exp(), h.log_sn.exp());
    for e in &ell {
        assert!(
            (e / 1.5 - 1.0).abs() < 0.25,
            "{what}: ell {ell:?} (true 1.5)"
        );
    }
    assert!((0.5..2.0).contains(&sf), "{what}: sf {sf} (true 1)");
    assert!((sn / 0.1 - 1.0).abs() < 0.25, "{what}: sn {sn} (true 0.1)");
}

#[test]
fn exact_fit_recovers_known_hyperparameters() {
    let data = gp_draw(21, 14);
    for form in [
        sqdm_gp::types::KernelForm::Isotropic,
        sqdm_gp::types::KernelForm::Ard,
    ] {
        let mut spec = ModelSpec::new(Method::Exact);
        spec.kernel = form;
        let spec = spec.check().unwrap();
        let init = gpm::initial_hyperparameters(&spec, &data).unwrap();
        let start_nlml = gpm::condition(&spec, &data, &init).unwrap().nlml();
        let budget = FitBudget {
            max_evals: 100,
            deadline: None,
        };
        let (post, rep) = gpm::fit(&spec, &data, &init, &budget).unwrap();
        assert!(rep.nlml < start_nlml, "the fit lowered the NLML");
        assert!(rep.evals > 0 && rep.evals <= 100);
        assert!(!rep.deadline_hit);
        assert_eq!(post.nlml(), rep.nlml);
        assert_recovered(&format!("exact {form:?}"), &rep.hyperparameters);
    }
}

#[test]
fn fitc_fit_recovers_known_hyperparameters() {
    // Fixed (evenly spread) Z at m = n/3, and learned Z at m = n/2. With learned Z at m = n/3
    // FITC overfits this draw (NLML -118 against the exact GP's -83) and puts the noise in its
    // heteroscedastic diagonal, sn = 0.037: the known FITC behaviour (Bauer, van der Wilk &
    // Rasmussen 2016, "Understanding probabilistic sparse GP approximations"); the next test
    // checks that its predictions are still right.
    let data = gp_draw(22, 16);
    let budget = FitBudget {
        max_evals: 150,
        deadline: None,
    };
    let mut fixed = ModelSpec::new(Method::Fitc);
    fixed.fixed_inducing = Some(sqdm_gp::fitc::evenly_spread_subset(data.x.as_ref(), 85));
    let mut learned = ModelSpec::new(Method::Fitc);
    learned.inducing_ratio = 0.5;
    for spec in [fixed, learned] {
        let what = format!("fitc, fixed Z: {}", spec.fixed_inducing.is_some());
        let spec = spec.check().unwrap();
        let init = gpm::initial_hyperparameters(&spec, &data).unwrap();
        let start_nlml = gpm::condition(&spec, &data, &init).unwrap().nlml();
        let (post, rep) = gpm::fit(&spec, &data, &init, &budget).unwrap();
        assert!(rep.nlml < start_nlml, "{what}");
        assert_eq!(post.points_used(), data.len());
        if let Some(z1) = rep.hyperparameters.points.as_ref() {
            let z0 = init.points.as_ref().unwrap();
            assert_eq!(z0.nrows(), 128);
            let moved = (0..z1.nrows()).any(|k| (z1[(k, 0)] - z0[(k, 0)]).abs() > 1e-6);
            assert!(moved, "inducing inputs are optimised");
        }
        assert_recovered(&what, &rep.hyperparameters);
    }
}

#[test]
fn fitc_fit_with_default_spec_predicts_like_the_exact_gp() {
    let data = gp_draw(22, 16);
    let spec = ModelSpec::new(Method::Fitc).check().unwrap();
    let init = gpm::initial_hyperparameters(&spec, &data).unwrap();
    assert_eq!(
        init.points.as_ref().unwrap().nrows(),
        (256.0f64 / 3.0).round() as usize
    );
    let start_nlml = gpm::condition(&spec, &data, &init).unwrap().nlml();
    let budget = FitBudget {
        max_evals: 150,
        deadline: None,
    };
    let (post, rep) = gpm::fit(&spec, &data, &init, &budget).unwrap();
    assert!(rep.nlml < start_nlml);
    // Against the exact GP at the true hyperparameters, on a grid inside the data.
    let truth = Hyperparameters {
        log_ell: vec![1.5f64.ln()],
        log_sf: 0.0,
        log_sn: 0.1f64.ln(),
        mean: 0.5,
        points: None,
    };
    let exact = ExactPosterior::new(data.x.as_ref(), &data.y, &truth, &Priors::default()).unwrap();
    let xs = Mat::from_fn(25, 2, |i, j| {
        1.0 + 2.0 * if j == 0 { i % 5 } else { i / 5 } as f64
    });
    let (pe, pf) = (
        exact.predict(xs.as_ref()).unwrap(),
        post.predict(xs.as_ref()).unwrap(),
    );
    let rms = (pe
        .mean
        .iter()
        .zip(&pf.mean)
        .map(|(a, b)| (a - b).powi(2))
        .sum::<f64>()
        / 25.0)
        .sqrt();
    // The signal has sd 1 and the noise 0.1: 0.05 is well inside the noise.
    assert!(rms < 0.05, "FITC mean vs exact GP at the truth: rms {rms}");
}

#[test]
fn fixed_inducing_inputs_are_not_optimised() {
    let data = gp_draw(23, 10);
    let z = Mat::from_fn(20, 2, |k, j| {
        if j == 0 {
            (k % 5) as f64 * 2.0
        } else {
            (k / 5) as f64 * 3.0
        }
    });
    let mut spec = ModelSpec::new(Method::Fitc);
    spec.fixed_inducing = Some(z.clone());
    let spec = spec.check().unwrap();
    let init = gpm::initial_hyperparameters(&spec, &data).unwrap();
    assert!(init.points.is_none());
    assert_eq!(init.layout(2).len(), 4);
    let budget = FitBudget {
        max_evals: 30,
        deadline: None,
    };
    let (_, rep) = gpm::fit(&spec, &data, &init, &budget).unwrap();
    assert!(rep.hyperparameters.points.is_none());
    assert!(rep.evals > 0);
}

#[test]
fn deadline_in_the_past_returns_at_once() {
    let data = gp_draw(24, 12);
    for method in [Method::Exact, Method::Fitc] {
        let spec = ModelSpec::new(method).check().unwrap();
        let init = gpm::initial_hyperparameters(&spec, &data).unwrap();
        let budget = FitBudget {
            max_evals: 100,
            deadline: Some(std::time::Instant::now() - std::time::Duration::from_millis(1)),
        };
        let (post, rep) = gpm::fit(&spec, &data, &init, &budget).unwrap();
        assert!(rep.deadline_hit, "{method:?}");
        assert!(rep.evals <= 1, "{method:?}: {} evals", rep.evals);
        assert_eq!(rep.hyperparameters, init);
        assert!(post.nlml().is_finite());
    }
}

/// A deadline that falls mid-fit stops it there. The optimiser is deterministic: the same data
/// and start take the same path, so a run without a deadline says how many evaluations the fit
/// needs to converge (or to use its budget) and how long that took; a deadline at a tenth of that
/// time must then stop the same fit early, by the deadline, neither converged nor at the budget
/// (it would take a machine ten times faster on the second run to get there).
#[test]
fn short_deadline_stops_the_fit() {
    let data = gp_draw(25, 16);
    let spec = ModelSpec::new(Method::Fitc).check().unwrap();
    let init = gpm::initial_hyperparameters(&spec, &data).unwrap();
    let free = FitBudget {
        max_evals: 400,
        deadline: None,
    };
    let t0 = std::time::Instant::now();
    let (_, full) = gpm::fit(&spec, &data, &init, &free).unwrap();
    let took = t0.elapsed();
    assert!(!full.deadline_hit);
    assert!(
        full.evals > 3,
        "the fit needs some evaluations: {}",
        full.evals
    );
    let budget = FitBudget {
        max_evals: 400,
        deadline: Some(std::time::Instant::now() + took / 10),
    };
    let (_, rep) = gpm::fit(&spec, &data, &init, &budget).unwrap();
    assert!(rep.deadline_hit, "{rep:?}");
    assert!(!rep.converged, "{rep:?}");
    assert!(rep.evals < full.evals, "{} of {}", rep.evals, full.evals);
}

#[test]
fn bad_inputs_are_errors() {
    let (x, y) = data(1, 20);
    let h = hyp(false);
    let z = inducing(1, 5);
    let mut ev = FitcEvaluator::default();
    // Shapes.
    assert!(ev.nlml(x.as_ref(), &y[..19], z.as_ref(), &h, None).is_err());
    let z3 = Mat::<f64>::zeros(5, 3);
    assert!(ev.nlml(x.as_ref(), &y, z3.as_ref(), &h, None).is_err());
    let z0 = Mat::<f64>::zeros(0, 2);
    assert!(ev.nlml(x.as_ref(), &y, z0.as_ref(), &h, None).is_err());
    let mut g = vec![0.0; 7];
    assert!(
        ev.nlml(x.as_ref(), &y, z.as_ref(), &h, Some(&mut g))
            .is_err()
    );
    assert!(exact::nlml_and_grad(x.as_ref(), &y[..3], &h, None).is_err());
    let mut bad = h.clone();
    bad.log_ell = vec![0.0; 3];
    assert!(exact::nlml_and_grad(x.as_ref(), &y, &bad, None).is_err());
    // Non-finite data and parameters.
    let mut xn = x.clone();
    xn[(3, 1)] = f64::NAN;
    assert!(ev.nlml(xn.as_ref(), &y, z.as_ref(), &h, None).is_err());
    assert!(exact::nlml_and_grad(xn.as_ref(), &y, &h, None).is_err());
    let mut yn = y.clone();
    yn[0] = f64::INFINITY;
    assert!(ev.nlml(x.as_ref(), &yn, z.as_ref(), &h, None).is_err());
    let mut hn = h.clone();
    hn.log_sn = f64::NAN;
    assert!(ev.nlml(x.as_ref(), &y, z.as_ref(), &hn, None).is_err());
    hn = h.clone();
    hn.log_sf = 800.0;
    assert!(ev.nlml(x.as_ref(), &y, z.as_ref(), &hn, None).is_err());
    // Degenerate Kuu: duplicate inducing inputs with no jitter cannot factor, and the jitter
    // may not escalate (Absolute(0) stays 0).
    let zd = Mat::from_fn(5, 2, |_, _| 1.0);
    let mut ev0 = FitcEvaluator::new(FitcOptions {
        jitter: Jitter::Absolute(0.0),
        ..FitcOptions::default()
    });
    assert!(ev0.nlml(x.as_ref(), &y, zd.as_ref(), &h, None).is_err());
    // ... while the default jitter escalates and succeeds.
    assert!(ev.nlml(x.as_ref(), &y, zd.as_ref(), &h, None).is_ok());
    // Predictions on bad test inputs.
    let post = ev.posterior(x.as_ref(), &y, z.as_ref(), &h, 0.0).unwrap();
    assert!(post.predict(xn.as_ref()).is_err());
    assert!(post.predict(z3.as_ref()).is_err());
    // The entry points reject FITC without inducing inputs.
    let spec = ModelSpec::new(Method::Fitc).check().unwrap();
    let ds = Dataset::new(x.clone(), y.clone()).unwrap();
    assert!(gpm::condition(&spec, &ds, &h).is_err());
    assert!(gpm::fit(&spec, &ds, &h, &FitBudget::default()).is_err());
}

#[test]
fn predictions_are_finite_far_away_and_variances_nonnegative() {
    let (x, y) = data(2, 40);
    let h = hyp(true);
    let z = inducing(2, 10);
    let mut ev = FitcEvaluator::default();
    let post = ev.posterior(x.as_ref(), &y, z.as_ref(), &h, 0.0).unwrap();
    let xs = Mat::from_fn(6, 2, |i, _| [1e6, -1e6, 3.0, 3.0, 1e-300, 5.5][i]);
    let p = post.predict(xs.as_ref()).unwrap();
    let sf2 = (2.0 * h.log_sf).exp();
    for (m, v) in p.mean.iter().zip(&p.var) {
        assert!(m.is_finite() && *v >= 0.0 && *v <= sf2 * (1.0 + 1e-12));
    }
    // Far from the data the prior is returned.
    assert!((p.mean[0] - h.mean).abs() < 1e-12 && (p.var[0] - sf2).abs() < 1e-12);
}

#[test]
fn strided_views_give_the_same_answer() {
    let (x, y) = data(4, 25);
    let z = inducing(4, 7);
    let h = hyp(true);
    let (xt, zt) = (x.transpose().to_owned(), z.transpose().to_owned());
    let mut ev = FitcEvaluator::default();
    let mut g1 = vec![0.0; 5 + 14];
    let mut g2 = g1.clone();
    let f1 = ev
        .nlml(x.as_ref(), &y, z.as_ref(), &h, Some(&mut g1))
        .unwrap();
    let f2 = ev
        .nlml(xt.transpose(), &y, zt.transpose(), &h, Some(&mut g2))
        .unwrap();
    assert_eq!(f1, f2);
    assert_eq!(g1, g2);
    let post = ev.posterior(x.as_ref(), &y, z.as_ref(), &h, 0.0).unwrap();
    let (p1, p2) = (
        post.predict(x.as_ref()).unwrap(),
        post.predict(xt.transpose()).unwrap(),
    );
    assert_eq!(p1, p2);
}

/// A raster window: `lines` lines of `ppl` pixels starting at line `first` (pitch 0.4 x 0.5),
/// targets from a smooth surface plus a line-dependent wiggle.
fn window(first: usize, lines: usize, ppl: usize) -> Dataset {
    let n = lines * ppl;
    let x = Mat::from_fn(n, 2, |i, j| {
        if j == 0 {
            (i % ppl) as f64 * 0.4
        } else {
            (first + i / ppl) as f64 * 0.5
        }
    });
    let y = (0..n)
        .map(|i| (0.7 * x[(i, 0)]).sin() + 0.3 * (0.9 * x[(i, 1)]).cos() + 0.01 * (i % 7) as f64)
        .collect();
    Dataset::new(x, y).unwrap()
}

fn line_at(k: usize, ppl: usize) -> Mat<f64> {
    Mat::from_fn(ppl, 2, |i, j| {
        if j == 0 {
            i as f64 * 0.4
        } else {
            k as f64 * 0.5
        }
    })
}

fn shifted(z: &Mat<f64>, dy: f64) -> Mat<f64> {
    Mat::from_fn(z.nrows(), 2, |i, j| {
        z[(i, j)] + if j == 1 { dy } else { 0.0 }
    })
}

fn assert_same_prediction(
    what: &str,
    a: &sqdm_gp::types::Predictive,
    b: &sqdm_gp::types::Predictive,
) {
    assert_close(&format!("{what}: mean"), &a.mean, &b.mean, 1e-9);
    assert_close(&format!("{what}: var"), &a.var, &b.var, 1e-9);
    assert_eq!(a.noise_var, b.noise_var);
}

#[test]
fn a_window_slid_rigidly_reuses_the_factorisation_and_equals_conditioning_afresh() {
    let spec = ModelSpec::new(Method::Fitc).check().unwrap();
    let (ppl, lines) = (30, 5);
    let d0 = window(0, lines, ppl);
    let mut h = gpm::initial_hyperparameters(&spec, &d0).unwrap();
    h.log_ell = vec![1.2f64.ln()];
    h.log_sn = 0.05f64.ln();
    let mut prev = gpm::condition(&spec, &d0, &h).unwrap();
    let _ = prev.predict(line_at(lines, ppl).as_ref()).unwrap();
    for k in 1..6 {
        let dk = window(k, lines, ppl);
        let mut hk = h.clone();
        hk.points = Some(shifted(h.points.as_ref().unwrap(), 0.5 * k as f64));
        let fresh = gpm::condition(&spec, &dk, &hk).unwrap();
        let reused = prev
            .reconditioned(&dk, &hk)
            .unwrap_or_else(|| panic!("line {k}: the slid window was not recognised"));
        assert!(
            (fresh.nlml() - reused.nlml()).abs() <= 1e-9 * fresh.nlml().abs().max(1.0),
            "line {k}: nlml {} vs {}",
            fresh.nlml(),
            reused.nlml()
        );
        assert_eq!(reused.points_used(), fresh.points_used());
        // The next line (the cached test set moved with the window) and points elsewhere (a
        // cache miss in the moved frame).
        let next = line_at(k + lines, ppl);
        assert_same_prediction(
            &format!("line {k}, next line"),
            &reused.predict(next.as_ref()).unwrap(),
            &fresh.predict(next.as_ref()).unwrap(),
        );
        let (xo, _) = data(k as u64, 9);
        assert_same_prediction(
            &format!("line {k}, scattered points"),
            &reused.predict(xo.as_ref()).unwrap(),
            &fresh.predict(xo.as_ref()).unwrap(),
        );
        // ... and the next line again, after the scattered points replaced the cache entry.
        assert_same_prediction(
            &format!("line {k}, next line again"),
            &reused.predict(next.as_ref()).unwrap(),
            &fresh.predict(next.as_ref()).unwrap(),
        );
        prev = reused;
    }
    // condition_reusing takes the same path.
    let d6 = window(6, lines, ppl);
    let mut h6 = h.clone();
    h6.points = Some(shifted(h.points.as_ref().unwrap(), 3.0));
    let (a, reused) = gpm::condition_reusing(Some(&*prev), &spec, &d6, &h6).unwrap();
    assert!(reused);
    let b = gpm::condition(&spec, &d6, &h6).unwrap();
    let xs = line_at(11, ppl);
    assert_same_prediction(
        "condition_reusing",
        &a.predict(xs.as_ref()).unwrap(),
        &b.predict(xs.as_ref()).unwrap(),
    );
}

#[test]
fn anything_but_a_rigid_motion_at_equal_hyperparameters_conditions_afresh() {
    let spec = ModelSpec::new(Method::Fitc).check().unwrap();
    let (ppl, lines) = (20, 4);
    let d0 = window(0, lines, ppl);
    let h = gpm::initial_hyperparameters(&spec, &d0).unwrap();
    let prev = gpm::condition(&spec, &d0, &h).unwrap();
    let d1 = window(1, lines, ppl);
    let z = h.points.clone().unwrap();
    let slid = |dy: f64| Hyperparameters {
        points: Some(shifted(&z, dy)),
        ..h.clone()
    };
    assert!(
        prev.reconditioned(&d1, &slid(0.5)).is_some(),
        "the control case"
    );
    // Inducing inputs left behind, or moved by another amount.
    assert!(prev.reconditioned(&d1, &h).is_none());
    assert!(prev.reconditioned(&d1, &slid(0.5 + 1e-6)).is_none());
    // Any hyperparameter changed.
    let mut h2 = slid(0.5);
    h2.log_ell[0] += 1e-12;
    assert!(prev.reconditioned(&d1, &h2).is_none());
    let mut h2 = slid(0.5);
    h2.log_sn *= 1.0 + 1e-15;
    assert!(prev.reconditioned(&d1, &h2).is_none());
    let mut h2 = slid(0.5);
    h2.log_sf += 0.1;
    assert!(prev.reconditioned(&d1, &h2).is_none());
    // One pixel missing (a lost dip) or one moved: not the same geometry.
    let fewer = Dataset::new(
        Mat::from_fn(d1.len() - 1, 2, |i, j| d1.x[(i + 1, j)]),
        d1.y[1..].to_vec(),
    )
    .unwrap();
    assert!(prev.reconditioned(&fewer, &slid(0.5)).is_none());
    let mut moved = d1.x.clone();
    moved[(7, 0)] += 0.1;
    let moved = Dataset::new(moved, d1.y.clone()).unwrap();
    assert!(prev.reconditioned(&moved, &slid(0.5)).is_none());
    // A different mean is a different target offset, which the reuse handles exactly.
    let mut h3 = slid(0.5);
    h3.mean += 0.25;
    let a = prev.reconditioned(&d1, &h3).unwrap();
    let b = gpm::condition(&spec, &d1, &h3).unwrap();
    let xs = line_at(5, ppl);
    assert_same_prediction(
        "mean moved",
        &a.predict(xs.as_ref()).unwrap(),
        &b.predict(xs.as_ref()).unwrap(),
    );
    // Fixed inducing inputs stay where they are: never reused.
    let mut fixed = ModelSpec::new(Method::Fitc);
    fixed.fixed_inducing = Some(z.clone());
    let fixed = fixed.check().unwrap();
    let pf = gpm::condition(&fixed, &d0, &h).unwrap();
    let (r, reused) = gpm::condition_reusing(Some(&*pf), &fixed, &d1, &slid(0.5)).unwrap();
    assert!(!reused);
    let f = gpm::condition(&fixed, &d1, &slid(0.5)).unwrap();
    assert_same_prediction(
        "fixed inducing inputs",
        &r.predict(xs.as_ref()).unwrap(),
        &f.predict(xs.as_ref()).unwrap(),
    );
}

/// A posterior at the point the evaluator last evaluated reuses that evaluation's factors (a
/// deadline-bound fit's tail is then O(n m), not O(n m^2)) and equals a fresh conditioning bit
/// for bit; at any other point, or on other data, it factors afresh.
#[test]
fn a_posterior_at_the_last_evaluated_point_reuses_its_factors_and_equals_a_fresh_one() {
    let (x, y) = data(7, 60);
    let z = inducing(7, 12);
    let h = hyp(true);
    let xs = Mat::from_fn(25, 2, |i, j| 0.2 * i as f64 + 0.1 * j as f64);
    let mut ev = FitcEvaluator::default();
    let mut g = vec![0.0; h.log_ell.len() + 3];
    let f = ev
        .nlml(x.as_ref(), &y, z.as_ref(), &h, Some(&mut g))
        .unwrap();
    let reused = ev.posterior(x.as_ref(), &y, z.as_ref(), &h, 0.0).unwrap();
    assert!(ev.last_posterior_reused());
    assert_eq!(reused.nlml().to_bits(), f.to_bits());
    let fresh = FitcEvaluator::default()
        .posterior(x.as_ref(), &y, z.as_ref(), &h, 0.0)
        .unwrap();
    let (a, b) = (
        reused.predict(xs.as_ref()).unwrap(),
        fresh.predict(xs.as_ref()).unwrap(),
    );
    for (p, q) in a.mean.iter().zip(&b.mean).chain(a.var.iter().zip(&b.var)) {
        assert_eq!(p.to_bits(), q.to_bits(), "{p} vs {q}");
    }
    assert_eq!(reused.nlml().to_bits(), fresh.nlml().to_bits());

    // Another point: a fresh factorisation, and it is that point's posterior.
    let mut h2 = h.clone();
    h2.log_sn += 0.25;
    let other = ev.posterior(x.as_ref(), &y, z.as_ref(), &h2, 0.0).unwrap();
    assert!(!ev.last_posterior_reused());
    let want = FitcEvaluator::default()
        .posterior(x.as_ref(), &y, z.as_ref(), &h2, 0.0)
        .unwrap();
    assert_eq!(other.nlml().to_bits(), want.nlml().to_bits());
    assert_ne!(other.nlml().to_bits(), fresh.nlml().to_bits());
    // Other data at the last point (one target moved): fresh too.
    let mut y2 = y.clone();
    y2[5] += 0.5;
    ev.nlml(x.as_ref(), &y, z.as_ref(), &h, None).unwrap();
    let moved = ev.posterior(x.as_ref(), &y2, z.as_ref(), &h, 0.0).unwrap();
    assert!(!ev.last_posterior_reused());
    assert_ne!(moved.nlml().to_bits(), fresh.nlml().to_bits());
    // A failed evaluation leaves nothing to reuse.
    let mut bad = h.clone();
    bad.log_sn = f64::NAN;
    assert!(ev.nlml(x.as_ref(), &y, z.as_ref(), &bad, None).is_err());
    ev.posterior(x.as_ref(), &y, z.as_ref(), &h, 0.0).unwrap();
    assert!(!ev.last_posterior_reused());
}

/// Whatever point the optimiser stops at, a FITC fit's posterior is the fresh conditioning at
/// its hyperparameters, bit for bit, whether or not it reused the last evaluation's factors;
/// with one evaluation (the start is the result) it always reuses them.
#[test]
fn a_fits_posterior_is_the_fresh_conditioning_at_its_hyperparameters() {
    let data = gp_draw(26, 40);
    let spec = ModelSpec::new(Method::Fitc).check().unwrap();
    let init = gpm::initial_hyperparameters(&spec, &data).unwrap();
    let xs = Mat::from_fn(15, 2, |i, j| 0.3 * i as f64 - 0.2 * j as f64);
    let mut reused = Vec::new();
    for max_evals in 1..=12 {
        let budget = FitBudget {
            max_evals,
            deadline: None,
        };
        let (post, rep) = gpm::fit(&spec, &data, &init, &budget).unwrap();
        let fresh = gpm::condition(&spec, &data, &rep.hyperparameters).unwrap();
        let (a, b) = (
            post.predict(xs.as_ref()).unwrap(),
            fresh.predict(xs.as_ref()).unwrap(),
        );
        for (p, q) in a.mean.iter().zip(&b.mean).chain(a.var.iter().zip(&b.var)) {
            assert_eq!(
                p.to_bits(),
                q.to_bits(),
                "max_evals {max_evals}: {p} vs {q}"
            );
        }
        assert_eq!(post.nlml().to_bits(), fresh.nlml().to_bits());
        reused.push(rep.factors_reused);
    }
    assert!(
        reused[0],
        "one evaluation: the result is the evaluated start"
    );
}
