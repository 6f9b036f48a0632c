//! The wire's enums by name and number, and [`wire_enum!`]: one table per enum of a program
//! (a domain enum), from which both directions of its mapping to the wire's enum are made.
//!
//! Every enum of the proto is a [`ProtoEnum`]: its number, its API name (prost's
//! `as_str_name`, e.g. `METHOD_FITC`) and the enum's own name for errors. The names on the wire
//! are these, written once, by the generated code.

use std::fmt;

/// An enum of the proto: what [`wire_enum!`]'s mappings need of it.
pub trait ProtoEnum: Copy + PartialEq + Into<i32> + TryFrom<i32> + 'static {
    /// The enum's name in the proto (`Method`), for the error an unknown number gets.
    const NAME: &'static str;

    /// The value's name in the proto (`METHOD_FITC`): the API's name of it.
    fn name(self) -> &'static str;

    /// The value's number on the wire.
    fn value(self) -> i32 {
        self.into()
    }
}

macro_rules! proto_enums {
    ($($e:ident),+ $(,)?) => {
        $(
            impl ProtoEnum for crate::$e {
                const NAME: &'static str = stringify!($e);

                fn name(self) -> &'static str {
                    self.as_str_name()
                }
            }
        )+
    };
}

proto_enums!(
    Dip,
    Method,
    KernelForm,
    GuardReason,
    FeedforwardPolicy,
    Predictor,
    PredictionKind,
    FitStatus,
    SessionState,
);

/// A number that is no value of its enum (or no value a mapping knows).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UnknownValue {
    /// The number received.
    pub value: i32,
    /// The proto enum it was meant as.
    pub name: &'static str,
}

impl fmt::Display for UnknownValue {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} is not a known {}", self.value, self.name)
    }
}

impl std::error::Error for UnknownValue {}

/// The domain value of wire number `v` by `table`: `Ok(None)` for `absent` (the wire's "not
/// set"), an error for a number that is no value of `P` or none the table maps.
pub fn lookup<D: Copy, P: ProtoEnum>(
    table: &[(D, P)],
    absent: Option<P>,
    v: i32,
) -> Result<Option<D>, UnknownValue> {
    let unknown = UnknownValue {
        value: v,
        name: P::NAME,
    };
    let p = P::try_from(v).map_err(|_| unknown)?;
    if absent == Some(p) {
        return Ok(None);
    }
    table
        .iter()
        .find(|(_, q)| *q == p)
        .map(|&(d, _)| Some(d))
        .ok_or(unknown)
}

/// Maps a program's enums to the wire's, one table each.
///
/// `wire_enum! { pub trait Wire; }` declares the mapping trait in the calling crate (a trait of
/// its own, so it may be implemented for enums of other crates); then each
/// `wire_enum! { impl Wire for Domain => proto::Enum { A => A, B => B } absent => Unspecified }`
/// is one enum's table. From it come `to_wire` (a `match`: every domain value must be in the
/// table, or the crate does not compile), `wire`, `wire_name` (the API name) and `from_wire`
/// (the table read backwards; the optional `absent` value decodes as `None`).
#[macro_export]
macro_rules! wire_enum {
    ($(#[$meta:meta])* $vis:vis trait $Trait:ident;) => {
        $(#[$meta])*
        $vis trait $Trait: Sized + Copy + 'static {
            /// The wire's enum.
            type Proto: $crate::ProtoEnum;
            /// Every domain value with its wire value.
            const TABLE: &'static [(Self, Self::Proto)];
            /// The wire value that means "not set" (decoded as `None`), if the domain has none.
            const ABSENT: Option<Self::Proto>;

            /// The wire value of `self`.
            fn to_wire(self) -> Self::Proto;

            /// The wire number of `self`.
            fn wire(self) -> i32 {
                $crate::ProtoEnum::value(self.to_wire())
            }

            /// The API's name of `self` (`METHOD_FITC`).
            fn wire_name(self) -> &'static str {
                $crate::ProtoEnum::name(self.to_wire())
            }

            /// The wire number of an optional value: `None` is the absent value (0 if none).
            fn wire_or_absent(v: Option<Self>) -> i32 {
                match v {
                    Some(d) => d.wire(),
                    None => Self::ABSENT.map_or(0, $crate::ProtoEnum::value),
                }
            }

            /// The domain value of wire number `v`; `Ok(None)` for the absent value.
            fn from_wire(v: i32) -> Result<Option<Self>, $crate::UnknownValue> {
                $crate::wire::lookup(Self::TABLE, Self::ABSENT, v)
            }
        }
    };
    (
        impl $Trait:ident for $domain:ty => $proto:ty {
            $($d:ident => $p:ident),+ $(,)?
        } $(absent => $a:ident)?
    ) => {
        impl $Trait for $domain {
            type Proto = $proto;
            const TABLE: &'static [(Self, $proto)] = &[$((Self::$d, <$proto>::$p)),+];
            const ABSENT: Option<$proto> = $crate::wire_enum!(@absent $proto $(, $a)?);

            fn to_wire(self) -> $proto {
                match self {
                    $(Self::$d => <$proto>::$p),+
                }
            }
        }
    };
    (@absent $proto:ty) => {
        None
    };
    (@absent $proto:ty, $a:ident) => {
        Some(<$proto>::$a)
    };
}

#[cfg(test)]
mod tests {

    #[derive(Debug, Clone, Copy, PartialEq)]
    enum Kind {
        Provisional,
        Refined,
    }

    wire_enum! { trait Wire; }
    wire_enum! {
        impl Wire for Kind => crate::PredictionKind {
            Provisional => Provisional,
            Refined => Refined,
        } absent => Unspecified
    }

    #[test]
    fn one_table_maps_both_ways_and_names_the_value() {
        assert_eq!(Kind::Refined.to_wire(), crate::PredictionKind::Refined);
        assert_eq!(Kind::Refined.wire(), 2);
        assert_eq!(Kind::Provisional.wire_name(), "PREDICTION_KIND_PROVISIONAL");
        assert_eq!(Kind::from_wire(1), Ok(Some(Kind::Provisional)));
        assert_eq!(Kind::from_wire(0), Ok(None));
        assert_eq!(Kind::wire_or_absent(None), 0);
        let e = Kind::from_wire(7).unwrap_err();
        assert_eq!(e.to_string(), "7 is not a known PredictionKind");
    }

    #[test]
    fn a_wire_value_the_table_lacks_is_unknown() {
        #[derive(Debug, Clone, Copy, PartialEq)]
        enum Live {
            Waiting,
        }
        wire_enum! {
            impl Wire for Live => crate::SessionState { Waiting => Waiting }
        }
        assert_eq!(Live::from_wire(1), Ok(Some(Live::Waiting)));
        assert_eq!(
            Live::from_wire(5).unwrap_err().to_string(),
            "5 is not a known SessionState"
        );
        assert_eq!(Live::wire_or_absent(None), 0);
    }
}
