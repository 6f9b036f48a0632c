//! Nonlinear conjugate gradients with Polak-Ribiere directions and the line search of Carl
//! Rasmussen's `minimize.m` (GPML), with a function-evaluation budget and a wall-clock deadline.
//!
//! A faithful port of minimize.m (2006-09-08 version) run with a negative `length` (a budget in
//! function evaluations) and `red = 1`. Differences, all additive:
//! - an evaluation that fails (`Err`, NaN or infinite value or gradient) during *interpolation*
//!   (minimize.m only guards extrapolation) becomes the upper end of the bracket, and the next
//!   trial point bisects the bracket;
//! - a gradient that is exactly zero stops the run (minimize.m would spend its budget on it);
//! - a wall-clock deadline, checked before every evaluation after the first: an evaluation starts
//!   only if it is expected to end by the deadline (the mean cost of this run's evaluations so
//!   far), so a caller that reserves time after the deadline (conditioning, prediction, sending)
//!   gets it;
//! - the returned point is the best one seen, which is minimize.m's `X` except when a line search
//!   accepted a point after having seen a lower value.
//!
//! [`minimize_hyperparameters`] is the driver the methods share: a [`Hyperparameters`] start,
//! clamped priors and a [`FitBudget`] in, the optimised hyperparameters out.

use std::time::Instant;

use super::error::{GpError, Result};
use super::prior::Priors;
use super::types::{FitBudget, FitReport, Hyperparameters, ParamLayout};

/// A differentiable objective: the NLML of a model as a function of its flat parameter vector.
pub trait Objective {
    /// Returns f(x) and writes df/dx into `grad` (same length as `x`). An `Err` means the
    /// objective cannot be evaluated at `x` (e.g. a Cholesky failed): the optimiser backs off.
    fn eval(&mut self, x: &[f64], grad: &mut [f64]) -> Result<f64>;
}

/// Stopping rules of [`minimize`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MinimizeOptions {
    /// Budget in function evaluations (minimize.m's negative `length`), >= 1. The evaluation at
    /// `x0` counts.
    pub max_evals: usize,
    /// Wall-clock deadline by which the last evaluation must end: an evaluation expected (at
    /// this run's mean cost so far) to end after it is not started, and the best point seen so
    /// far is returned.
    pub deadline: Option<Instant>,
}

/// What [`minimize`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct MinimizeOutcome {
    /// The best point seen.
    pub x: Vec<f64>,
    /// f at `x`.
    pub f: f64,
    /// Function evaluations used (failed ones included), never more than `max_evals`.
    pub evals: usize,
    /// Line searches performed (started).
    pub line_searches: usize,
    /// Stopped by its own test (two failed line searches in a row, or a vanishing gradient)
    /// rather than by the evaluation budget or the deadline.
    pub converged: bool,
    /// The deadline stopped it.
    pub deadline_hit: bool,
    /// The best f after each evaluation (the first is f at `x0`): what each evaluation gained.
    pub trace: Vec<f64>,
}

/// Don't re-evaluate within 0.1 of the limit of the current bracket.
const INT: f64 = 0.1;
/// Extrapolate at most 3 times the current step.
const EXT: f64 = 3.0;
/// At most 20 evaluations per line search.
const MAX: usize = 20;
/// Largest allowed ratio of successive initial steps.
const RATIO: f64 = 10.0;
/// Strong Wolfe curvature constant: |slope| must drop below SIG times the initial slope.
const SIG: f64 = 0.1;
/// Sufficient-decrease (Armijo) constant; 0 < RHO < SIG < 1.
const RHO: f64 = SIG / 2.0;

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// One trial evaluation along the search direction.
enum Trial {
    /// Finite value and gradient (the gradient is in the evaluator's buffer).
    Ok(f64),
    /// `Err`, or a non-finite value or gradient.
    Failed,
    /// The deadline passed before the evaluation; nothing was evaluated.
    Deadline,
    /// The budget is spent; nothing was evaluated.
    Budget,
}

/// The objective with its evaluation counter, the deadline and the best point seen.
struct Evaluator<'a, O: Objective + ?Sized> {
    obj: &'a mut O,
    max_evals: usize,
    deadline: Option<Instant>,
    evals: usize,
    /// When the run began: `started.elapsed() / evals` is the mean cost of an evaluation.
    started: Instant,
    /// Scratch: the trial point and its gradient.
    xt: Vec<f64>,
    gt: Vec<f64>,
    best_x: Vec<f64>,
    best_f: f64,
    /// The best f after each evaluation.
    trace: Vec<f64>,
}

