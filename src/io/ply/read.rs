//! PLY body decoding: a column-wise fast path for fixed-size binary vertex records, a per-record
//! path for records with lists, and a line-based ascii path. Errors name the byte (binary) or line
//! (ascii) where the data ran out or went wrong.

use std::io::Read;

use super::input::{Input, Line};
use super::scalar::{
    Scalar, parse_f64, parse_position, push_bytes, push_token, read_f64, with_column, with_type,
};
use super::{ElementDef, Encoding, Header, PropertyKind, header, io_err, malformed, type_name};
use crate::cloud::{FieldData, PointCloud, ScalarType};
use crate::io::{DecodeLimits, Decoded, Decoding, FormatError, PointSink};

/// Records reserved up front when the body length is unknown; vectors grow past it as data arrives.
const UNKNOWN_BODY_RESERVE: u64 = 1 << 16;
/// Longest ascii body line (a face with a huge list still fits).
const MAX_ASCII_LINE: usize = 16 * 1024 * 1024;

/// Reads the vertex element of a PLY file into a cloud; every other element is parsed and skipped.
pub fn read(reader: impl Read, limits: DecodeLimits) -> Result<PointCloud, FormatError> {
    crate::io::collect(|sink| read_into(reader, limits, sink))
}

/// Reads the vertex element into `out`, run by run; every other element is parsed and skipped.
pub fn read_into(reader: impl Read, limits: DecodeLimits, out: &mut dyn PointSink) -> Decoding {
    let mut input = Input::new(reader);
    let header = header::parse(&mut input, limits.max_points)?;
    let body = limits.body_len.map(|n| n.saturating_sub(header.len));
    check_body(&header, body)?;

    let mut line = header.lines;
    let mut meta = None;
    let mut out = Some(out);
    for el in &header.elements {
        let is_vertex = el.name == "vertex";
        let mut sink = match (is_vertex, out.take()) {
            (true, Some(o)) => VertexSink::for_vertex(el, reserve(el, header.encoding, body), o),
            (_, o) => {
                out = o;
                VertexSink::skipping(el)
            }
        };
        match header.encoding {
            Encoding::Ascii => ascii_element(&mut input, el, &mut line, &mut sink)?,
            Encoding::BinaryLittleEndian => binary_element::<_, false>(&mut input, el, &mut sink)?,
            Encoding::BinaryBigEndian => binary_element::<_, true>(&mut input, el, &mut sink)?,
        }
        if is_vertex {
            sink.flush()?;
            meta = Some(super::parse_meta(&header.comments, el.count as usize));
        }
    }
    // The header parser guarantees a vertex element, so this only guards against future changes.
    let meta =
        meta.ok_or_else(|| FormatError::Unsupported("PLY file without a vertex element".into()))?;
    Ok(Decoded {
        meta,
        ..Default::default()
    })
}

/// Rejects, before reading the body, a header whose records cannot fit in the bytes that follow it.
fn check_body(header: &Header, body: Option<u64>) -> Result<(), FormatError> {
    let Some(body) = body else { return Ok(()) };
    let ascii = header.encoding == Encoding::Ascii;
    let mut need: u128 = 0;
    let mut parts = Vec::new();
    for el in header.elements.iter().filter(|e| e.count > 0) {
        let per = if ascii {
            2 * el.properties.len() as u128
        } else {
            el.min_size() as u128
        };
        need += el.count as u128 * per;
        let size = match (ascii, el.fixed_size()) {
            (true, _) => format!("{} values each", el.properties.len()),
            (false, Some(s)) => format!("{s} bytes"),
            (false, None) => format!("at least {per} bytes"),
        };
        parts.push(format!("{} {} records of {size}", el.count, el.name));
    }
    // The last ascii value needs no separator after it.
    let need = if ascii { need.saturating_sub(1) } else { need };
    if need <= body as u128 {
        return Ok(());
    }
    let what = if ascii {
        "bytes of ascii text"
    } else {
        "bytes"
    };
    Err(malformed(
        format!(
            "the header (ending at byte {}) claims {}, needing at least {need} {what}, but only {body} bytes follow it",
            header.len,
            parts.join(" and ")
        ),
        None,
        Some(header.len),
        format!("at least {need} bytes of body"),
    ))
}

/// Records to reserve for the vertex element: what the header claims, but never more than the body
/// could hold, nor more than a small constant when the body length is unknown.
fn reserve(el: &ElementDef, encoding: Encoding, body: Option<u64>) -> usize {
    let per = match encoding {
        Encoding::Ascii => 2 * el.properties.len() as u64,
        _ => el.min_size(),
    };
    let fits = match body {
        Some(b) => b / per.max(1),
        None => UNKNOWN_BODY_RESERVE,
    };
    usize::try_from(el.count.min(fits)).unwrap_or(0)
}

