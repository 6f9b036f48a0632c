//! Floors by bisection: the shortest total scan time at which a scan passes (completes, or
//! completes with nMSE below the threshold), searched between two bounds to a relative
//! tolerance. Pure arithmetic on an outcome table, so it is tested without a scan.
//!
//! The rule, monotone or not: the floor of a table of (time, pass) outcomes is the shortest
//! scanned time that passes and above which no scanned time fails. A scan that completes at
//! `t` but not at `1.1 t` therefore does not make `t` a floor: the floor is above the failing
//! `1.1 t`, and the search goes on between that failure and the next pass above it. So a floor
//! is always the upper end of a bracket `[a, b]`, `a` failing (or `a` the lower bound), `b`
//! passing, `b / a <= 1 + tolerance`, with every scanned time above `b` passing. A pass below
//! the bracket (seen by chance) is not a floor and is counted as non-monotonic.

/// What to do next in one search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Probe {
    /// Scan at this total time, s.
    Scan(f64),
    /// Done: the floor, or `None` when even the upper bound fails.
    Floor(Option<f64>),
}

/// The floor of `outcomes` under the module's rule (no bounds, no tolerance): `None` when the
/// longest scanned time fails or nothing was scanned.
pub fn floor_of(outcomes: &[(f64, bool)]) -> Option<f64> {
    let fail = outcomes
        .iter()
        .filter(|(_, ok)| !ok)
        .map(|(t, _)| *t)
        .max_by(f64::total_cmp);
    outcomes
        .iter()
        .filter(|(t, ok)| *ok && fail.is_none_or(|f| *t > f))
        .map(|(t, _)| *t)
        .min_by(f64::total_cmp)
}

/// Passing times below the floor of `outcomes` (evidence the outcome is not monotone in the
/// scan time).
pub fn passes_below_floor(outcomes: &[(f64, bool)]) -> usize {
    let floor = floor_of(outcomes).unwrap_or(f64::INFINITY);
    outcomes.iter().filter(|(t, ok)| *ok && *t < floor).count()
}

/// The next step of the search for the floor between `lo` and `hi` to the relative
/// `tolerance`, given what was scanned so far (outcomes outside the bounds are ignored). The
/// upper bound is scanned first (it fails: no floor), then the lower bound (it passes: the
/// floor is the bound), then the geometric middle of the bracket, rounded to 0.1 s.
pub fn next_probe(outcomes: &[(f64, bool)], lo: f64, hi: f64, tolerance: f64) -> Probe {
    let inside: Vec<(f64, bool)> = outcomes
        .iter()
        .copied()
        .filter(|(t, _)| *t >= lo * (1.0 - 1e-9) && *t <= hi * (1.0 + 1e-9))
        .collect();
    let at = |x: f64| {
        inside
            .iter()
            .filter(|(t, _)| (t - x).abs() <= 1e-9 * x)
            .map(|(_, ok)| *ok)
            .reduce(|a, b| a && b)
    };
    match at(hi) {
        None => return Probe::Scan(hi),
        Some(false) => return Probe::Floor(None),
        Some(true) => {}
    }
    let fail = inside
        .iter()
        .filter(|(_, ok)| !ok)
        .map(|(t, _)| *t)
        .max_by(f64::total_cmp);
    let Some(a) = fail else {
        return match at(lo) {
            None => Probe::Scan(lo),
            // No failure at all and the lower bound scanned: it passes.
            Some(_) => Probe::Floor(Some(lo)),
        };
    };
    let b = floor_of(&inside).unwrap_or(hi);
    if b <= a * (1.0 + tolerance) {
        return Probe::Floor(Some(b));
    }
    let mid = ((a * b).sqrt() * 10.0).round() / 10.0;
    if mid <= a || mid >= b {
        return Probe::Floor(Some(b));
    }
    Probe::Scan(mid)
}

