//! The deadline policy of fits, in plain code with an injectable [`Clock`], so it is tested
//! with a fake one.
//!
//! A line's deadline is its arrival plus its `budget_seconds`: the refined prediction must be
//! on the wire before it. After the optimiser's last evaluation the fit still conditions on the
//! fitted hyperparameters, the session predicts the next line and the transport sends it; the
//! policy reserves measured time for each ([`Costs`], per session, so for the session's size)
//! plus the session's transport margin, and gives the optimiser the rest ([`plan`]). The
//! optimiser itself starts an evaluation only if it expects it to end in time
//! ([`crate::gp::minimize::ends_in_time`]). A fit that cannot buy one evaluation is skipped;
//! under load a fit gets a fair share of its window ([`plan`]'s `behind`); a result ready after
//! the deadline is withheld ([`on_time`]).

use std::time::{Duration, Instant};

/// Where the policy reads the time.
pub trait Clock: Send + Sync + std::fmt::Debug {
    /// Now.
    fn now(&self) -> Instant;
}

/// The real monotonic clock.
#[derive(Debug, Clone, Copy, Default)]
pub struct SystemClock;

impl Clock for SystemClock {
    fn now(&self) -> Instant {
        Instant::now()
    }
}

/// A running estimate of a cost: the smoothed mean and mean deviation of RFC 6298 (TCP's
/// retransmission timer), so the bound follows a noisy machine without trusting one sample.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CostEstimate {
    mean: Option<f64>,
    dev: f64,
}

impl CostEstimate {
    /// Takes one measured cost in.
    pub fn observe(&mut self, d: Duration) {
        let x = d.as_secs_f64();
        match self.mean {
            None => {
                self.mean = Some(x);
                self.dev = x / 2.0;
            }
            Some(m) => {
                self.dev += ((x - m).abs() - self.dev) / 4.0;
                self.mean = Some(m + (x - m) / 8.0);
            }
        }
    }

    /// The mean plus the deviation; `None` before the first sample. (Twice the deviation left
    /// 50-100 ms unused of a 1 s budget at R2 on a loaded machine, with the least slack 16 ms.)
    pub fn bound(&self) -> Option<Duration> {
        self.mean
            .map(|m| Duration::from_secs_f64((m + self.dev).max(0.0)))
    }
}

/// One session's measured costs (they scale with its size, so they are kept per session).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Costs {
    /// Conditioning on new hyperparameters (the fit's tail; fresh provisional conditionings
    /// count too, so the first fit has an estimate).
    pub conditioning: CostEstimate,
    /// Applying a fit: predicting the next line and building the prediction.
    pub predict: CostEstimate,
    /// One NLML + gradient evaluation.
    pub evaluation: CostEstimate,
}

impl Costs {
    /// What to reserve after the optimiser's last evaluation, transport margin excluded.
    pub fn tail(&self) -> Duration {
        self.conditioning.bound().unwrap_or_default() + self.predict.bound().unwrap_or_default()
    }

    /// One evaluation: measured, or before any fit twice a conditioning (an NLML and its
    /// gradient cost a few factorisations), or nothing known.
    pub fn evaluation(&self) -> Duration {
        self.evaluation
            .bound()
            .or_else(|| self.conditioning.bound().map(|c| 2 * c))
            .unwrap_or_default()
    }
}

/// What a fit taken from the queue does.
#[derive(Debug, Clone, PartialEq)]
pub enum Plan {
    /// Run the optimiser until `stop_at` (its evaluations end by then).
    Run {
        /// The optimiser's deadline.
        stop_at: Instant,
        /// `Some(why)`: the fit got only a share of its window because other fits wait.
        shared: Option<String>,
    },
    /// No evaluation fits before the deadline: the provisional prediction stands. Why.
    Skip(String),
}

fn ms(d: Duration) -> String {
    format!("{:.1} ms", d.as_secs_f64() * 1e3)
}