/// Where a property's value goes.
#[derive(Debug, Clone, Copy)]
enum Slot {
    Pos(usize),
    Field(usize),
    Skip,
}

/// Receives decoded records and passes them on to the decode's `PointSink` a run at a time. For
/// non-vertex elements every slot is `Skip` and nothing is kept.
struct VertexSink<'a> {
    slots: Vec<Slot>,
    keep: bool,
    position_type: ScalarType,
    positions: Vec<[f64; 3]>,
    names: Vec<String>,
    fields: Vec<FieldData>,
    out: Option<&'a mut dyn PointSink>,
    /// Points per run.
    run: usize,
}

impl<'a> VertexSink<'a> {
    fn skipping(el: &ElementDef) -> VertexSink<'a> {
        VertexSink {
            slots: vec![Slot::Skip; el.properties.len()],
            keep: false,
            position_type: ScalarType::F32,
            positions: Vec::new(),
            names: Vec::new(),
            fields: Vec::new(),
            out: None,
            run: usize::MAX,
        }
    }

    fn for_vertex(el: &ElementDef, reserve: usize, out: &'a mut dyn PointSink) -> VertexSink<'a> {
        let has = |n: &str| el.properties.iter().any(|p| p.name == n);
        let run = out.run_points().max(1);
        let reserve = reserve.min(run);
        let mut sink = VertexSink {
            slots: Vec::with_capacity(el.properties.len()),
            keep: true,
            position_type: ScalarType::F32,
            positions: Vec::with_capacity(reserve),
            names: Vec::new(),
            fields: Vec::new(),
            out: Some(out),
            run,
        };
        for p in &el.properties {
            let slot = match (p.name.as_str(), p.kind) {
                (_, PropertyKind::List { .. }) => Slot::Skip,
                (axis @ ("x" | "y" | "z"), PropertyKind::Scalar(ty)) => {
                    // f32 cannot hold every 32-bit integer, so those and doubles keep f64 on output.
                    if matches!(ty, ScalarType::F64 | ScalarType::I32 | ScalarType::U32) {
                        sink.position_type = ScalarType::F64;
                    }
                    Slot::Pos(match axis {
                        "x" => 0,
                        "y" => 1,
                        _ => 2,
                    })
                }
                (name, PropertyKind::Scalar(ty)) => {
                    let canonical = match name.strip_prefix("diffuse_") {
                        Some(c @ ("red" | "green" | "blue")) if !has(c) => c,
                        _ => name,
                    };
                    sink.names.push(canonical.to_string());
                    sink.fields.push(FieldData::with_capacity(ty, reserve));
                    Slot::Field(sink.fields.len() - 1)
                }
            };
            sink.slots.push(slot);
        }
        sink
    }

    /// Records the current run still has room for (at least 1).
    fn room(&self) -> usize {
        self.run.saturating_sub(self.positions.len()).max(1)
    }

    /// Passes the run on once it is full.
    fn flush_if_full(&mut self) -> Result<(), FormatError> {
        if self.keep && self.positions.len() >= self.run {
            self.flush()?;
        }
        Ok(())
    }

    /// Passes on what was gathered since the last run, as the next run (an empty one too: it still
    /// names the fields).
    fn flush(&mut self) -> Result<(), FormatError> {
        let Some(out) = self.out.as_deref_mut() else {
            return Ok(());
        };
        let cap = self.run.min(crate::io::RUN_POINTS);
        let (pos, ty) = (&mut self.positions, self.position_type);
        out.run(crate::io::take_run(
            pos,
            ty,
            &self.names,
            &mut self.fields,
            cap,
        ))
    }
}

fn binary_eof(at: u64, el: &ElementDef, done: u64) -> FormatError {
    let size = match el.fixed_size() {
        Some(s) => format!(" of {s} bytes"),
        None => String::new(),
    };
    malformed(
        format!(
            "unexpected end of data at byte {at}: expected {} {} records{size}, got {done}",
            el.count, el.name
        ),
        None,
        Some(at),
        format!("{} {} records{size}", el.count, el.name),
    )
}

fn binary_element<R: Read, const BE: bool>(
    input: &mut Input<R>,
    el: &ElementDef,
    sink: &mut VertexSink<'_>,
) -> Result<(), FormatError> {
    match el.fixed_size() {
        Some(rs) if sink.keep => binary_fixed::<R, BE>(input, el, rs, sink),
        Some(rs) => {
            let want = el.count.saturating_mul(rs as u64);
            let got = input.skip(want).map_err(io_err)?;
            if got < want {
                return Err(binary_eof(input.offset(), el, got / rs.max(1) as u64));
            }
            Ok(())
        }
        None => binary_records::<R, BE>(input, el, sink),
    }
}

