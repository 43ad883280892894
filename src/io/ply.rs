//! PLY reader and writer (ascii, binary LE/BE, every scalar type, any elements), streaming.

use std::io::{Read, Write};

use crate::cloud::PointCloud;
use crate::io::{DecodeLimits, FormatError};

/// PLY body encodings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    Ascii,
    BinaryLittleEndian,
    BinaryBigEndian,
}

/// Reads the vertex element of a PLY file into a cloud.
pub fn read(_reader: impl Read, _limits: DecodeLimits) -> Result<PointCloud, FormatError> {
    Err(FormatError::Unsupported(
        "ply reader not written yet".into(),
    ))
}

/// Writes a cloud as PLY with every field.
pub fn write(_cloud: &PointCloud, _encoding: Encoding, _writer: impl Write) -> std::io::Result<()> {
    Err(std::io::Error::other("ply writer not written yet"))
}
