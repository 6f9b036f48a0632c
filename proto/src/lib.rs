//! The sqdm-learner wire: the types generated from `sqdm/learner/v1/learner.proto` (beside this
//! crate's manifest), the gRPC codec they use, the affinity header a deployment routes by, and
//! [`wire_enum!`], the one table-driven mapping between the wire's enums and a program's own.
//!
//! The server and the client crate both build on it; it holds no server code, so a client
//! compiles the wire without the server's dependencies.
#![warn(missing_docs)]

#[allow(missing_docs, clippy::all)]
mod generated {
    tonic::include_proto!("sqdm.learner.v1");
}
pub use generated::*;

pub mod codec;
pub mod wire;

pub use wire::{ProtoEnum, UnknownValue};

/// The encoded file descriptor set, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    tonic::include_file_descriptor_set!("sqdm_learner_descriptor");

/// The gRPC metadata key that carries a session's affinity key: a client sends it on every call
/// of a session (and on CreateSession, where it becomes the session id), and a Kubernetes/Envoy
/// deployment routes by it to the session's replica.
pub const AFFINITY_HEADER: &str = "x-sqdm-session-id";
