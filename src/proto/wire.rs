//! [`Wire`]: the mapping of the program's enums to the wire's, one table per enum (made by
//! [`sqdm_proto::wire_enum!`]), and the tables of the GP's enums. The session's enums have
//! theirs in [`convert`](super::convert); the session names a method by [`Wire::wire_name`].

use crate::gp::types::{KernelForm, Method};

sqdm_proto::wire_enum! {
    /// A domain enum with its wire enum: `to_wire`, `wire_name` (the API's name, as the
    /// generated `as_str_name`) and `from_wire`, all from one table.
    pub trait Wire;
}

sqdm_proto::wire_enum! {
    impl Wire for Method => sqdm_proto::Method {
        Fitc => Fitc,
        Ssgpr => Ssgpr,
        Exact => Exact,
        SodSlidingWindow => SodSlidingWindow,
        SodEvolving => SodEvolving,
        SodClustered => SodClustered,
        Kronecker => Kronecker,
    } absent => Unspecified
}

sqdm_proto::wire_enum! {
    impl Wire for KernelForm => sqdm_proto::KernelForm {
        Isotropic => Isotropic,
        Ard => Ard,
    } absent => Unspecified
}