/// The hot path: whole runs of fixed-size records are decoded column by column straight from the
/// input buffer, with the type and byte order resolved once per column and run.
fn binary_fixed<R: Read, const BE: bool>(
    input: &mut Input<R>,
    el: &ElementDef,
    rs: usize,
    sink: &mut VertexSink<'_>,
) -> Result<(), FormatError> {
    let mut axes = [(ScalarType::F32, 0usize); 3];
    let mut columns = Vec::new();
    let mut offset = 0;
    for (p, slot) in el.properties.iter().zip(&sink.slots) {
        if let PropertyKind::Scalar(ty) = p.kind {
            match *slot {
                Slot::Pos(k) => axes[k] = (ty, offset),
                Slot::Field(i) => columns.push((i, offset)),
                Slot::Skip => {}
            }
            offset += ty.size();
        }
    }
    let mut done = 0u64;
    while done < el.count {
        let have = input.fill(rs).map_err(io_err)?;
        if have < rs {
            return Err(binary_eof(input.offset() + have as u64, el, done));
        }
        let n = (have / rs)
            .min(usize::try_from(el.count - done).unwrap_or(usize::MAX))
            .min(sink.room());
        let chunk = &input.avail()[..n * rs];
        decode_positions::<BE>(axes, chunk, rs, &mut sink.positions);
        for &(i, off) in &columns {
            with_column!(&mut sink.fields[i], v => decode_column::<_, BE>(chunk, rs, off, v));
        }
        input.consume(n * rs);
        done += n as u64;
        sink.flush_if_full()?;
    }
    Ok(())
}

fn decode_positions<const BE: bool>(
    axes: [(ScalarType, usize); 3],
    chunk: &[u8],
    rs: usize,
    dst: &mut Vec<[f64; 3]>,
) {
    let [(tx, ox), (ty, oy), (tz, oz)] = axes;
    if tx == ty && ty == tz {
        with_type!(tx, T => decode_xyz::<T, BE>(chunk, rs, [ox, oy, oz], dst));
    } else {
        // Mixed axis types are rare: zero-fill, then one pass per axis.
        let start = dst.len();
        dst.resize(start + chunk.len() / rs, [0.0; 3]);
        for (k, (t, off)) in axes.into_iter().enumerate() {
            with_type!(t, T => decode_axis::<T, BE>(chunk, rs, off, k, &mut dst[start..]));
        }
    }
}

#[inline(always)]
fn decode_xyz<T: Scalar, const BE: bool>(
    chunk: &[u8],
    rs: usize,
    off: [usize; 3],
    dst: &mut Vec<[f64; 3]>,
) {
    dst.extend(chunk.chunks_exact(rs).map(|r| {
        [
            T::read::<BE>(&r[off[0]..]).to_f64(),
            T::read::<BE>(&r[off[1]..]).to_f64(),
            T::read::<BE>(&r[off[2]..]).to_f64(),
        ]
    }));
}

#[inline(always)]
fn decode_axis<T: Scalar, const BE: bool>(
    chunk: &[u8],
    rs: usize,
    off: usize,
    k: usize,
    dst: &mut [[f64; 3]],
) {
    for (r, p) in chunk.chunks_exact(rs).zip(dst) {
        p[k] = T::read::<BE>(&r[off..]).to_f64();
    }
}

#[inline(always)]
fn decode_column<T: Scalar, const BE: bool>(chunk: &[u8], rs: usize, off: usize, v: &mut Vec<T>) {
    v.extend(chunk.chunks_exact(rs).map(|r| T::read::<BE>(&r[off..])));
}

/// Records with list properties, one property at a time (faces, or the rare vertex with a list).
fn binary_records<R: Read, const BE: bool>(
    input: &mut Input<R>,
    el: &ElementDef,
    sink: &mut VertexSink<'_>,
) -> Result<(), FormatError> {
    for done in 0..el.count {
        let mut pos = [0.0; 3];
        for (p, slot) in el.properties.iter().zip(&sink.slots) {
            match p.kind {
                PropertyKind::Scalar(ty) => {
                    let have = input.fill(ty.size()).map_err(io_err)?;
                    if have < ty.size() {
                        return Err(binary_eof(input.offset() + have as u64, el, done));
                    }
                    let b = input.avail();
                    match *slot {
                        Slot::Pos(k) => pos[k] = read_f64::<BE>(ty, b),
                        Slot::Field(i) => push_bytes::<BE>(&mut sink.fields[i], b),
                        Slot::Skip => {}
                    }
                    input.consume(ty.size());
                }
                PropertyKind::List { count, item } => {
                    let at = input.offset();
                    let have = input.fill(count.size()).map_err(io_err)?;
                    if have < count.size() {
                        return Err(binary_eof(at + have as u64, el, done));
                    }
                    let n = read_f64::<BE>(count, input.avail());
                    input.consume(count.size());
                    let Some(n) = list_len(n) else {
                        return Err(malformed(
                            format!(
                                "invalid list length {n} at byte {at} in {} record {done} (property '{}')",
                                el.name, p.name
                            ),
                            None,
                            Some(at),
                            format!("a non-negative whole {} list length", type_name(count)),
                        ));
                    };
                    let want = n.saturating_mul(item.size() as u64);
                    if input.skip(want).map_err(io_err)? < want {
                        return Err(binary_eof(input.offset(), el, done));
                    }
                }
            }
        }
        if sink.keep {
            sink.positions.push(pos);
            sink.flush_if_full()?;
        }
    }
    Ok(())
}

