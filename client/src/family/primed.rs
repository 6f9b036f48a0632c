//! The primed variant: the second dip of each image scanned with the first dip's map as its
//! prior (`--primed`), and with another seed's first dip as a deliberately wrong prior
//! (`--wrong-prior`); the arithmetic that compares them with the second dip scanned alone.
//!
//! The prior of a case is the first dip's scan at that dip's own shortest good time (the image
//! a user would take first), or at the ladder's longest time when no rung was good. So the time
//! for both maps is `first + second`: `first + alone` unprimed, `first + primed` primed. Pure
//! functions of the rows.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::rows::FamilyRow;
use crate::plant::Dip;
use crate::primed::PairOrder;

/// The row tag of the second dip primed by the first (`vplus-primed`), or by a wrong prior
/// (`vplus-wrongprior`).
pub fn primed_tag(dip: Dip, wrong: bool) -> String {
    format!(
        "{}-{}",
        dip.tag(),
        if wrong { "wrongprior" } else { "primed" }
    )
}

/// Shortest scan time of `rows` of (`surface`, `dip`, `source`, `esc`) that completed with
/// nMSE below `threshold`.
pub fn shortest_good(
    rows: &[FamilyRow],
    (surface, dip, source, esc): (&str, &str, &str, &str),
    threshold: f64,
) -> Option<f64> {
    rows.iter()
        .filter(|r| r.surface == surface && r.dip == dip && r.source == source && r.esc == esc)
        .filter(|r| r.completed && r.nmse.is_some_and(|n| n < threshold))
        .map(|r| r.scan_time_s)
        .min_by(f64::total_cmp)
}

/// The rung a case's prior is taken from: the first dip's shortest good time, else the longest
/// rung it was scanned at.
pub fn prior_rung(
    rows: &[FamilyRow],
    key: (&str, &str, &str, &str),
    threshold: f64,
) -> Option<f64> {
    shortest_good(rows, key, threshold).or_else(|| {
        let (surface, dip, source, esc) = key;
        rows.iter()
            .filter(|r| r.surface == surface && r.dip == dip && r.source == source && r.esc == esc)
            .map(|r| r.scan_time_s)
            .max_by(f64::total_cmp)
    })
}

/// One image, one order, one source: the shortest good times, s.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrimedCase {
    /// Surface.
    pub surface: String,
    /// Which dip first.
    pub order: String,
    /// Source.
    pub source: String,
    /// ESC mismatch.
    pub esc: String,
    /// The first dip, alone.
    pub first_s: Option<f64>,
    /// The second dip, alone.
    pub alone_s: Option<f64>,
    /// The second dip, primed by the first.
    pub primed_s: Option<f64>,
    /// The second dip, primed by another seed's first dip.
    pub wrong_s: Option<f64>,
}

/// The primed variant over the family.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct PrimedSummary {
    /// Order (`minus-first`, `plus-first`).
    pub order: String,
    /// Cases.
    pub cases: usize,
    /// Geometric mean of alone / primed shortest good time, over the cases where both have one.
    pub speedup_geo: Option<f64>,
    /// Cases in that mean.
    pub speedup_n: usize,
    /// Cases where only the primed scan reached the threshold.
    pub primed_only: usize,
    /// Cases where only the scan alone reached it.
    pub alone_only: usize,
    /// Geometric mean of (first + alone) / (first + primed), over the cases where all three
    /// have a good time.
    pub total_speedup_geo: Option<f64>,
    /// Cases in that mean.
    pub total_n: usize,
    /// (case, time) pairs where primed and alone both completed.
    pub mse_pairs: usize,
    /// Of those, pairs where the primed MSE was above the alone one.
    pub mse_worse: usize,
    /// Geometric mean of primed MSE / alone MSE over the pairs.
    pub mse_ratio_geo: Option<f64>,
    /// Largest primed / alone MSE over the pairs.
    pub mse_ratio_max: Option<f64>,
    /// Geometric mean of wrong-prior / alone shortest good time (1.1 = 10 % longer).
    pub wrong_cost_geo: Option<f64>,
    /// Cases in that mean.
    pub wrong_n: usize,
    /// Cases where the scan alone reached the threshold and the wrong-prior one did not.
    pub wrong_lost: usize,
    /// Geometric mean of wrong-prior MSE / alone MSE where both completed.
    pub wrong_mse_ratio_geo: Option<f64>,
}

fn geo(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| (v.iter().map(|x| x.ln()).sum::<f64>() / v.len() as f64).exp())
}