impl<O: Objective + ?Sized> Evaluator<'_, O> {
    /// Evaluates at `x + t s`, counting the evaluation and keeping the best point.
    fn at(&mut self, x: &[f64], t: f64, s: &[f64]) -> Trial {
        if self.evals >= self.max_evals {
            return Trial::Budget;
        }
        if let Some(d) = self.deadline
            && !ends_in_time(Instant::now(), self.started, self.evals, d)
        {
            return Trial::Deadline;
        }
        for ((xt, xi), si) in self.xt.iter_mut().zip(x).zip(s) {
            *xt = xi + t * si;
        }
        self.evals += 1;
        match self.obj.eval(&self.xt, &mut self.gt) {
            Ok(f) if f.is_finite() && self.gt.iter().all(|g| g.is_finite()) => {
                if f < self.best_f {
                    self.best_f = f;
                    self.best_x.copy_from_slice(&self.xt);
                }
                self.trace.push(self.best_f);
                Trial::Ok(f)
            }
            _ => {
                self.trace.push(self.best_f);
                Trial::Failed
            }
        }
    }
}

/// Whether one more evaluation, at the mean cost of the `evals` done since `started`, is
/// expected to end by `deadline`: the rule [`minimize`] starts each evaluation after the first by.
/// Takes the time as an argument so the rule can be checked without a clock.
pub fn ends_in_time(now: Instant, started: Instant, evals: usize, deadline: Instant) -> bool {
    let spent = now.saturating_duration_since(started);
    let mean = spent / u32::try_from(evals.max(1)).unwrap_or(u32::MAX);
    now + mean < deadline
}

