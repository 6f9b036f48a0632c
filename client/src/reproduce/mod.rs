//! The paper's experiments (Sec. "Implementation and Simulation Results"): MSE against total scan
//! time per method, surface and dip, and FITC's compute time per line against the backward-scan
//! time, written as CSV, a Markdown table and PNG figures.
//!
//! Scheduling: scans without a learner are pure simulation and deterministic, so they run in
//! parallel; learner scans run `learner_jobs` at a time (default one) after them, because their
//! outcome depends on wall-clock time (a refined prediction that misses the backward-scan time is
//! replaced by the provisional one) and parallel scans would compete for the same cores. The
//! compute-time figure comes from a FITC scan re-run alone after the sweep, with the machine's load
//! average recorded beside it.
//!
//! Parts: [`config`] (what to scan), [`run`] (scheduling the scans and measuring them),
//! [`table`] (rows, the summary and its CSV), [`figures`] (plots and maps), [`markdown`] (the
//! tables of `results/table.md`).

pub mod config;
pub mod figures;
pub mod markdown;
pub mod run;
pub mod table;

pub use config::{PAPER_METHODS, ReproduceConfig, SurfacePlan};
pub use markdown::markdown;
pub use run::{loadavg, process_cpu_s, render, run};
pub use table::{CompTime, Part, ScanRow, Summary, TableRow};