/// Runs a whole search against `pass` (for tests and offline tables): the floor and the times
/// scanned, in order. At most `max_scans` scans (the floor found so far if it runs out).
pub fn search(
    pass: impl Fn(f64) -> bool,
    lo: f64,
    hi: f64,
    tolerance: f64,
    max_scans: usize,
) -> (Option<f64>, Vec<f64>) {
    let mut outcomes = Vec::new();
    loop {
        match next_probe(&outcomes, lo, hi, tolerance) {
            Probe::Floor(f) => return (f, outcomes.iter().map(|(t, _)| *t).collect()),
            Probe::Scan(t) if outcomes.len() < max_scans => outcomes.push((t, pass(t))),
            Probe::Scan(_) => {
                return (
                    floor_of(&outcomes),
                    outcomes.iter().map(|(t, _)| *t).collect(),
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_monotone_table_is_bracketed_to_the_tolerance() {
        // Passes from 137 s up.
        let (floor, scanned) = search(|t| t >= 137.0, 30.0, 960.0, 0.05, 30);
        let f = floor.unwrap();
        assert!(f >= 137.0 && f <= 137.0 * 1.05, "{f} {scanned:?}");
        assert_eq!(&scanned[..2], &[960.0, 30.0]);
        // Every scan below the floor failed, every one at or above it passed.
        assert!(scanned.iter().all(|t| (*t >= 137.0) == (*t >= f)));
        // log2(ln(32) / ln(1.05)) = 6.2: at most 7 middles after the two bounds.
        assert!(scanned.len() <= 9, "{scanned:?}");
        // The bracket below the floor is within the tolerance.
        let below = scanned
            .iter()
            .filter(|t| **t < f)
            .copied()
            .fold(0.0, f64::max);
        assert!(f / below <= 1.05 + 1e-12, "{f} {below}");
    }

    #[test]
    fn bounds_decide_at_once() {
        assert_eq!(
            search(|_| true, 30.0, 960.0, 0.05, 30),
            (Some(30.0), vec![960.0, 30.0])
        );
        assert_eq!(
            search(|_| false, 30.0, 960.0, 0.05, 30),
            (None, vec![960.0])
        );
    }

    #[test]
    fn the_middle_is_geometric_and_rounded() {
        assert_eq!(
            next_probe(&[(960.0, true), (30.0, false)], 30.0, 960.0, 0.05),
            Probe::Scan(169.7)
        );
        // Within the tolerance: the passing end.
        assert_eq!(
            next_probe(&[(100.0, false), (104.0, true)], 100.0, 104.0, 0.05),
            Probe::Floor(Some(104.0))
        );
    }

    #[test]
    fn a_failure_above_a_pass_moves_the_floor_above_it() {
        // Passes at 60, fails at 66 (non-monotonic), passes from 200 up.
        let table = [
            (960.0, true),
            (30.0, false),
            (60.0, true),
            (66.0, false),
            (200.0, true),
        ];
        assert_eq!(floor_of(&table), Some(200.0));
        assert_eq!(passes_below_floor(&table), 1);
        // The search goes on between 66 and 200.
        assert_eq!(
            next_probe(&table, 30.0, 960.0, 0.05),
            Probe::Scan(((66.0f64 * 200.0).sqrt() * 10.0).round() / 10.0)
        );
        // A whole search on a table with a hole: passes at [50, 60) and from 150 up.
        let pass = |t: f64| (50.0..60.0).contains(&t) || t >= 150.0;
        let (f, scanned) = search(pass, 30.0, 960.0, 0.05, 40);
        let f = f.unwrap();
        // Either the hole was never probed (floor just below 60) or it was, and the floor is
        // then the upper transition; never a pass with a failure above it.
        let table: Vec<(f64, bool)> = scanned.iter().map(|t| (*t, pass(*t))).collect();
        assert!(table.iter().all(|(t, ok)| *t < f || *ok), "{table:?}");
        assert!(
            f >= 150.0 && f <= 150.0 * 1.05 || f >= 50.0 && f < 60.0,
            "{f}"
        );
    }

    #[test]
    fn outcomes_outside_the_bounds_are_ignored_and_the_scan_cap_holds() {
        assert_eq!(
            next_probe(&[(2000.0, false), (10.0, true)], 30.0, 960.0, 0.05),
            Probe::Scan(960.0)
        );
        let (f, scanned) = search(|t| t >= 137.0, 30.0, 960.0, 0.001, 4);
        assert_eq!(scanned.len(), 4);
        assert!(f.unwrap() >= 137.0);
    }
}