/// Minimises `obj` from `x0`: Polak-Ribiere CG with minimize.m's line search. `Err` only if `obj`
/// cannot be evaluated at `x0` at all (or `max_evals` is 0).
///
/// `x0` is always evaluated (the outcome needs its value), even if the deadline has passed; the
/// deadline is checked before every later evaluation.
pub fn minimize<O: Objective + ?Sized>(
    obj: &mut O,
    x0: &[f64],
    opts: &MinimizeOptions,
) -> Result<MinimizeOutcome> {
    if opts.max_evals == 0 {
        return Err(GpError::InvalidInput(
            "minimize needs a budget of at least one evaluation".into(),
        ));
    }
    let n = x0.len();
    let started = Instant::now();
    let mut df0 = vec![0.0; n];
    let f0 = obj.eval(x0, &mut df0)?;
    if !f0.is_finite() || df0.iter().any(|g| !g.is_finite()) {
        return Err(GpError::FitFailed(format!(
            "objective is not finite at the initial point (f = {f0})"
        )));
    }
    let mut ev = Evaluator {
        obj,
        max_evals: opts.max_evals,
        deadline: opts.deadline,
        evals: 1,
        started,
        xt: vec![0.0; n],
        gt: vec![0.0; n],
        best_x: x0.to_vec(),
        best_f: f0,
        trace: vec![f0],
    };
    let mut out = MinimizeOutcome {
        x: Vec::new(),
        f: f0,
        evals: 0,
        line_searches: 0,
        converged: false,
        deadline_hit: false,
        trace: Vec::new(),
    };
    let finish = |ev: Evaluator<'_, O>, mut out: MinimizeOutcome| {
        out.evals = ev.evals;
        out.trace = ev.trace;
        out.x = ev.best_x;
        out.f = ev.best_f;
        Ok(out)
    };

    let mut x = x0.to_vec();
    let mut f0 = f0;
    let mut ls_failed = false;
    // Initial search direction (steepest) and slope; initial step red/(|s|^2 + 1) with red = 1.
    let mut s: Vec<f64> = df0.iter().map(|g| -g).collect();
    let mut d0 = -dot(&s, &s);
    let mut x3 = 1.0 / (1.0 - d0);
    // Best point of the current line search (minimize.m's X0, F0, dF0).
    let mut bx = x.clone();
    let mut bdf = df0.clone();
    let mut df3 = vec![0.0; n];

    while ev.evals < ev.max_evals {
        if d0 == 0.0 {
            // Zero gradient: a stationary point (or every parameter clamped).
            out.converged = true;
            return finish(ev, out);
        }
        out.line_searches += 1;
        bx.copy_from_slice(&x);
        let mut bf = f0;
        bdf.copy_from_slice(&df0);
        let mut m = MAX.min(ev.max_evals - ev.evals);

        let (mut x2, mut f2, mut d2);
        let (mut f3, mut d3);
        let (mut x4, mut f4, mut d4) = (0.0, 0.0, 0.0);
        // Extrapolation: from 0 and x3, until the slope at x3 is no longer steeply negative or
        // the value has risen above the Armijo line.
        loop {
            x2 = 0.0;
            f2 = f0;
            d2 = d0;
            f3 = f0;
            df3.copy_from_slice(&df0);
            let mut success = false;
            while !success && m > 0 {
                m -= 1;
                match ev.at(&x, x3, &s) {
                    Trial::Ok(f) => {
                        f3 = f;
                        df3.copy_from_slice(&ev.gt);
                        success = true;
                    }
                    Trial::Failed => x3 = (x2 + x3) / 2.0,
                    Trial::Deadline => {
                        out.deadline_hit = true;
                        return finish(ev, out);
                    }
                    Trial::Budget => return finish(ev, out),
                }
            }
            if f3 < bf {
                for ((b, xi), si) in bx.iter_mut().zip(&x).zip(&s) {
                    *b = xi + x3 * si;
                }
                bf = f3;
                bdf.copy_from_slice(&df3);
            }
            d3 = dot(&df3, &s);
            if d3 > SIG * d0 || f3 > f0 + x3 * RHO * d0 || m == 0 {
                break;
            }
            // Move point 2 to 1 and 3 to 2; cubic extrapolation.
            let (x1, f1, d1) = (x2, f2, d2);
            x2 = x3;
            f2 = f3;
            d2 = d3;
            let a = 6.0 * (f1 - f2) + 3.0 * (d2 + d1) * (x2 - x1);
            let b = 3.0 * (f2 - f1) - (2.0 * d1 + d2) * (x2 - x1);
            // A negative discriminant gives NaN here (minimize.m: a complex x3), caught below.
            x3 = x1 - d1 * (x2 - x1).powi(2) / (b + (b * b - a * d1 * (x2 - x1)).sqrt());
            if !x3.is_finite() || x3 < 0.0 || x3 > x2 * EXT {
                x3 = x2 * EXT;
            } else if x3 < x2 + INT * (x2 - x1) {
                x3 = x2 + INT * (x2 - x1);
            }
        }

        // Interpolation: shrink the bracket [x2, x4] until the strong Wolfe conditions hold.
        while (d3.abs() > -SIG * d0 || f3 > f0 + x3 * RHO * d0) && m > 0 {
            if d3 > 0.0 || f3 > f0 + x3 * RHO * d0 {
                x4 = x3;
                f4 = f3;
                d4 = d3;
            } else {
                x2 = x3;
                f2 = f3;
                d2 = d3;
            }
            if !f4.is_finite() {
                // The upper end failed to evaluate: bisect.
                x3 = (x2 + x4) / 2.0;
            } else if f4 > f0 {
                x3 = x2 - (0.5 * d2 * (x4 - x2).powi(2)) / (f4 - f2 - d2 * (x4 - x2));
            } else {
                let a = 6.0 * (f2 - f4) / (x4 - x2) + 3.0 * (d4 + d2);
                let b = 3.0 * (f4 - f2) - (2.0 * d2 + d4) * (x4 - x2);
                x3 = x2 + ((b * b - a * d2 * (x4 - x2).powi(2)).sqrt() - b) / a;
            }
            if !x3.is_finite() {
                x3 = (x2 + x4) / 2.0;
            }
            x3 = x3.min(x4 - INT * (x4 - x2)).max(x2 + INT * (x4 - x2));
            m -= 1;
            match ev.at(&x, x3, &s) {
                Trial::Ok(f) => {
                    f3 = f;
                    df3.copy_from_slice(&ev.gt);
                    if f3 < bf {
                        for ((b, xi), si) in bx.iter_mut().zip(&x).zip(&s) {
                            *b = xi + x3 * si;
                        }
                        bf = f3;
                        bdf.copy_from_slice(&df3);
                    }
                    d3 = dot(&df3, &s);
                }
                Trial::Failed => {
                    // Treated as an infinitely high value: it becomes the bracket's upper end.
                    f3 = f64::INFINITY;
                    d3 = f64::INFINITY;
                }
                Trial::Deadline => {
                    out.deadline_hit = true;
                    return finish(ev, out);
                }
                Trial::Budget => return finish(ev, out),
            }
        }

        if d3.abs() < -SIG * d0 && f3 < f0 + x3 * RHO * d0 {
            // Line search succeeded: move, then the Polak-Ribiere direction.
            for (xi, si) in x.iter_mut().zip(&s) {
                *xi += x3 * si;
            }
            f0 = f3;
            let beta = (dot(&df3, &df3) - dot(&df0, &df3)) / dot(&df0, &df0);
            for (si, g) in s.iter_mut().zip(&df3) {
                *si = beta * *si - g;
            }
            std::mem::swap(&mut df0, &mut df3);
            let d_old = d0;
            d0 = dot(&df0, &s);
            if d0 > 0.0 || !d0.is_finite() {
                // Not a descent direction: steepest descent.
                for (si, g) in s.iter_mut().zip(&df0) {
                    *si = -g;
                }
                d0 = -dot(&s, &s);
            }
            // Initial step of the next search from the ratio of slopes, at most RATIO times this one.
            x3 *= RATIO.min(d_old / (d0 - f64::MIN_POSITIVE));
            ls_failed = false;
        } else {
            // Line search failed: restore the best point of this search.
            x.copy_from_slice(&bx);
            f0 = bf;
            df0.copy_from_slice(&bdf);
            if ls_failed {
                out.converged = true;
                return finish(ev, out);
            }
            for (si, g) in s.iter_mut().zip(&df0) {
                *si = -g;
            }
            d0 = -dot(&s, &s);
            x3 = 1.0 / (1.0 - d0);
            ls_failed = true;
        }
    }
    finish(ev, out)
}

