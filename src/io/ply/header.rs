//! PLY header parsing and validation; every error names the header line and its byte offset.

use std::io::Read;

use super::input::Input;
use super::{
    ElementDef, Encoding, Header, PropertyDef, PropertyKind, io_err, malformed, parse_type,
};
use crate::io::FormatError;
use crate::io::header_line::{HeaderLine, HeaderLines, Wording, keyword_and_rest};

/// Longest header line we accept.
const MAX_LINE: usize = 64 * 1024;
/// Largest header we accept.
const MAX_HEADER: u64 = 4 * 1024 * 1024;

static WORDING: Wording = Wording {
    max_line: MAX_LINE,
    max_header: MAX_HEADER,
    end: "end_header",
    over_header: |line| {
        format!("header line {line}: header is over {MAX_HEADER} bytes without end_header")
    },
    ends_early: |_, byte| {
        format!("unexpected end of data at byte {byte}: the header has no end_header line")
    },
    too_long: |line, byte| format!("header line {line} at byte {byte} is over {MAX_LINE} bytes"),
};

const TYPES: &str = "one of char uchar short ushort int uint float double \
                     (or int8 uint8 int16 uint16 int32 uint32 float32 float64)";

/// Parses the header, leaving `input` at the first body byte. A `vertex` count over `max_points` is
/// rejected as soon as its line is read.
pub(super) fn parse<R: Read>(input: &mut Input<R>, max_points: u64) -> Result<Header, FormatError> {
    check_magic(input)?;
    let mut declared = Declared {
        encoding: None,
        comments: Vec::new(),
        obj_info: Vec::new(),
        elements: Vec::new(),
        max_points,
    };
    let mut lines = HeaderLines::new(&WORDING);
    loop {
        let line = lines.next(input)?;
        let text = std::str::from_utf8(&line.bytes)
            .map_err(|_| {
                line.err(
                    format!("header line {} is not text", line.no),
                    "an ascii header line",
                )
            })?
            .trim_end_matches('\r');
        let (keyword, rest) = keyword_and_rest(text.split_ascii_whitespace());
        match keyword {
            "" => {}
            "ply" if line.no == 1 => {}
            "format" => declared.format(&line, text, &rest)?,
            "comment" => declared.comments.push(after_keyword(text)),
            "obj_info" => declared.obj_info.push(after_keyword(text)),
            "element" => declared.element(&line, text, &rest)?,
            "property" => declared.property(&line, text, &rest)?,
            "end_header" => return declared.end_header(&line, input.offset()),
            other => {
                return Err(line.err(
                    format!("header line {}: unknown keyword '{other}'", line.no),
                    "format, comment, obj_info, element, property or end_header",
                ));
            }
        }
    }
}

/// The body must start with `ply` and a line break or blank.
fn check_magic<R: Read>(input: &mut Input<R>) -> Result<(), FormatError> {
    let head = input.fill(5).map_err(io_err)?;
    let magic = &input.avail()[..head.min(4)];
    if magic.is_empty() {
        return Err(FormatError::Unsupported(
            "empty body: expected a PLY file starting with 'ply'".into(),
        ));
    }
    let is_ply = magic.starts_with(b"ply")
        && magic
            .get(3)
            .is_none_or(|b| matches!(b, b'\n' | b'\r' | b' ' | b'\t'));
    if !is_ply {
        return Err(FormatError::Unsupported(
            "not a PLY file: it does not start with 'ply'".into(),
        ));
    }
    Ok(())
}

/// What the header lines read so far declare.
struct Declared {
    encoding: Option<(Encoding, String)>,
    comments: Vec<String>,
    obj_info: Vec<String>,
    elements: Vec<ElementDef>,
    max_points: u64,
}

impl Declared {
    fn format(&mut self, line: &HeaderLine, text: &str, rest: &[&str]) -> Result<(), FormatError> {
        let no = line.no;
        if self.encoding.is_some() || !self.elements.is_empty() {
            return Err(line.err(
                format!("header line {no}: unexpected second 'format' line: '{text}'"),
                "one format line, before the elements",
            ));
        }
        let [enc, version] = rest[..] else {
            return Err(line.err(
                format!("header line {no}: bad format line '{text}'"),
                "format <ascii|binary_little_endian|binary_big_endian> 1.0",
            ));
        };
        let Some(enc) = Encoding::from_keyword(enc) else {
            return Err(line.err(
                format!("header line {no}: unknown PLY format '{enc}'"),
                "ascii, binary_little_endian or binary_big_endian",
            ));
        };
        if !(version == "1" || version.starts_with("1.")) {
            return Err(line.err(
                format!("header line {no}: unsupported PLY version '{version}'"),
                "version 1.0",
            ));
        }
        self.encoding = Some((enc, version.to_string()));
        Ok(())
    }

