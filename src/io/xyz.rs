//! XYZ / CSV / TXT point lists: one point per line, delimiter sniffed (space, tab, comma, semicolon),
//! an optional header row naming the columns, `#` and `//` comment lines skipped.
//!
//! Without a header the columns are `x y z` then `column_4, column_5, ...`. With one, `x y z`
//! (any case) are the positions, `nx ny nz` (or `normal_x..z`) f32 normals, `r g b` / `red green
//! blue` colours (u8 when every value is an integer 0..=255, else f32), anything else an f64 field.

use std::io::{self, Read, Write};

use super::ply::input::{Input, Line};
use crate::cloud::{FieldData, PointCloud, ScalarType};
use crate::io::{DecodeLimits, Decoded, Decoding, FormatError, PointSink, take_run};

const MAX_LINE: usize = 1024 * 1024;
/// Points reserved up front; a text format has no count to trust, vectors grow as lines arrive.
const RESERVE: usize = 1 << 16;

/// The column separator of a file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delimiter {
    /// Runs of spaces and tabs.
    Whitespace,
    Comma,
    Semicolon,
}

impl Delimiter {
    /// Sniffed from the first data or header line.
    fn of(line: &str) -> Delimiter {
        if line.contains(',') {
            Delimiter::Comma
        } else if line.contains(';') {
            Delimiter::Semicolon
        } else {
            Delimiter::Whitespace
        }
    }

    fn split(self, line: &str) -> Vec<&str> {
        match self {
            Delimiter::Whitespace => line.split_ascii_whitespace().collect(),
            Delimiter::Comma => line.split(',').map(str::trim).collect(),
            Delimiter::Semicolon => line.split(';').map(str::trim).collect(),
        }
    }

    fn as_char(self) -> char {
        match self {
            Delimiter::Whitespace => ' ',
            Delimiter::Comma => ',',
            Delimiter::Semicolon => ';',
        }
    }
}

fn is_comment(line: &str) -> bool {
    line.starts_with('#') || line.starts_with("//")
}

fn parse_num(tok: &str) -> Option<f64> {
    let t = tok.trim_start_matches(['-', '+']);
    if t.eq_ignore_ascii_case("nan") {
        return Some(f64::NAN);
    }
    tok.parse().ok()
}

/// What a column holds.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Role {
    Pos(usize),
    Field(usize),
}

fn canonical(name: &str) -> String {
    let lower = name.to_ascii_lowercase();
    match lower.as_str() {
        "x" | "y" | "z" => lower,
        "nx" | "normal_x" => "nx".into(),
        "ny" | "normal_y" => "ny".into(),
        "nz" | "normal_z" => "nz".into(),
        "r" | "red" => "red".into(),
        "g" | "green" => "green".into(),
        "b" | "blue" => "blue".into(),
        _ => name.to_string(),
    }
}

fn malformed(message: String, line: u64, byte: u64, expected: impl Into<String>) -> FormatError {
    FormatError::Malformed {
        message,
        line: Some(line),
        byte: Some(byte),
        expected: Some(expected.into()),
    }
}

/// Reads a point list.
pub fn read(reader: impl Read, limits: DecodeLimits) -> Result<PointCloud, FormatError> {
    crate::io::collect(|sink| read_into(reader, limits, sink))
}

