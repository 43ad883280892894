//! PCD (PCL's Point Cloud Data, v0.6/v0.7) reader and writer: `ascii`, `binary`, `binary_compressed`.
//!
//! Every `TYPE`/`SIZE` pair PCL defines is read (8-byte integers widen to f64, exact below 2^53),
//! `COUNT > 1` becomes `name_0 .. name_{n-1}`, `_` padding is skipped, `rgb`/`rgba` unpack to
//! `red green blue [alpha]` u8 and PCL's `normal_x..z` map to `nx ny nz`. NaN points and the
//! `WIDTH × HEIGHT` grid of organized clouds are kept. Counts are checked against the limits and
//! the body length before anything is allocated.

use std::io::{self, Read, Write};

use super::header_line::{HeaderLine, HeaderLines, Wording, keyword_and_rest};
use super::ply::input::{Input, Line};
use super::ply::{io_err, malformed};
use crate::cloud::{CloudMeta, FieldData, Organized, PointCloud, ScalarType};
use crate::io::{DecodeLimits, Decoded, Decoding, FormatError, PointSink};

const MAX_LINE: usize = 64 * 1024;
const MAX_HEADER: u64 = 1024 * 1024;
/// Longest ascii body line (PCL writes a few hundred bytes per point at most).
const MAX_DATA_LINE: usize = 1024 * 1024;
/// LZF expands at most 264 bytes out of a 3-byte back-reference, so a block claiming more than
/// this ratio is lying.
const LZF_MAX_RATIO: u64 = 90;
/// Points decoded per binary read, bounding the staging buffer.
const CHUNK_POINTS: usize = 16 * 1024;
/// Largest point record accepted (PCL's widest descriptors, e.g. VFH's 308 floats, are far below).
const MAX_POINT_SIZE: usize = 256 * 1024;
/// Most values per point accepted; each becomes a column.
const MAX_VALUES: usize = 16 * 1024;
/// Bytes of column capacity reserved up front, whatever the header claims.
const MAX_RESERVE_BYTES: usize = 64 << 20;
/// Records reserved up front when the body length is unknown.
const UNKNOWN_BODY_RESERVE: u64 = 1 << 16;

/// `VIEWPOINT 0 0 0 1 0 0 0`: at the origin, no rotation.
const IDENTITY_VIEWPOINT: [f64; 7] = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0];

/// PCD body encodings (the `DATA` line).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DataMode {
    Ascii,
    Binary,
    BinaryCompressed,
}

impl DataMode {
    pub fn keyword(self) -> &'static str {
        match self {
            DataMode::Ascii => "ascii",
            DataMode::Binary => "binary",
            DataMode::BinaryCompressed => "binary_compressed",
        }
    }

    fn from_keyword(s: &str) -> Option<DataMode> {
        match s.to_ascii_lowercase().as_str() {
            "ascii" => Some(DataMode::Ascii),
            "binary" => Some(DataMode::Binary),
            "binary_compressed" => Some(DataMode::BinaryCompressed),
            _ => None,
        }
    }
}

/// One declared field: `TYPE` letter, `SIZE` in bytes, `COUNT`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PcdField {
    pub name: String,
    pub kind: u8,
    pub size: usize,
    pub count: usize,
}

/// A parsed PCD header.
#[derive(Debug, Clone, PartialEq)]
pub struct Header {
    pub version: String,
    pub fields: Vec<PcdField>,
    pub width: u64,
    pub height: u64,
    pub viewpoint: [f64; 7],
    pub points: u64,
    pub data: DataMode,
    /// Header length in bytes (where the body starts).
    pub len: u64,
    /// Header lines, so ascii body lines are numbered as in the file.
    pub lines: u64,
}

impl Header {
    fn point_size(&self) -> usize {
        self.fields.iter().map(|f| f.size * f.count).sum()
    }
}

/// The storage type for a PCD `TYPE`/`SIZE` pair, or `None` when PCL does not define the pair.
fn scalar_for(kind: u8, size: usize) -> Option<ScalarType> {
    Some(match (kind, size) {
        (b'I', 1) => ScalarType::I8,
        (b'I', 2) => ScalarType::I16,
        (b'I', 4) => ScalarType::I32,
        (b'U', 1) => ScalarType::U8,
        (b'U', 2) => ScalarType::U16,
        (b'U', 4) => ScalarType::U32,
        (b'F', 4) => ScalarType::F32,
        // The data model has no 64-bit integers; f64 holds them exactly up to 2^53.
        (b'I' | b'U', 8) | (b'F', 8) => ScalarType::F64,
        _ => return None,
    })
}

/// PCL's field name for one of ours (`nx` is `normal_x` in PCL).
fn pcl_name(name: &str) -> &str {
    match name {
        "nx" => "normal_x",
        "ny" => "normal_y",
        "nz" => "normal_z",
        other => other,
    }
}

fn our_name(name: &str) -> &str {
    match name {
        "normal_x" => "nx",
        "normal_y" => "ny",
        "normal_z" => "nz",
        other => other,
    }
}

static WORDING: Wording = Wording {
    max_line: MAX_LINE,
    max_header: MAX_HEADER,
    end: "a DATA line",
    over_header: |line| {
        format!("PCD header line {line}: header is over {MAX_HEADER} bytes without a DATA line")
    },
    ends_early: |line, _| format!("PCD header line {line}: the file ends before the DATA line"),
    too_long: |line, _| format!("PCD header line {line} is longer than {MAX_LINE} bytes"),
};

/// Reads and validates the header, leaving `input` at the first body byte.
pub(crate) fn parse_header<R: Read>(
    input: &mut Input<R>,
    limits: DecodeLimits,
) -> Result<Header, FormatError> {
    let mut declared = Declared::default();
    let mut lines = HeaderLines::new(&WORDING);
    let data = loop {
        let line = lines.next(input)?;
        let text = String::from_utf8_lossy(&line.bytes).into_owned();
        let text = text.trim();
        if text.is_empty() || text.starts_with('#') {
            continue;
        }
        let (key, rest) = keyword_and_rest(text.split_whitespace());
        if let Some(data) = declared.keyword(&line, &key.to_ascii_uppercase(), &rest)? {
            break data;
        }
    };
    declared.finish(data, input.offset(), lines.count(), limits)
}

