//! The CG optimiser (a port of GPML's minimize.m) on standard test functions, its safeguards,
//! its budget and its deadline; and step-by-step agreement with a reference port
//! (`scripts/minimize_reference.py`, output committed in `tests/fixtures/`).

use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sqdm_gp::minimize::{MinimizeOptions, Objective, minimize};
use sqdm_gp::{GpError, Result};

/// Chained Rosenbrock, same operation order as the reference script.
fn rosenbrock(x: &[f64], g: &mut [f64]) -> f64 {
    g.fill(0.0);
    let mut f = 0.0;
    for k in 0..x.len() - 1 {
        let a = x[k + 1] - x[k] * x[k];
        let b = 1.0 - x[k];
        f += 100.0 * a * a + b * b;
        g[k] += -400.0 * x[k] * a - 2.0 * b;
        g[k + 1] += 200.0 * a;
    }
    f
}

/// An objective from a closure, counting its evaluations and recording the values.
struct Counted<F> {
    f: F,
    evals: usize,
    trace: Vec<f64>,
}

impl<F: FnMut(&[f64], &mut [f64]) -> Result<f64>> Objective for Counted<F> {
    fn eval(&mut self, x: &[f64], grad: &mut [f64]) -> Result<f64> {
        self.evals += 1;
        let v = (self.f)(x, grad);
        if let Ok(v) = v {
            self.trace.push(v);
        }
        v
    }
}

fn counted<F: FnMut(&[f64], &mut [f64]) -> Result<f64>>(f: F) -> Counted<F> {
    Counted {
        f,
        evals: 0,
        trace: Vec::new(),
    }
}

fn opts(max_evals: usize) -> MinimizeOptions {
    MinimizeOptions {
        max_evals,
        deadline: None,
    }
}

#[test]
fn matches_reference_port_step_by_step() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/minimize_reference.json"
    ))
    .unwrap();
    let fixture: serde_json::Value = serde_json::from_str(&text).unwrap();
    let cases = fixture["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 2);
    for case in cases {
        let x0: Vec<f64> = serde_json::from_value(case["x0"].clone()).unwrap();
        let trace: Vec<f64> = serde_json::from_value(case["trace"].clone()).unwrap();
        let budget = case["max_evals"].as_u64().unwrap() as usize;
        let mut obj = counted(|x: &[f64], g: &mut [f64]| Ok(rosenbrock(x, g)));
        let out = minimize(&mut obj, &x0, &opts(budget)).unwrap();
        assert_eq!(out.evals, case["evals"].as_u64().unwrap() as usize);
        assert_eq!(obj.trace.len(), trace.len(), "{}", case["name"]);
        for (k, (a, b)) in obj.trace.iter().zip(&trace).enumerate() {
            assert!(
                (a - b).abs() <= 1e-9 * b.abs().max(1e-12),
                "{} eval {k}: {a} vs reference {b}",
                case["name"]
            );
        }
        let best = trace.iter().cloned().fold(f64::INFINITY, f64::min);
        assert!((out.f - best).abs() <= 1e-9 * best.abs().max(1e-12));
    }
}

#[test]
fn rosenbrock_2d_converges() {
    let mut obj = counted(|x: &[f64], g: &mut [f64]| Ok(rosenbrock(x, g)));
    let out = minimize(&mut obj, &[-1.0, 0.0], &opts(400)).unwrap();
    assert!(out.f < 1e-14, "f = {}", out.f);
    for xi in &out.x {
        assert!((xi - 1.0).abs() < 1e-6, "x = {:?}", out.x);
    }
    assert_eq!(obj.evals, out.evals);
}

#[test]
fn rosenbrock_10d_converges() {
    let x0: Vec<f64> = (0..10)
        .map(|k| if k % 2 == 0 { 0.5 } else { 1.3 })
        .collect();
    let mut obj = counted(|x: &[f64], g: &mut [f64]| Ok(rosenbrock(x, g)));
    let out = minimize(&mut obj, &x0, &opts(3000)).unwrap();
    assert!(out.f < 1e-12, "f = {} after {} evals", out.f, out.evals);
    for xi in &out.x {
        assert!((xi - 1.0).abs() < 1e-5, "x = {:?}", out.x);
    }
}

