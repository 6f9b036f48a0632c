//! Gaussian-process maths for the feedforward of the SQDM 2DOF controller.
//!
//! Everything here is pure: matrices in, results out; no tokio, no I/O, no global state, and
//! Cargo enforces it (this crate depends on faer, rand and thiserror only). The server crate
//! re-exports it as `sqdm_learner::gp`. The session layer calls [`model::condition`] (posterior
//! at fixed hyperparameters, for the provisional prediction) and [`model::fit`] (CG on the
//! hyperparameters within a budget, for the refined one).
//!
//! Conventions: inputs are `n x d` matrices (rows are points, d = 2 for tip positions (x, y));
//! positive hyperparameters live in log space; NLML means negative log marginal likelihood plus
//! `-log p(theta)` of the priors.
//!
//! # Layers
//! Each module imports only from the layers below it (`use super::...` arrows form a DAG):
//! ```text
//! model                              the dispatcher: Method -> &dyn GpMethod
//! exact fitc ssgpr kron sod          the methods (sod -> exact: SoD is the exact GP on a subset;
//!                                    no other arrow between methods)
//! method  incremental  lagfit        the GpMethod trait; the IncrementalModel trait and the
//!                                    sliding Window its models share; fits with log tau learned
//! minimize  kernel  lag              CG + the hyperparameter driver; the SE kernel, jitter, start;
//!                                    the ESC's lag as an observation operator
//! spec                               ModelSpec -> CheckedSpec
//! prior                              priors on the flat parameter vector
//! cholupdate                         one-pass rank-one/two changes of a Cholesky factor
//! types  linalg                      shared data types + Posterior; Cholesky, log-det, constants
//! error                              GpError: never a panic
//! ```
#![warn(missing_docs)]

mod cholupdate;
pub mod error;
pub mod exact;
pub mod fitc;
pub mod incremental;
pub mod kernel;
pub mod kron;
pub mod lag;
pub mod lagfit;
mod linalg;
pub mod method;
pub mod minimize;
pub mod model;
pub mod prior;
pub mod sod;
pub mod spec;
pub mod ssgpr;
pub mod types;

pub use error::{GpError, Result};