/// Each header keyword's values with the line they stand on, as far as the header has been read.
#[derive(Default)]
struct Declared {
    version: Option<String>,
    names: Option<(Vec<String>, u64)>,
    sizes: Option<(Vec<usize>, u64)>,
    types: Option<(Vec<u8>, u64)>,
    counts: Option<(Vec<usize>, u64)>,
    grid: Grid,
    viewpoint: Option<[f64; 7]>,
}

/// `WIDTH`, `HEIGHT` and `POINTS` (with its line) as declared; each may be left out.
#[derive(Default, Clone, Copy)]
struct Grid {
    width: Option<u64>,
    height: Option<u64>,
    points: Option<(u64, u64)>,
}

/// `s` as a non-negative integer, else an error naming `what` on `line`.
fn uint(line: &HeaderLine, s: &str, what: &str) -> Result<u64, FormatError> {
    s.parse::<u64>().map_err(|_| {
        line.err(
            format!(
                "PCD header line {}: {what} `{s}` is not a non-negative integer",
                line.no
            ),
            "a non-negative integer",
        )
    })
}

/// The single integer a `WIDTH`, `HEIGHT` or `POINTS` line takes.
fn one(line: &HeaderLine, rest: &[&str], what: &str) -> Result<u64, FormatError> {
    match rest {
        [v] => uint(line, v, what),
        _ => Err(line.err(
            format!(
                "PCD header line {}: {what} takes one value, found {}",
                line.no,
                rest.len()
            ),
            "one integer",
        )),
    }
}

fn uint_list(line: &HeaderLine, rest: &[&str], what: &str) -> Result<Vec<usize>, FormatError> {
    rest.iter()
        .map(|s| uint(line, s, what).map(|n| n as usize))
        .collect()
}

fn counts(line: &HeaderLine, rest: &[&str]) -> Result<Vec<usize>, FormatError> {
    let v = uint_list(line, rest, "COUNT")?;
    if let Some(i) = v.iter().position(|&c| c == 0 || c > 1 << 20) {
        return Err(line.err(
            format!(
                "PCD header line {}: COUNT {} of field {} is out of range",
                line.no,
                v[i],
                i + 1
            ),
            "a COUNT between 1 and 1048576",
        ));
    }
    Ok(v)
}

fn types(line: &HeaderLine, rest: &[&str]) -> Result<Vec<u8>, FormatError> {
    rest.iter()
        .map(|s| match s.as_bytes() {
            [c @ (b'I' | b'U' | b'F' | b'i' | b'u' | b'f')] => Ok(c.to_ascii_uppercase()),
            _ => Err(line.err(
                format!("PCD header line {}: TYPE `{s}` is not I, U or F", line.no),
                "I, U or F",
            )),
        })
        .collect()
}

fn viewpoint(line: &HeaderLine, rest: &[&str]) -> Result<[f64; 7], FormatError> {
    let v: Vec<f64> = rest.iter().filter_map(|s| s.parse().ok()).collect();
    match <[f64; 7]>::try_from(v) {
        Ok(v) if rest.len() == 7 => Ok(v),
        _ => Err(line.err(
            format!(
                "PCD header line {}: VIEWPOINT needs 7 numbers (tx ty tz qw qx qy qz)",
                line.no
            ),
            "7 numbers",
        )),
    }
}

fn data_mode(line: &HeaderLine, rest: &[&str]) -> Result<DataMode, FormatError> {
    match rest.first().and_then(|s| DataMode::from_keyword(s)) {
        Some(m) if rest.len() == 1 => Ok(m),
        _ => Err(line.err(
            format!(
                "PCD header line {}: DATA `{}` is not ascii, binary or binary_compressed",
                line.no,
                rest.join(" ")
            ),
            "ascii, binary or binary_compressed",
        )),
    }
}

impl Declared {
    /// Takes in one keyword line (`key` upper-cased); the `DATA` line ends the header.
    fn keyword(
        &mut self,
        line: &HeaderLine,
        key: &str,
        rest: &[&str],
    ) -> Result<Option<DataMode>, FormatError> {
        let no = line.no;
        match key {
            "VERSION" => self.version = Some(rest.join(" ")),
            "FIELDS" | "COLUMNS" => {
                self.names = Some((rest.iter().map(|s| s.to_string()).collect(), no))
            }
            "SIZE" => self.sizes = Some((uint_list(line, rest, "SIZE")?, no)),
            "COUNT" => self.counts = Some((counts(line, rest)?, no)),
            "TYPE" => self.types = Some((types(line, rest)?, no)),
            "WIDTH" => self.grid.width = Some(one(line, rest, "WIDTH")?),
            "HEIGHT" => self.grid.height = Some(one(line, rest, "HEIGHT")?),
            "POINTS" => self.grid.points = Some((one(line, rest, "POINTS")?, no)),
            "VIEWPOINT" => self.viewpoint = Some(viewpoint(line, rest)?),
            "DATA" => return data_mode(line, rest).map(Some),
            other => {
                return Err(line.err(
                    format!("PCD header line {no}: unknown header keyword `{other}`"),
                    "one of VERSION FIELDS SIZE TYPE COUNT WIDTH HEIGHT VIEWPOINT POINTS DATA",
                ));
            }
        }
        Ok(None)
    }

