//! LAS / LAZ 1.2–1.4 through the `las` crate (LAZ via its pure-Rust `laz` feature).
//!
//! The crate needs `Read + Seek`. From a seekable reader (a stored blob, a file) the points are
//! decoded in place, run by run, never holding the file. An upload stream is only checked as it
//! arrives (`check_stream`: the public header's limits, then the length); its points are read from
//! the store afterwards. `read_buffered_into` serves the one caller left with a plain stream (a
//! pipe into the CLI): it buffers the file in memory, at most the upload limit.
//! Scale, offset, point format and version go into `CloudMeta::las` so a LAS download re-encodes
//! the same integers. Kept as fields: `intensity`, `return_number`, `number_of_returns`,
//! `classification`, `scan_angle`, `user_data`, `point_source_id`, `gps_time`, `red green blue`
//! (u16, as LAS stores them) and `nir`, plus the flags `scan_direction`, `edge_of_flight_line`,
//! `synthetic`, `key_point`, `withheld`, `overlap`, `scanner_channel` (u8) when any point sets one.

use std::io::{self, BufReader, Cursor, Read, Seek, SeekFrom, Write};

use las::point::Classification;
use las::{Point, Transform, Vector};

use crate::cloud::{Field, FieldData, LasMeta, PointCloud, ScalarType};
use crate::io::{DecodeLimits, Decoded, Decoding, FormatError, PointSink};

/// The 1.4 public header is the longest (375 bytes).
const MAX_PUBLIC_HEADER: u64 = 375;
/// Points decoded per call into the crate.
const CHUNK: u64 = 1 << 20;

/// Per-point LAS flags, kept as u8 0/1 fields (scanner_channel 0..3) only when some point sets them.
const FLAGS: [&str; 7] = [
    "scan_direction",
    "edge_of_flight_line",
    "synthetic",
    "key_point",
    "withheld",
    "overlap",
    "scanner_channel",
];

/// True for the fields a LAS record can carry; anything else is dropped on write.
pub fn carries(name: &str) -> bool {
    ATTRIBUTES.contains(&name) || FLAGS.contains(&name)
}

/// The attribute fields, in the order they are read.
const ATTRIBUTES: [&str; 12] = [
    "intensity",
    "return_number",
    "number_of_returns",
    "classification",
    "scan_angle",
    "user_data",
    "point_source_id",
    "gps_time",
    "red",
    "green",
    "blue",
    "nir",
];

fn malformed(message: String, byte: Option<u64>, expected: &str) -> FormatError {
    FormatError::Malformed {
        message,
        line: None,
        byte,
        expected: Some(expected.into()),
    }
}

fn crate_err(e: las::Error) -> FormatError {
    malformed(
        format!("invalid LAS data: {e}"),
        None,
        "a valid LAS/LAZ file",
    )
}

/// Runs a call that decodes points in the `las`/`laz` crates, turning a panic in them into a
/// malformed-input error. Their LAZ decoder indexes its models with symbols decoded from the bytes,
/// which only well-formed streams keep in range: corrupt point data made it index out of bounds
/// (`tests/data/fuzz/las/laz-model-index-panic`), a 500 and a panic in the log instead of a 422.
/// Only the crate call is inside, so a panic of pointd's own still surfaces.
fn decoding<T>(f: impl FnOnce() -> las::Result<T>) -> Result<T, FormatError> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
        Ok(r) => r.map_err(crate_err),
        Err(payload) => {
            let why = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_default();
            Err(malformed(
                format!("corrupt LAS/LAZ point data: the decoder failed ({why})"),
                None,
                "a valid LAS/LAZ file",
            ))
        }
    }
}

/// The columns of a LAS read, one per dimension the point format has, filled point by point.
struct Columns {
    format: las::point::Format,
    positions: Vec<[f64; 3]>,
    intensity: Vec<u16>,
    return_number: Vec<u8>,
    number_of_returns: Vec<u8>,
    classification: Vec<u8>,
    scan_angle: Vec<f32>,
    user_data: Vec<u8>,
    point_source_id: Vec<u16>,
    gps_time: Vec<f64>,
    rgb: [Vec<u16>; 3],
    nir: Vec<u16>,
    /// One column per name of `FLAGS`, in order.
    flags: [Vec<u8>; 7],
}

