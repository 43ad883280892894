//! PLY reader and writer (ascii, binary LE/BE, every scalar type, any elements), streaming.
//!
//! The reader keeps the `vertex` element (positions as f64, every other scalar property as a typed
//! field) and parses-and-skips every other element. It never allocates by what the header claims:
//! counts are checked against the limits and the known body length before the body is touched.

mod header;
pub(crate) mod input;
mod read;
mod read_mesh;
mod scalar;
mod write;

use std::io::Read;

use crate::cloud::{CloudMeta, LasMeta, Organized, ScalarType};
use crate::io::FormatError;

pub use read::{read, read_into};
pub use read_mesh::read_mesh;
pub use write::{StreamWriter, write, write_mesh};

/// PLY body encodings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    Ascii,
    BinaryLittleEndian,
    BinaryBigEndian,
}

impl Encoding {
    /// The keyword on the header's `format` line.
    pub fn keyword(self) -> &'static str {
        match self {
            Encoding::Ascii => "ascii",
            Encoding::BinaryLittleEndian => "binary_little_endian",
            Encoding::BinaryBigEndian => "binary_big_endian",
        }
    }

    fn from_keyword(s: &str) -> Option<Encoding> {
        match s {
            "ascii" => Some(Encoding::Ascii),
            "binary_little_endian" => Some(Encoding::BinaryLittleEndian),
            "binary_big_endian" => Some(Encoding::BinaryBigEndian),
            _ => None,
        }
    }
}

/// The shape of one property as declared in the header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PropertyKind {
    Scalar(ScalarType),
    /// A count of type `count`, then that many items of type `item`.
    List {
        count: ScalarType,
        item: ScalarType,
    },
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PropertyDef {
    pub name: String,
    pub kind: PropertyKind,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ElementDef {
    pub name: String,
    pub count: u64,
    pub properties: Vec<PropertyDef>,
    /// 1-based header line of the `element` declaration, for error messages.
    pub line: u64,
}

impl ElementDef {
    /// Bytes per binary record when no property is a list.
    pub fn fixed_size(&self) -> Option<usize> {
        self.properties
            .iter()
            .map(|p| match p.kind {
                PropertyKind::Scalar(t) => Some(t.size()),
                PropertyKind::List { .. } => None,
            })
            .sum()
    }

    /// The fewest bytes a binary record can take (lists empty): a safe lower bound for body checks.
    pub fn min_size(&self) -> u64 {
        self.properties
            .iter()
            .map(|p| match p.kind {
                PropertyKind::Scalar(t) | PropertyKind::List { count: t, .. } => t.size() as u64,
            })
            .sum()
    }
}

/// A parsed PLY header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Header {
    pub encoding: Encoding,
    pub version: String,
    pub comments: Vec<String>,
    pub obj_info: Vec<String>,
    pub elements: Vec<ElementDef>,
    /// Header length in bytes, i.e. the offset where the body starts.
    pub len: u64,
    /// Number of header lines, so ascii body lines can be numbered as in the file.
    pub lines: u64,
}

impl Header {
    pub fn element(&self, name: &str) -> Option<&ElementDef> {
        self.elements.iter().find(|e| e.name == name)
    }
}

/// Reads and validates just the header (e.g. to report counts without decoding the body).
pub fn read_header(reader: impl Read) -> Result<Header, FormatError> {
    let mut input = input::Input::new(reader);
    header::parse(&mut input, u64::MAX)
}

/// Parses a PLY scalar type name, accepting both spellings (`float` and `float32`, ...).
pub fn parse_type(s: &str) -> Option<ScalarType> {
    Some(match s {
        "char" | "int8" => ScalarType::I8,
        "uchar" | "uint8" => ScalarType::U8,
        "short" | "int16" => ScalarType::I16,
        "ushort" | "uint16" => ScalarType::U16,
        "int" | "int32" => ScalarType::I32,
        "uint" | "uint32" => ScalarType::U32,
        "float" | "float32" => ScalarType::F32,
        "double" | "float64" => ScalarType::F64,
        _ => return None,
    })
}