/// What [`minimize_hyperparameters`] found.
pub(crate) struct Optimised {
    pub hyp: Hyperparameters,
    pub evals: usize,
    pub converged: bool,
    pub deadline_hit: bool,
    /// The best NLML after each evaluation.
    pub trace: Vec<f64>,
    /// When the optimiser returned: what follows until the report is the final conditioning.
    pub finished: Instant,
}

impl Optimised {
    /// The fit's report, with the NLML of the posterior built at `self.hyp` and the time since
    /// the fit began.
    pub(crate) fn report(self, nlml: f64, start: Instant) -> FitReport {
        FitReport {
            hyperparameters: self.hyp,
            nlml,
            evals: self.evals,
            elapsed: start.elapsed(),
            conditioning: self.finished.elapsed(),
            factors_reused: false,
            deadline_hit: self.deadline_hit,
            converged: self.converged,
            nlml_trace: self.trace,
        }
    }
}

/// Runs CG from `init` (clamped parameters set first) within `budget`. A deadline already past
/// returns `init` at once, with `deadline_hit`. `Err` only if the objective cannot be evaluated
/// at `init` at all.
pub(crate) fn minimize_hyperparameters<O: Objective>(
    obj: &mut O,
    layout: &ParamLayout,
    priors: &Priors,
    init: &Hyperparameters,
    budget: &FitBudget,
) -> Result<Optimised> {
    let mut x0 = init.to_vec();
    priors.clamp(layout, &mut x0);
    let expired = budget.deadline.is_some_and(|d| Instant::now() >= d);
    if expired || budget.max_evals == 0 {
        return Ok(Optimised {
            hyp: Hyperparameters::from_vec(layout, &x0)?,
            evals: 0,
            converged: false,
            deadline_hit: expired,
            trace: Vec::new(),
            finished: Instant::now(),
        });
    }
    let opts = MinimizeOptions {
        max_evals: budget.max_evals,
        deadline: budget.deadline,
    };
    let out = minimize(obj, &x0, &opts).map_err(|e| GpError::FitFailed(e.to_string()))?;
    if !out.f.is_finite() || out.x.iter().any(|v| !v.is_finite()) {
        return Err(GpError::FitFailed(
            "optimiser returned a non-finite point".into(),
        ));
    }
    Ok(Optimised {
        hyp: Hyperparameters::from_vec(layout, &out.x)?,
        evals: out.evals,
        converged: out.converged,
        deadline_hit: out.deadline_hit,
        trace: out.trace,
        finished: Instant::now(),
    })
}
