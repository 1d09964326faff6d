//! The recorded byte form of bus messages: little-endian, fields in declaration order, no
//! padding, independent of the in-memory `#[repr(C)]` layout.
//!
//! Each message type describes itself ([`FieldSpec`]) with Python `struct` format codes, so that
//! any tool can decode a recording from the schema stored in the file (see `docs/recording.md`).

use serde::Serialize;

/// A recorded message could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// The message is shorter than its type's fixed size.
    #[error("{type_name}: message truncated: needs {needed} more bytes at byte {at}")]
    Truncated {
        /// The message type.
        type_name: &'static str,
        /// Byte offset where the data ran out.
        at: usize,
        /// Bytes still needed.
        needed: usize,
    },
    /// The message is longer than its type's fixed size.
    #[error("{type_name}: {extra} unexpected bytes after the end of the message")]
    TrailingBytes {
        /// The message type.
        type_name: &'static str,
        /// Bytes left over.
        extra: usize,
    },
}

/// How one field is laid out in the recorded form.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct FieldSpec {
    /// Field name, with its unit (`x_m`, `t_event_ns`).
    pub name: &'static str,
    /// Python `struct` format codes of the field (`d`, `9d`, or the expansion of a nested type).
    pub format: String,
    /// For an array: its length.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub count: Option<usize>,
    /// For a nested type (or an array of one): its fields.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub fields: Vec<FieldSpec>,
}

/// A value with a fixed little-endian recorded form.
pub trait WireField: Sized {
    /// Bytes of the recorded form.
    const WIRE_LEN: usize;
    /// Appends the Python `struct` format codes of this type.
    fn format(out: &mut String);
    /// Appends the recorded bytes.
    fn put(&self, out: &mut Vec<u8>);
    /// Reads a value from the front of `b`, advancing it. `at` is the offset of `b` in the
    /// whole message, for error messages.
    fn take(b: &mut &[u8], at: &mut usize, type_name: &'static str) -> Result<Self, WireError>;
    /// Whether every floating-point number in the value is finite (no NaN, no ∞): what a
    /// publisher checks before anything goes on the bus.
    fn is_finite(&self) -> bool {
        true
    }
    /// The name of the first field holding a NaN or ∞, if any (for the error).
    fn first_non_finite(&self) -> Option<&'static str> {
        None
    }
    /// The description of a field of this type called `name`.
    fn spec(name: &'static str) -> FieldSpec {
        let mut format = String::new();
        Self::format(&mut format);
        FieldSpec {
            name,
            format,
            count: None,
            fields: Vec::new(),
        }
    }
}

fn take_bytes<const N: usize>(
    b: &mut &[u8],
    at: &mut usize,
    type_name: &'static str,
) -> Result<[u8; N], WireError> {
    let Some((head, rest)) = b.split_first_chunk::<N>() else {
        return Err(WireError::Truncated {
            type_name,
            at: *at,
            needed: N - b.len(),
        });
    };
    *b = rest;
    *at += N;
    Ok(*head)
}

macro_rules! wire_primitive {
    ($($ty:ty => $code:literal $(, finite: $finite:path)?);* $(;)?) => {$(
        impl WireField for $ty {
            const WIRE_LEN: usize = std::mem::size_of::<$ty>();
            fn format(out: &mut String) {
                out.push_str($code);
            }
            fn put(&self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_le_bytes());
            }
            fn take(b: &mut &[u8], at: &mut usize, type_name: &'static str) -> Result<Self, WireError> {
                Ok(<$ty>::from_le_bytes(take_bytes(b, at, type_name)?))
            }
            $(
                fn is_finite(&self) -> bool {
                    $finite(*self)
                }
            )?
        }
    )*};
}

wire_primitive!(
    u8 => "B"; u16 => "H"; u32 => "I"; u64 => "Q"; i32 => "i"; i64 => "q";
    f32 => "f", finite: f32::is_finite; f64 => "d", finite: f64::is_finite;
);