/// A list length read in any type (ant.ply stores it as float32) must be a whole, non-negative number.
fn list_len(n: f64) -> Option<u64> {
    (n >= 0.0 && n.fract() == 0.0 && n < u32::MAX as f64 * 2.0).then_some(n as u64)
}

/// One record per line; blank lines between records are tolerated.
fn ascii_element<R: Read>(
    input: &mut Input<R>,
    el: &ElementDef,
    line_no: &mut u64,
    sink: &mut VertexSink<'_>,
) -> Result<(), FormatError> {
    if el.properties.is_empty() {
        return Ok(());
    }
    let mut done = 0u64;
    while done < el.count {
        *line_no += 1;
        let n = *line_no;
        let (content, total) = match input.line(MAX_ASCII_LINE).map_err(io_err)? {
            Line::Found { content, total } => (content, total),
            Line::Eof => {
                return Err(malformed(
                    format!(
                        "unexpected end of data at line {n}: expected {} {} records, got {done}",
                        el.count, el.name
                    ),
                    Some(n),
                    None,
                    format!("{} {} records", el.count, el.name),
                ));
            }
            Line::TooLong => {
                return Err(malformed(
                    format!("line {n} is over {MAX_ASCII_LINE} bytes"),
                    Some(n),
                    None,
                    format!("one {} record per line", el.name),
                ));
            }
        };
        let Ok(text) = std::str::from_utf8(&input.avail()[..content]) else {
            return Err(malformed(
                format!("line {n} is not ascii text"),
                Some(n),
                None,
                format!("a {} record of ascii numbers", el.name),
            ));
        };
        if !text.trim_ascii().is_empty() {
            ascii_record(text, n, el, sink)?;
            done += 1;
        }
        input.consume(total);
    }
    Ok(())
}

fn ascii_record(
    text: &str,
    n: u64,
    el: &ElementDef,
    sink: &mut VertexSink<'_>,
) -> Result<(), FormatError> {
    let mut toks = text.split_ascii_whitespace();
    let mut pos = [0.0; 3];
    for (p, slot) in el.properties.iter().zip(&sink.slots) {
        let missing = || {
            malformed(
                format!(
                    "line {n}: the line ends before {} property '{}'",
                    el.name, p.name
                ),
                Some(n),
                None,
                format!("{} values of a {} record", el.properties.len(), el.name),
            )
        };
        let bad = |tok: &str, ty: ScalarType| {
            malformed(
                format!(
                    "line {n}: cannot read '{tok}' as {} for {} property '{}'",
                    type_name(ty),
                    el.name,
                    p.name
                ),
                Some(n),
                None,
                format!("a {} value", type_name(ty)),
            )
        };
        let tok = toks.next().ok_or_else(missing)?;
        match p.kind {
            PropertyKind::Scalar(ty) => match *slot {
                Slot::Pos(k) => pos[k] = parse_position(ty, tok).ok_or_else(|| bad(tok, ty))?,
                Slot::Field(i) => {
                    if !push_token(&mut sink.fields[i], tok) {
                        return Err(bad(tok, ty));
                    }
                }
                Slot::Skip => {
                    parse_f64(ty, tok).ok_or_else(|| bad(tok, ty))?;
                }
            },
            PropertyKind::List { count, .. } => {
                let len = parse_f64(count, tok)
                    .and_then(list_len)
                    .ok_or_else(|| bad(tok, count))?;
                for _ in 0..len {
                    toks.next().ok_or_else(missing)?;
                }
            }
        }
    }
    if let Some(extra) = toks.next() {
        return Err(malformed(
            format!(
                "line {n}: unexpected extra value '{extra}' after the {} properties of a {} record",
                el.properties.len(),
                el.name
            ),
            Some(n),
            None,
            format!("one {} record per line", el.name),
        ));
    }
    if sink.keep {
        sink.positions.push(pos);
        sink.flush_if_full()?;
    }
    Ok(())
}