/// The cases of `rows` for `orders`: every (surface, source, esc) with rows of the second dip
/// primed.
pub fn primed_cases(rows: &[FamilyRow], orders: &[PairOrder], threshold: f64) -> Vec<PrimedCase> {
    let mut keys = BTreeMap::new();
    for &o in orders {
        let (first, second) = o.dips();
        let tag = primed_tag(second, false);
        for r in rows.iter().filter(|r| r.dip == tag) {
            keys.insert(
                (r.surface.clone(), o.name(), r.source.clone(), r.esc.clone()),
                (first, second),
            );
        }
    }
    keys.into_iter()
        .map(|((surface, order, source, esc), (first, second))| {
            let good = |dip: &str| shortest_good(rows, (&surface, dip, &source, &esc), threshold);
            PrimedCase {
                first_s: good(first.tag()),
                alone_s: good(second.tag()),
                primed_s: good(&primed_tag(second, false)),
                wrong_s: good(&primed_tag(second, true)),
                surface,
                order: order.to_string(),
                source,
                esc,
            }
        })
        .collect()
}

/// MSE ratios of the rows tagged `variant` against the second dip alone, per (case, time) where
/// both completed.
fn mse_ratios(rows: &[FamilyRow], second: Dip, variant: &str) -> Vec<f64> {
    let mut out = Vec::new();
    for v in rows.iter().filter(|r| r.dip == variant && r.completed) {
        let alone = rows.iter().find(|r| {
            r.dip == second.tag()
                && r.surface == v.surface
                && r.source == v.source
                && r.esc == v.esc
                && r.scan_time_s == v.scan_time_s
                && r.completed
        });
        if let (Some(a), Some(m)) = (alone.and_then(|a| a.mse_mv2), v.mse_mv2)
            && a > 0.0
            && m > 0.0
        {
            out.push(m / a);
        }
    }
    out
}

/// The summary of one order.
pub fn summarise_primed(rows: &[FamilyRow], order: PairOrder, threshold: f64) -> PrimedSummary {
    let cases = primed_cases(rows, &[order], threshold);
    let second = order.dips().1;
    let (mut speed, mut total, mut wrong) = (Vec::new(), Vec::new(), Vec::new());
    let mut s = PrimedSummary {
        order: order.name().to_string(),
        cases: cases.len(),
        ..Default::default()
    };
    for c in &cases {
        match (c.alone_s, c.primed_s) {
            (Some(a), Some(p)) => {
                speed.push(a / p);
                if let Some(f) = c.first_s {
                    total.push((f + a) / (f + p));
                }
            }
            (None, Some(_)) => s.primed_only += 1,
            (Some(_), None) => s.alone_only += 1,
            (None, None) => {}
        }
        match (c.alone_s, c.wrong_s) {
            (Some(a), Some(w)) => wrong.push(w / a),
            (Some(_), None)
                if rows.iter().any(|r| {
                    r.dip == primed_tag(second, true)
                        && r.surface == c.surface
                        && r.source == c.source
                }) =>
            {
                s.wrong_lost += 1
            }
            _ => {}
        }
    }
    let mse = mse_ratios(rows, second, &primed_tag(second, false));
    let wrong_mse = mse_ratios(rows, second, &primed_tag(second, true));
    s.speedup_geo = geo(&speed);
    s.speedup_n = speed.len();
    s.total_speedup_geo = geo(&total);
    s.total_n = total.len();
    s.mse_pairs = mse.len();
    s.mse_worse = mse.iter().filter(|&&r| r > 1.0).count();
    s.mse_ratio_geo = geo(&mse);
    s.mse_ratio_max = mse.iter().copied().max_by(f64::total_cmp);
    s.wrong_cost_geo = geo(&wrong);
    s.wrong_n = wrong.len();
    s.wrong_mse_ratio_geo = geo(&wrong_mse);
    s
}

