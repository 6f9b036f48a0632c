//! sqdm-client: the microscope side of sqdm-learner.
//!
//! Layers, each using only those above it:
//! - [`plant`]: the frequency-shift spectrum, its dips and the PLL sensor; [`esc`]: the
//!   extremum seeking controller (the feedback part); [`surface`]: test surfaces from
//!   electrostatics; [`image`]: PNG maps and plots.
//! - [`feedforward`]: where `V_FF` comes from (none, previous line, linear); [`learner`]: the
//!   learner service as a source (over `sqdm_learner_client`'s session and stream; [`step`]:
//!   a line sent and its predictions awaited until its deadline); [`source`]: the
//!   list of every source and how each is built; [`oracle`]: the true next line (the limit).
//! - [`scan`]: one simulated 2DOF scan; [`report`]: its MSE and per-line record.
//! - [`run`]: a scan end to end (settings, a learner in this process, images and report);
//!   [`error`]: what running can fail with.
//! - [`sweep`]: MSE against scan time over sources, surfaces and dips; [`reproduce`]: the paper's
//!   experiments; [`family`]: the family benchmark against previous line and the oracle;
//!   [`load`]: N simulated microscopes against one learner; [`primed`]: both dips, the second
//!   primed by the first's session.
#![warn(missing_docs)]
// `!(x > 0.0)` is how the configs reject NaN as well as non-positive values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod error;
pub mod esc;
pub mod family;
pub mod feedforward;
pub mod image;
pub mod learner;
pub mod load;
pub mod oracle;
pub mod plant;
pub mod primed;
pub mod report;
pub mod reproduce;
pub mod run;
pub mod scan;
pub mod source;
pub mod step;
pub mod surface;
pub mod sweep;
