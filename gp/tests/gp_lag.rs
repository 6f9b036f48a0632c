//! FITC and the exact GP on targets seen through the ESC's lag: the gradients (with
//! `d/d log tau`) against finite differences, the NLML and the prediction of `f` against the
//! filtered covariances written out densely, the lag that is no lag, and the fit learning `tau`.

use faer::Mat;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sqdm_gp::exact::{ExactPosterior, nlml_and_grad_lagged};
use sqdm_gp::fitc::{FitcEvaluator, LagInput};
use sqdm_gp::kernel::SeKernel;
use sqdm_gp::lag::{LagData, LagLine, LagOperator};
use sqdm_gp::lagfit::TauSpec;
use sqdm_gp::prior::Prior;
use sqdm_gp::spec::ModelSpec;
use sqdm_gp::types::{Dataset, FitBudget, Hyperparameters, Method, Posterior};

/// Lines of a raster with their own pixel counts and dwells: (pixels, dwell in s).
const LINES: [(usize, f64); 4] = [(9, 0.004), (7, 0.01), (9, 0.004), (8, 0.03)];

fn raster(lines: &[(usize, f64)]) -> (Mat<f64>, Vec<LagLine>) {
    let n: usize = lines.iter().map(|l| l.0).sum();
    let mut x = Mat::zeros(n, 2);
    let mut row = 0;
    for (k, &(len, _)) in lines.iter().enumerate() {
        for i in 0..len {
            x[(row, 0)] = i as f64 * 8.0 / len as f64;
            x[(row, 1)] = k as f64;
            row += 1;
        }
    }
    let lag = lines
        .iter()
        .map(|&(len, pixel_dwell_s)| LagLine { len, pixel_dwell_s })
        .collect();
    (x, lag)
}

fn truth(x: f64, y: f64) -> f64 {
    0.3 + (0.9 * x).sin() * (0.5 * y).cos()
}

/// Targets `ff + L (f - ff) + noise` at `log_tau`, with the feedforward the truth of the line
/// before (a scan's previous-line feedforward).
fn lagged_targets(
    x: &Mat<f64>,
    lines: &[LagLine],
    log_tau: f64,
    noise: f64,
    seed: u64,
) -> (Vec<f64>, Vec<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = x.nrows();
    let f: Vec<f64> = (0..n).map(|i| truth(x[(i, 0)], x[(i, 1)])).collect();
    let ff: Vec<f64> = (0..n).map(|i| truth(x[(i, 0)], x[(i, 1)] - 1.0)).collect();
    let op = LagOperator::new(lines, log_tau).unwrap();
    let mut e: Vec<f64> = f.iter().zip(&ff).map(|(a, b)| a - b).collect();
    op.apply(&mut e);
    let y = (0..n)
        .map(|i| ff[i] + e[i] + noise * (rng.random::<f64>() - 0.5))
        .collect();
    (y, ff)
}

/// A scan as the instrument makes it: line 0 fed forward with a constant (kept unlagged, as a
/// session keeps a line it never served), every later line with the line measured before it,
/// each measured through the lag at `log_tau` with uniform noise of width `noise`.
fn scanned(
    x: &Mat<f64>,
    width: usize,
    count: usize,
    dwell: f64,
    log_tau: f64,
    noise: f64,
    seed: u64,
) -> (Vec<f64>, LagData) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = width * count;
    let mut ff = vec![0.3; n];
    let mut y = vec![0.0; n];
    let lag = LagOperator::new(
        &[LagLine {
            len: width,
            pixel_dwell_s: dwell,
        }],
        log_tau,
    )
    .unwrap();
    for k in 0..count {
        let rows = k * width..(k + 1) * width;
        if k > 0 {
            for i in rows.clone() {
                ff[i] = y[i - width];
            }
        }
        let mut e: Vec<f64> = rows
            .clone()
            .map(|i| sharp(x[(i, 0)], x[(i, 1)]) - ff[i])
            .collect();
        if k > 0 {
            lag.apply(&mut e);
        }
        for (j, i) in rows.enumerate() {
            y[i] = ff[i] + e[j] + noise * (rng.random::<f64>() - 0.5);
        }
    }
    let mut lines = vec![
        LagLine {
            len: width,
            pixel_dwell_s: dwell
        };
        count
    ];
    lines[0] = LagLine::unlagged(width);
    (
        y,
        LagData {
            lines,
            feedforward: ff,
        },
    )
}

