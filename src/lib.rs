//! sqdm-learner: learns online what a scanning quantum dot microscope will see on its next scan
//! line, so the 2DOF controller's feedforward can be a Gaussian-process prediction.
//!
//! # Layout
//! - [`gp`]: pure maths. Kernels, exact GP, FITC, SSGPR, Kronecker, subset-of-data policies, the
//!   CG optimiser. Matrices in, results out: no async, no I/O.
//! - [`proto`]: the generated gRPC types of `proto/sqdm/learner/v1/learner.proto`.
//! - [`session`]: one scan's learner as a plain state machine (config validation, lines, active
//!   set, provisional and refined predictions). No async, no I/O.
//! - [`service`]: the session registry, tokens, limits, fit scheduling on a pool of worker
//!   threads (one fit per session, coalesced), idle eviction. Transport-agnostic.
//! - [`store`]: persistence behind the `Store` trait (commit a line before acknowledging it):
//!   in memory, or on disk (redb, `--data-dir`) so sessions survive a crash.
//! - [`auth`]: API keys, sessions per key, rate limits, the redacting `Secret`.
//! - [`tls`]: rustls on the gRPC listener from PEM files.
//! - [`grpc`]: the `Learner` gRPC service and the Scan stream driver.
//! - [`http`]: axum routes: `/healthz`, `/readyz`, `/metrics`, JSON and PNG session views.
//! - [`metrics`]: the server's own (non-global) Prometheus recorder and its metrics.
//! - [`image`]: the PNG rendering of a scan so far with the predicted next line.
//! - [`server`]: `start(ServeConfig)` assembles gRPC (+ health, reflection) and HTTP; graceful
//!   shutdown.
#![warn(missing_docs)]

pub mod auth;
pub mod gp;
pub mod grpc;
pub mod http;
pub mod image;
pub mod metrics;
pub mod proto;
pub mod server;
pub mod service;
pub mod session;
pub mod store;
pub mod tls;
