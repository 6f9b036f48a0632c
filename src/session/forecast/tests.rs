//! The selector and the ESC lag model, on synthetic lines.

use super::*;

fn line(v: f64, n: usize) -> Vec<f64> {
    vec![v; n]
}

#[test]
fn the_gp_policy_always_serves_the_gp() {
    let mut s = Selector::new(Policy::Gp, None);
    for k in 1..5u32 {
        let prev = line(k as f64, 3);
        let (m, p) = s.choose(k + 1, line(100.0, 3), Some(&prev), None);
        assert_eq!((m, p), (line(100.0, 3), Predictor::Gp));
        s.observe(k + 1, &line(k as f64 + 1.0, 3), &[], None);
    }
    // It still scores: the view shows how far the GP was off.
    assert!(s.recent_mse(Predictor::Gp).unwrap() > 1e3);
    assert_eq!(s.served()[&Predictor::Gp], 4);
}

#[test]
fn select_starts_with_the_previous_line_and_follows_the_best_recent_predictor() {
    let mut s = Selector::new(
        Policy::Select {
            lines: 2,
            margin: 1.0,
        },
        None,
    );
    // A surface rising by 1 a line; the GP predicts it exactly at first, then drifts away.
    let truth = |k: u32| line(k as f64, 4);
    let mut picks = Vec::new();
    for k in 0..10u32 {
        let target = k + 1;
        let gp_off = if k < 5 { 0.0 } else { 3.0 };
        let prev = truth(k);
        let before = k.checked_sub(1).map(truth);
        let gp: Vec<f64> = truth(target).iter().map(|v| v + gp_off).collect();
        let (m, p) = s.choose(target, gp, Some(&prev), before.as_deref());
        picks.push(p);
        // The chosen mean is the chosen predictor's line.
        match p {
            Predictor::PreviousLine => assert_eq!(m, prev),
            Predictor::Gp => assert_eq!(m[0], target as f64 + gp_off),
            Predictor::Linear => {}
            Predictor::MeasuredLine => panic!("a candidate only with the lag known"),
            Predictor::Prior => panic!("no prior offered"),
        }
        s.observe(target, &truth(target), &[], None);
    }
    assert_eq!(picks[0], Predictor::PreviousLine, "no score yet");
    // Line 1 scored: GP exact, previous off by 1 -> GP.
    assert_eq!(picks[1], Predictor::Gp);
    // Linear is exact on a ramp too; the GP wins ties.
    assert_eq!(&picks[1..6], &[Predictor::Gp; 5]);
    // The GP drifts at k = 5 (target 6, off by 3); scored at line 6, from k = 6 on linear
    // (exact) is chosen over the GP.
    assert_eq!(picks[6], Predictor::Linear);
    assert_eq!(picks[9], Predictor::Linear);
}

#[test]
fn invalid_pixels_do_not_count_and_stale_predictions_are_dropped() {
    let mut s = Selector::new(
        Policy::Select {
            lines: 3,
            margin: 1.0,
        },
        None,
    );
    let prev = vec![0.0, 0.0];
    s.choose(1, vec![0.0, 50.0], Some(&prev), None);
    s.choose(2, vec![9.0, 9.0], Some(&prev), None);
    // Pixel 1 invalid: the GP's 50 there is not held against it.
    s.observe(1, &[0.0, 1.0], &[true, false], None);
    assert_eq!(s.recent_mse(Predictor::Gp), Some(0.0));
    assert_eq!(s.recent_mse(Predictor::PreviousLine), Some(0.0));
    // Line 3 arrives before line 2 (a skipped line): line 2's predictions are gone.
    s.observe(3, &[0.0, 0.0], &[], None);
    s.observe(2, &[0.0, 0.0], &[], None);
    assert_eq!(s.recent_mse(Predictor::Gp), Some(0.0));
}