impl Columns {
    fn new(n: usize, format: las::point::Format) -> Columns {
        Columns {
            format,
            positions: Vec::with_capacity(n),
            intensity: Vec::with_capacity(n),
            return_number: Vec::with_capacity(n),
            number_of_returns: Vec::with_capacity(n),
            classification: Vec::with_capacity(n),
            scan_angle: Vec::with_capacity(n),
            user_data: Vec::with_capacity(n),
            point_source_id: Vec::with_capacity(n),
            gps_time: Vec::new(),
            rgb: Default::default(),
            nir: Vec::new(),
            flags: Default::default(),
        }
    }

    fn push(&mut self, p: &las::Point) {
        let format = self.format;
        self.positions.push([p.x, p.y, p.z]);
        // Legacy formats spell "overlap" as class 12, which the crate turns into a flag.
        let legacy_overlap = p.is_overlap && !format.is_extended;
        for (k, v) in [
            (p.scan_direction == las::point::ScanDirection::LeftToRight) as u8,
            p.is_edge_of_flight_line as u8,
            p.is_synthetic as u8,
            p.is_key_point as u8,
            p.is_withheld as u8,
            (p.is_overlap && !legacy_overlap) as u8,
            p.scanner_channel,
        ]
        .into_iter()
        .enumerate()
        {
            self.flags[k].push(v);
        }
        self.intensity.push(p.intensity);
        self.return_number.push(p.return_number);
        self.number_of_returns.push(p.number_of_returns);
        self.classification.push(if legacy_overlap {
            12
        } else {
            u8::from(p.classification)
        });
        self.scan_angle.push(p.scan_angle);
        self.user_data.push(p.user_data);
        self.point_source_id.push(p.point_source_id);
        if format.has_gps_time {
            self.gps_time.push(p.gps_time.unwrap_or(0.0));
        }
        if format.has_color {
            let c = p.color.unwrap_or_default();
            self.rgb[0].push(c.red);
            self.rgb[1].push(c.green);
            self.rgb[2].push(c.blue);
        }
        if format.has_nir {
            self.nir.push(p.nir.unwrap_or(0));
        }
    }

    /// The points gathered since the last run, with the format's dimensions and every flag column
    /// as fields (the sink leaves out the flags no point sets: `Decoded::drop_if_zero`).
    /// `next`: the points to make room for in the following run.
    fn take_run(&mut self, next: usize) -> PointCloud {
        let format = self.format;
        let mut fresh = Columns::new(next, format);
        std::mem::swap(self, &mut fresh);
        let c = fresh;
        let mut fields = vec![
            ("intensity", FieldData::U16(c.intensity)),
            ("return_number", FieldData::U8(c.return_number)),
            ("number_of_returns", FieldData::U8(c.number_of_returns)),
            ("classification", FieldData::U8(c.classification)),
            ("scan_angle", FieldData::F32(c.scan_angle)),
            ("user_data", FieldData::U8(c.user_data)),
            ("point_source_id", FieldData::U16(c.point_source_id)),
        ];
        if format.has_gps_time {
            fields.push(("gps_time", FieldData::F64(c.gps_time)));
        }
        if format.has_color {
            let [r, g, b] = c.rgb;
            fields.push(("red", FieldData::U16(r)));
            fields.push(("green", FieldData::U16(g)));
            fields.push(("blue", FieldData::U16(b)));
        }
        if format.has_nir {
            fields.push(("nir", FieldData::U16(c.nir)));
        }
        for (name, values) in FLAGS.iter().zip(c.flags) {
            fields.push((name, FieldData::U8(values)));
        }
        PointCloud {
            positions: c.positions,
            position_type: ScalarType::F64,
            fields: fields
                .into_iter()
                .map(|(name, data)| Field {
                    name: name.into(),
                    data,
                })
                .collect(),
            meta: Default::default(),
        }
    }
}

/// What the public header says, checked against the limits and the body length.
struct Claim {
    points: u64,
    compressed: bool,
    /// Bytes an uncompressed file needs for the points it claims.
    need: u128,
    /// Where the point data starts (a LAZ file's chunk table offset is there).
    data_start: u64,
    /// Where the VLRs start, and how many there are.
    header_size: u64,
    vlrs: u32,
    /// Bytes per point record.
    record_length: u64,
}