/// A surface with a feature a few pixels wide, as the lag sees a molecule.
fn sharp(x: f64, y: f64) -> f64 {
    0.3 + (2.0 * x).sin() * (0.5 * y).cos()
        + 0.3 * (-(x - 4.0).powi(2) / 0.5 - (y - 4.5).powi(2) / 2.0).exp()
}

fn inducing(m: usize, seed: u64) -> Mat<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Mat::from_fn(m, 2, |_, j| {
        if j == 0 {
            rng.random_range(0.0..8.0)
        } else {
            rng.random_range(0.0..3.0)
        }
    })
}

fn hyp(ard: bool) -> Hyperparameters {
    Hyperparameters {
        log_ell: if ard {
            vec![1.1f64.ln(), 1.6f64.ln()]
        } else {
            vec![1.3f64.ln()]
        },
        log_sf: 0.7f64.ln(),
        log_sn: 0.05f64.ln(),
        mean: 0.2,
        points: None,
    }
}

/// Lower Cholesky factor of a small dense SPD matrix.
fn chol(a: &Mat<f64>) -> Mat<f64> {
    let n = a.nrows();
    let mut l = Mat::zeros(n, n);
    for j in 0..n {
        let mut d = a[(j, j)];
        for k in 0..j {
            d -= l[(j, k)] * l[(j, k)];
        }
        assert!(d > 0.0, "not positive definite at {j}");
        l[(j, j)] = d.sqrt();
        for i in j + 1..n {
            let mut s = a[(i, j)];
            for k in 0..j {
                s -= l[(i, k)] * l[(j, k)];
            }
            l[(i, j)] = s / l[(j, j)];
        }
    }
    l
}

/// `A^-1 B` for SPD `A` by its Cholesky factor.
fn solve(a: &Mat<f64>, b: &Mat<f64>) -> Mat<f64> {
    let l = chol(a);
    let n = a.nrows();
    let mut x = b.clone();
    for c in 0..b.ncols() {
        for i in 0..n {
            let mut s = x[(i, c)];
            for k in 0..i {
                s -= l[(i, k)] * x[(k, c)];
            }
            x[(i, c)] = s / l[(i, i)];
        }
        for i in (0..n).rev() {
            let mut s = x[(i, c)];
            for k in i + 1..n {
                s -= l[(k, i)] * x[(k, c)];
            }
            x[(i, c)] = s / l[(i, i)];
        }
    }
    x
}

fn logdet(a: &Mat<f64>) -> f64 {
    let l = chol(a);
    (0..a.nrows()).map(|i| 2.0 * l[(i, i)].ln()).sum()
}