#[test]
fn the_window_forgets_old_lines() {
    let mut s = Selector::new(
        Policy::Select {
            lines: 1,
            margin: 1.0,
        },
        None,
    );
    let prev = vec![0.0];
    s.choose(1, vec![10.0], Some(&prev), None);
    s.observe(1, &[0.0], &[], None);
    s.choose(2, vec![0.0], Some(&prev), None);
    s.observe(2, &[0.0], &[], None);
    assert_eq!(s.recent_mse(Predictor::Gp), Some(0.0));
}

/// The first-order model integrated finely (Euler, 2000 steps a dwell): what an ESC with
/// time constant `tau` measures on `truth` fed forward with `ff`.
fn lagged(truth: &[f64], ff: &[f64], dwell: f64, tau: f64) -> Vec<f64> {
    let steps = 2000;
    let dt = dwell / steps as f64;
    let mut u = 0.0;
    truth
        .iter()
        .zip(ff)
        .map(|(t, f)| {
            let (mut sum, mut n) = (0.0, 0);
            for s in 0..steps {
                u += (t - f - u) * dt / tau;
                if s >= steps / 2 {
                    sum += u;
                    n += 1;
                }
            }
            f + sum / n as f64
        })
        .collect()
}

#[test]
fn undoing_the_lag_recovers_the_line_the_esc_tracked() {
    let truth: Vec<f64> = (0..48)
        .map(|i| 0.02 * (i as f64 / 5.0).sin() + 0.01 * (i as f64 / 11.0).cos())
        .collect();
    let ff = vec![0.015; 48];
    for (dwell, tau) in [(0.013, 0.04), (0.026, 0.04), (0.06, 0.04)] {
        let lag = EscLag {
            pixel_dwell_s: dwell,
            tau_s: tau,
        };
        let m = lagged(&truth, &ff, dwell, tau);
        let worst = |a: &[f64]| {
            a.iter()
                .zip(&truth)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max)
        };
        let before = worst(&m);
        let after = worst(&lag.undo(&m, &ff));
        assert!(before > 1e-3, "dwell {dwell}: the lag shows ({before})");
        assert!(after < 1e-4, "dwell {dwell}: undone to {after} V");
    }
}

#[test]
fn with_the_lag_known_a_predictor_of_the_lagged_line_no_longer_wins_the_score() {
    // Each line adds a ripple of period 6 pixels to the one before. The "GP" predicts
    // exactly the line the ESC will measure when the previous line is fed forward: against
    // the measured line it is perfect, against the truth it is off by the lag, 0.87 of the
    // previous line's error (a first-order lag at dwell = tau / 3), which is not half.
    let (dwell, tau) = (0.013, 0.04);
    let truth = |k: u32| -> Vec<f64> {
        (0..48)
            .map(|i| 0.004 * k as f64 * (std::f64::consts::TAU * i as f64 / 6.0).sin())
            .collect()
    };
    let run = |lag: Option<EscLag>| {
        let mut s = Selector::new(
            Policy::Select {
                lines: 2,
                margin: 0.5,
            },
            lag,
        );
        let mut picks = Vec::new();
        for k in 0..3u32 {
            let prev = truth(k);
            let gp = lagged(&truth(k + 1), &prev, dwell, tau);
            let (mean, p) = s.choose(k + 1, gp, Some(&prev), None);
            picks.push(p);
            s.observe(k + 1, &lagged(&truth(k + 1), &mean, dwell, tau), &[], None);
        }
        (picks, s)
    };
    let (blind, _) = run(None);
    assert_eq!(&blind[..2], &[Predictor::PreviousLine, Predictor::Gp]);
    let (honest, s) = run(Some(EscLag {
        pixel_dwell_s: dwell,
        tau_s: tau,
    }));
    assert!(!honest.contains(&Predictor::Gp), "{honest:?}");
    // Scored in measurement space the GP is not below half the baseline's error.
    let ratio = s.recent_mse(Predictor::Gp).unwrap() / s.baseline_mse().unwrap();
    assert!(ratio > 0.5, "{ratio}");
}

