//! PLY header parsing and validation; every error names the header line and its byte offset.

use std::io::Read;

use super::input::{Input, Line};
use super::{
    ElementDef, Encoding, Header, PropertyDef, PropertyKind, io_err, malformed, parse_type,
};
use crate::io::FormatError;

/// Longest header line we accept; real headers have short lines, garbage may have none.
const MAX_LINE: usize = 64 * 1024;
/// Largest header we accept, so a stream of comment lines cannot run forever.
const MAX_HEADER: u64 = 4 * 1024 * 1024;

const TYPES: &str = "one of char uchar short ushort int uint float double \
                     (or int8 uint8 int16 uint16 int32 uint32 float32 float64)";

/// Parses the header, leaving `input` at the first body byte. A `vertex` count over `max_points` is
/// rejected as soon as its line is read.
pub(super) fn parse<R: Read>(input: &mut Input<R>, max_points: u64) -> Result<Header, FormatError> {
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

    let mut encoding: Option<(Encoding, String)> = None;
    let mut comments = Vec::new();
    let mut obj_info = Vec::new();
    let mut elements: Vec<ElementDef> = Vec::new();
    let mut line_no = 0u64;
    loop {
        let start = input.offset();
        line_no += 1;
        let err =
            |msg: String, expected: &str| malformed(msg, Some(line_no), Some(start), expected);
        if start > MAX_HEADER {
            return Err(err(
                format!(
                    "header line {line_no}: header is over {MAX_HEADER} bytes without end_header"
                ),
                "end_header",
            ));
        }
        let (content, total) = match input.line(MAX_LINE).map_err(io_err)? {
            Line::Found { content, total } => (content, total),
            Line::Eof => {
                return Err(err(
                    format!(
                        "unexpected end of data at byte {start}: the header has no end_header line"
                    ),
                    "end_header",
                ));
            }
            Line::TooLong => {
                return Err(err(
                    format!("header line {line_no} at byte {start} is over {MAX_LINE} bytes"),
                    "a header line",
                ));
            }
        };
        let text = std::str::from_utf8(&input.avail()[..content])
            .map_err(|_| {
                err(
                    format!("header line {line_no} is not text"),
                    "an ascii header line",
                )
            })?
            .trim_end_matches('\r')
            .to_string();
        let at_eof_without_newline = content == total;
        input.consume(total);

        let mut words = text.split_ascii_whitespace();
        let keyword = words.next().unwrap_or("");
        let rest: Vec<&str> = words.collect();
        match keyword {
            "" => {}
            "ply" if line_no == 1 => {}
            "format" => {
                if encoding.is_some() || !elements.is_empty() {
                    return Err(err(
                        format!("header line {line_no}: unexpected second 'format' line: '{text}'"),
                        "one format line, before the elements",
                    ));
                }
                let [enc, version] = rest[..] else {
                    return Err(err(
                        format!("header line {line_no}: bad format line '{text}'"),
                        "format <ascii|binary_little_endian|binary_big_endian> 1.0",
                    ));
                };
                let Some(enc) = Encoding::from_keyword(enc) else {
                    return Err(err(
                        format!("header line {line_no}: unknown PLY format '{enc}'"),
                        "ascii, binary_little_endian or binary_big_endian",
                    ));
                };
                if !(version == "1" || version.starts_with("1.")) {
                    return Err(err(
                        format!("header line {line_no}: unsupported PLY version '{version}'"),
                        "version 1.0",
                    ));
                }
                encoding = Some((enc, version.to_string()));
            }
            "comment" => comments.push(after_keyword(&text)),
            "obj_info" => obj_info.push(after_keyword(&text)),
            "element" => {
                let [name, count] = rest[..] else {
                    return Err(err(
                        format!("header line {line_no}: bad element line '{text}'"),
                        "element <name> <count>",
                    ));
                };
                let Ok(count) = count.parse::<u64>() else {
                    return Err(err(
                        format!(
                            "header line {line_no}: element count '{count}' is not a non-negative integer"
                        ),
                        "element <name> <count>",
                    ));
                };
                if name == "vertex" && count > max_points {
                    return Err(FormatError::TooLarge(format!(
                        "header line {line_no} '{text}' claims {count} points, over the limit of {max_points}"
                    )));
                }
                if elements.iter().any(|e| e.name == name) {
                    return Err(err(
                        format!("header line {line_no}: element '{name}' is declared twice"),
                        "distinct element names",
                    ));
                }
                elements.push(ElementDef {
                    name: name.to_string(),
                    count,
                    properties: Vec::new(),
                    line: line_no,
                });
            }
            "property" => {
                let Some(element) = elements.last_mut() else {
                    return Err(err(
                        format!("header line {line_no}: property before any element: '{text}'"),
                        "an element line before its properties",
                    ));
                };
                let (kind, name) = match rest[..] {
                    ["list", count, item, name] => {
                        let (Some(count), Some(item)) = (parse_type(count), parse_type(item))
                        else {
                            return Err(err(
                                format!(
                                    "header line {line_no}: unknown type in list property '{text}'"
                                ),
                                TYPES,
                            ));
                        };
                        (PropertyKind::List { count, item }, name)
                    }
                    [ty, name] if ty != "list" => {
                        let Some(ty) = parse_type(ty) else {
                            return Err(err(
                                format!("header line {line_no}: unknown property type '{ty}'"),
                                TYPES,
                            ));
                        };
                        (PropertyKind::Scalar(ty), name)
                    }
                    _ => {
                        return Err(err(
                            format!("header line {line_no}: bad property line '{text}'"),
                            "property <type> <name> or property list <count type> <item type> <name>",
                        ));
                    }
                };
                if element.properties.iter().any(|p| p.name == name) {
                    return Err(err(
                        format!(
                            "header line {line_no}: property '{name}' appears twice in element '{}'",
                            element.name
                        ),
                        "distinct property names",
                    ));
                }
                element.properties.push(PropertyDef {
                    name: name.to_string(),
                    kind,
                });
            }
            "end_header" => {
                let Some((encoding, version)) = encoding else {
                    return Err(err(
                        format!("header line {line_no}: end_header before any format line"),
                        "format <ascii|binary_little_endian|binary_big_endian> 1.0",
                    ));
                };
                if at_eof_without_newline && encoding != Encoding::Ascii {
                    return Err(err(
                        format!("header line {line_no}: end_header is not followed by a newline"),
                        "end_header and a newline",
                    ));
                }
                let header = Header {
                    encoding,
                    version,
                    comments,
                    obj_info,
                    elements,
                    len: input.offset(),
                    lines: line_no,
                };
                check_vertex(&header)?;
                return Ok(header);
            }
            other => {
                return Err(err(
                    format!("header line {line_no}: unknown keyword '{other}'"),
                    "format, comment, obj_info, element, property or end_header",
                ));
            }
        }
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