#[test]
fn convex_quadratic_reaches_known_minimum() {
    let n = 12;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    // A = B^T B + I (well conditioned SPD), minimum at A^-1 b = x_star.
    let bm: Vec<f64> = (0..n * n).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut a = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            a[i * n + j] = (0..n).map(|k| bm[k * n + i] * bm[k * n + j]).sum::<f64>()
                + if i == j { 1.0 } else { 0.0 };
        }
    }
    let x_star: Vec<f64> = (0..n).map(|_| rng.random_range(-3.0..3.0)).collect();
    let f = move |x: &[f64], g: &mut [f64]| {
        // f = 1/2 (x - x*)^T A (x - x*) + 2
        let e: Vec<f64> = x.iter().zip(&x_star).map(|(a, b)| a - b).collect();
        let mut v = 2.0;
        for i in 0..n {
            g[i] = (0..n).map(|j| a[i * n + j] * e[j]).sum();
            v += 0.5 * e[i] * g[i];
        }
        Ok(v)
    };
    let x_star2: Vec<f64> = {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let _: Vec<f64> = (0..n * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        (0..n).map(|_| rng.random_range(-3.0..3.0)).collect()
    };
    let mut obj = counted(f);
    let out = minimize(&mut obj, &vec![0.0; n], &opts(300)).unwrap();
    assert!((out.f - 2.0).abs() < 1e-12, "f = {}", out.f);
    for (a, b) in out.x.iter().zip(&x_star2) {
        assert!((a - b).abs() < 1e-6, "{a} vs {b}");
    }
}

/// Pseudo-Huber bowl around 1: nearly linear far away, so the line search extrapolates by the
/// maximum factor and overshoots into the region x_i > 3 where the objective fails.
fn huber_with_hole(x: &[f64], g: &mut [f64], nan: bool) -> Result<f64> {
    if x.iter().any(|&v| v > 3.0) {
        return if nan {
            Ok(f64::NAN)
        } else {
            Err(GpError::NonFinite("test hole"))
        };
    }
    let mut f = 0.0;
    for (xi, gi) in x.iter().zip(g.iter_mut()) {
        let e = xi - 1.0;
        let r = (1.0 + e * e).sqrt();
        f += r - 1.0;
        *gi = e / r;
    }
    Ok(f)
}

#[test]
fn backs_off_from_err_and_nan() {
    for nan in [false, true] {
        let mut failures = 0usize;
        let mut obj = counted(|x: &[f64], g: &mut [f64]| {
            let v = huber_with_hole(x, g, nan);
            if !matches!(v, Ok(f) if f.is_finite()) {
                failures += 1;
            }
            v
        });
        let out = minimize(&mut obj, &[-10.0, -12.0, -11.0], &opts(300)).unwrap();
        let evals = obj.evals;
        drop(obj);
        assert!(failures > 0, "the hole was never hit (nan = {nan})");
        assert_eq!(evals, out.evals);
        assert!(out.f.is_finite() && out.f < 1e-12, "f = {}", out.f);
        for xi in &out.x {
            assert!((xi - 1.0).abs() < 1e-5, "x = {:?}", out.x);
        }
    }
}

#[test]
fn budget_is_honoured_exactly() {
    for budget in [1, 2, 7, 13, 21, 22, 37, 64] {
        let mut obj = counted(|x: &[f64], g: &mut [f64]| Ok(rosenbrock(x, g)));
        let out = minimize(&mut obj, &[-1.2, 1.0, -1.2, 1.0], &opts(budget)).unwrap();
        assert_eq!(obj.evals, budget, "budget {budget}");
        assert_eq!(out.evals, budget);
        assert!(!out.converged && !out.deadline_hit);
        // The returned value is the best value evaluated.
        let best = obj.trace.iter().cloned().fold(f64::INFINITY, f64::min);
        assert_eq!(out.f, best);
        let mut g = [0.0; 4];
        assert_eq!(rosenbrock(&out.x, &mut g), out.f);
    }
}

#[test]
fn zero_budget_is_an_error() {
    let mut obj = counted(|x: &[f64], g: &mut [f64]| Ok(rosenbrock(x, g)));
    assert!(minimize(&mut obj, &[0.0, 0.0], &opts(0)).is_err());
    assert_eq!(obj.evals, 0);
}

#[test]
fn past_deadline_returns_at_once() {
    let mut obj = counted(|x: &[f64], g: &mut [f64]| Ok(rosenbrock(x, g)));
    let o = MinimizeOptions {
        max_evals: 100,
        deadline: Some(Instant::now()),
    };
    let out = minimize(&mut obj, &[-1.0, 0.0], &o).unwrap();
    assert!(out.deadline_hit && !out.converged);
    assert_eq!(out.evals, 1);
    assert_eq!(obj.evals, 1);
    assert_eq!(out.x, vec![-1.0, 0.0]);
    assert_eq!(out.f, 4.0 + 100.0);
}