/// Reads and checks the public header from the first bytes of `reader` (into `buf`): a point
/// count over the limit, or more points than `limits.body_len` bytes can hold, is refused before
/// anything else is read.
fn read_claim(
    reader: &mut impl Read,
    buf: &mut Vec<u8>,
    limits: DecodeLimits,
) -> Result<Claim, FormatError> {
    reader
        .take(MAX_PUBLIC_HEADER)
        .read_to_end(buf)
        .map_err(|e| FormatError::Io(e.to_string()))?;
    if !buf.starts_with(b"LASF") {
        return Err(malformed(
            "not a LAS file: it does not start with `LASF`".into(),
            Some(0),
            "the LASF signature",
        ));
    }
    let raw = las::raw::Header::read_from(Cursor::new(&buf)).map_err(|e| {
        malformed(
            format!(
                "the LAS public header is truncated or invalid ({} bytes): {e}",
                buf.len()
            ),
            Some(buf.len() as u64),
            "a complete LAS public header",
        )
    })?;
    let points = match raw.large_file {
        Some(l) if l.number_of_point_records > 0 => l.number_of_point_records,
        _ => raw.number_of_point_records as u64,
    };
    if points > limits.max_points {
        return Err(FormatError::TooLarge(format!(
            "the LAS header claims {points} points, over the limit of {}",
            limits.max_points
        )));
    }
    let compressed = raw.point_data_record_format & 0x80 != 0;
    let need =
        raw.offset_to_point_data as u128 + points as u128 * raw.point_data_record_length as u128;
    if let Some(body) = limits.body_len
        && !compressed
        && need > body as u128
    {
        return Err(malformed(
            format!(
                "the LAS header claims {points} points of {} bytes from byte {}, needing {need} bytes, but the file has {body}",
                raw.point_data_record_length, raw.offset_to_point_data
            ),
            Some(body),
            &format!("{need} bytes"),
        ));
    }
    Ok(Claim {
        points,
        compressed,
        need,
        data_start: raw.offset_to_point_data as u64,
        header_size: raw.header_size as u64,
        vlrs: raw.number_of_variable_length_records,
        record_length: raw.point_data_record_length as u64,
    })
}

/// Refuses a LAZ file whose chunk table claims more chunks than the file has bytes (each chunk
/// holds at least its first point): the `laz` crate sizes the table from that count before reading
/// it, so a 2 KiB file made it allocate 1.3 GB (found by fuzzing; docs/fuzzing.md). Offsets that
/// do not point into the file are left to the crate, which reports them. Returns the table's
/// chunk count when there is one.
fn check_chunk_table(
    reader: &mut (impl Read + Seek),
    claim: &Claim,
    file_len: u64,
) -> Result<Option<u64>, FormatError> {
    if !claim.compressed {
        return Ok(None);
    }
    let mut read_at = |pos: SeekFrom| -> Option<[u8; 8]> {
        let mut word = [0u8; 8];
        reader.seek(pos).ok()?;
        reader.read_exact(&mut word).ok()?;
        Some(word)
    };
    let Some(word) = read_at(SeekFrom::Start(claim.data_start)) else {
        return Ok(None);
    };
    let mut offset = i64::from_le_bytes(word);
    // -1: the writer could not seek back, and put the offset in the file's last 8 bytes.
    if offset == -1 {
        match read_at(SeekFrom::End(-8)) {
            Some(word) => offset = i64::from_le_bytes(word),
            None => return Ok(None),
        }
    }
    let Ok(offset) = u64::try_from(offset) else {
        return Ok(None);
    };
    let Some(table) = read_at(SeekFrom::Start(offset)) else {
        return Ok(None);
    };
    let chunks = u32::from_le_bytes([table[4], table[5], table[6], table[7]]) as u64;
    if chunks > file_len {
        return Err(malformed(
            format!(
                "the LAZ chunk table at byte {offset} claims {chunks} chunks, more than the file's {file_len} bytes can hold"
            ),
            Some(offset + 4),
            "at most one chunk per byte of the file",
        ));
    }
    Ok(Some(chunks))
}

/// Refuses an uncompressed file that ends before the points its header claims.
fn check_length(claim: &Claim, file_len: u64) -> Result<(), FormatError> {
    if !claim.compressed && claim.need > file_len as u128 {
        return Err(malformed(
            format!(
                "the LAS point data ends at byte {file_len}, before the {} points the header claims",
                claim.points
            ),
            Some(file_len),
            &format!("{} bytes", claim.need),
        ));
    }
    Ok(())
}