    /// Checks the declarations against each other and the limits once the `DATA` line is read;
    /// `len` is where the body starts, `lines` how many header lines there were.
    fn finish(
        self,
        data: DataMode,
        len: u64,
        lines: u64,
        limits: DecodeLimits,
    ) -> Result<Header, FormatError> {
        let at = |line: u64| malformed_at(line, len);
        let Some((names, names_line)) = self.names else {
            return Err(at(lines)(
                "the PCD header has no FIELDS line".into(),
                "a FIELDS line",
            ));
        };
        let Some((sizes, sizes_line)) = self.sizes else {
            return Err(at(lines)(
                "the PCD header has no SIZE line".into(),
                "a SIZE line",
            ));
        };
        let n = names.len();
        // PCD 0.6 headers may leave out TYPE (floats) and COUNT (1 each).
        let (types, types_line) = self.types.unwrap_or_else(|| (vec![b'F'; n], sizes_line));
        let (counts, counts_line) = self.counts.unwrap_or_else(|| (vec![1; n], sizes_line));
        for (what, got, line) in [
            ("SIZE", sizes.len(), sizes_line),
            ("TYPE", types.len(), types_line),
            ("COUNT", counts.len(), counts_line),
        ] {
            if got != n {
                return Err(at(line)(
                    format!(
                        "PCD header line {line}: {what} has {got} entries but FIELDS (line {names_line}) has {n}"
                    ),
                    &format!("{n} {what} entries"),
                ));
            }
        }
        let mut fields = Vec::with_capacity(n);
        for (((name, kind), size), count) in names.into_iter().zip(types).zip(sizes).zip(counts) {
            if scalar_for(kind, size).is_none() {
                return Err(at(types_line)(
                    format!(
                        "PCD header line {types_line}: field `{name}` has TYPE {} with SIZE {size}, which PCD does not define",
                        kind as char
                    ),
                    "I or U with SIZE 1, 2, 4 or 8, or F with SIZE 4 or 8",
                ));
            }
            fields.push(PcdField {
                name,
                kind,
                size,
                count,
            });
        }
        check_record(&fields, names_line, counts_line, len)?;
        let (points, width, height) = self.grid.resolve(lines, len, limits)?;
        Ok(Header {
            version: self.version.unwrap_or_else(|| String::from("0.7")),
            fields,
            width,
            height,
            viewpoint: self.viewpoint.unwrap_or(IDENTITY_VIEWPOINT),
            points,
            data,
            len,
            lines,
        })
    }
}

impl Grid {
    /// `(POINTS, WIDTH, HEIGHT)`, each filled in from the others when left out.
    fn resolve(
        self,
        lines: u64,
        len: u64,
        limits: DecodeLimits,
    ) -> Result<(u64, u64, u64), FormatError> {
        let at = |line: u64| malformed_at(line, len);
        let (points, points_line) = match (self.points, self.width, self.height) {
            (Some((p, l)), _, _) => (p, l),
            (None, Some(w), h) => (w.saturating_mul(h.unwrap_or(1)), lines),
            (None, None, _) => {
                return Err(at(lines)(
                    "the PCD header has neither POINTS nor WIDTH".into(),
                    "a POINTS line",
                ));
            }
        };
        let width = self.width.unwrap_or(points);
        let height = self.height.unwrap_or(1);
        if points > limits.max_points {
            return Err(FormatError::TooLarge(format!(
                "PCD header line {points_line} claims {points} points, over the limit of {}",
                limits.max_points
            )));
        }
        if width as u128 * height as u128 != points as u128 {
            return Err(at(points_line)(
                format!("PCD header: WIDTH {width} × HEIGHT {height} is not POINTS {points}"),
                &format!("POINTS {}", width as u128 * height as u128),
            ));
        }
        Ok((points, width, height))
    }
}

/// A point record within the size limits, with single `x`, `y` and `z` values.
fn check_record(
    fields: &[PcdField],
    names_line: u64,
    counts_line: u64,
    len: u64,
) -> Result<(), FormatError> {
    let at = |line: u64| malformed_at(line, len);
    let point_size: usize = fields.iter().map(|f| f.size * f.count).sum();
    let values: usize = fields.iter().map(|f| f.count).sum();
    if point_size > MAX_POINT_SIZE || values > MAX_VALUES {
        return Err(at(counts_line)(
            format!(
                "PCD header line {counts_line}: a point of {values} values and {point_size} bytes is over the limit of {MAX_VALUES} values / {MAX_POINT_SIZE} bytes"
            ),
            "a smaller point record",
        ));
    }
    for axis in ["x", "y", "z"] {
        match fields.iter().find(|f| f.name == axis) {
            Some(f) if f.count == 1 => {}
            Some(_) => {
                return Err(at(counts_line)(
                    format!("PCD header line {counts_line}: field `{axis}` must have COUNT 1"),
                    "COUNT 1",
                ));
            }
            None => {
                return Err(at(names_line)(
                    format!(
                        "PCD header line {names_line}: FIELDS has no `{axis}`; positions are required"
                    ),
                    "fields x y z",
                ));
            }
        }
    }
    Ok(())
}

fn malformed_at(line: u64, byte: u64) -> impl Fn(String, &str) -> FormatError {
    move |msg, expected| malformed(msg, Some(line), Some(byte), expected)
}

/// Where one value of a record goes.
#[derive(Debug, Clone, Copy)]
enum Target {
    Pos(usize),
    /// Packed colour; `alpha` for `rgba` (PCL stores ARGB, high byte alpha).
    Rgb {
        alpha: bool,
    },
    Field(usize),
    Skip,
}

/// One value per point: which bytes, what type, where it goes.
#[derive(Debug, Clone)]
struct Col {
    kind: u8,
    size: usize,
    /// Offset in a binary record.
    offset: usize,
    /// Start of this field's block in the compressed (structure-of-arrays) layout, and the stride
    /// between consecutive points there.
    soa_base: usize,
    soa_stride: usize,
    target: Target,
    /// Header field name (with `_k` for COUNT > 1), for errors.
    name: String,
}

/// Decoded points, column by column.
struct Sink<'a> {
    cols: Vec<Col>,
    positions: Vec<[f64; 3]>,
    names: Vec<String>,
    fields: Vec<FieldData>,
    has_rgb: Option<usize>,
    position_type: ScalarType,
    out: &'a mut dyn PointSink,
    /// Points per run.
    run: usize,
}