#[test]
fn slow_objective_stops_at_deadline() {
    let mut obj = counted(|x: &[f64], g: &mut [f64]| {
        std::thread::sleep(Duration::from_millis(3));
        Ok(rosenbrock(x, g))
    });
    let o = MinimizeOptions {
        max_evals: 100_000,
        deadline: Some(Instant::now() + Duration::from_millis(40)),
    };
    let out = minimize(&mut obj, &[-1.0, 0.0], &o).unwrap();
    assert!(out.deadline_hit && !out.converged);
    assert!(out.evals >= 1 && out.evals < 100_000);
    assert!(out.f <= 104.0);
}

#[test]
fn unevaluable_start_is_an_error() {
    let mut obj = counted(|_: &[f64], _: &mut [f64]| Err(GpError::NonFinite("start")));
    assert!(minimize(&mut obj, &[0.0], &opts(10)).is_err());
    let mut obj = counted(|_: &[f64], g: &mut [f64]| {
        g[0] = 1.0;
        Ok(f64::NAN)
    });
    assert!(minimize(&mut obj, &[0.0], &opts(10)).is_err());
    let mut obj = counted(|_: &[f64], g: &mut [f64]| {
        g[0] = f64::INFINITY;
        Ok(1.0)
    });
    assert!(minimize(&mut obj, &[0.0], &opts(10)).is_err());
}

#[test]
fn zero_gradient_converges_at_once() {
    let mut obj = counted(|_: &[f64], g: &mut [f64]| {
        g.fill(0.0);
        Ok(3.0)
    });
    let out = minimize(&mut obj, &[1.0, 2.0], &opts(50)).unwrap();
    assert!(out.converged);
    assert_eq!(out.evals, 1);
    assert_eq!(out.x, vec![1.0, 2.0]);
}

#[test]
fn two_failed_line_searches_stop_and_keep_start() {
    // The gradient has the wrong sign: every "descent" step goes uphill, so line searches fail.
    let mut obj = counted(|x: &[f64], g: &mut [f64]| {
        g[0] = -2.0 * x[0];
        Ok(x[0] * x[0])
    });
    let out = minimize(&mut obj, &[1.0], &opts(500)).unwrap();
    assert!(out.converged && !out.deadline_hit);
    assert_eq!(out.line_searches, 2);
    assert!(out.evals < 500);
    assert_eq!(out.x, vec![1.0]);
    assert_eq!(out.f, 1.0);
}

#[test]
fn backs_off_from_failure_during_interpolation() {
    // 1-D pseudo-Huber bowl around 1 that fails on (1.2, 1.5): extrapolation from -20 overshoots
    // to x > 1.5 (slope positive, a bracket), and the first interpolated point lands in the hole.
    let mut xs = Vec::new();
    let mut first_failure = None;
    let mut obj = counted(|x: &[f64], g: &mut [f64]| {
        xs.push(x[0]);
        if x[0] > 1.2 && x[0] < 1.5 {
            first_failure.get_or_insert(xs.len() - 1);
            return Err(GpError::NonFinite("test hole"));
        }
        let e = x[0] - 1.0;
        let r = (1.0 + e * e).sqrt();
        g[0] = e / r;
        Ok(r - 1.0)
    });
    let out = minimize(&mut obj, &[-20.0], &opts(200)).unwrap();
    drop(obj);
    let k = first_failure.expect("the hole was never hit");
    assert!(
        xs[..k].iter().any(|&x| x > 1.5),
        "no bracket before the failure"
    );
    assert!(out.f < 1e-12 && (out.x[0] - 1.0).abs() < 1e-5, "{out:?}");
}

/// With evaluations of a constant cost, the rule the optimiser starts each evaluation by never
/// starts one that would end after the deadline, and stops less than one evaluation before it
/// (simulated time: no clock, no sleep).
#[test]
fn the_last_evaluation_ends_before_the_deadline() {
    use sqdm_gp::minimize::ends_in_time;
    let t0 = Instant::now();
    for (cost_ms, budget_ms) in [(20u64, 1000u64), (7, 100), (30, 59), (50, 50)] {
        let cost = Duration::from_millis(cost_ms);
        let deadline = t0 + Duration::from_millis(budget_ms);
        let (mut now, mut evals) = (t0 + cost, 1usize);
        while ends_in_time(now, t0, evals, deadline) {
            now += cost;
            evals += 1;
        }
        assert!(
            now <= deadline,
            "{cost_ms} ms in {budget_ms} ms: ended late"
        );
        assert!(
            now + cost >= deadline,
            "{cost_ms} ms in {budget_ms} ms: stopped {:?} early",
            deadline - now
        );
    }
}