/// Linear extrapolation 0.64x the GP's recent MSE: chosen over the GP with the margin 1 (the
/// smaller error wins), not with a margin of 0.4; the previous line (far worse) loses to both.
#[test]
fn linear_extrapolation_replaces_the_gp_only_below_the_linear_margin() {
    let truth = |k: u32| vec![0.001 * f64::from(k * k); 4];
    let run = |linear_margin: f64| {
        let mut s = Selector::new(
            Policy::Select {
                lines: 2,
                margin: 0.5,
            },
            None,
        )
        .with_linear_margin(linear_margin);
        let mut picks = Vec::new();
        for k in 2..10 {
            let gp: Vec<f64> = truth(k).iter().map(|v| v + 0.0025).collect();
            let (_, p) = s.choose(k, gp, Some(&truth(k - 1)), Some(&truth(k - 2)));
            picks.push(p);
            s.observe(k, &truth(k), &[], None);
        }
        let ratio = s.recent_mse(Predictor::Linear).unwrap() / s.recent_mse(Predictor::Gp).unwrap();
        assert!((ratio - 0.64).abs() < 1e-9, "{ratio}");
        *picks.last().unwrap()
    };
    assert_eq!(run(1.0), Predictor::Linear);
    assert_eq!(run(0.4), Predictor::Gp);
}

/// The client scanned line 1 with its own feedforward (a fallback, or a provisional
/// prediction when the refined one came late), not the mean served last: sent with the
/// line, the correction undoes the lag with it and recovers the true line; without it the
/// served mean gives a wrong line.
#[test]
fn with_the_lag_known_the_feedforward_the_client_sent_is_the_one_undone() {
    let (dwell, tau) = (0.013, 0.04);
    let lag = EscLag {
        pixel_dwell_s: dwell,
        tau_s: tau,
    };
    let truth: Vec<f64> = (0..16)
        .map(|i| 0.01 + 0.005 * (i as f64 / 3.0).sin())
        .collect();
    let select = Policy::Select {
        lines: 2,
        margin: 0.5,
    };
    let off = |c: &[f64]| {
        c.iter()
            .zip(&truth)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max)
    };
    // Served: 5 mV above the truth; really used: the truth shifted 8 mV down.
    let served: Vec<f64> = truth.iter().map(|v| v + 0.005).collect();
    let used: Vec<f64> = truth.iter().map(|v| v - 0.008).collect();
    let measured = lagged(&truth, &used, dwell, tau);
    let corrected = |sent: Option<&[f64]>| {
        let mut s = Selector::new(select, Some(lag));
        s.observe(0, &truth, &[], None);
        s.choose(1, served.clone(), Some(&truth), None);
        s.observe(1, &measured, &[], sent);
        s.corrected(1).unwrap().to_vec()
    };
    assert!(off(&corrected(Some(&used))) < 1e-4);
    assert!(off(&corrected(None)) > 1e-3);
    // A sent line of the wrong length is ignored (the session refuses it before).
    assert_eq!(corrected(Some(&used[..3])), corrected(None));
}

#[test]
fn with_the_lag_known_select_keeps_corrected_lines_but_not_the_unserved_first() {
    let (dwell, tau) = (0.013, 0.04);
    let lag = EscLag {
        pixel_dwell_s: dwell,
        tau_s: tau,
    };
    let truth = |k: u32| -> Vec<f64> {
        (0..16)
            .map(|i| 0.01 * k as f64 + 0.005 * (i as f64 / 3.0).sin())
            .collect()
    };
    let select = Policy::Select {
        lines: 2,
        margin: 0.5,
    };
    for policy in [select, Policy::Gp] {
        let mut s = Selector::new(policy, Some(lag));
        // Line 0: scanned with a constant feedforward the server never served.
        let m0 = lagged(&truth(0), &[truth(0)[0]; 16], dwell, tau);
        s.observe(0, &m0, &[], None);
        assert_eq!(s.corrected(0), None);
        let (mean, _) = s.choose(1, vec![9.0; 16], Some(&m0), None);
        let m1 = lagged(&truth(1), &mean, dwell, tau);
        s.observe(1, &m1, &[], None);
        match policy {
            Policy::Gp => assert_eq!(s.corrected(1), None, "the paper's GP is untouched"),
            Policy::Select { .. } => {
                let c = s.corrected(1).unwrap().to_vec();
                let off = c
                    .iter()
                    .zip(truth(1))
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max);
                assert!(off < 1e-4, "{off}");
                // The previous-line candidate of line 2 is the corrected line 1; the
                // measured line 1 competes beside it.
                let (mean, p) = s.choose(2, vec![9.0; 16], Some(&m1), Some(&m0));
                let cand = |q: Predictor| {
                    s.pending[&2]
                        .iter()
                        .find(|(c, _)| *c == q)
                        .unwrap()
                        .1
                        .clone()
                };
                assert_eq!(cand(Predictor::PreviousLine), c);
                assert_eq!(cand(Predictor::MeasuredLine), m1);
                assert_eq!(mean, cand(p));
                assert_ne!(p, Predictor::Gp);
            }
        }
    }
}

