//! The wire: the `sqdm-proto` crate's generated types of `proto/sqdm/learner/v1/learner.proto`,
//! re-exported, and their mapping to the domain types: [`wire`] (the mapping trait, and the
//! tables of the GP's enums) and [`convert`] (the session's enums and messages). Both edges that
//! speak protobuf use it: the gRPC adapter and the disk store (which keeps configs as encoded
//! `SessionConfig`s).

pub use sqdm_proto::*;

pub mod convert;
pub mod wire;
