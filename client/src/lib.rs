//! sqdm-client: the microscope side of sqdm-learner.
//!
//! - [`plant`]: the frequency-shift spectrum, its dips and the PLL sensor.
//! - [`esc`]: the extremum seeking controller (the feedback part).
//! - [`feedforward`]: where `V_FF` comes from (none, previous line, linear, the learner).
//! - [`scan`]: one simulated 2DOF scan; [`report`]: its MSE and per-line record.
//! - [`reproduce`]: the paper's experiments (MSE against scan time, compute time per line).
//! - [`surface`]: test surfaces from electrostatics; [`image`]: PNG maps and plots.
#![warn(missing_docs)]
// `!(x > 0.0)` is how the configs reject NaN as well as non-positive values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod esc;
pub mod feedforward;
pub mod image;
pub mod learner;
pub mod load;
pub mod plant;
pub mod report;
pub mod reproduce;
pub mod run;
pub mod scan;
pub mod surface;
pub mod surface_file;