/// Plans a fit taken from the queue at `now` for a line due at `deadline`. `behind`: fits
/// still queued after this one; `threads`: fit workers. Under load each fit gets the share of
/// its window that processor sharing would give it (`threads / (threads + behind)`), at least
/// one evaluation, so sessions degrade to fewer evaluations together instead of the earliest
/// ones taking everything and the rest being skipped.
pub fn plan(
    now: Instant,
    deadline: Instant,
    costs: &Costs,
    margin: Duration,
    behind: usize,
    threads: usize,
) -> Plan {
    let reserve = costs.tail() + margin;
    let eval = costs.evaluation();
    let Some(stop_at) = deadline.checked_sub(reserve).filter(|&s| s > now) else {
        return Plan::Skip(format!(
            "no time before the deadline: {} left, {} reserved for conditioning, prediction \
             and the transport margin",
            ms(deadline.saturating_duration_since(now)),
            ms(reserve)
        ));
    };
    let window = stop_at - now;
    if window <= eval {
        return Plan::Skip(format!(
            "{} before the deadline buys no evaluation (one costs ~{}; {} reserved for \
             conditioning, prediction and the transport margin)",
            ms(deadline - now),
            ms(eval),
            ms(reserve)
        ));
    }
    let threads = threads.max(1);
    if behind == 0 {
        return Plan::Run {
            stop_at,
            shared: None,
        };
    }
    let share = window.mul_f64(threads as f64 / (threads + behind) as f64);
    // At least one evaluation (plus a little, so the optimiser's own rule lets it start).
    let share = share.max(eval.mul_f64(1.5)).min(window);
    if share >= window {
        return Plan::Run {
            stop_at,
            shared: None,
        };
    }
    Plan::Run {
        stop_at: now + share,
        shared: Some(format!(
            "shared the fit pool with {behind} queued fits: {} of a {} window",
            ms(share),
            ms(window)
        )),
    }
}

/// Whether a refined prediction sent at `now` is in time for `deadline`; a late one is withheld
/// (the provisional prediction stands).
pub fn on_time(now: Instant, deadline: Instant) -> bool {
    now <= deadline
}

#[cfg(test)]
pub(crate) mod fake {
    use std::collections::VecDeque;
    use std::sync::Mutex;
    use std::time::{Duration, Instant};

    /// A clock that reads the instants it was given, in order, and then stays at the last one.
    #[derive(Debug)]
    pub struct ScriptedClock(Mutex<VecDeque<Instant>>);

    impl ScriptedClock {
        pub fn new(times: impl IntoIterator<Item = Instant>) -> Self {
            Self(Mutex::new(times.into_iter().collect()))
        }

        /// A clock stuck at `t`.
        pub fn at(t: Instant) -> Self {
            Self::new([t])
        }

        /// Moves the clock on by `d`.
        pub fn advance(&self, d: Duration) {
            let mut q = self.0.lock().unwrap();
            let t = *q.back().unwrap() + d;
            q.clear();
            q.push_back(t);
        }
    }