/// Checks an upload stream as it arrives, holding only the header: the limits up front, then the
/// length. The points are decoded from the stored file afterwards (`read_into`).
pub fn check_stream(mut reader: impl Read, limits: DecodeLimits) -> Result<(), FormatError> {
    let mut buf = Vec::new();
    let claim = read_claim(&mut reader, &mut buf, limits)?;
    let rest =
        io::copy(&mut reader, &mut io::sink()).map_err(|e| FormatError::Io(e.to_string()))?;
    check_length(&claim, buf.len() as u64 + rest)
}

/// Reads a LAS or LAZ file from a stream that cannot seek, buffering it in memory.
pub fn read_buffered_into(
    mut reader: impl Read,
    limits: DecodeLimits,
    out: &mut dyn PointSink,
) -> Decoding {
    let mut buf = Vec::new();
    let claim = read_claim(&mut reader, &mut buf, limits)?;
    reader
        .read_to_end(&mut buf)
        .map_err(|e| FormatError::Io(e.to_string()))?;
    check_length(&claim, buf.len() as u64)?;
    read_into(Cursor::new(buf), limits, out)
}

/// The bounds a LAS/LAZ header states (`None` for other formats or an unreadable header): a hint
/// only, which writers usually but not always get exactly right.
pub fn header_bounds(
    format: crate::io::Format,
    reader: impl Read + Seek + Send + Sync + 'static,
) -> Option<([f64; 3], [f64; 3])> {
    if !matches!(format, crate::io::Format::Las | crate::io::Format::Laz) {
        return None;
    }
    let r = decoding(|| las::Reader::new(BufReader::new(reader))).ok()?;
    let b = r.header().bounds();
    Some(([b.min.x, b.min.y, b.min.z], [b.max.x, b.max.y, b.max.z]))
}

/// Reads a LAS or LAZ file.
pub fn read(reader: impl Read, limits: DecodeLimits) -> Result<PointCloud, FormatError> {
    crate::io::collect(|sink| read_buffered_into(reader, limits, sink))
}

/// Reads a LAS or LAZ file in place, run by run.
pub fn read_into<R: Read + Seek + Send + Sync + 'static>(
    reader: R,
    limits: DecodeLimits,
    out: &mut dyn PointSink,
) -> Decoding {
    read_ranges_into(reader, limits, None, out)
}

/// `read_into` of the points in `ranges` only (ascending, disjoint `start..end` of point indices):
/// LAZ seeks through its chunk table, so a tiled job reads only the chunks its tiles need. Every
/// range ends its run (runs never span two ranges), and the last run may be empty.
pub fn read_ranges_into<R: Read + Seek + Send + Sync + 'static>(
    mut reader: R,
    limits: DecodeLimits,
    ranges: Option<&[(u64, u64)]>,
    out: &mut dyn PointSink,
) -> Decoding {
    let io_err = |e: io::Error| FormatError::Io(e.to_string());
    let file_len = reader.seek(SeekFrom::End(0)).map_err(io_err)?;
    reader.seek(SeekFrom::Start(0)).map_err(io_err)?;
    let mut buf = Vec::new();
    let claim = read_claim(&mut reader, &mut buf, limits)?;
    check_length(&claim, file_len)?;
    let table_chunks = check_chunk_table(&mut reader, &claim, file_len)?;
    let points = claim.points;
    reader.seek(SeekFrom::Start(0)).map_err(io_err)?;
    if let Some(vlr) = laszip_vlr(&mut reader, &claim) {
        let seeks = ranges.is_some_and(|r| r.len() > 1 || r.first().is_some_and(|f| f.0 > 0));
        check_layers(&mut reader, &vlr, &claim, table_chunks, file_len, seeks)?;
        check_variable_chunks(&mut reader, &vlr, &claim)?;
    }
    reader.seek(SeekFrom::Start(0)).map_err(io_err)?;
    let mut r = decoding(|| las::Reader::new(BufReader::with_capacity(1 << 20, reader)))?;
    let header = r.header().clone();
    let format = *header.point_format();
    let t = header.transforms();
    let version = header.version();
    let run = out.run_points().max(1) as u64;
    // LAZ has no minimum size per point, so reserve by the file's size; vectors grow past it if needed.
    let reserve = points.min(file_len).min(run);
    let mut columns = Columns::new(usize::try_from(reserve).unwrap_or(0), format);
    let whole = [(0, points)];
    let ranges = ranges.unwrap_or(&whole);
    for (k, &(start, end)) in ranges.iter().enumerate() {
        let end = end.min(points);
        if start >= end {
            continue;
        }
        if ranges.len() > 1 || start > 0 {
            decoding(|| r.seek(start))?;
        }
        let mut done = start;
        while done < end {
            let data = decoding(|| r.read_points(CHUNK.min(end - done).min(run)))?;
            if data.is_empty() {
                return Err(malformed(
                    format!("the LAS data ends after {done} of {points} points"),
                    None,
                    &format!("{points} points"),
                ));
            }
            for p in data.points() {
                columns.push(&p.map_err(crate_err)?);
            }
            done += data.len() as u64;
            let last_range = k + 1 == ranges.len();
            let full = columns.positions.len() as u64 >= run;
            if (full && done < end) || (done >= end && !last_range) {
                let next = (end - done).clamp(1, run);
                out.run(columns.take_run(usize::try_from(next).unwrap_or(0)))?;
            }
        }
    }
    out.run(columns.take_run(0))?;
    let mut plain_format = format;
    plain_format.is_compressed = false;
    Ok(Decoded {
        meta: crate::cloud::CloudMeta {
            las: Some(LasMeta {
                scale: [t.x.scale, t.y.scale, t.z.scale],
                offset: [t.x.offset, t.y.offset, t.z.offset],
                point_format: plain_format.to_u8().map_err(crate_err)?,
                version: (version.major, version.minor),
            }),
            ..Default::default()
        },
        drop_if_zero: &FLAGS,
        ..Default::default()
    })
}