#[test]
fn with_the_lag_known_a_replacement_must_not_be_worse_on_its_worst_pixel() {
    // Dwell >> tau: the lag is negligible and the corrected line is the measured one.
    let lag = EscLag {
        pixel_dwell_s: 1.0,
        tau_s: 1e-4,
    };
    let run = |lag: Option<EscLag>| {
        let mut s = Selector::new(
            Policy::Select {
                lines: 2,
                margin: 0.5,
            },
            lag,
        );
        let mut picks = Vec::new();
        for k in 0..4u32 {
            let truth = vec![0.02 * (k + 1) as f64; 48];
            // The previous line is 20 mV off everywhere; the GP is exact but 50 mV off on
            // one pixel: an eighth of the MSE, 2.5 times the worst error.
            let prev = vec![0.02 * k as f64; 48];
            let mut gp = truth.clone();
            gp[20] += 0.05;
            let (_, p) = s.choose(k + 1, gp, Some(&prev), None);
            picks.push(p);
            s.observe(k + 1, &truth, &[], None);
        }
        picks
    };
    assert_eq!(run(None)[1..], [Predictor::Gp; 3]);
    // (Linear extrapolation is exact on this ramp and may serve once it has two lines.)
    let honest = run(Some(lag));
    assert!(!honest.contains(&Predictor::Gp), "{honest:?}");
    assert!(
        honest[..3]
            .iter()
            .all(|p| matches!(p, Predictor::PreviousLine | Predictor::MeasuredLine)),
        "{honest:?}"
    );
}

#[test]
fn the_forward_lag_is_what_undo_inverts_and_matches_the_integrated_esc() {
    let truth: Vec<f64> = (0..32).map(|i| 0.03 * (i as f64 / 4.0).sin()).collect();
    let ff = vec![0.01; 32];
    for (dwell, tau) in [(0.013, 0.04), (0.06, 0.04), (0.004, 0.04)] {
        let lag = EscLag {
            pixel_dwell_s: dwell,
            tau_s: tau,
        };
        let e: Vec<f64> = truth.iter().zip(&ff).map(|(t, f)| t - f).collect();
        let model: Vec<f64> = lag.apply(&e).iter().zip(&ff).map(|(l, f)| f + l).collect();
        let fine = lagged(&truth, &ff, dwell, tau);
        let off = model
            .iter()
            .zip(&fine)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(off < 1e-5, "dwell {dwell}: forward model off by {off}");
        if lag.gain() < MAX_LAG_GAIN {
            let back = lag.undo(&model, &ff);
            let err = back
                .iter()
                .zip(&truth)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(err < 1e-12, "dwell {dwell}: undo(apply) off by {err}");
        }
    }
}

