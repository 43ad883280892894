//! Cloud file formats: sniffing, streaming decode and encode. May use `cloud`, never store/http/jobs.

pub mod image;
pub mod mesh;
pub mod ply;

use std::io::{Read, Write};

use crate::cloud::PointCloud;

/// A file format the service reads or writes.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, utoipa::ToSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum Format {
    /// PLY, binary little-endian on output.
    Ply,
    /// PLY, ascii on output.
    PlyAscii,
    /// PLY, binary big-endian on output.
    PlyBe,
}

impl Format {
    /// The canonical name used in metadata and `?format=`.
    pub fn as_str(self) -> &'static str {
        match self {
            Format::Ply => "ply",
            Format::PlyAscii => "ply-ascii",
            Format::PlyBe => "ply-be",
        }
    }

    pub fn parse(s: &str) -> Option<Format> {
        match s.to_ascii_lowercase().as_str() {
            "ply" | "ply-binary" | "ply-le" => Some(Format::Ply),
            "ply-ascii" => Some(Format::PlyAscii),
            "ply-be" => Some(Format::PlyBe),
            _ => None,
        }
    }

    pub fn media_type(self) -> &'static str {
        match self {
            Format::Ply | Format::PlyAscii | Format::PlyBe => "application/x-ply",
        }
    }

    pub fn extension(self) -> &'static str {
        match self {
            Format::Ply | Format::PlyAscii | Format::PlyBe => "ply",
        }
    }
}

/// Limits applied while decoding, checked before anything is allocated.
#[derive(Debug, Clone, Copy)]
pub struct DecodeLimits {
    /// Maximum number of points a cloud may hold.
    pub max_points: u64,
    /// Total body length when known up front (Content-Length, file size); lets a header that
    /// claims more data than the body holds be rejected before reading it.
    pub body_len: Option<u64>,
}

impl Default for DecodeLimits {
    fn default() -> Self {
        DecodeLimits {
            max_points: 500_000_000,
            body_len: None,
        }
    }
}

/// A decode error: what was wrong and where (line for text, byte offset for binary).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FormatError {
    /// The bytes are not any format we read.
    #[error("unsupported format: {0}")]
    Unsupported(String),
    /// The file is of a known format but malformed.
    #[error("{message}")]
    Malformed {
        message: String,
        /// 1-based line number, for text data.
        line: Option<u64>,
        /// 0-based byte offset, for binary data (and headers).
        byte: Option<u64>,
        /// What the decoder expected at that position.
        expected: Option<String>,
    },
    /// Structurally valid but over a configured limit (too many points).
    #[error("{0}")]
    TooLarge(String),
    #[error("i/o error: {0}")]
    Io(String),
}

/// Guesses the format from the first bytes of a file.
pub fn sniff(head: &[u8]) -> Option<Format> {
    if head.starts_with(b"ply") {
        Some(Format::Ply)
    } else {
        None
    }
}

/// The precise PLY encoding from the header's `format` line, when it is within `head`.
pub fn sniff_encoding(head: &[u8]) -> Option<Format> {
    if !head.starts_with(b"ply") {
        return None;
    }
    let text = String::from_utf8_lossy(head);
    let line = text
        .lines()
        .find(|l| l.trim_start().starts_with("format "))?;
    match line.split_whitespace().nth(1)? {
        "ascii" => Some(Format::PlyAscii),
        "binary_little_endian" => Some(Format::Ply),
        "binary_big_endian" => Some(Format::PlyBe),
        _ => None,
    }
}

/// Decodes a whole cloud from a reader, streaming. `format` comes from `sniff` or a `?format=` override;
/// any PLY variant reads every PLY encoding.
pub fn decode(
    format: Format,
    reader: impl Read,
    limits: DecodeLimits,
) -> Result<PointCloud, FormatError> {
    match format {
        Format::Ply | Format::PlyAscii | Format::PlyBe => ply::read(reader, limits),
    }
}

/// Encodes a cloud in the given format.
pub fn encode(format: Format, cloud: &PointCloud, writer: impl Write) -> std::io::Result<()> {
    match format {
        Format::Ply => ply::write(cloud, ply::Encoding::BinaryLittleEndian, writer),
        Format::PlyAscii => ply::write(cloud, ply::Encoding::Ascii, writer),
        Format::PlyBe => ply::write(cloud, ply::Encoding::BinaryBigEndian, writer),
    }
}