/// The data of a compressed file's LASzip VLR, if it can be read (else the crate reports why).
fn laszip_vlr(reader: &mut (impl Read + Seek), claim: &Claim) -> Option<Vec<u8>> {
    if !claim.compressed {
        return None;
    }
    reader.seek(SeekFrom::Start(claim.header_size)).ok()?;
    for _ in 0..claim.vlrs {
        let vlr = las::raw::Vlr::read_from(&mut *reader, false).ok()?;
        if vlr.user_id.starts_with(b"laszip encoded") && vlr.record_id == 22204 {
            return Some(vlr.data);
        }
    }
    None
}

/// Refuses a LAZ file with variable-size chunks whose chunk table lists fewer points than the
/// header claims: the `laz` crate looks each chunk's point count up in the table and panicked
/// (index out of bounds) past its end (found by fuzzing; docs/fuzzing.md). The table is at most
/// one chunk per byte of the file (`check_chunk_table`), so reading it here is bounded.
fn check_variable_chunks(
    reader: &mut (impl Read + Seek),
    vlr: &[u8],
    claim: &Claim,
) -> Result<(), FormatError> {
    let Ok(vlr) = laz::LazVlr::from_buffer(vlr) else {
        return Ok(());
    };
    // The crate splits each record by the items' sizes and panicked (slice out of range) when
    // they add up to more than the header's record length (found by fuzzing).
    let items: u64 = vlr.items().iter().map(|i| u64::from(i.size())).sum();
    if items != claim.record_length {
        return Err(malformed(
            format!(
                "the LASzip VLR's items take {items} bytes per point, but the header's point records are {} bytes",
                claim.record_length
            ),
            None,
            "LASzip items matching the point record length",
        ));
    }
    if !vlr.uses_variable_size_chunks() {
        return Ok(());
    }
    reader
        .seek(SeekFrom::Start(claim.data_start))
        .map_err(|e| FormatError::Io(e.to_string()))?;
    // Without a readable table the crate refuses the file itself, or reads each chunk's count.
    let Ok(table) = laz::laszip::ChunkTable::read_from(&mut *reader, &vlr) else {
        return Ok(());
    };
    let listed: u64 = table
        .as_ref()
        .iter()
        .map(|c| c.point_count)
        .fold(0, u64::saturating_add);
    if listed < claim.points {
        return Err(malformed(
            format!(
                "the LAZ chunk table lists {listed} points in {} chunks, but the header claims {}",
                table.len(),
                claim.points
            ),
            Some(claim.data_start),
            "a chunk table covering every point",
        ));
    }
    Ok(())
}

