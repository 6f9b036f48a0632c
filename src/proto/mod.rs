//! The wire: the generated types of `proto/sqdm/learner/v1/learner.proto` and, in [`convert`],
//! their mapping to the session's domain types. Both edges that speak protobuf use it: the gRPC
//! adapter and the disk store (which keeps configs as encoded `SessionConfig`s).

#[allow(missing_docs, clippy::all)]
mod generated {
    tonic::include_proto!("sqdm.learner.v1");
}
pub use generated::*;

pub mod codec;
pub mod convert;

/// The encoded file descriptor set, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    tonic::include_file_descriptor_set!("sqdm_learner_descriptor");