impl<T: WireField + Copy + Default, const N: usize> WireField for [T; N] {
    const WIRE_LEN: usize = N * T::WIRE_LEN;
    fn format(out: &mut String) {
        let mut one = String::new();
        T::format(&mut one);
        if one.len() == 1 {
            out.push_str(&format!("{N}{one}"));
        } else {
            for _ in 0..N {
                out.push_str(&one);
            }
        }
    }
    fn put(&self, out: &mut Vec<u8>) {
        for v in self {
            v.put(out);
        }
    }
    fn is_finite(&self) -> bool {
        self.iter().all(WireField::is_finite)
    }
    fn take(b: &mut &[u8], at: &mut usize, type_name: &'static str) -> Result<Self, WireError> {
        let mut a = [T::default(); N];
        for v in &mut a {
            *v = T::take(b, at, type_name)?;
        }
        Ok(a)
    }
    fn spec(name: &'static str) -> FieldSpec {
        let mut spec = T::spec(name);
        spec.format.clear();
        Self::format(&mut spec.format);
        spec.count = Some(N);
        spec
    }
}

/// A whole message type: a named struct of [`WireField`]s.
pub trait Wire: WireField {
    /// The stable type name, shared with the bus (`agvloc.VisionPose`).
    const TYPE_NAME: &'static str;
    /// The layout of every field, in order.
    fn fields() -> Vec<FieldSpec>;
    /// The recorded bytes of this value.
    fn to_wire(&self) -> Vec<u8> {
        let mut out = Vec::new();
        self.put(&mut out);
        out
    }
    /// Decodes exactly one value from `bytes`.
    fn from_wire(bytes: &[u8]) -> Result<Self, WireError> {
        let mut b = bytes;
        let mut at = 0;
        let v = Self::take(&mut b, &mut at, Self::TYPE_NAME)?;
        if !b.is_empty() {
            return Err(WireError::TrailingBytes {
                type_name: Self::TYPE_NAME,
                extra: b.len(),
            });
        }
        Ok(v)
    }
    /// The Python `struct` format of the whole message, with its byte-order mark (`<…`).
    fn struct_format() -> String {
        let mut s = String::from("<");
        Self::format(&mut s);
        s
    }
}

/// Defines a `#[repr(C)]` bus payload and its recorded form in one place, so that the struct,
/// its byte layout and its schema cannot disagree.
#[macro_export]
#[doc(hidden)]
macro_rules! wire_struct {
    (
        $(#[$meta:meta])*
        pub struct $name:ident as $type_name:tt {
            $( $(#[$fmeta:meta])* pub $field:ident : $ty:ty ),* $(,)?
        }
    ) => {
        $(#[$meta])*
        #[repr(C)]
        #[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, serde::Serialize)]
        #[type_name($type_name)]
        pub struct $name {
            $( $(#[$fmeta])* pub $field: $ty, )*
        }

        impl $crate::wire::WireField for $name {
            const WIRE_LEN: usize = 0 $( + <$ty as $crate::wire::WireField>::WIRE_LEN )*;
            fn format(out: &mut String) {
                $( <$ty as $crate::wire::WireField>::format(out); )*
            }
            fn put(&self, out: &mut Vec<u8>) {
                $( $crate::wire::WireField::put(&self.$field, out); )*
            }
            fn is_finite(&self) -> bool {
                true $( && $crate::wire::WireField::is_finite(&self.$field) )*
            }
            fn first_non_finite(&self) -> Option<&'static str> {
                $(
                    if !$crate::wire::WireField::is_finite(&self.$field) {
                        return Some(
                            $crate::wire::WireField::first_non_finite(&self.$field)
                                .unwrap_or(stringify!($field)),
                        );
                    }
                )*
                None
            }
            fn take(
                b: &mut &[u8],
                at: &mut usize,
                type_name: &'static str,
            ) -> Result<Self, $crate::wire::WireError> {
                Ok(Self {
                    $( $field: $crate::wire::WireField::take(b, at, type_name)?, )*
                })
            }
            fn spec(name: &'static str) -> $crate::wire::FieldSpec {
                let mut format = String::new();
                <Self as $crate::wire::WireField>::format(&mut format);
                $crate::wire::FieldSpec {
                    name,
                    format,
                    count: None,
                    fields: <Self as $crate::wire::Wire>::fields(),
                }
            }
        }

        impl $crate::wire::Wire for $name {
            const TYPE_NAME: &'static str = $type_name;
            fn fields() -> Vec<$crate::wire::FieldSpec> {
                vec![ $( <$ty as $crate::wire::WireField>::spec(stringify!($field)), )* ]
            }
        }
    };
}