/// Refuses a LAZ file with the layered compression (point formats 6 to 10) whose chunks claim
/// layers larger than what is left of the file: the `laz` crate allocates each layer's claimed
/// size before reading it, so a 2 KiB file made it allocate 604 MB (found by fuzzing;
/// docs/fuzzing.md). Walks the chunk headers where the crate will read them: the first point raw,
/// a point count, one size per layer, then the layers.
fn check_layers(
    reader: &mut (impl Read + Seek),
    raw_vlr: &[u8],
    claim: &Claim,
    table_chunks: Option<u64>,
    file_len: u64,
    seeks: bool,
) -> Result<(), FormatError> {
    let Ok(vlr) = laz::LazVlr::from_buffer(raw_vlr) else {
        return Ok(()); // the crate reports a broken VLR itself
    };
    let mut layers = 0u64;
    for item in vlr.items() {
        layers += match item.item_type() {
            laz::LazItemType::Point14 => 9,
            laz::LazItemType::RGB14 | laz::LazItemType::WavePacket14 => 1,
            laz::LazItemType::RGBNIR14 => 2,
            laz::LazItemType::Byte14(n) => n as u64,
            // LASzip 1 and 2 items are not layered: their decoder reads as it goes.
            _ => return Ok(()),
        };
    }
    // Every chunk holds a size per layer; more layers than bytes cannot be.
    if 4 * layers > file_len {
        return Err(malformed(
            format!("the LASzip VLR declares {layers} compressed layers, more than the file holds"),
            None,
            "a LASzip VLR that fits the file",
        ));
    }
    // A variable chunk size has its chunks listed in the table; the crate reads a fixed size's
    // sequentially, chunk_size points each.
    // The VLR's first field: 1 is "point-wise", where the crate decodes the points as one chunk
    // and reads no chunk table offset, whatever the items (layered items included: the crate
    // picks the layered decoder by their version). Read from the bytes: `laz` keeps it private.
    let pointwise = raw_vlr.get(..2) == Some(&1u16.to_le_bytes()[..]);
    let chunks = if pointwise {
        1
    } else if vlr.uses_variable_size_chunks() {
        table_chunks.unwrap_or(1)
    } else {
        claim.points.div_ceil(u64::from(vlr.chunk_size()).max(1))
    };
    let raw_point: u64 = vlr.items().iter().map(|i| u64::from(i.size())).sum();
    // The point data starts with the chunk table's offset (8 bytes), then the first chunk; a
    // point-wise file's with its one chunk (the `las` fuzzer's `laz-pointwise-layer-size-1.6GB` put
    // layered items in one, and the walk 8 bytes off missed its 1.68 GB layer claim).
    let mut pos = claim.data_start + if pointwise { 0 } else { 8 };
    let mut sizes = vec![0u8; 4 * layers as usize];
    let mut starts = Vec::new();
    for _ in 0..chunks {
        if seeks {
            starts.push(pos);
        }
        match chunk_layers(reader, pos, raw_point, &mut sizes, file_len)? {
            Some(end) => pos = end,
            None => break, // a truncated chunk: the crate reports where the data ends
        }
    }
    // A seek (a tiled job's ranged read) starts at a chunk where the chunk table's byte counts put
    // it, then reads on chunk by chunk from there; the walk above checked only the chunks that
    // follow one another from the first. A well-formed table puts every chunk where the walk found
    // it, so a read that seeks refuses any other start. A whole read ignores the table, as the
    // crate does, so a file with a broken table still loads whole.
    if pointwise || !seeks {
        return Ok(());
    }
    reader
        .seek(SeekFrom::Start(claim.data_start))
        .map_err(|e| FormatError::Io(e.to_string()))?;
    if let Ok(table) = laz::laszip::ChunkTable::read_from(&mut *reader, &vlr) {
        let mut start = claim.data_start + 8;
        for (k, entry) in table.as_ref().iter().enumerate() {
            if start >= file_len {
                break;
            }
            if starts.get(k) != Some(&start) {
                return Err(malformed(
                    format!(
                        "the LAZ chunk table puts chunk {k} at byte {start}, where the file has no chunk start"
                    ),
                    Some(start),
                    "a chunk table matching the chunks",
                ));
            }
            start = start.saturating_add(entry.byte_count);
        }
    }
    Ok(())
}

