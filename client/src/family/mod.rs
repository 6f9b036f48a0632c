//! The family benchmark: many seeded surfaces, both dips, a scan-time ladder and any
//! set of feedforward sources, summarised as "how short a scan does each source allow, against the
//! instrument's previous-line feedforward and against the oracle".
//!
//! Per case (surface, seed, dip) and source: the floor of the scan time that completes, and the
//! floor that completes with normalised MSE below a threshold: by bisection between two bounds
//! to a tolerance ([`bisect`], the default), or over a ladder of times (`--times`). Either way
//! a floor is the shortest time scanned above which no scanned time fails ([`bisect`] says why). Per source: how often those are
//! no later than the baseline's (previous line), their geometric-mean speed-up over the baseline
//! and ratio to the oracle, and the MSE ratio to the baseline wherever both complete. The summary
//! is a pure function of the rows ([`summarise`]), so it is tested on hand-made rows and can be
//! re-rendered from a CSV ([`rows_from_csv`]).
//!
//! The simulated ESC can differ from what the client tells the learner (`--esc`, see
//! [`EscMismatch`](crate::esc::EscMismatch)): each mismatch is a dimension of its own, its cases compared with the
//! baseline under the same physical ESC. Every scan also checks what was fed forward against the
//! range measured so far ([`ServedStats`]), so that a study says whether anything served left
//! its envelope.
//!
//! Parts: [`config`] (the arguments and what they imply), [`bisect`] (the floors' arithmetic),
//! [`floors`] (one scan as a task, the search of a case), [`rows`] (one scan's row and the CSV),
//! [`summary`] (the arithmetic), [`output`] (tables and files written), [`run`] (the ladder),
//! [`primed`] (the second dip primed by the first, and its arithmetic).

pub mod bisect;
pub mod config;
pub mod floors;
pub mod output;
pub mod primed;
pub mod rows;
pub mod run;
pub mod summary;

pub use config::{FamilyArgs, SeedList, len, needs_learner, parse_seeds, sources, stands_in};
pub use output::{candidates_csv, case_table, esc_table, markdown};
pub use rows::{CsvError, FamilyRow, ServedStats, rows_from_csv, rows_to_csv};
pub use run::{FamilyOutcome, resummarise, run};
pub use summary::{CaseSummary, EscSourceSummary, SourceCase, SourceSummary, Summary, summarise};

#[cfg(test)]
mod tests {
    use super::*;

    const CSV: &str = "\
surface,seed,dip,source,scan_time_s,completed,abort_line,mse_mv2,nmse,mean_compute_s,max_compute_s,budget_s
random-1,1,vplus,previous,60,true,,4.0,4e-5,,,0.5
random-1,1,vplus,previous,120,true,,1.0,1e-6,,,1
random-1,1,vplus,gp,60,false,7,,,,,0.5
random-1,1,vplus,gp,120,true,,0.25,2e-7,0.05,0.1,1
random-1,1,vplus,oracle,60,true,,0.5,5e-6,,,0.5
random-1,1,vplus,oracle,120,true,,0.25,2e-7,,,1
random-2,2,vplus,previous,60,false,3,,,,,0.5
random-2,2,vplus,previous,120,true,,9.0,9e-5,,,1
random-2,2,vplus,gp,60,true,,1.0,8e-6,0.1,0.2,0.5
random-2,2,vplus,gp,120,true,,1.0,1e-6,0.1,0.2,1
random-2,2,vplus,oracle,60,true,,1.0,1e-6,,,0.5
random-2,2,vplus,oracle,120,true,,1.0,1e-6,,,1
";

    #[test]
    fn seed_lists_parse_ranges_and_refuse_nonsense() {
        assert_eq!(parse_seeds("1-3,7").unwrap().0, vec![1, 2, 3, 7]);
        assert!(parse_seeds("3-1").is_err());
        assert!(parse_seeds("x").is_err());
        assert!(parse_seeds("").is_err());
    }

    #[test]
    fn the_summary_arithmetic_on_a_hand_made_csv() {
        let rows = rows_from_csv(CSV).unwrap();
        assert_eq!(rows.len(), 12);
        let s = summarise(&rows, "previous", 1e-5);
        assert_eq!(s.oracle.as_deref(), Some("oracle"));
        assert_eq!(s.cases.len(), 2);
        let c1 = &s.cases[0].sources;
        assert_eq!(c1["gp"].shortest_complete_s, Some(120.0));
        assert_eq!(c1["previous"].shortest_complete_s, Some(60.0));
        assert_eq!(c1["previous"].shortest_good_s, Some(120.0));
        assert_eq!(c1["oracle"].shortest_good_s, Some(60.0));
        assert_eq!(c1["gp"].compute_share_at_shortest, Some(0.05));
        let gp = s.sources.iter().find(|x| x.source == "gp").unwrap();
        // Pairs where both complete: case 1 at 120 (0.25 / 1), case 2 at 120 (1 / 9).
        assert_eq!(gp.mse_pairs, 2);
        assert!((gp.mse_ratio_geo.unwrap() - (0.25f64 / 9.0).sqrt()).abs() < 1e-12);
        assert_eq!(gp.mse_worse, 0);
        assert!((gp.mse_ratio_max.unwrap() - 0.25).abs() < 1e-12);
        // Good: case 1 gp 120 vs previous 120 (1x, no later); case 2 gp 60 vs previous never
        // (no later, no speed-up defined).
        assert_eq!(gp.good_no_later, 2);
        assert_eq!(gp.good_speedup_n, 1);
        assert!((gp.good_speedup_geo.unwrap() - 1.0).abs() < 1e-12);
        // Against the oracle: case 1 120/60, case 2 60/60.
        assert!((gp.good_vs_oracle_geo.unwrap() - 2f64.sqrt()).abs() < 1e-12);
        // Completing: case 1 gp 120 vs previous 60 (later), case 2 gp 60 vs 120 (2x).
        assert_eq!(gp.complete_no_later, 1);
        assert_eq!(gp.complete_speedup_n, 2);
        assert!((gp.complete_speedup_geo.unwrap() - (0.5f64 * 2.0).sqrt()).abs() < 1e-12);
        assert!((gp.compute_share_max.unwrap() - 0.2).abs() < 1e-12);
        let prev = s.sources.iter().find(|x| x.source == "previous").unwrap();
        assert_eq!(prev.mse_pairs, 3);
        assert_eq!(prev.good_no_later, 2);
        assert!((prev.mse_ratio_geo.unwrap() - 1.0).abs() < 1e-12);
        // The CSV round-trips.
        let csv = String::from_utf8(rows_to_csv(&rows).unwrap()).unwrap();
        assert_eq!(rows_from_csv(&csv).unwrap(), rows);
        let md = markdown(&s);
        assert!(md.contains("| 2 of 2 |") && md.contains("oracle"), "{md}");
    }

    #[test]
    fn a_bad_csv_names_the_line_and_the_column() {
        let e = rows_from_csv("surface,seed\nx,1\n").unwrap_err();
        assert!(e.to_string().contains("dip"), "{e}");
        let bad = CSV.replace(
            "random-1,1,vplus,gp,120,true",
            "random-1,1,vplus,gp,120,maybe",
        );
        let e = rows_from_csv(&bad).unwrap_err();
        assert_eq!(e.line, 5);
    }
}