/// Reads a text cloud into `out`, run by run. Colour columns are passed on as f64: whether they
/// are bytes is known only at the end (`Decoded::bytes_if_whole`).
pub fn read_into(reader: impl Read, limits: DecodeLimits, out: &mut dyn PointSink) -> Decoding {
    let run = out.run_points().max(1);
    let reserve = RESERVE.min(run);
    let mut count = 0u64;
    let mut input = Input::new(reader);
    let mut line_no = 0u64;
    let mut layout: Option<(Delimiter, Vec<Role>, Vec<String>)> = None;
    let mut positions: Vec<[f64; 3]> = Vec::with_capacity(reserve);
    let mut columns: Vec<FieldData> = Vec::new();
    loop {
        let start = input.offset();
        let (content, total) = match input
            .line(MAX_LINE)
            .map_err(|e| FormatError::Io(e.to_string()))?
        {
            Line::Found { content, total } => (content, total),
            Line::Eof => break,
            Line::TooLong => {
                return Err(malformed(
                    format!("line {} is longer than {MAX_LINE} bytes", line_no + 1),
                    line_no + 1,
                    start,
                    "one point per line",
                ));
            }
        };
        line_no += 1;
        let text = match std::str::from_utf8(&input.avail()[..content]) {
            Ok(t) => t.trim().to_owned(),
            Err(_) => {
                return Err(malformed(
                    format!("line {line_no} is not UTF-8 text"),
                    line_no,
                    start,
                    "numbers separated by spaces, tabs, commas or semicolons",
                ));
            }
        };
        input.consume(total);
        if text.is_empty() || is_comment(&text) {
            continue;
        }
        if layout.is_none() {
            {
                let delim = Delimiter::of(&text);
                let toks = delim.split(&text);
                let is_header = toks.iter().any(|t| parse_num(t).is_none());
                let names: Vec<String> = if is_header {
                    toks.iter()
                        .map(|t| canonical(t.trim_matches('"')))
                        .collect()
                } else {
                    (0..toks.len())
                        .map(|i| match i {
                            0 => "x".into(),
                            1 => "y".into(),
                            2 => "z".into(),
                            _ => format!("column_{}", i + 1),
                        })
                        .collect()
                };
                let mut roles = Vec::new();
                let mut fields = Vec::new();
                for n in &names {
                    roles.push(match n.as_str() {
                        "x" => Role::Pos(0),
                        "y" => Role::Pos(1),
                        "z" => Role::Pos(2),
                        _ => {
                            fields.push(n.clone());
                            Role::Field(fields.len() - 1)
                        }
                    });
                }
                for (k, axis) in ["x", "y", "z"].iter().enumerate() {
                    if roles.iter().filter(|r| **r == Role::Pos(k)).count() != 1 {
                        return Err(malformed(
                            format!(
                                "line {line_no}: {} needs exactly one `{axis}` column (found: {})",
                                if is_header {
                                    "the header row"
                                } else {
                                    "a point"
                                },
                                names.join(" ")
                            ),
                            line_no,
                            start,
                            if is_header {
                                "a header row naming x, y and z"
                            } else {
                                "at least 3 numbers"
                            },
                        ));
                    }
                }
                columns = fields
                    .iter()
                    .map(|n| FieldData::with_capacity(column_type(n), reserve))
                    .collect();
                layout = Some((delim, roles, fields));
                if is_header {
                    continue;
                }
            }
        }
        let Some((delim, roles, names)) = &layout else {
            continue;
        };
        let toks = delim.split(&text);
        if toks.len() != roles.len() {
            return Err(malformed(
                format!(
                    "line {line_no} has {} columns; expected {}",
                    toks.len(),
                    roles.len()
                ),
                line_no,
                start,
                format!("{} columns", roles.len()),
            ));
        }
        if count >= limits.max_points {
            return Err(FormatError::TooLarge(format!(
                "line {line_no}: more than the limit of {} points",
                limits.max_points
            )));
        }
        let mut p = [0.0; 3];
        for (j, (tok, role)) in toks.iter().zip(roles).enumerate() {
            let v = parse_num(tok).ok_or_else(|| {
                let name = match role {
                    Role::Pos(k) => ["x", "y", "z"][*k].to_string(),
                    Role::Field(i) => names[*i].clone(),
                };
                malformed(
                    format!(
                        "line {line_no}, column {} (`{name}`): `{tok}` is not a number",
                        j + 1
                    ),
                    line_no,
                    start,
                    "a number",
                )
            })?;
            match role {
                Role::Pos(k) => p[*k] = v,
                Role::Field(i) => columns[*i].push_f64(v),
            }
        }
        positions.push(p);
        count += 1;
        if positions.len() >= run {
            let run = take_run(
                &mut positions,
                ScalarType::F64,
                names,
                &mut columns,
                reserve,
            );
            out.run(run)?;
        }
    }
    let names = layout.map(|(_, _, names)| names).unwrap_or_default();
    out.run(take_run(
        &mut positions,
        ScalarType::F64,
        &names,
        &mut columns,
        0,
    ))?;
    Ok(Decoded {
        bytes_if_whole: &COLOURS,
        ..Default::default()
    })
}

/// Colour columns: bytes when every value is a whole number in 0..=255, else f32.
const COLOURS: [&str; 4] = ["red", "green", "blue", "alpha"];

/// The column type a text column gets: f32 for normals, f64 for everything else (text carries no
/// type, and f64 holds any decimal we wrote). Colours are narrowed at the end (`bytes_if_whole`).
fn column_type(name: &str) -> ScalarType {
    match name {
        "nx" | "ny" | "nz" => ScalarType::F32,
        _ => ScalarType::F64,
    }
}

/// Writes a header row and one line per point, with `delimiter` between columns.
pub fn write(cloud: &PointCloud, delimiter: Delimiter, mut w: impl Write) -> io::Result<()> {
    let sep = delimiter.as_char();
    let mut header = String::from("x y z");
    crate::io::check_field_lengths(cloud)?;
    for f in &cloud.fields {
        header.push(' ');
        header.extend(f.name.chars().map(|c| {
            if c.is_whitespace() || c == ',' || c == ';' {
                '_'
            } else {
                c
            }
        }));
    }
    let header: String = header.replace(' ', &sep.to_string());
    w.write_all(header.as_bytes())?;
    w.write_all(b"\n")?;
    let mut buf = String::with_capacity(1 << 20);
    for i in 0..cloud.len() {
        for k in 0..3 {
            if k > 0 {
                buf.push(sep);
            }
            super::pcd::push_float(&mut buf, cloud.positions[i][k], false);
        }
        for f in &cloud.fields {
            buf.push(sep);
            match &f.data {
                // Text has no f32: the widened value's digits read back as the same number.
                FieldData::F32(v) => super::pcd::push_float(&mut buf, v[i] as f64, false),
                d => super::pcd::push_text(&mut buf, d, i),
            }
        }
        buf.push('\n');
        if buf.len() >= 1 << 20 {
            w.write_all(buf.as_bytes())?;
            buf.clear();
        }
    }
    w.write_all(buf.as_bytes())?;
    w.flush()
}

/// True when the first non-comment line of `head` is numbers (at least 3) or a header row naming
/// x, y and z.
pub fn sniff(head: &[u8]) -> bool {
    // The last line of the head may be cut short; only complete lines are judged.
    let text = String::from_utf8_lossy(head);
    let Some(line) = text
        .lines()
        .map(str::trim)
        .find(|l| !l.is_empty() && !is_comment(l))
    else {
        return false;
    };
    if line.bytes().any(|b| b < 0x20 && b != b'\t') {
        return false;
    }
    let toks = Delimiter::of(line).split(line);
    if toks.len() >= 3 && toks.iter().all(|t| parse_num(t).is_some()) {
        return true;
    }
    let names: Vec<String> = toks
        .iter()
        .map(|t| canonical(t.trim_matches('"')))
        .collect();
    ["x", "y", "z"].iter().all(|a| names.iter().any(|n| n == a))
}
