//! Per-type codecs (bytes in either order, ascii tokens) and the type-dispatch macros, so hot loops
//! are monomorphised per type and byte order and dispatch happens once per column, not per value.

use std::io::Write;

use crate::cloud::{FieldData, ScalarType};

pub(super) trait Scalar: Copy + 'static {
    const SIZE: usize;
    fn read<const BE: bool>(b: &[u8]) -> Self;
    fn put<const BE: bool>(self, out: &mut [u8]);
    fn to_f64(self) -> f64;
    fn parse_token(tok: &str) -> Option<Self>;
    fn format(self, out: &mut Vec<u8>);
}

/// The byte codec is shared; `$ops` (`int_ops` or `float_ops`) supplies the ascii side.
macro_rules! scalar {
    ($ops:ident: $($t:ty),*) => {$(
        impl Scalar for $t {
            const SIZE: usize = std::mem::size_of::<$t>();
            #[inline(always)]
            fn read<const BE: bool>(b: &[u8]) -> Self {
                let mut a = [0u8; std::mem::size_of::<$t>()];
                a.copy_from_slice(&b[..Self::SIZE]);
                if BE { <$t>::from_be_bytes(a) } else { <$t>::from_le_bytes(a) }
            }
            #[inline(always)]
            fn put<const BE: bool>(self, out: &mut [u8]) {
                let a = if BE { self.to_be_bytes() } else { self.to_le_bytes() };
                out[..Self::SIZE].copy_from_slice(&a);
            }
            #[inline(always)]
            fn to_f64(self) -> f64 {
                self as f64
            }
            fn parse_token(tok: &str) -> Option<Self> {
                $ops!(parse $t, tok)
            }
            fn format(self, out: &mut Vec<u8>) {
                $ops!(format self, out)
            }
        }
    )*};
}

macro_rules! int_ops {
    (parse $t:ty, $tok:expr) => {
        // Some writers print integers as `255.0`; accept them when exact and in range.
        $tok.parse::<$t>().ok().or_else(|| {
            let f: f64 = $tok.parse().ok()?;
            let ok = f.fract() == 0.0 && f >= <$t>::MIN as f64 && f <= <$t>::MAX as f64;
            ok.then_some(f as $t)
        })
    };
    (format $v:expr, $out:expr) => {{
        let _ = write!($out, "{}", $v);
    }};
}

macro_rules! float_ops {
    (parse $t:ty, $tok:expr) => {
        $tok.parse::<$t>().ok()
    };
    (format $v:expr, $out:expr) => {{
        // Display is the shortest repr that parses back to the same value; NaN keeps its sign.
        let _ = if $v.is_nan() {
            $out.write_all(if $v.is_sign_negative() {
                b"-nan"
            } else {
                b"nan"
            })
        } else {
            write!($out, "{}", $v)
        };
    }};
}

scalar!(int_ops: i8, u8, i16, u16, i32, u32);
scalar!(float_ops: f32, f64);

/// Runs `$body` with `$T` bound to the Rust type of a `ScalarType` value.
macro_rules! with_type {
    ($ty:expr, $T:ident => $body:expr) => {
        with_type!(@arms $ty, $T, $body; I8 i8, U8 u8, I16 i16, U16 u16, I32 i32, U32 u32, F32 f32, F64 f64)
    };
    (@arms $ty:expr, $T:ident, $body:expr; $($v:ident $t:ty),*) => {
        match $ty {
            $(ScalarType::$v => {
                type $T = $t;
                $body
            })*
        }
    };
}

/// Runs `$body` with `$v` bound to the typed vector inside a `FieldData`.
macro_rules! with_column {
    ($data:expr, $v:ident => $body:expr) => {
        with_column!(@arms $data, $v, $body; I8, U8, I16, U16, I32, U32, F32, F64)
    };
    (@arms $data:expr, $v:ident, $body:expr; $($variant:ident),*) => {
        match $data {
            $(FieldData::$variant($v) => $body,)*
        }
    };
}

pub(super) use {with_column, with_type};

/// Decodes one value of type `ty` from the front of `b`, widened to f64.
pub(super) fn read_f64<const BE: bool>(ty: ScalarType, b: &[u8]) -> f64 {
    with_type!(ty, T => T::read::<BE>(b).to_f64())
}

/// Parses an ascii token as type `ty`, widened to f64 (floats parse in their own width first, so a
/// `float` token rounds exactly as a 32-bit reader would).
pub(super) fn parse_f64(ty: ScalarType, tok: &str) -> Option<f64> {
    with_type!(ty, T => T::parse_token(tok).map(Scalar::to_f64))
}

/// Parses an ascii coordinate: a `float` or `double` token keeps the decimal's double value, as
/// Open3D and most readers do (rounding `512345.678` to f32 would move it by up to 3 cm, and
/// UTM northings by up to 0.25 m); integer types are parsed, and range-checked, as declared.
pub(super) fn parse_position(ty: ScalarType, tok: &str) -> Option<f64> {
    if ty.is_float() {
        f64::parse_token(tok)
    } else {
        parse_f64(ty, tok)
    }
}

/// Appends one value decoded from the front of `b` to a column, in the column's own type.
pub(super) fn push_bytes<const BE: bool>(col: &mut FieldData, b: &[u8]) {
    with_column!(col, v => v.push(Scalar::read::<BE>(b)))
}

/// Appends one parsed ascii token to a column; `false` if the token is not a value of its type.
pub(super) fn push_token(col: &mut FieldData, tok: &str) -> bool {
    with_column!(col, v => match Scalar::parse_token(tok) {
        Some(x) => {
            v.push(x);
            true
        }
        None => false,
    })
}
