//! The ESC's lag in the GP's likelihood (`esc_likelihood`): the config's rules, the lag the
//! session undoes and the one the GP conditions through being one model, and the time constant
//! learned over a scan whose ESC is faster or slower than stated.

use super::*;
use crate::gp::lag::{LagLine, LagOperator};
use crate::session::forecast::EscLag;

const DWELL: f64 = 0.004;
const TAU: f64 = 0.04;

/// A surface with a feature a few pixels wide (a molecule as the lag sees it at short dwell).
fn truth(k: u32, ppl: u32) -> Vec<f64> {
    (0..ppl)
        .map(|i| {
            let (x, y) = (f64::from(i), f64::from(k));
            0.3 * (0.25 * x + 0.2 * y).sin()
                + 0.15
                    * (-((x - 0.6 * f64::from(ppl)).powi(2) + (2.0 * y - 12.0).powi(2)) / 18.0)
                        .exp()
        })
        .collect()
}

/// What the instrument measures of line `k` fed forward with `ff`: `ff + L (truth - ff)`
/// through the true lag, plus a deterministic wiggle of +-0.5 mV standing in for noise.
fn measure(k: u32, ppl: u32, ff: &[f64]) -> Vec<f64> {
    let t = truth(k, ppl);
    let e: Vec<f64> = t.iter().zip(ff).map(|(a, b)| a - b).collect();
    let lag = EscLag {
        pixel_dwell_s: DWELL,
        tau_s: TAU,
    };
    lag.apply(&e)
        .iter()
        .zip(ff)
        .enumerate()
        .map(|(i, (l, f))| f + l + 5e-4 * (1.7 * i as f64 + 0.3 * f64::from(k)).sin())
        .collect()
}

fn lagged_config(ppl: u32, stated: f64, policy: FeedforwardPolicy) -> SessionConfig {
    let mut c = config(ppl, 16);
    if let Some(g) = &mut c.grid {
        g.pitch_y = 1.0;
    }
    c.pixel_dwell_s = DWELL;
    c.esc_tau_s = stated;
    c.esc_likelihood = true;
    c.max_evaluations = 30;
    c.feedforward = Some(policy);
    c
}

/// Scans `lines` lines, each fed forward with what the session served for it (refined when
/// the fit gave one), and fits after every line. The learned time constants after each line.
fn scan(s: &mut Session, ppl: u32, lines: u32) -> Vec<f64> {
    let mut served = vec![truth(0, ppl)[0]; ppl as usize];
    let mut learned = Vec::new();
    for k in 0..lines {
        let mut l = line(k, measure(k, ppl, &served));
        if k > 0 {
            l.feedforward = served.clone();
        }
        let l = s.validate_line(l, &SessionDefaults::default()).unwrap();
        let p = predicted(s.accept_line(l, Instant::now()));
        served = p.mean;
        if let Some(job) = s.fit_job() {
            let r = job.run();
            if let FitOutcome::Fitted(Some(p)) = s.apply_fit(&job, r) {
                served = p.mean;
            }
        }
        learned.push(s.info("x", false).esc_tau_learned_s.unwrap());
    }
    learned
}

/// Ten lines of 40 pixels through a 40 ms lag at 4 ms per pixel, each fed forward with what the
/// session served: from 10 ms or 160 ms stated, under both policies, the learned time constant
/// is within 20 % of the true one after 10 lines (measured: 40.4-44.1 ms).
#[test]
fn the_session_learns_the_time_constant_from_a_quarter_to_four_times_the_stated_one() {
    let ppl = 40;
    for policy in [FeedforwardPolicy::Select, FeedforwardPolicy::Gp] {
        for factor in [0.25, 4.0] {
            let c = lagged_config(ppl, factor * TAU, policy);
            let mut s = Session::new(spec(&c).unwrap()).unwrap();
            let learned = scan(&mut s, ppl, 10);
            let last = *learned.last().unwrap();
            assert!(
                (last / TAU - 1.0).abs() < 0.2,
                "{policy:?}, stated {factor}x: learned {learned:?} s against {TAU} s"
            );
            assert_eq!(s.last_fit().esc_tau_s, Some(last));
        }
    }
}

/// The lag the selector undoes and scores with and the one the GP conditions through are the
/// same first-order model (the same coefficients, the same recursion up to rounding).
#[test]
fn the_session_lag_and_the_gp_operator_are_one_model() {
    let e: Vec<f64> = (0..37).map(|i| (0.37 * f64::from(i)).sin()).collect();
    for (dwell, tau) in [(0.004, 0.04), (0.02, 0.04), (1e-7, 0.04), (0.1, 0.01)] {
        let lag = EscLag {
            pixel_dwell_s: dwell,
            tau_s: tau,
        };
        let op = LagOperator::new(
            &[LagLine {
                len: e.len(),
                pixel_dwell_s: dwell,
            }],
            tau.ln(),
        )
        .unwrap();
        let mut le = e.clone();
        op.apply(&mut le);
        for (a, b) in lag.apply(&e).iter().zip(&le) {
            assert!((a - b).abs() < 1e-14, "{dwell}/{tau}: {a} vs {b}");
        }
    }
}

#[test]
fn esc_likelihood_needs_the_lag_and_a_method_that_conditions_through_it() {
    let mut c = config(8, 4);
    c.esc_likelihood = true;
    assert!(
        err_msg(spec(&c)).starts_with("config.esc_likelihood needs config.pixel_dwell_s"),
        "{}",
        err_msg(spec(&c))
    );
    c.pixel_dwell_s = DWELL;
    c.esc_tau_s = TAU;
    c.method = Some(Method::Ssgpr);
    assert!(err_msg(spec(&c)).starts_with("config.esc_likelihood needs method FITC or EXACT"));
    c.method = Some(Method::Exact);
    let s = spec(&c).unwrap();
    assert!(s.esc_likelihood);
    assert!(s.to_config().esc_likelihood);
    let s = Session::new(s).unwrap();
    let start = s.info("x", false).esc_tau_learned_s.unwrap();
    assert!((start / TAU - 1.0).abs() < 1e-12, "{start}");
    // Without it nothing is learned and nothing reported.
    c.esc_likelihood = false;
    let s = Session::new(spec(&c).unwrap()).unwrap();
    assert_eq!(s.info("x", false).esc_tau_learned_s, None);
}