    fn element(&mut self, line: &HeaderLine, text: &str, rest: &[&str]) -> Result<(), FormatError> {
        let no = line.no;
        let [name, count] = rest[..] else {
            return Err(line.err(
                format!("header line {no}: bad element line '{text}'"),
                "element <name> <count>",
            ));
        };
        let Ok(count) = count.parse::<u64>() else {
            return Err(line.err(
                format!("header line {no}: element count '{count}' is not a non-negative integer"),
                "element <name> <count>",
            ));
        };
        if name == "vertex" && count > self.max_points {
            return Err(FormatError::TooLarge(format!(
                "header line {no} '{text}' claims {count} points, over the limit of {}",
                self.max_points
            )));
        }
        if self.elements.iter().any(|e| e.name == name) {
            return Err(line.err(
                format!("header line {no}: element '{name}' is declared twice"),
                "distinct element names",
            ));
        }
        self.elements.push(ElementDef {
            name: name.to_string(),
            count,
            properties: Vec::new(),
            line: no,
        });
        Ok(())
    }

    fn property(
        &mut self,
        line: &HeaderLine,
        text: &str,
        rest: &[&str],
    ) -> Result<(), FormatError> {
        let no = line.no;
        let Some(element) = self.elements.last_mut() else {
            return Err(line.err(
                format!("header line {no}: property before any element: '{text}'"),
                "an element line before its properties",
            ));
        };
        let (kind, name) = match rest[..] {
            ["list", count, item, name] => {
                let (Some(count), Some(item)) = (parse_type(count), parse_type(item)) else {
                    return Err(line.err(
                        format!("header line {no}: unknown type in list property '{text}'"),
                        TYPES,
                    ));
                };
                (PropertyKind::List { count, item }, name)
            }
            [ty, name] if ty != "list" => {
                let Some(ty) = parse_type(ty) else {
                    return Err(line.err(
                        format!("header line {no}: unknown property type '{ty}'"),
                        TYPES,
                    ));
                };
                (PropertyKind::Scalar(ty), name)
            }
            _ => {
                return Err(line.err(
                    format!("header line {no}: bad property line '{text}'"),
                    "property <type> <name> or property list <count type> <item type> <name>",
                ));
            }
        };
        if element.properties.iter().any(|p| p.name == name) {
            return Err(line.err(
                format!(
                    "header line {no}: property '{name}' appears twice in element '{}'",
                    element.name
                ),
                "distinct property names",
            ));
        }
        element.properties.push(PropertyDef {
            name: name.to_string(),
            kind,
        });
        Ok(())
    }

    /// The finished header; `len` is where the body starts.
    fn end_header(self, line: &HeaderLine, len: u64) -> Result<Header, FormatError> {
        let no = line.no;
        let Some((encoding, version)) = self.encoding else {
            return Err(line.err(
                format!("header line {no}: end_header before any format line"),
                "format <ascii|binary_little_endian|binary_big_endian> 1.0",
            ));
        };
        if line.ends_input && encoding != Encoding::Ascii {
            return Err(line.err(
                format!("header line {no}: end_header is not followed by a newline"),
                "end_header and a newline",
            ));
        }
        let header = Header {
            encoding,
            version,
            comments: self.comments,
            obj_info: self.obj_info,
            elements: self.elements,
            len,
            lines: no,
        };
        check_vertex(&header)?;
        Ok(header)
    }
}

fn after_keyword(line: &str) -> String {
    line.split_once([' ', '\t'])
        .map(|(_, rest)| rest.to_string())
        .unwrap_or_default()
}

/// A cloud needs a vertex element with scalar x, y and z.
fn check_vertex(header: &Header) -> Result<(), FormatError> {
    let Some(vertex) = header.element("vertex") else {
        return Err(malformed(
            format!(
                "header line {}: the header declares no 'vertex' element",
                header.lines
            ),
            Some(header.lines),
            Some(header.len),
            "element vertex <count> with properties x, y, z",
        ));
    };
    for axis in ["x", "y", "z"] {
        match vertex.properties.iter().find(|p| p.name == axis) {
            Some(PropertyDef {
                kind: PropertyKind::Scalar(_),
                ..
            }) => {}
            found => {
                let what = if found.is_some() {
                    "is a list"
                } else {
                    "is missing"
                };
                return Err(malformed(
                    format!(
                        "header line {}: vertex property '{axis}' {what}",
                        vertex.line
                    ),
                    Some(vertex.line),
                    None,
                    "scalar vertex properties x, y and z",
                ));
            }
        }
    }
    Ok(())
}