/// Undoing the lag amplifies noise by 1 / (1 - c); beyond MAX_LAG_GAIN (a dwell far below
/// tau, e.g. 1e-8 s against 1 s) the correction is partial and its gain stays at the cap,
/// so a unit error in a measured pixel moves the corrected line by at most MAX_LAG_GAIN.
#[test]
fn an_ill_conditioned_lag_is_undone_only_in_part() {
    let gain = |dwell: f64, tau: f64| {
        EscLag {
            pixel_dwell_s: dwell,
            tau_s: tau,
        }
        .gain()
    };
    assert!(
        (gain(0.013, 0.04) - 4.5).abs() < 0.2,
        "{}",
        gain(0.013, 0.04)
    );
    assert!(
        gain(3.8e-3, 0.04) < MAX_LAG_GAIN,
        "a 63-pixel scan at 30 s is fully undone"
    );
    for (dwell, tau) in [(1.0366e-8, 1.0), (1e-6, 10.0), (1e-3, 1.0)] {
        assert_eq!(gain(dwell, tau), MAX_LAG_GAIN);
        let lag = EscLag {
            pixel_dwell_s: dwell,
            tau_s: tau,
        };
        let mut measured = vec![0.5; 16];
        let base = lag.undo(&measured, &[0.5; 16]);
        measured[3] += 1e-3;
        let bumped = lag.undo(&measured, &[0.5; 16]);
        let moved = bumped
            .iter()
            .zip(&base)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(
            moved <= 1e-3 * MAX_LAG_GAIN * (1.0 + 1e-9),
            "{dwell}/{tau}: {moved}"
        );
        assert!(bumped.iter().all(|v| v.is_finite()));
    }
}

/// The ESC tracks faster, or slower, than the client said (a quarter or four times the
/// stated time constant): undone with the stated one, the corrected line overshoots (or
/// undershoots), and fed forward an overshoot would grow line after line. What is served is
/// never much further from the truth than the measured line, the instrument's own
/// feedforward, and over the scan no further.
#[test]
fn under_a_mis_stated_lag_the_served_line_stays_as_good_as_the_measured_one() {
    let dwell = 0.02;
    for (stated, real) in [(0.04, 0.01), (0.01, 0.04), (0.04, 0.04)] {
        let truth = |k: u32| -> Vec<f64> {
            (0..48)
                .map(|i| {
                    let (x, y) = (i as f64, f64::from(k));
                    0.3 + 0.04 * (x / 5.0 + y / 3.0).sin() + 0.02 * (x / 2.0 - y / 4.0).cos()
                })
                .collect()
        };
        let worst = |a: &[f64], b: &[f64]| {
            a.iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f64::max)
        };
        let mut s = Selector::new(
            Policy::Select {
                lines: 2,
                margin: 0.5,
            },
            Some(EscLag {
                pixel_dwell_s: dwell,
                tau_s: stated,
            }),
        );
        let mut measured = vec![lagged(&truth(0), &[truth(0)[0]; 48], dwell, real)];
        s.observe(0, &measured[0], &[], None);
        let (mut served_sum, mut measured_sum) = (0.0, 0.0);
        for k in 1..30u32 {
            let prev = measured[k as usize - 1].clone();
            let before = (k >= 2).then(|| measured[k as usize - 2].clone());
            // A GP that learned the corrected lines: it predicts the corrected previous line.
            let gp = s.corrected(k - 1).map_or(prev.clone(), <[f64]>::to_vec);
            let (mean, p) = s.choose(k, gp, Some(&prev), before.as_deref());
            let served_err = worst(&mean, &truth(k));
            let measured_err = worst(&prev, &truth(k));
            assert!(
                served_err <= 1.5 * measured_err + 1e-3,
                "{stated}/{real}, line {k}: served {p:?} {served_err} V off, the measured \
                 line {measured_err}"
            );
            if k >= 5 {
                served_sum += served_err;
                measured_sum += measured_err;
            }
            let m = lagged(&truth(k), &mean, dwell, real);
            s.observe(k, &m, &[], Some(&mean));
            measured.push(m);
        }
        assert!(
            served_sum <= measured_sum,
            "{stated}/{real}: served {served_sum}, measured {measured_sum}"
        );
        // Over-correction (the dangerous side: it overshoots) is found and undone; the check
        // never corrects more than the real lag. Under-correction makes consecutive lines
        // look alike (a lagged line resembles its feedforward), so a time constant stated
        // too short may stand: the correction is then partial, the safe side.
        let tau = s.lag().unwrap().tau_s;
        assert!(
            tau <= real * 1.42,
            "{stated}/{real}: the lag in force is {tau} s"
        );
        if real < stated {
            assert!(
                (tau / real - 1.0).abs() < 0.42,
                "{stated}/{real}: the lag in force is {tau} s"
            );
        }
    }
}

