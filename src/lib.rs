//! sqdm-learner: learns online what a scanning quantum dot microscope will see on its next scan
//! line, so the 2DOF controller's feedforward can be a Gaussian-process prediction.
//!
//! # Layout
//! Floors, bottom up; each module uses only the floors below it (no circles).
//! - [`gp`]: pure maths, the `sqdm-gp` crate (`gp/`, faer + rand only, so Cargo enforces it):
//!   kernels, exact GP, FITC, SSGPR (each with its pixel-by-pixel sliding window, one
//!   `IncrementalModel`: `IncrementalExact`, `IncrementalFitc`, `IncrementalSsgpr`), Kronecker,
//!   subset-of-data policies, the CG optimiser. Matrices in, results out: no async, no I/O.
//! - [`session`]: one scan's learner as a plain state machine, in domain types only, with its own
//!   [`session::SessionError`]: `config` (config as asked for, defaults, limits), `spec` (config
//!   as run), `line` (line checks), `outcome` (predictions, line and fit outcomes, the
//!   `SessionInfo` view), `conditioning` (the hyperparameters an active set is conditioned at),
//!   `evolving` (the evolving GP's scan-long set), `fit` (the fit job and the fit state),
//!   `forecast` (the feedforward policy: per line the GP, the previous line or linear
//!   extrapolation, by their one-line-ahead errors, on lines with the ESC's lag undone when the
//!   client gave it), `pixels/` (the pixelwise path, one file a job: model dispatch, chunk checks,
//!   window sync, off-lock rebuilds), `rate` (the one token bucket), `machine` (the `Session`, composing the parts, each of which owns
//!   its state). No async, no I/O, no proto (only the API's names of its enums, through
//!   `proto::wire`).
//! - [`proto`]: the wire. The `sqdm-proto` crate (`proto/`: the generated types of
//!   `proto/sqdm/learner/v1/learner.proto`, the affinity header, the table-driven enum
//!   mapping), `proto::wire` (the GP's enums' tables) and `proto::convert`, the one mapping
//!   between the wire and the session's types (used by the gRPC adapter and the disk store).
//!
//! The typed client (`LearnerSession`) is the `sqdm-learner-client` crate (`learner-client/`),
//! which builds on `sqdm-proto` alone.
//! - [`store`]: persistence behind the `Store` trait (commit a line before acknowledging it):
//!   in memory, or on disk (redb, `--data-dir`, prost records; first-format files migrated at
//!   open) so sessions survive a crash.
//! - [`metrics`]: the server's own (non-global) Prometheus recorder and its metrics.
//! - [`service`]: the session registry, tokens, limits, each session's stream of
//!   `StreamEvent`s and the fit scheduling behind it (a pool of low-priority worker threads
//!   taking fits earliest deadline first, one fit per session, coalesced; ordering guarantees in
//!   `service::stream`; the deadline policy, with its injectable clock, in `service::deadline`),
//!   idle eviction, `Predict`. Domain types in and out; no tonic, no proto.
//! - [`live`]: watching a scan in a browser: `live::feed`, the per-session feed the service
//!   publishes lines, predictions, fits and pixel chunks to (bounded, never waited on), and
//!   `live::page`, the HTTP side's live page, index and server-sent events (an adapter).
//! - [`image`]: the PNG rendering of a scan so far with the predicted next line.
//! - [`gsf`]: Gwyddion Simple Field files (the scan so far for SPM software; the client's
//!   exports and surface files).
//! - Adapters: [`grpc`] (the `Learner` gRPC service, the Scan stream driver; the only place
//!   `StreamEvent`s become `ScanResponse`s and errors become `Status`es), [`http`] (axum:
//!   `/healthz`, `/readyz`, `/metrics`, JSON and PNG session views serialised from domain
//!   types), [`auth`] (API keys, sessions per key, rate limits, the redacting `Secret`), [`tls`]
//!   (rustls on the gRPC listener from PEM files).
//! - [`server`]: `start(ServeConfig)` assembles gRPC (+ health, reflection) and HTTP; graceful
//!   shutdown. `main.rs`: the `sqdm-learner serve` binary.
//! - [`cli`]: what both binaries print when they fail (one paragraph, each cause once).
#![warn(missing_docs)]

pub mod auth;
pub mod cli;
pub use sqdm_gp as gp;
pub mod grpc;
pub mod gsf;
pub mod http;
pub mod image;
pub mod live;
pub mod metrics;
pub mod proto;
pub mod server;
pub mod service;
pub mod session;
pub mod store;
pub mod tls;