/// The classic PLY name of a type, which every PLY reader understands.
pub fn type_name(ty: ScalarType) -> &'static str {
    match ty {
        ScalarType::I8 => "char",
        ScalarType::U8 => "uchar",
        ScalarType::I16 => "short",
        ScalarType::U16 => "ushort",
        ScalarType::I32 => "int",
        ScalarType::U32 => "uint",
        ScalarType::F32 => "float",
        ScalarType::F64 => "double",
    }
}

/// `comment` lines recording what PLY has no keyword for, so a cloud stored as PLY (job results)
/// keeps its organized grid and LAS quantisation: `pointd organized W H`,
/// `pointd las scale SX SY SZ offset OX OY OZ format F version MAJOR.MINOR`.
pub fn meta_comments(meta: &CloudMeta) -> Vec<String> {
    let mut out = Vec::new();
    if let Some(o) = meta.organized {
        out.push(format!("pointd organized {} {}", o.width, o.height));
    }
    if let Some(v) = meta.viewpoint {
        let v: Vec<String> = v.iter().map(|x| format!("{x:?}")).collect();
        out.push(format!("pointd viewpoint {}", v.join(" ")));
    }
    if let Some(l) = meta.las {
        out.push(format!(
            "pointd las scale {:?} {:?} {:?} offset {:?} {:?} {:?} format {} version {}.{}",
            l.scale[0],
            l.scale[1],
            l.scale[2],
            l.offset[0],
            l.offset[1],
            l.offset[2],
            l.point_format,
            l.version.0,
            l.version.1
        ));
    }
    out
}

/// The metadata recorded by `meta_comments`; malformed or foreign comments are ignored.
pub fn parse_meta(comments: &[String], points: usize) -> CloudMeta {
    let mut meta = CloudMeta::default();
    for c in comments {
        let t: Vec<&str> = c.split_whitespace().collect();
        match t.as_slice() {
            ["pointd", "viewpoint", rest @ ..] if rest.len() == 7 => {
                let v: Vec<f64> = rest.iter().filter_map(|s| s.parse().ok()).collect();
                if let Ok(v) = <[f64; 7]>::try_from(v) {
                    meta.viewpoint = Some(v);
                }
            }
            ["pointd", "organized", w, h] => {
                if let (Ok(width), Ok(height)) = (w.parse::<u32>(), h.parse::<u32>()) {
                    // A grid that no longer matches the points would mislead PCD writers.
                    if width as usize * height as usize == points {
                        meta.organized = Some(Organized { width, height });
                    }
                }
            }
            [
                "pointd",
                "las",
                "scale",
                sx,
                sy,
                sz,
                "offset",
                ox,
                oy,
                oz,
                "format",
                f,
                "version",
                v,
            ] => {
                let num = |s: &str| s.parse::<f64>().ok().filter(|x| x.is_finite());
                let version = v
                    .split_once('.')
                    .and_then(|(a, b)| Some((a.parse().ok()?, b.parse().ok()?)));
                if let (
                    Some(sx),
                    Some(sy),
                    Some(sz),
                    Some(ox),
                    Some(oy),
                    Some(oz),
                    Ok(f),
                    Some(version),
                ) = (
                    num(sx),
                    num(sy),
                    num(sz),
                    num(ox),
                    num(oy),
                    num(oz),
                    f.parse::<u8>(),
                    version,
                ) && sx > 0.0
                    && sy > 0.0
                    && sz > 0.0
                    && f <= 10
                {
                    meta.las = Some(LasMeta {
                        scale: [sx, sy, sz],
                        offset: [ox, oy, oz],
                        point_format: f,
                        version,
                    });
                }
            }
            _ => {}
        }
    }
    meta
}

/// Builds a `FormatError::Malformed`.
pub(crate) fn malformed(
    message: impl Into<String>,
    line: Option<u64>,
    byte: Option<u64>,
    expected: impl Into<String>,
) -> FormatError {
    FormatError::Malformed {
        message: message.into(),
        line,
        byte,
        expected: Some(expected.into()),
    }
}

pub(crate) fn io_err(e: std::io::Error) -> FormatError {
    FormatError::Io(e.to_string())
}