/// An ESC four times faster than stated. The first lines, fed forward with the measured line,
/// show the over-correction and the check moves to a shorter time constant; the lines after
/// are fed forward within half a millivolt, so every time constant undoes about the same small
/// error and the costs tie. The time constant found stays in force through the ties (going
/// back to the stated one would over-correct the next badly fed line).
#[test]
fn a_lag_found_shorter_than_stated_stays_in_force_while_the_lines_carry_no_evidence() {
    let (dwell, stated, real) = (0.044, 0.16, 0.04);
    let truth = |k: u32| -> Vec<f64> {
        (0..32)
            .map(|i| {
                let (x, y) = (i as f64, f64::from(k));
                -1.0 + 0.03 * (x / 4.0 + y / 2.5).sin() + 0.015 * (x / 2.0 - y / 3.0).cos()
            })
            .collect()
    };
    let mut s = Selector::new(
        Policy::Select {
            lines: 2,
            margin: 0.5,
        },
        Some(EscLag {
            pixel_dwell_s: dwell,
            tau_s: stated,
        }),
    );
    let mut prev = lagged(&truth(0), &[truth(0)[0]; 32], dwell, real);
    s.observe(0, &prev, &[], None);
    let mut taus = Vec::new();
    for k in 1..40u32 {
        s.choose(k, prev.clone(), Some(&prev), None);
        // Lines 1-8: the measured line fed forward (errors of a line's change, 10-30 mV);
        // then a feedforward 0.5 mV off the truth.
        let ff: Vec<f64> = if k <= 8 {
            prev.clone()
        } else {
            truth(k)
                .iter()
                .enumerate()
                .map(|(i, v)| v + 5e-4 * (i as f64 / 3.0).sin())
                .collect()
        };
        let m = lagged(&truth(k), &ff, dwell, real);
        s.observe(k, &m, &[], Some(&ff));
        taus.push(s.lag().unwrap().tau_s);
        prev = m;
    }
    // Served lines 1-2 make one adjacent pair: the stated lag stands.
    assert_eq!(&taus[..2], &[stated; 2], "{taus:?}");
    let found = taus
        .iter()
        .position(|t| *t < stated)
        .expect("the over-correction shows");
    assert!(found < 12, "{taus:?}");
    assert!(
        taus[found..].iter().all(|t| *t < stated),
        "the lag in force went back to the stated one: {taus:?}"
    );
}

#[test]
fn a_line_of_another_dwell_is_corrected_with_its_own_dwell() {
    let (dwell, tau, own) = (0.013, 0.04, 0.052);
    let truth: Vec<f64> = (0..48)
        .map(|i| 0.02 * (i as f64 / 5.0).sin() + 0.01 * (i as f64 / 11.0).cos())
        .collect();
    let lag = EscLag {
        pixel_dwell_s: dwell,
        tau_s: tau,
    };
    let policy = Policy::Select {
        lines: 2,
        margin: 0.5,
    };
    let run = |told: Option<f64>| {
        let mut s = Selector::new(policy, Some(lag));
        let flat = vec![0.0; 48];
        let (mean, _) = s.choose(1, flat.clone(), Some(&flat), None);
        // Scanned four times slower than the session's dwell.
        let m = lagged(&truth, &mean, own, tau);
        s.observe_at(1, &m, &[], None, told);
        let c = s.corrected(1).expect("corrected").to_vec();
        c.iter()
            .zip(&truth)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max)
    };
    let with_own = run(Some(own));
    let with_session = run(None);
    assert!(with_own < 1e-4, "own dwell: {with_own} V");
    assert!(with_session > 1e-3, "session's dwell: {with_session} V");
}