impl<'a> Sink<'a> {
    fn new(header: &Header, reserve: usize, out: &'a mut dyn PointSink) -> Sink<'a> {
        let run = out.run_points().max(1);
        let reserve = reserve.min(run);
        let mut cols = Vec::new();
        let mut names = Vec::new();
        let mut fields = Vec::new();
        let mut has_rgb = None;
        let mut offset = 0;
        let mut soa_base = 0;
        let n = header.points as usize;
        for f in &header.fields {
            for k in 0..f.count {
                let name = if f.count > 1 {
                    format!("{}_{k}", f.name)
                } else {
                    f.name.clone()
                };
                let target = match f.name.as_str() {
                    "x" => Target::Pos(0),
                    "y" => Target::Pos(1),
                    "z" => Target::Pos(2),
                    "_" => Target::Skip,
                    "rgb" | "rgba" if f.count == 1 && f.size == 4 && has_rgb.is_none() => {
                        let alpha = f.name == "rgba";
                        has_rgb = Some(fields.len());
                        for c in ["red", "green", "blue"] {
                            names.push(c.to_string());
                            fields.push(FieldData::with_capacity(ScalarType::U8, reserve));
                        }
                        if alpha {
                            names.push("alpha".to_string());
                            fields.push(FieldData::with_capacity(ScalarType::U8, reserve));
                        }
                        Target::Rgb { alpha }
                    }
                    _ => {
                        let ty = scalar_for(f.kind, f.size).unwrap_or(ScalarType::F64);
                        names.push(our_name(&name).to_string());
                        fields.push(FieldData::with_capacity(ty, reserve));
                        Target::Field(fields.len() - 1)
                    }
                };
                cols.push(Col {
                    kind: f.kind,
                    size: f.size,
                    offset: offset + k * f.size,
                    soa_base: soa_base + k * f.size,
                    soa_stride: f.size * f.count,
                    target,
                    name,
                });
            }
            offset += f.size * f.count;
            soa_base = soa_base.saturating_add((f.size * f.count).saturating_mul(n));
        }
        let position_type = match header.fields.iter().find(|f| f.name == "x") {
            Some(f) if f.kind == b'F' && f.size == 4 => ScalarType::F32,
            _ => ScalarType::F64,
        };
        Sink {
            cols,
            positions: Vec::with_capacity(reserve),
            names,
            fields,
            has_rgb,
            position_type,
            out,
            run,
        }
    }

    /// Passes the run on once it is full.
    fn flush_if_full(&mut self) -> Result<(), FormatError> {
        if self.positions.len() >= self.run {
            self.flush()?;
        }
        Ok(())
    }

    /// Passes on the points since the last run as the next run (an empty one names the fields).
    fn flush(&mut self) -> Result<(), FormatError> {
        let cap = self.run.min(crate::io::RUN_POINTS);
        let (pos, ty) = (&mut self.positions, self.position_type);
        let run = crate::io::take_run(pos, ty, &self.names, &mut self.fields, cap);
        self.out.run(run)
    }

    fn push_rgb(&mut self, bits: u32, alpha: bool) {
        let Some(first) = self.has_rgb else { return };
        let bytes = [
            (bits >> 16) as u8,
            (bits >> 8) as u8,
            bits as u8,
            (bits >> 24) as u8,
        ];
        let n = if alpha { 4 } else { 3 };
        for (k, b) in bytes.iter().take(n).enumerate() {
            if let FieldData::U8(v) = &mut self.fields[first + k] {
                v.push(*b);
            }
        }
    }

    /// Decodes one point whose value for column `j` starts at `at(j)` in `bytes`.
    fn push_binary(&mut self, bytes: &[u8], at: impl Fn(&Col) -> usize) {
        let mut p = [0.0; 3];
        for j in 0..self.cols.len() {
            let c = &self.cols[j];
            let o = at(c);
            let b = &bytes[o..o + c.size];
            match c.target {
                Target::Skip => {}
                Target::Pos(k) => p[k] = le_value(c.kind, c.size, b),
                Target::Rgb { alpha } => {
                    let bits = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                    self.push_rgb(bits, alpha);
                }
                Target::Field(i) => push_le(&mut self.fields[i], c.kind, c.size, b),
            }
        }
        self.positions.push(p);
    }

    /// Passes on the last run; the header's grid and viewpoint are the cloud's metadata.
    fn finish(mut self, header: &Header) -> Result<Decoded, FormatError> {
        self.flush()?;
        let mut meta = CloudMeta::default();
        if header.viewpoint != IDENTITY_VIEWPOINT {
            meta.viewpoint = Some(header.viewpoint);
        }
        if header.height > 1
            && let (Ok(width), Ok(height)) =
                (u32::try_from(header.width), u32::try_from(header.height))
        {
            meta.organized = Some(Organized { width, height });
        }
        Ok(Decoded {
            meta,
            ..Default::default()
        })
    }
}

fn le_value(kind: u8, size: usize, b: &[u8]) -> f64 {
    match (kind, size) {
        (b'I', 1) => b[0] as i8 as f64,
        (b'U', 1) => b[0] as f64,
        (b'I', 2) => i16::from_le_bytes([b[0], b[1]]) as f64,
        (b'U', 2) => u16::from_le_bytes([b[0], b[1]]) as f64,
        (b'I', 4) => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
        (b'U', 4) => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
        (b'F', 4) => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
        (b'I', 8) => i64::from_le_bytes(b8(b)) as f64,
        (b'U', 8) => u64::from_le_bytes(b8(b)) as f64,
        _ => f64::from_le_bytes(b8(b)),
    }
}

fn b8(b: &[u8]) -> [u8; 8] {
    let mut a = [0; 8];
    a.copy_from_slice(&b[..8]);
    a
}

/// Appends one little-endian value to a column of the type `scalar_for` chose for it.
fn push_le(col: &mut FieldData, kind: u8, size: usize, b: &[u8]) {
    match col {
        FieldData::I8(v) => v.push(b[0] as i8),
        FieldData::U8(v) => v.push(b[0]),
        FieldData::I16(v) => v.push(i16::from_le_bytes([b[0], b[1]])),
        FieldData::U16(v) => v.push(u16::from_le_bytes([b[0], b[1]])),
        FieldData::I32(v) => v.push(i32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        FieldData::U32(v) => v.push(u32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        FieldData::F32(v) => v.push(f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        FieldData::F64(v) => v.push(le_value(kind, size, b)),
    }
}

/// Reads a PCD file into a cloud.
pub fn read(reader: impl Read, limits: DecodeLimits) -> Result<PointCloud, FormatError> {
    crate::io::collect(|sink| read_into(reader, limits, sink))
}

/// Reads a PCD file into `out`, run by run. A `binary_compressed` body is one LZF block of
/// column-major data, so it is decompressed whole (its size is checked against the limits first).
pub fn read_into(reader: impl Read, limits: DecodeLimits, out: &mut dyn PointSink) -> Decoding {
    let mut input = Input::new(reader);
    let header = parse_header(&mut input, limits)?;
    read_body(&mut input, &header, limits, out)
}

fn read_body<R: Read>(
    input: &mut Input<R>,
    header: &Header,
    limits: DecodeLimits,
    out: &mut dyn PointSink,
) -> Result<Decoded, FormatError> {
    let body = limits.body_len.map(|n| n.saturating_sub(header.len));
    let point_size = header.point_size() as u64;
    let values: u64 = header.fields.iter().map(|f| f.count as u64).sum();
    let (need, fits) = match header.data {
        DataMode::Binary => (
            header.points as u128 * point_size as u128,
            body.map(|b| b / point_size.max(1)),
        ),
        DataMode::BinaryCompressed => {
            // 8 bytes of sizes, then at least 1/LZF_MAX_RATIO of the data.
            let raw = header.points as u128 * point_size as u128;
            let min = if raw == 0 {
                0
            } else {
                8 + raw / LZF_MAX_RATIO as u128
            };
            (
                min,
                body.map(|b| b.saturating_mul(LZF_MAX_RATIO) / point_size.max(1)),
            )
        }
        DataMode::Ascii => (
            (header.points as u128 * 2 * values as u128).saturating_sub(1),
            body.map(|b| b / (2 * values).max(1)),
        ),
    };
    if let Some(b) = body
        && need > b as u128
    {
        return Err(malformed(
            format!(
                "the PCD header (ending at byte {}) claims {} points of {} ({}), needing at least {need} bytes, but only {b} bytes follow it",
                header.len,
                header.points,
                if header.data == DataMode::Ascii {
                    format!("{values} values")
                } else {
                    format!("{point_size} bytes")
                },
                header.data.keyword()
            ),
            None,
            Some(header.len),
            format!("at least {need} bytes of body"),
        ));
    }
    let reserve = header
        .points
        .min(fits.unwrap_or(UNKNOWN_BODY_RESERVE))
        .min(limits.max_points)
        .min((MAX_RESERVE_BYTES / header.point_size().max(1)) as u64);
    let mut sink = Sink::new(header, usize::try_from(reserve).unwrap_or(0), out);
    match header.data {
        DataMode::Ascii => ascii_body(input, header, &mut sink)?,
        DataMode::Binary => binary_body(input, header, &mut sink)?,
        DataMode::BinaryCompressed => compressed_body(input, header, &mut sink)?,
    }
    sink.finish(header)
}

fn binary_body<R: Read>(
    input: &mut Input<R>,
    header: &Header,
    sink: &mut Sink<'_>,
) -> Result<(), FormatError> {
    let size = header.point_size();
    let mut done = 0u64;
    while done < header.points {
        let want = ((header.points - done) as usize)
            .min(CHUNK_POINTS)
            .min((MAX_RESERVE_BYTES / size.max(1)).max(1));
        let have = input.fill(want * size.max(1)).map_err(io_err)?;
        // x y z are required, so a record is never empty.
        let whole = (have / size.max(1)).min(want);
        if whole == 0 {
            return Err(malformed(
                format!(
                    "the PCD binary data ends at byte {} after {done} of {} points of {size} bytes",
                    input.offset() + have as u64,
                    header.points
                ),
                None,
                Some(input.offset() + have as u64),
                format!(
                    "{} more bytes",
                    (header.points - done) * size as u64 - have as u64
                ),
            ));
        }
        let bytes = &input.avail()[..whole * size];
        for r in 0..whole {
            let rec = &bytes[r * size..(r + 1) * size];
            sink.push_binary(rec, |c| c.offset);
            sink.flush_if_full()?;
        }
        input.consume(whole * size);
        done += whole as u64;
    }
    Ok(())
}

fn compressed_body<R: Read>(
    input: &mut Input<R>,
    header: &Header,
    sink: &mut Sink<'_>,
) -> Result<(), FormatError> {
    let start = input.offset();
    let have = input.fill(8).map_err(io_err)?;
    if have < 8 {
        if header.points == 0 {
            return Ok(());
        }
        return Err(malformed(
            format!(
                "the PCD binary_compressed data ends at byte {} before its 8-byte size prefix",
                start + have as u64
            ),
            None,
            Some(start + have as u64),
            "compressed and uncompressed sizes (2 × u32)",
        ));
    }
    let a = input.avail();
    let compressed = u32::from_le_bytes([a[0], a[1], a[2], a[3]]) as u64;
    let raw = u32::from_le_bytes([a[4], a[5], a[6], a[7]]) as u64;
    input.consume(8);
    let expected_raw = header.points.saturating_mul(header.point_size() as u64);
    if raw != expected_raw {
        return Err(malformed(
            format!(
                "the PCD binary_compressed block at byte {start} says {raw} uncompressed bytes, but {} points of {} bytes need {expected_raw}",
                header.points,
                header.point_size()
            ),
            None,
            Some(start + 4),
            format!("uncompressed size {expected_raw}"),
        ));
    }
    if raw > compressed.saturating_mul(LZF_MAX_RATIO) {
        return Err(malformed(
            format!(
                "the PCD binary_compressed block at byte {start} claims {raw} bytes out of {compressed}, more than LZF can expand"
            ),
            None,
            Some(start),
            format!("a compressed size of at least {}", raw / LZF_MAX_RATIO),
        ));
    }
    // Read through `take` so the buffer grows with what arrives, never with what the prefix claims.
    let mut data = Vec::new();
    let mut taken = InputRead(input).take(compressed);
    taken.read_to_end(&mut data).map_err(io_err)?;
    if (data.len() as u64) < compressed {
        return Err(malformed(
            format!(
                "the PCD binary_compressed data ends at byte {} of a {compressed}-byte block starting at byte {}",
                start + 8 + data.len() as u64,
                start + 8
            ),
            None,
            Some(start + 8 + data.len() as u64),
            format!("{} more bytes", compressed - data.len() as u64),
        ));
    }
    if raw == 0 {
        return Ok(());
    }
    let plain = lzf::decompress(&data, raw as usize).map_err(|e| {
        malformed(
            format!("the PCD binary_compressed block at byte {start} does not decompress: {e:?}"),
            None,
            Some(start + 8),
            "LZF-compressed data",
        )
    })?;
    if plain.len() as u64 != raw {
        return Err(malformed(
            format!(
                "the PCD binary_compressed block at byte {start} decompresses to {} bytes, not {raw}",
                plain.len()
            ),
            None,
            Some(start + 8),
            format!("{raw} bytes after decompression"),
        ));
    }
    for i in 0..header.points as usize {
        sink.push_binary(&plain, |c| c.soa_base + i * c.soa_stride);
        sink.flush_if_full()?;
    }
    Ok(())
}

/// `Read` over the buffered input, so `take` can bound a read.
struct InputRead<'a, R>(&'a mut Input<R>);

impl<R: Read> Read for InputRead<'_, R> {
    fn read(&mut self, out: &mut [u8]) -> io::Result<usize> {
        let have = self.0.fill(1)?;
        let n = have.min(out.len());
        out[..n].copy_from_slice(&self.0.avail()[..n]);
        self.0.consume(n);
        Ok(n)
    }
}

fn ascii_body<R: Read>(
    input: &mut Input<R>,
    header: &Header,
    sink: &mut Sink<'_>,
) -> Result<(), FormatError> {
    let mut line_no = header.lines;
    let mut done = 0u64;
    let ncols = sink.cols.len();
    while done < header.points {
        let start = input.offset();
        line_no += 1;
        let (content, total) = match input.line(MAX_DATA_LINE).map_err(io_err)? {
            Line::Found { content, total } => (content, total),
            Line::Eof => {
                return Err(malformed(
                    format!(
                        "the PCD ascii data ends at line {line_no} after {done} of {} points",
                        header.points
                    ),
                    Some(line_no),
                    Some(start),
                    format!("{} more points", header.points - done),
                ));
            }
            Line::TooLong => {
                return Err(malformed(
                    format!("PCD line {line_no} is longer than {MAX_DATA_LINE} bytes"),
                    Some(line_no),
                    Some(start),
                    "a point per line",
                ));
            }
        };
        let text = std::str::from_utf8(&input.avail()[..content])
            .map_err(|_| {
                malformed(
                    format!("PCD line {line_no} is not text"),
                    Some(line_no),
                    Some(start),
                    "ascii numbers",
                )
            })?
            .to_owned();
        input.consume(total);
        let toks: Vec<&str> = text.split_ascii_whitespace().collect();
        if toks.is_empty() {
            continue;
        }
        if toks.len() != ncols {
            return Err(malformed(
                format!(
                    "PCD line {line_no} has {} values; the header declares {ncols} per point",
                    toks.len()
                ),
                Some(line_no),
                Some(start),
                format!("{ncols} values"),
            ));
        }
        let mut p = [0.0; 3];
        for (j, tok) in toks.iter().enumerate() {
            let c = &sink.cols[j];
            let bad = || {
                malformed(
                    format!(
                        "PCD line {line_no}, column {} (`{}`): `{tok}` is not a {}",
                        j + 1,
                        c.name,
                        type_words(c.kind, c.size)
                    ),
                    Some(line_no),
                    Some(start),
                    type_words(c.kind, c.size),
                )
            };
            let v = parse_value(c.kind, c.size, tok).ok_or_else(bad)?;
            match c.target {
                Target::Skip => {}
                Target::Pos(k) => p[k] = v,
                Target::Rgb { alpha } => {
                    let bits = if c.kind == b'F' {
                        (v as f32).to_bits()
                    } else {
                        v as u32
                    };
                    sink.push_rgb(bits, alpha);
                }
                Target::Field(i) => sink.fields[i].push_f64(v),
            }
        }
        sink.positions.push(p);
        sink.flush_if_full()?;
        done += 1;
    }
    Ok(())
}

fn type_words(kind: u8, size: usize) -> String {
    match kind {
        b'F' => format!("{}-bit float", size * 8),
        b'I' => format!("{}-bit signed integer", size * 8),
        _ => format!("{}-bit unsigned integer", size * 8),
    }
}

/// Parses an ascii value; integers must be integral and in range so the typed column holds them
/// exactly. Floats keep the decimal's double value whatever their SIZE: positions stay double (as
/// Open3D and PCL's own double fields read them), and an `F 4` attribute column rounds on push.
pub fn parse_value(kind: u8, size: usize, tok: &str) -> Option<f64> {
    if kind == b'F' {
        let t = tok.trim_start_matches(['-', '+']);
        if t.eq_ignore_ascii_case("nan") {
            return Some(f64::NAN);
        }
        return tok.parse().ok();
    }
    if kind == b'I' {
        let v: i64 = tok.parse().ok()?;
        let bits = size as u32 * 8;
        let ok = bits == 64 || (v >= -(1i64 << (bits - 1)) && v < (1i64 << (bits - 1)));
        return ok.then_some(v as f64);
    }
    let v: u64 = tok.parse().ok()?;
    let ok = size == 8 || v < (1u64 << (size * 8));
    ok.then_some(v as f64)
}

/// What the writer emits for each cloud column.
enum OutCol<'a> {
    Pos(usize, ScalarType),
    Field(&'a FieldData),
    /// red, green, blue and maybe alpha u8 columns packed into one value.
    Rgb([&'a [u8]; 3], Option<&'a [u8]>),
}

fn pcd_type(ty: ScalarType) -> (char, usize) {
    match ty {
        ScalarType::I8 => ('I', 1),
        ScalarType::U8 => ('U', 1),
        ScalarType::I16 => ('I', 2),
        ScalarType::U16 => ('U', 2),
        ScalarType::I32 => ('I', 4),
        ScalarType::U32 => ('U', 4),
        ScalarType::F32 => ('F', 4),
        ScalarType::F64 => ('F', 8),
    }
}

/// Writes a cloud as PCD v0.7 in the given mode. `red green blue` u8 columns (plus `alpha`) are
/// packed into `rgb` (F 4, as PCL and Open3D expect) or `rgba` (U 4); every other field keeps its type.
pub fn write(cloud: &PointCloud, mode: DataMode, mut w: impl Write) -> io::Result<()> {
    crate::io::check_field_lengths(cloud)?;
    let cols = out_columns(cloud);
    write_header(cloud, &cols, mode, &mut w)?;
    match mode {
        DataMode::Binary => write_binary(cloud, &cols, &mut w)?,
        DataMode::BinaryCompressed => write_compressed(cloud, &cols, &mut w)?,
        DataMode::Ascii => write_ascii(cloud, &cols, &mut w)?,
    }
    w.flush()
}

/// The PCD columns for a cloud, named as PCL names them: positions first (f32 when that loses
/// nothing), colour packed where it stood, then every other field.
fn out_columns(cloud: &PointCloud) -> Vec<(String, OutCol<'_>)> {
    let pos_ty = crate::io::position_type(cloud.position_type, &cloud.positions);
    let u8col = |name: &str| match cloud.field(name).map(|f| &f.data) {
        Some(FieldData::U8(v)) => Some(v.as_slice()),
        _ => None,
    };
    let rgb = match (u8col("red"), u8col("green"), u8col("blue")) {
        (Some(r), Some(g), Some(b)) => Some(([r, g, b], u8col("alpha"))),
        _ => None,
    };
    let mut cols: Vec<(String, OutCol)> = vec![
        ("x".into(), OutCol::Pos(0, pos_ty)),
        ("y".into(), OutCol::Pos(1, pos_ty)),
        ("z".into(), OutCol::Pos(2, pos_ty)),
    ];
    let mut rgb_done = false;
    for f in &cloud.fields {
        if let Some((c, a)) = rgb {
            let packs = ["red", "green", "blue"].contains(&f.name.as_str())
                || (f.name == "alpha" && a.is_some());
            if packs {
                if !rgb_done {
                    let name = if a.is_some() { "rgba" } else { "rgb" };
                    cols.push((name.into(), OutCol::Rgb(c, a)));
                    rgb_done = true;
                }
                continue;
            }
        }
        let name: String = pcl_name(&f.name)
            .chars()
            .map(|ch| if ch.is_ascii_whitespace() { '_' } else { ch })
            .collect();
        cols.push((name, OutCol::Field(&f.data)));
    }
    cols
}

fn write_header(
    cloud: &PointCloud,
    cols: &[(String, OutCol)],
    mode: DataMode,
    w: &mut impl Write,
) -> io::Result<()> {
    let n = cloud.len();
    let kinds: Vec<(char, usize)> = cols
        .iter()
        .map(|(_, c)| match c {
            OutCol::Pos(_, t) => pcd_type(*t),
            OutCol::Field(d) => pcd_type(d.scalar_type()),
            OutCol::Rgb(_, None) => ('F', 4),
            OutCol::Rgb(_, Some(_)) => ('U', 4),
        })
        .collect();
    let (width, height) = match cloud.meta.organized {
        Some(o) if o.width as usize * o.height as usize == n => {
            (o.width as usize, o.height as usize)
        }
        _ => (n, 1),
    };
    let join = |f: &dyn Fn(usize) -> String| (0..cols.len()).map(f).collect::<Vec<_>>().join(" ");
    let viewpoint = cloud
        .meta
        .viewpoint
        .unwrap_or(IDENTITY_VIEWPOINT)
        .map(|v| v.to_string())
        .join(" ");
    let header = format!(
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {}\nSIZE {}\nTYPE {}\nCOUNT {}\nWIDTH {width}\nHEIGHT {height}\nVIEWPOINT {viewpoint}\nPOINTS {n}\nDATA {}\n",
        join(&|i| cols[i].0.clone()),
        join(&|i| kinds[i].1.to_string()),
        join(&|i| kinds[i].0.to_string()),
        join(&|_| "1".to_string()),
        mode.keyword()
    );
    w.write_all(header.as_bytes())
}

/// Appends point `i`'s value of column `c`, little-endian.
fn put_value(cloud: &PointCloud, c: &OutCol, i: usize, out: &mut Vec<u8>) {
    match c {
        OutCol::Pos(k, ScalarType::F32) => {
            out.extend_from_slice(&(cloud.positions[i][*k] as f32).to_le_bytes())
        }
        OutCol::Pos(k, _) => out.extend_from_slice(&cloud.positions[i][*k].to_le_bytes()),
        OutCol::Field(d) => put_le(d, i, out),
        OutCol::Rgb(c, a) => out.extend_from_slice(&packed(c, *a, i).to_le_bytes()),
    }
}

/// `DATA binary`: one record after another, written in steps of about 1 MiB.
fn write_binary(
    cloud: &PointCloud,
    cols: &[(String, OutCol)],
    w: &mut impl Write,
) -> io::Result<()> {
    let mut buf = Vec::with_capacity(1 << 20);
    for i in 0..cloud.len() {
        for (_, c) in cols {
            put_value(cloud, c, i, &mut buf);
        }
        if buf.len() >= 1 << 20 {
            w.write_all(&buf)?;
            buf.clear();
        }
    }
    w.write_all(&buf)
}

/// `DATA binary_compressed`: column after column, LZF-compressed as one block behind its
/// compressed and plain lengths.
fn write_compressed(
    cloud: &PointCloud,
    cols: &[(String, OutCol)],
    w: &mut impl Write,
) -> io::Result<()> {
    let mut plain = Vec::new();
    for (_, c) in cols {
        for i in 0..cloud.len() {
            put_value(cloud, c, i, &mut plain);
        }
    }
    let packed_data = lzf_compress(&plain);
    let too_big = || {
        io::Error::new(
            io::ErrorKind::InvalidInput,
            "cloud too large for one PCD binary_compressed block (4 GiB)",
        )
    };
    let clen = u32::try_from(packed_data.len()).map_err(|_| too_big())?;
    let rlen = u32::try_from(plain.len()).map_err(|_| too_big())?;
    w.write_all(&clen.to_le_bytes())?;
    w.write_all(&rlen.to_le_bytes())?;
    w.write_all(&packed_data)
}

/// `DATA ascii`: a line a point, written in steps of about 1 MiB.
fn write_ascii(
    cloud: &PointCloud,
    cols: &[(String, OutCol)],
    w: &mut impl Write,
) -> io::Result<()> {
    let mut buf = String::with_capacity(1 << 20);
    for i in 0..cloud.len() {
        for (j, (_, c)) in cols.iter().enumerate() {
            if j > 0 {
                buf.push(' ');
            }
            match c {
                // The double's decimal also for `F 4` (f32-exact) positions: the ascii reader
                // keeps a coordinate's double, so this reads back exactly.
                OutCol::Pos(k, _) => push_float(&mut buf, cloud.positions[i][*k], false),
                OutCol::Field(d) => push_text(&mut buf, d, i),
                OutCol::Rgb(c, None) => {
                    use std::fmt::Write as _;
                    let _ = write!(buf, "{:e}", f32::from_bits(packed(c, None, i)));
                }
                OutCol::Rgb(c, a) => buf.push_str(&packed(c, *a, i).to_string()),
            }
        }
        buf.push('\n');
        if buf.len() >= 1 << 20 {
            w.write_all(buf.as_bytes())?;
            buf.clear();
        }
    }
    w.write_all(buf.as_bytes())
}

fn packed(c: &[&[u8]; 3], a: Option<&[u8]>, i: usize) -> u32 {
    let alpha = a.map_or(0, |a| a[i]) as u32;
    (alpha << 24) | ((c[0][i] as u32) << 16) | ((c[1][i] as u32) << 8) | c[2][i] as u32
}

fn put_le(d: &FieldData, i: usize, out: &mut Vec<u8>) {
    match d {
        FieldData::I8(v) => out.extend_from_slice(&v[i].to_le_bytes()),
        FieldData::U8(v) => out.push(v[i]),
        FieldData::I16(v) => out.extend_from_slice(&v[i].to_le_bytes()),
        FieldData::U16(v) => out.extend_from_slice(&v[i].to_le_bytes()),
        FieldData::I32(v) => out.extend_from_slice(&v[i].to_le_bytes()),
        FieldData::U32(v) => out.extend_from_slice(&v[i].to_le_bytes()),
        FieldData::F32(v) => out.extend_from_slice(&v[i].to_le_bytes()),
        FieldData::F64(v) => out.extend_from_slice(&v[i].to_le_bytes()),
    }
}

/// Shortest text that parses back to the same value (NaN as `nan`, as PCL writes it).
pub(crate) fn push_float(buf: &mut String, v: f64, single: bool) {
    use std::fmt::Write as _;
    if v.is_nan() {
        buf.push_str("nan");
    } else if single {
        let _ = write!(buf, "{}", v as f32);
    } else {
        let _ = write!(buf, "{v}");
    }
}

pub(crate) fn push_text(buf: &mut String, d: &FieldData, i: usize) {
    use std::fmt::Write as _;
    let _ = match d {
        FieldData::I8(v) => write!(buf, "{}", v[i]),
        FieldData::U8(v) => write!(buf, "{}", v[i]),
        FieldData::I16(v) => write!(buf, "{}", v[i]),
        FieldData::U16(v) => write!(buf, "{}", v[i]),
        FieldData::I32(v) => write!(buf, "{}", v[i]),
        FieldData::U32(v) => write!(buf, "{}", v[i]),
        FieldData::F32(v) => {
            push_float(buf, v[i] as f64, true);
            Ok(())
        }
        FieldData::F64(v) => {
            push_float(buf, v[i], false);
            Ok(())
        }
    };
}

/// LZF-compresses `plain`; data LZF cannot shrink is stored as literal runs, which is still a valid
/// LZF stream (PCL's reader accepts it), so the writer never fails on incompressible input.
pub fn lzf_compress(plain: &[u8]) -> Vec<u8> {
    if plain.is_empty() {
        return Vec::new();
    }
    match lzf::compress(plain) {
        Ok(c) => c,
        Err(_) => {
            let mut out = Vec::with_capacity(plain.len() + plain.len() / 32 + 1);
            for run in plain.chunks(32) {
                out.push((run.len() - 1) as u8);
                out.extend_from_slice(run);
            }
            out
        }
    }
}

/// The encoding named on the `DATA` line, when the header is within `head`.
pub fn sniff_mode(head: &[u8]) -> Option<DataMode> {
    let text = String::from_utf8_lossy(head);
    text.lines()
        .map(str::trim)
        .find_map(|l| {
            let (key, rest) = l.split_once(char::is_whitespace)?;
            key.eq_ignore_ascii_case("DATA").then_some(rest)
        })
        .and_then(|rest| DataMode::from_keyword(rest.trim()))
}

/// True when `head` starts like a PCD header (the `# .PCD` comment or a VERSION/FIELDS line).
pub fn sniff(head: &[u8]) -> bool {
    let text = String::from_utf8_lossy(&head[..head.len().min(512)]);
    for line in text.lines().map(str::trim) {
        if line.is_empty() {
            continue;
        }
        if line.starts_with("# .PCD") {
            return true;
        }
        if line.starts_with('#') {
            continue;
        }
        let key = line
            .split_whitespace()
            .next()
            .unwrap_or("")
            .to_ascii_uppercase();
        return key == "VERSION" || key == "FIELDS";
    }
    false
}