fn central(f: &mut dyn FnMut(&[f64]) -> f64, x0: &[f64], h: f64) -> Vec<f64> {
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

fn split(v: &[f64], n_ell: usize, m: usize) -> (Hyperparameters, Mat<f64>, f64) {
    let h = Hyperparameters {
        log_ell: v[..n_ell].to_vec(),
        log_sf: v[n_ell],
        log_sn: v[n_ell + 1],
        mean: v[n_ell + 2],
        points: None,
    };
    let z = Mat::from_fn(m, 2, |k, j| v[n_ell + 3 + 2 * k + j]);
    (h, z, v[n_ell + 3 + 2 * m])
}

fn gradient_case(ard: bool, tau_factor: f64) {
    let (x, lines) = raster(&LINES);
    let (y, ff) = lagged_targets(&x, &lines, 0.04f64.ln(), 0.02, 3);
    let m = 10;
    let z0 = inducing(m, 5);
    let h0 = hyp(ard);
    let n_ell = h0.log_ell.len();
    let mut theta = [h0.log_ell.as_slice(), &[h0.log_sf, h0.log_sn, h0.mean]].concat();
    for k in 0..m {
        theta.extend([z0[(k, 0)], z0[(k, 1)]]);
    }
    theta.push((0.04 * tau_factor).ln());
    let mut ev = FitcEvaluator::default();
    let mut eval = |v: &[f64], g: Option<&mut [f64]>| -> f64 {
        let (h, z, log_tau) = split(v, n_ell, m);
        let op = LagOperator::new(&lines, log_tau).unwrap();
        let lag = LagInput {
            op: &op,
            feedforward: &ff,
        };
        ev.nlml_lagged(x.as_ref(), &y, z.as_ref(), &h, lag, g)
            .unwrap()
    };
    let mut g = vec![0.0; theta.len()];
    eval(&theta, Some(&mut g));
    let num = central(&mut |v| eval(v, None), &theta, 1e-5);
    let scale = num.iter().fold(0.0f64, |s, v| s.max(v.abs()));
    for (i, (a, b)) in g.iter().zip(&num).enumerate() {
        let err = (a - b).abs() / b.abs().max(1e-2 * scale);
        assert!(err < 1e-6, "[{i}] analytic {a:e} vs FD {b:e} (rel {err:e})");
    }
    // d/d log tau is there and not negligible: the test would see it wrong.
    assert!(g[theta.len() - 1].abs() > 1e-3 * scale, "{g:?}");
}

#[test]
fn lagged_gradient_matches_finite_differences_iso() {
    gradient_case(false, 1.0);
}

#[test]
fn lagged_gradient_matches_finite_differences_ard_and_other_tau() {
    gradient_case(true, 0.3);
    gradient_case(true, 3.0);
}

/// The FITC covariance of the filtered process, written out: `Q = Kfu (Kuu + eps I)^-1 Kuf`,
/// `K~ = L Q L^T + diag(L K L^T - L Q L^T) + sn^2 I`, `r = y - ff - L (mean - ff)`.
#[test]
fn lagged_fitc_matches_the_dense_filtered_covariance() {
    let (x, lines) = raster(&LINES);
    let log_tau = 0.03f64.ln();
    let (y, ff) = lagged_targets(&x, &lines, 0.04f64.ln(), 0.02, 11);
    let n = x.nrows();
    let z = inducing(12, 2);
    let h = hyp(true);
    let op = LagOperator::new(&lines, log_tau).unwrap();
    let lag = LagInput {
        op: &op,
        feedforward: &ff,
    };
    let mut ev = FitcEvaluator::default();
    let nlml = ev
        .nlml_lagged(x.as_ref(), &y, z.as_ref(), &h, lag, None)
        .unwrap();
    let jitter = ev.last_jitter();
    let post = ev
        .posterior_lagged(x.as_ref(), &y, z.as_ref(), &h, lag, 0.0)
        .unwrap();

    let kern = SeKernel::from_log(&h.log_ell, h.log_sf, 2).unwrap();
    let l = op.dense();
    let mut kuu = kern.cross(z.as_ref(), z.as_ref());
    for i in 0..z.nrows() {
        kuu[(i, i)] += jitter;
    }
    let kuf = kern.cross(z.as_ref(), x.as_ref());
    let kff = kern.cross(x.as_ref(), x.as_ref());
    let kufl = &kuf * l.transpose();
    let q = kufl.transpose() * solve(&kuu, &kufl);
    let lkl = &l * &kff * l.transpose();
    let sn2 = (2.0 * h.log_sn).exp();
    let mut kt = q.clone();
    for i in 0..n {
        kt[(i, i)] += (lkl[(i, i)] - q[(i, i)]).max(0.0) + sn2;
    }
    let mut dm: Vec<f64> = ff.iter().map(|f| h.mean - f).collect();
    op.apply(&mut dm);
    let r = Mat::from_fn(n, 1, |i, _| y[i] - ff[i] - dm[i]);
    let al = solve(&kt, &r);
    let fit: f64 = (0..n).map(|i| r[(i, 0)] * al[(i, 0)]).sum();
    let dense = 0.5 * logdet(&kt) + 0.5 * fit + 0.5 * n as f64 * (2.0 * std::f64::consts::PI).ln();
    assert!(
        (nlml - dense).abs() < 1e-9 * dense.abs().max(1.0),
        "NLML {nlml} vs dense {dense}"
    );
    assert!((post.nlml() - dense).abs() < 1e-9 * dense.abs().max(1.0));

    // The prediction is of f (not of the lagged measurement): mean + Q*z K~^-1 r, variance
    // k** - Q*z K~^-1 Qz*.
    let xs = Mat::from_fn(7, 2, |i, j| if j == 0 { 1.1 * i as f64 } else { 4.0 });
    let p = post.predict(xs.as_ref()).unwrap();
    let ksu = kern.cross(xs.as_ref(), z.as_ref());
    let qsz = &ksu * solve(&kuu, &kufl);
    let mu = &qsz * &al;
    let cov = &qsz * solve(&kt, &qsz.transpose().to_owned());
    for i in 0..xs.nrows() {
        let (m_d, v_d) = (h.mean + mu[(i, 0)], kern.sf2 - cov[(i, i)]);
        assert!(
            (p.mean[i] - m_d).abs() < 1e-9,
            "mean {i}: {} vs {m_d}",
            p.mean[i]
        );
        assert!(
            (p.var[i] - v_d).abs() < 1e-9,
            "var {i}: {} vs {v_d}",
            p.var[i]
        );
    }
}

/// A dwell of many time constants is no lag (`L = I`): the lagged NLML is the plain one, and the
/// feedforward drops out.
#[test]
fn a_lag_far_shorter_than_a_dwell_is_no_lag() {
    let long: Vec<(usize, f64)> = LINES.iter().map(|&(n, _)| (n, 1e3)).collect();
    let (x, lines) = raster(&long);
    let (y, _) = lagged_targets(&x, &lines, 0.04f64.ln(), 0.02, 1);
    let ff: Vec<f64> = (0..x.nrows()).map(|i| (i as f64).sin()).collect();
    let z = inducing(9, 4);
    let h = hyp(false);
    let op = LagOperator::new(&lines, 0.04f64.ln()).unwrap();
    let lag = LagInput {
        op: &op,
        feedforward: &ff,
    };
    let mut ev = FitcEvaluator::default();
    let a = ev
        .nlml_lagged(x.as_ref(), &y, z.as_ref(), &h, lag, None)
        .unwrap();
    let b = ev.nlml(x.as_ref(), &y, z.as_ref(), &h, None).unwrap();
    assert!((a - b).abs() < 1e-12 * b.abs().max(1.0), "{a} vs {b}");
    let short = LagOperator::new(&raster(&LINES).1, 0.04f64.ln()).unwrap();
    let lag = LagInput {
        op: &short,
        feedforward: &ff,
    };
    let c = ev
        .nlml_lagged(x.as_ref(), &y, z.as_ref(), &h, lag, None)
        .unwrap();
    assert!(
        (c - b).abs() > 1e-3,
        "a real lag changes the NLML: {c} vs {b}"
    );
}

#[test]
fn a_lag_that_does_not_cover_the_data_is_an_error() {
    let (x, lines) = raster(&LINES);
    let (y, ff) = lagged_targets(&x, &lines, 0.04f64.ln(), 0.02, 1);
    let op = LagOperator::new(&lines[..2], 0.04f64.ln()).unwrap();
    let lag = LagInput {
        op: &op,
        feedforward: &ff,
    };
    let z = inducing(5, 1);
    let err =
        FitcEvaluator::default().nlml_lagged(x.as_ref(), &y, z.as_ref(), &hyp(false), lag, None);
    assert!(err.is_err());
}

/// Ten lines of 32 pixels at 4 ms per pixel, each fed forward with the line measured before it:
/// from a stated time constant 4x too long or too short, the fit (prior: log-normal around the
/// stated value, one factor of 2 per standard deviation) finds the true one within 10 %
/// (measured: 38.8 and 39.4 ms), and its prediction of `f` on the measured lines beats the lagged measurement's own error.
#[test]
fn the_fit_learns_the_time_constant_from_stated_values_a_quarter_to_four_times_off() {
    let spec_lines: Vec<(usize, f64)> = (0..10).map(|_| (32, 0.004)).collect();
    let (x, _) = raster(&spec_lines);
    let (y, lag) = scanned(&x, 32, 10, 0.004, 0.04f64.ln(), 0.004, 21);
    let data = Dataset::new(x.clone(), y.clone()).unwrap();
    let spec = ModelSpec::new(Method::Fitc).check().unwrap();
    let f: Vec<f64> = (0..x.nrows())
        .map(|i| sharp(x[(i, 0)], x[(i, 1)]))
        .collect();
    let rms = |a: &[f64], b: &[f64]| {
        (a.iter().zip(b).map(|(p, q)| (p - q).powi(2)).sum::<f64>() / a.len() as f64).sqrt()
    };
    let measured_err = rms(&y, &f);
    for factor in [0.25, 4.0] {
        let learned = learn_tau(&spec, &data, &lag, factor, |fit: &dyn Posterior| {
            let p = fit.predict(x.as_ref()).unwrap();
            let err = rms(&p.mean, &f);
            assert!(
                err < 0.5 * measured_err,
                "stated {factor}x: posterior RMS {err} vs lagged measurement {measured_err}"
            );
        });
        assert!(
            (learned / 0.04 - 1.0).abs() < 0.1,
            "stated {factor}x: learned tau {learned} s against 0.04 s"
        );
    }
}

/// Fits from a stated time constant `factor` x 40 ms; `check` sees the posterior. The learned
/// tau, s.
fn learn_tau(
    spec: &sqdm_gp::spec::CheckedSpec,
    data: &Dataset,
    lag: &LagData,
    factor: f64,
    check: impl Fn(&dyn Posterior),
) -> f64 {
    let stated = (0.04 * factor).ln();
    let tau = TauSpec {
        log_tau: stated,
        prior: Prior::Gaussian {
            mean: stated,
            std: 2f64.ln(),
        },
    };
    let mut init = sqdm_gp::model::initial_hyperparameters(spec, data).unwrap();
    init.log_ell = vec![1.0f64.ln(); init.log_ell.len()];
    let budget = FitBudget {
        max_evals: 200,
        deadline: None,
    };
    let (post, _) = sqdm_gp::model::fit_lagged(spec, data, &init, lag, &tau, &budget).unwrap();
    check(post.as_ref());
    post.lag_log_tau().unwrap().exp()
}

/// The exact GP of the filtered process, `Kz = L K L^T + sn^2 I`, written out.
#[test]
fn lagged_exact_gp_matches_the_dense_filtered_covariance_and_its_gradient_fd() {
    let (x, lines) = raster(&LINES);
    let (y, ff) = lagged_targets(&x, &lines, 0.04f64.ln(), 0.02, 17);
    let n = x.nrows();
    let h = hyp(true);
    let log_tau = 0.05f64.ln();
    let op = LagOperator::new(&lines, log_tau).unwrap();
    let nlml = nlml_and_grad_lagged(x.as_ref(), &y, &h, &op, &ff, None).unwrap();
    let kern = SeKernel::from_log(&h.log_ell, h.log_sf, 2).unwrap();
    let l = op.dense();
    let mut kz = &l * kern.cross(x.as_ref(), x.as_ref()) * l.transpose();
    let sn2 = (2.0 * h.log_sn).exp();
    for i in 0..n {
        kz[(i, i)] += sn2;
    }
    let mut dm: Vec<f64> = ff.iter().map(|f| h.mean - f).collect();
    op.apply(&mut dm);
    let r = Mat::from_fn(n, 1, |i, _| y[i] - ff[i] - dm[i]);
    let al = solve(&kz, &r);
    let fit: f64 = (0..n).map(|i| r[(i, 0)] * al[(i, 0)]).sum();
    let dense = 0.5 * logdet(&kz) + 0.5 * fit + 0.5 * n as f64 * (2.0 * std::f64::consts::PI).ln();
    assert!(
        (nlml - dense).abs() < 1e-9 * dense.abs().max(1.0),
        "{nlml} vs {dense}"
    );

    let post = ExactPosterior::new_lagged(x.as_ref(), &y, &h, &op, &ff, 0.0).unwrap();
    let xs = Mat::from_fn(6, 2, |i, j| if j == 0 { 1.3 * i as f64 } else { 3.5 });
    let p = post.predict(xs.as_ref()).unwrap();
    let kzs = &l * kern.cross(x.as_ref(), xs.as_ref());
    let mu = kzs.transpose() * &al;
    let cov = kzs.transpose() * solve(&kz, &kzs);
    for i in 0..xs.nrows() {
        let (m_d, v_d) = (h.mean + mu[(i, 0)], kern.sf2 - cov[(i, i)]);
        assert!(
            (p.mean[i] - m_d).abs() < 1e-9,
            "mean {i}: {} vs {m_d}",
            p.mean[i]
        );
        assert!(
            (p.var[i] - v_d).abs() < 1e-9,
            "var {i}: {} vs {v_d}",
            p.var[i]
        );
    }

    let theta = [h.log_ell.as_slice(), &[h.log_sf, h.log_sn, h.mean, log_tau]].concat();
    let eval = |v: &[f64], g: Option<&mut [f64]>| -> f64 {
        let hh = Hyperparameters {
            log_ell: v[..2].to_vec(),
            log_sf: v[2],
            log_sn: v[3],
            mean: v[4],
            points: None,
        };
        let op = LagOperator::new(&lines, v[5]).unwrap();
        nlml_and_grad_lagged(x.as_ref(), &y, &hh, &op, &ff, g).unwrap()
    };
    let mut g = vec![0.0; theta.len()];
    eval(&theta, Some(&mut g));
    let num = central(&mut |v| eval(v, None), &theta, 1e-5);
    let scale = num.iter().fold(0.0f64, |s, v| s.max(v.abs()));
    for (i, (a, b)) in g.iter().zip(&num).enumerate() {
        let err = (a - b).abs() / b.abs().max(1e-2 * scale);
        assert!(err < 1e-6, "[{i}] analytic {a:e} vs FD {b:e} (rel {err:e})");
    }
    assert!(g[5].abs() > 1e-3 * scale);
}

/// Unlagged lines mixed with lagged ones: each row is `f` itself there.
#[test]
fn unlagged_lines_are_observations_of_f() {
    let lines = [
        LagLine::unlagged(3),
        LagLine {
            len: 4,
            pixel_dwell_s: 0.004,
        },
    ];
    let op = LagOperator::new(&lines, 0.04f64.ln()).unwrap();
    let l = op.dense();
    for i in 0..3 {
        for k in 0..7 {
            assert_eq!(l[(i, k)], if i == k { 1.0 } else { 0.0 });
        }
    }
    assert!(l[(4, 3)] > 0.0 && l[(3, 3)] < 1.0);
    let dl = op.dense_tangent();
    assert!((0..3).all(|i| (0..7).all(|k| dl[(i, k)] == 0.0)));
}

/// The same for the exact GP on a smaller scan (8 lines of 24 pixels: 32.5 and 34.7 ms measured).
#[test]
fn the_exact_fit_learns_the_time_constant() {
    let spec_lines: Vec<(usize, f64)> = (0..8).map(|_| (24, 0.004)).collect();
    let (x, _) = raster(&spec_lines);
    let (y, lag) = scanned(&x, 24, 8, 0.004, 0.04f64.ln(), 0.004, 5);
    let data = Dataset::new(x, y).unwrap();
    let spec = ModelSpec::new(Method::Exact).check().unwrap();
    for factor in [0.25, 4.0] {
        let learned = learn_tau(&spec, &data, &lag, factor, |_| {});
        assert!(
            (learned / 0.04 - 1.0).abs() < 0.25,
            "stated {factor}x: learned tau {learned} s against 0.04 s"
        );
    }
}