/// The primed variant as Markdown: one summary row per order, then one row per case.
pub fn primed_markdown(rows: &[FamilyRow], orders: &[PairOrder], threshold: f64) -> String {
    let f = |v: Option<f64>, p: usize| v.map_or("-".to_string(), |x| format!("{x:.p$}"));
    let mut s = format!(
        "| order | cases | speed-up of the 2nd dip (n) | primed only / alone only | total speed-up (n) | MSE primed/alone geo, max (pairs, worse) | wrong prior: time cost (n, lost), MSE |\n|---|---|---|---|---|---|---|\n"
    );
    for &o in orders {
        let p = summarise_primed(rows, o, threshold);
        s += &format!(
            "| {} | {} | {} ({}) | {} / {} | {} ({}) | {}, {} ({}, {}) | {} ({}, {}), {} |\n",
            p.order,
            p.cases,
            f(p.speedup_geo, 2),
            p.speedup_n,
            p.primed_only,
            p.alone_only,
            f(p.total_speedup_geo, 2),
            p.total_n,
            f(p.mse_ratio_geo, 3),
            f(p.mse_ratio_max, 3),
            p.mse_pairs,
            p.mse_worse,
            f(p.wrong_cost_geo, 2),
            p.wrong_n,
            p.wrong_lost,
            f(p.wrong_mse_ratio_geo, 3),
        );
    }
    s += "\n| case | order | source | esc | first s | second alone s | primed s | wrong prior s |\n|---|---|---|---|---|---|---|---|\n";
    for c in primed_cases(rows, orders, threshold) {
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
            c.surface,
            c.order,
            c.source,
            c.esc,
            f(c.first_s, 0),
            f(c.alone_s, 0),
            f(c.primed_s, 0),
            f(c.wrong_s, 0)
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(surface: &str, dip: &str, t: f64, nmse: Option<f64>, mse: Option<f64>) -> FamilyRow {
        FamilyRow {
            surface: surface.into(),
            seed: 1,
            dip: dip.into(),
            source: "robust".into(),
            scan_time_s: t,
            completed: nmse.is_some(),
            abort_line: None,
            mse_mv2: mse,
            nmse,
            mean_compute_s: None,
            max_compute_s: None,
            budget_s: 0.0,
            predictors: String::new(),
            esc: "true".into(),
            served_max_abs_v: None,
            served_excess_v: None,
            served_outside: None,
            rescans: None,
            elapsed_s: None,
        }
    }

    #[test]
    fn the_primed_arithmetic_of_two_cases() {
        let good = Some(1e-6);
        let bad = Some(1e-3);
        let rows = vec![
            // Case a: V- good from 120 s; V+ alone from 240 s, primed from 60 s, wrong prior 240.
            row("a", "vminus", 60.0, bad, Some(9.0)),
            row("a", "vminus", 120.0, good, Some(1.0)),
            row("a", "vplus", 60.0, None, None),
            row("a", "vplus", 120.0, bad, Some(4.0)),
            row("a", "vplus", 240.0, good, Some(1.0)),
            row("a", "vplus-primed", 60.0, good, Some(2.0)),
            row("a", "vplus-primed", 120.0, good, Some(2.0)),
            row("a", "vplus-primed", 240.0, good, Some(0.5)),
            row("a", "vplus-wrongprior", 240.0, good, Some(1.0)),
            // Case b: V+ alone from 60 s, primed from 60 s; V- from 60 s.
            row("b", "vminus", 60.0, good, Some(1.0)),
            row("b", "vplus", 60.0, good, Some(1.0)),
            row("b", "vplus-primed", 60.0, good, Some(1.0)),
            row("b", "vplus-wrongprior", 60.0, bad, Some(1.21)),
        ];
        let c = primed_cases(&rows, &[PairOrder::MinusFirst], 1e-5);
        assert_eq!(c.len(), 2);
        assert_eq!(
            (c[0].first_s, c[0].alone_s, c[0].primed_s, c[0].wrong_s),
            (Some(120.0), Some(240.0), Some(60.0), Some(240.0))
        );
        let s = summarise_primed(&rows, PairOrder::MinusFirst, 1e-5);
        // Speed-ups 4 and 1: geo-mean 2.
        assert!((s.speedup_geo.unwrap() - 2.0).abs() < 1e-12);
        assert_eq!(s.speedup_n, 2);
        // Totals (120 + 240) / (120 + 60) = 2 and (60 + 60) / (60 + 60) = 1.
        assert!((s.total_speedup_geo.unwrap() - 2f64.sqrt()).abs() < 1e-12);
        // MSE pairs where both completed: a@120 (2/4), a@240 (0.5/1), b@60 (1/1); none worse.
        assert_eq!((s.mse_pairs, s.mse_worse), (3, 0));
        assert!((s.mse_ratio_geo.unwrap() - 0.25f64.cbrt()).abs() < 1e-12);
        assert_eq!(s.mse_ratio_max, Some(1.0));
        // Wrong prior: a costs 1x; b lost its good time.
        assert_eq!((s.wrong_n, s.wrong_lost), (1, 1));
        assert_eq!(s.wrong_cost_geo, Some(1.0));
        // MSE 1/1 (a@240) and 1.21/1 (b@60).
        assert!((s.wrong_mse_ratio_geo.unwrap() - 1.1).abs() < 1e-12);
        assert_eq!(s.primed_only + s.alone_only, 0);
        let md = primed_markdown(&rows, &[PairOrder::MinusFirst], 1e-5);
        assert!(md.contains("| minus-first | 2 | 2.00 (2) |"), "{md}");
    }

    #[test]
    fn the_prior_comes_from_the_first_dips_shortest_good_rung_else_its_longest() {
        let rows = vec![
            row("a", "vminus", 60.0, Some(1e-3), Some(9.0)),
            row("a", "vminus", 120.0, Some(1e-6), Some(1.0)),
            row("a", "vminus", 240.0, Some(1e-7), Some(1.0)),
            row("b", "vminus", 60.0, None, None),
            row("b", "vminus", 120.0, Some(1e-3), Some(3.0)),
        ];
        let key = |s| (s, "vminus", "robust", "true");
        assert_eq!(prior_rung(&rows, key("a"), 1e-5), Some(120.0));
        assert_eq!(prior_rung(&rows, key("b"), 1e-5), Some(120.0));
        assert_eq!(prior_rung(&rows, key("c"), 1e-5), None);
        assert_eq!(primed_tag(Dip::Plus, false), "vplus-primed");
        assert_eq!(primed_tag(Dip::Minus, true), "vminus-wrongprior");
    }
}