    impl super::Clock for ScriptedClock {
        fn now(&self) -> Instant {
            let mut q = self.0.lock().unwrap();
            if q.len() > 1 {
                q.pop_front().unwrap()
            } else {
                *q.front().unwrap()
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::fake::ScriptedClock;
    use super::*;
    use crate::gp::minimize::ends_in_time;

    fn costs(cond_ms: u64, predict_ms: u64, eval_ms: u64) -> Costs {
        let mut c = Costs::default();
        c.conditioning.observe(Duration::from_millis(cond_ms));
        c.predict.observe(Duration::from_millis(predict_ms));
        c.evaluation.observe(Duration::from_millis(eval_ms));
        c
    }

    /// Runs a fit under the fake clock: evaluations of `eval` each, started by the optimiser's
    /// rule until the plan's stop, then the tail; returns the send time.
    fn simulate(
        clock: &ScriptedClock,
        stop_at: Instant,
        eval: Duration,
        tail: Duration,
    ) -> Instant {
        let started = clock.now();
        clock.advance(eval);
        let mut evals = 1;
        while ends_in_time(clock.now(), started, evals, stop_at) {
            clock.advance(eval);
            evals += 1;
        }
        clock.advance(tail);
        clock.now()
    }

    #[test]
    fn a_fit_ends_before_its_deadline_within_one_evaluation() {
        let t0 = Instant::now();
        let clock = ScriptedClock::at(t0);
        let c = costs(10, 1, 20);
        let margin = Duration::from_millis(5);
        let deadline = t0 + Duration::from_secs(1);
        let Plan::Run { stop_at, shared } = plan(clock.now(), deadline, &c, margin, 0, 1) else {
            panic!("a 1 s budget buys evaluations");
        };
        assert!(shared.is_none());
        // Reserved: the bounds of the conditioning (10 + 5 ms) and prediction (1 + 0.5 ms), and
        // the margin.
        assert_eq!(
            deadline - stop_at,
            Duration::from_micros(15_000 + 1_500 + 5_000)
        );
        // The fit's real costs are the estimates' means: it sends before the deadline, less
        // than one evaluation plus the reserve's slack before it.
        let sent = simulate(
            &clock,
            stop_at,
            Duration::from_millis(20),
            Duration::from_millis(11),
        );
        assert!(on_time(sent, deadline), "{:?} late", sent - deadline);
        let slack = deadline - sent;
        // Slack: the reserve (21.5 ms) plus under one evaluation, minus the real tail (11 ms).
        assert!(
            slack < Duration::from_micros(21_500 + 20_000 - 11_000),
            "{slack:?}"
        );
    }

    #[test]
    fn a_budget_that_cannot_buy_one_evaluation_is_skipped() {
        let t0 = Instant::now();
        let c = costs(10, 1, 20);
        let margin = Duration::from_millis(5);
        // 40 ms: the reserve (21.5 ms) leaves 18.5 ms, less than an evaluation (20 + 10 ms).
        let why = match plan(t0, t0 + Duration::from_millis(40), &c, margin, 0, 1) {
            Plan::Skip(why) => why,
            other => panic!("{other:?}"),
        };
        assert!(why.contains("buys no evaluation"), "{why}");
        // A deadline already past (the fit waited in the queue too long).
        let why = match plan(
            t0 + Duration::from_secs(2),
            t0 + Duration::from_secs(1),
            &c,
            margin,
            0,
            1,
        ) {
            Plan::Skip(why) => why,
            other => panic!("{other:?}"),
        };
        assert!(why.starts_with("no time before the deadline"), "{why}");
        // With no measurement yet a fit runs.
        assert!(matches!(
            plan(
                t0,
                t0 + Duration::from_millis(40),
                &Costs::default(),
                margin,
                0,
                1
            ),
            Plan::Run { shared: None, .. }
        ));
    }

    #[test]
    fn queued_fits_share_the_window_fairly() {
        let t0 = Instant::now();
        let c = costs(10, 1, 20);
        let margin = Duration::from_millis(5);
        let deadline = t0 + Duration::from_secs(2);
        let full = match plan(t0, deadline, &c, margin, 0, 1) {
            Plan::Run { stop_at, .. } => stop_at - t0,
            other => panic!("{other:?}"),
        };
        // Four fits due together on one worker: each, taken in turn, gets a quarter of the
        // first window, so all four run, none is skipped.
        let mut now = t0;
        for behind in (0..4).rev() {
            match plan(now, deadline, &c, margin, behind, 1) {
                Plan::Run { stop_at, shared } => {
                    let got = stop_at - now;
                    let quarter = full / 4;
                    assert!(got.abs_diff(quarter) < Duration::from_millis(1), "{got:?}");
                    assert_eq!(shared.is_some(), behind > 0);
                    now = stop_at;
                }
                other => panic!("{behind} behind: {other:?}"),
            }
        }
        // Two workers: a fit with two behind gets half.
        match plan(t0, deadline, &c, margin, 2, 2) {
            Plan::Run { stop_at, .. } => {
                assert!((stop_at - t0).abs_diff(full / 2) < Duration::from_millis(1));
            }
            other => panic!("{other:?}"),
        }
        // A share is never below one evaluation (x 1.5).
        match plan(t0, deadline, &c, margin, 1000, 1) {
            Plan::Run { stop_at, .. } => {
                assert_eq!(stop_at - t0, c.evaluation().mul_f64(1.5));
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn the_estimate_follows_the_costs() {
        let mut e = CostEstimate::default();
        assert_eq!(e.bound(), None);
        e.observe(Duration::from_millis(10));
        assert_eq!(e.bound(), Some(Duration::from_millis(15)));
        for _ in 0..100 {
            e.observe(Duration::from_millis(4));
        }
        let b = e.bound().unwrap();
        assert!(
            b >= Duration::from_millis(4) && b < Duration::from_micros(4100),
            "{b:?}"
        );
    }
}