/// Checks the layer sizes of the layered LAZ chunk starting at `pos` (its first point raw, its
/// point count, then one size per layer) against what is left of the file; the end of its layers,
/// or `None` when the file ends inside its header.
fn chunk_layers(
    reader: &mut (impl Read + Seek),
    pos: u64,
    raw_point: u64,
    sizes: &mut [u8],
    file_len: u64,
) -> Result<Option<u64>, FormatError> {
    let at = pos.saturating_add(raw_point + 4);
    if at.saturating_add(sizes.len() as u64) > file_len {
        return Ok(None);
    }
    reader
        .seek(SeekFrom::Start(at))
        .and_then(|_| reader.read_exact(sizes))
        .map_err(|e| FormatError::Io(e.to_string()))?;
    let end = at + sizes.len() as u64;
    let total: u64 = sizes
        .chunks_exact(4)
        .map(|b| u64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])))
        .sum();
    if total > file_len - end {
        return Err(malformed(
            format!(
                "the LAZ chunk at byte {pos} claims {total} bytes of layers, but the file has {} bytes after its header",
                file_len - end
            ),
            Some(at),
            "layer sizes within the file",
        ));
    }
    Ok(Some(end + total))
}

/// The point format to write: the one read when it still fits the fields, else the smallest that
/// carries GPS time and colour when the cloud has them.
fn point_format(cloud: &PointCloud) -> u8 {
    let has = |n: &str| cloud.field(n).is_some();
    let gps = has("gps_time");
    let colour = has("red") && has("green") && has("blue");
    let nir = has("nir");
    let extended = cloud.meta.las.is_some_and(|l| l.point_format >= 6);
    if extended {
        match (colour, nir) {
            (true, true) => 8,
            (true, false) => 7,
            _ => 6,
        }
    } else {
        match (gps, colour) {
            (false, false) => 0,
            (true, false) => 1,
            (false, true) => 2,
            (true, true) => 3,
        }
    }
}

/// Scale and offset: the stored ones when every finite point still fits in i32 with them, else
/// millimetres (coarser if the extent needs it) from the floor of the minimum.
fn transforms(cloud: &PointCloud) -> Vector<Transform> {
    let fits = |scale: [f64; 3], offset: [f64; 3]| {
        cloud
            .positions
            .iter()
            .filter(|p| p.iter().all(|c| c.is_finite()))
            .all(|p| {
                (0..3).all(|k| {
                    let q = ((p[k] - offset[k]) / scale[k]).round();
                    q >= i32::MIN as f64 && q <= i32::MAX as f64
                })
            })
    };
    let (scale, offset) = match cloud.meta.las {
        Some(l) if fits(l.scale, l.offset) => (l.scale, l.offset),
        _ => {
            let (lo, hi) = cloud.bounds().unwrap_or(([0.0; 3], [0.0; 3]));
            let offset = [lo[0].floor(), lo[1].floor(), lo[2].floor()];
            let mut scale = [0.001; 3];
            for k in 0..3 {
                while (hi[k] - offset[k]) / scale[k] > i32::MAX as f64 / 2.0 {
                    scale[k] *= 10.0;
                }
            }
            (scale, offset)
        }
    };
    let t = |k: usize| Transform {
        scale: scale[k],
        offset: offset[k],
    };
    Vector {
        x: t(0),
        y: t(1),
        z: t(2),
    }
}

/// LAS colours are u16: u8 colours widen by 257 (255 → 65535), floats in 0..1 scale to 0..65535.
fn colour16(cloud: &PointCloud, name: &str) -> Option<Vec<u16>> {
    let d = &cloud.field(name)?.data;
    let n = cloud.len();
    Some(match d {
        FieldData::U8(v) => v.iter().map(|&c| c as u16 * 257).collect(),
        FieldData::U16(v) => v.clone(),
        FieldData::F32(_) | FieldData::F64(_) => {
            let unit = (0..n).all(|i| d.get_f64(i) <= 1.0);
            (0..n)
                .map(|i| {
                    let v = d.get_f64(i);
                    let v = if unit { v * 65535.0 } else { v };
                    v.round().clamp(0.0, 65535.0) as u16
                })
                .collect()
        }
        _ => (0..n)
            .map(|i| d.get_f64(i).clamp(0.0, 65535.0) as u16)
            .collect(),
    })
}

/// Writes LAS (or LAZ when `compressed`). Points with a non-finite coordinate cannot be quantised
/// and are left out.
pub fn write(cloud: &PointCloud, compressed: bool, mut w: impl Write) -> io::Result<()> {
    let other = |e: las::Error| io::Error::other(format!("LAS encoding failed: {e}"));
    let pf = point_format(cloud);
    let version = match cloud.meta.las {
        Some(l) if (pf < 6 || l.version >= (1, 4)) && l.version >= (1, 2) => l.version,
        _ if pf >= 6 => (1, 4),
        _ => (1, 2),
    };
    let mut builder = las::Builder::from(version);
    let mut format = las::point::Format::new(pf).map_err(other)?;
    format.is_compressed = compressed;
    builder.point_format = format;
    builder.transforms = transforms(cloud);
    builder.generating_software = "pointd".into();
    builder.system_identifier = "pointd".into();
    let header = builder.into_header().map_err(other)?;
    let mut writer = las::Writer::new(Cursor::new(Vec::new()), header).map_err(other)?;
    let num = |name: &str| cloud.field(name).map(|f| &f.data);
    let (intensity, ret, nret, class) = (
        num("intensity"),
        num("return_number"),
        num("number_of_returns"),
        num("classification"),
    );
    let (angle, user, source, gps) = (
        num("scan_angle"),
        num("user_data"),
        num("point_source_id"),
        num("gps_time"),
    );
    let nir = num("nir");
    let flag = |name: &str, i: usize| num(name).is_some_and(|d| d.get_f64(i) != 0.0);
    let rgb = match (
        colour16(cloud, "red"),
        colour16(cloud, "green"),
        colour16(cloud, "blue"),
    ) {
        (Some(r), Some(g), Some(b)) => Some([r, g, b]),
        _ => None,
    };
    let max_return = if pf >= 6 { 15.0 } else { 7.0 };
    let get = |d: Option<&FieldData>, i: usize, lo: f64, hi: f64| {
        d.map_or(0.0, |d| {
            let v = d.get_f64(i);
            if v.is_nan() {
                0.0
            } else {
                v.round().clamp(lo, hi)
            }
        })
    };
    for (i, p) in cloud.positions.iter().enumerate() {
        if !p.iter().all(|c| c.is_finite()) {
            continue;
        }
        let c = get(class, i, 0.0, if pf >= 6 { 255.0 } else { 31.0 }) as u8;
        let (classification, class_overlap) = match Classification::new(c) {
            Ok(cl) => (cl, false),
            Err(_) => (Classification::CreatedNeverClassified, true),
        };
        let point = Point {
            x: p[0],
            y: p[1],
            z: p[2],
            intensity: get(intensity, i, 0.0, 65535.0) as u16,
            return_number: get(ret, i, 0.0, max_return) as u8,
            number_of_returns: get(nret, i, 0.0, max_return) as u8,
            classification,
            is_overlap: class_overlap || flag("overlap", i),
            scan_direction: if flag("scan_direction", i) {
                las::point::ScanDirection::LeftToRight
            } else {
                las::point::ScanDirection::RightToLeft
            },
            is_edge_of_flight_line: flag("edge_of_flight_line", i),
            is_synthetic: flag("synthetic", i),
            is_key_point: flag("key_point", i),
            is_withheld: flag("withheld", i),
            scanner_channel: if pf >= 6 {
                get(num("scanner_channel"), i, 0.0, 3.0) as u8
            } else {
                0
            },
            scan_angle: angle.map_or(0.0, |d| d.get_f64(i) as f32),
            user_data: get(user, i, 0.0, 255.0) as u8,
            point_source_id: get(source, i, 0.0, 65535.0) as u16,
            gps_time: format
                .has_gps_time
                .then(|| gps.map_or(0.0, |d| d.get_f64(i))),
            color: rgb
                .as_ref()
                .filter(|_| format.has_color)
                .map(|c| las::Color::new(c[0][i], c[1][i], c[2][i])),
            nir: format.has_nir.then(|| get(nir, i, 0.0, 65535.0) as u16),
            ..Default::default()
        };
        writer.write_point(point).map_err(other)?;
    }
    writer.close().map_err(other)?;
    let bytes = writer.into_inner().map_err(other)?.into_inner();
    w.write_all(&bytes)?;
    w.flush()
}

/// True for the LAS signature; `laz` when the point format has the compression bit LASzip sets.
pub fn sniff(head: &[u8]) -> Option<bool> {
    if !head.starts_with(b"LASF") {
        return None;
    }
    Some(head.get(104).is_some_and(|f| f & 0x80 != 0))
}
