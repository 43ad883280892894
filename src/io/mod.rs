//! Cloud file formats: sniffing, streaming decode and encode. May use `cloud`, never store/http/jobs.

mod header_line;
pub mod image;
pub mod las;
pub mod mesh;
pub mod pcd;
pub mod ply;
pub mod spill;
pub mod xyz;

use std::io::{Read, Seek, Write};

use crate::cloud::stats::{self, CloudStats};
use crate::cloud::{CloudMeta, FieldData, PointCloud, ScalarType};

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
    /// PCD with `DATA binary` on output.
    Pcd,
    /// PCD with `DATA ascii` on output.
    PcdAscii,
    /// PCD with `DATA binary_compressed` (LZF) on output.
    PcdCompressed,
    /// LAS (uncompressed).
    Las,
    /// LAZ (LASzip-compressed LAS).
    Laz,
    /// Space-separated text with a header row.
    Xyz,
    /// Comma-separated text with a header row.
    Csv,
}

/// Every `?format=` name, for error messages and docs.
pub const FORMAT_NAMES: &str =
    "ply, ply-ascii, ply-be, pcd, pcd-ascii, pcd-compressed, las, laz, xyz, csv";

impl Format {
    /// Every format, each encoding once.
    pub const ALL: [Format; 10] = [
        Format::Ply,
        Format::PlyAscii,
        Format::PlyBe,
        Format::Pcd,
        Format::PcdAscii,
        Format::PcdCompressed,
        Format::Las,
        Format::Laz,
        Format::Xyz,
        Format::Csv,
    ];

    /// The canonical name used in metadata and `?format=`.
    pub fn as_str(self) -> &'static str {
        match self {
            Format::Ply => "ply",
            Format::PlyAscii => "ply-ascii",
            Format::PlyBe => "ply-be",
            Format::Pcd => "pcd",
            Format::PcdAscii => "pcd-ascii",
            Format::PcdCompressed => "pcd-compressed",
            Format::Las => "las",
            Format::Laz => "laz",
            Format::Xyz => "xyz",
            Format::Csv => "csv",
        }
    }

    pub fn parse(s: &str) -> Option<Format> {
        match s.to_ascii_lowercase().as_str() {
            "ply" | "ply-binary" | "ply-le" => Some(Format::Ply),
            "ply-ascii" => Some(Format::PlyAscii),
            "ply-be" => Some(Format::PlyBe),
            "pcd" | "pcd-binary" => Some(Format::Pcd),
            "pcd-ascii" => Some(Format::PcdAscii),
            "pcd-compressed" | "pcd-binary-compressed" => Some(Format::PcdCompressed),
            "las" => Some(Format::Las),
            "laz" => Some(Format::Laz),
            "xyz" | "txt" | "pts" => Some(Format::Xyz),
            "csv" => Some(Format::Csv),
            _ => None,
        }
    }

    /// The format a file extension names (`cloud.laz` → LAZ), for `pointd run --output`.
    pub fn from_extension(ext: &str) -> Option<Format> {
        match ext.to_ascii_lowercase().as_str() {
            "ply" => Some(Format::Ply),
            "pcd" => Some(Format::Pcd),
            "las" => Some(Format::Las),
            "laz" => Some(Format::Laz),
            "xyz" | "txt" | "pts" => Some(Format::Xyz),
            "csv" => Some(Format::Csv),
            _ => None,
        }
    }

    pub fn media_type(self) -> &'static str {
        match self {
            Format::Ply | Format::PlyAscii | Format::PlyBe => "application/x-ply",
            Format::Pcd | Format::PcdAscii | Format::PcdCompressed => "application/x-pcd",
            Format::Las => "application/vnd.las",
            Format::Laz => "application/vnd.laszip",
            Format::Xyz => "text/plain",
            Format::Csv => "text/csv",
        }
    }

    pub fn extension(self) -> &'static str {
        match self {
            Format::Ply | Format::PlyAscii | Format::PlyBe => "ply",
            Format::Pcd | Format::PcdAscii | Format::PcdCompressed => "pcd",
            Format::Las => "las",
            Format::Laz => "laz",
            Format::Xyz => "xyz",
            Format::Csv => "csv",
        }
    }

    /// Formats read by the same decoder (every PLY encoding, every PCD mode, LAS and LAZ, text).
    pub fn family(self) -> &'static str {
        match self {
            Format::Ply | Format::PlyAscii | Format::PlyBe => "ply",
            Format::Pcd | Format::PcdAscii | Format::PcdCompressed => "pcd",
            Format::Las | Format::Laz => "las",
            Format::Xyz | Format::Csv => "xyz",
        }
    }

    /// False for LAS/LAZ, whose integer coordinates cannot hold NaN or infinity: those points are
    /// left out of the file.
    pub fn carries_non_finite(self) -> bool {
        !matches!(self, Format::Las | Format::Laz)
    }

    /// Fields of `names` this format cannot write (LAS has a fixed record; the others carry any field).
    pub fn dropped_fields<'a>(self, names: impl IntoIterator<Item = &'a str>) -> Vec<String> {
        match self {
            Format::Las | Format::Laz => names
                .into_iter()
                .filter(|n| !las::carries(n))
                .map(str::to_string)
                .collect(),
            _ => Vec::new(),
        }
    }
}

/// Refuses to write a cloud whose columns do not all have one value per point.
pub(crate) fn check_field_lengths(cloud: &PointCloud) -> std::io::Result<()> {
    match cloud.fields.iter().find(|f| f.data.len() != cloud.len()) {
        Some(f) => Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!(
                "field '{}' has {} values for {} points",
                f.name,
                f.data.len(),
                cloud.len()
            ),
        )),
        None => Ok(()),
    }
}

/// The type the positions are written in: f32 only when the cloud's positions are f32 and every
/// coordinate is f32-exact (NaN and infinities are), f64 otherwise. So an ascii `float` file, whose
/// decimals are kept as doubles, is re-encoded as `double`; one type for all three axes keeps a
/// read-back cloud rewriting to the same bytes.
pub(crate) fn position_type(wanted: ScalarType, positions: &[[f64; 3]]) -> ScalarType {
    let exact = |c: &f64| c.is_nan() || (*c as f32) as f64 == *c;
    if wanted != ScalarType::F64 && positions.iter().flatten().all(exact) {
        ScalarType::F32
    } else {
        ScalarType::F64
    }
}

/// Pairs column names with their data, in order.
pub(crate) fn named_fields(
    names: Vec<String>,
    data: Vec<crate::cloud::FieldData>,
) -> Vec<crate::cloud::Field> {
    names
        .into_iter()
        .zip(data)
        .map(|(name, data)| crate::cloud::Field { name, data })
        .collect()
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

/// Guesses the format from the first bytes of a file: the PLY magic, `LASF` (LAZ when the point
/// format has the LASzip compression bit), a PCD header (`# .PCD` or a first line VERSION/FIELDS),
/// then numeric text (or a header row naming x y z) as XYZ/CSV. A few KiB of head is enough.
pub fn sniff(head: &[u8]) -> Option<Format> {
    if head.starts_with(b"ply") {
        Some(Format::Ply)
    } else if let Some(laz) = las::sniff(head) {
        Some(if laz { Format::Laz } else { Format::Las })
    } else if pcd::sniff(head) {
        Some(Format::Pcd)
    } else if xyz::sniff(head) {
        Some(Format::Xyz)
    } else {
        None
    }
}

/// The precise encoding (PLY `format` line, PCD `DATA` line, CSV commas), when `head` shows it.
pub fn sniff_encoding(head: &[u8]) -> Option<Format> {
    match sniff(head)? {
        Format::Ply => sniff_ply_encoding(head),
        Format::Pcd => pcd::sniff_mode(head).map(|m| match m {
            pcd::DataMode::Ascii => Format::PcdAscii,
            pcd::DataMode::Binary => Format::Pcd,
            pcd::DataMode::BinaryCompressed => Format::PcdCompressed,
        }),
        Format::Xyz => {
            let text = String::from_utf8_lossy(head);
            let first = text
                .lines()
                .map(str::trim)
                .find(|l| !l.is_empty() && !l.starts_with('#') && !l.starts_with("//"))?;
            Some(if first.contains(',') {
                Format::Csv
            } else {
                Format::Xyz
            })
        }
        other => Some(other),
    }
}

/// A short printable rendering of what a body starts with, for `unsupported_format` messages.
pub fn describe_head(head: &[u8]) -> String {
    let shown: String = head
        .iter()
        .take(24)
        .map(|&b| {
            if b.is_ascii_graphic() || b == b' ' {
                (b as char).to_string()
            } else {
                format!("\\x{b:02x}")
            }
        })
        .collect();
    format!("the body starts with `{shown}`")
}

fn sniff_ply_encoding(head: &[u8]) -> Option<Format> {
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

/// A reader LAS/LAZ can be decoded from in place (the `las` crate's bounds).
pub trait SeekRead: Read + Seek + Send + Sync + 'static {}
impl<T: Read + Seek + Send + Sync + 'static> SeekRead for T {}

/// Points per run when a decode streams (`scan`, tiles): a few MiB at most, and per-run costs vanish.
pub const RUN_POINTS: usize = 1 << 16;

/// Where a decoder delivers its points: runs of consecutive points, in file order.
pub trait PointSink {
    /// Points a run holds before the decoder passes it on (`usize::MAX`: the whole cloud in one).
    fn run_points(&self) -> usize;
    /// The next run. Every run of a decode has the same fields in the same order and types, and
    /// there is at least one run (maybe empty: it still names the fields). `meta` is left empty;
    /// the decode's `Decoded` carries it.
    fn run(&mut self, run: PointCloud) -> Result<(), FormatError>;
}

/// What a decode reports after its last run.
#[derive(Debug, Clone, Default)]
pub struct Decoded {
    pub meta: CloudMeta,
    /// Fields that are not part of the cloud when every value is zero (LAS flags no point sets):
    /// a streaming decoder cannot know it before the end, so the sink leaves them out.
    pub drop_if_zero: &'static [&'static str],
    /// f64 fields that become u8 when every value is a whole number in 0..=255, else f32 (text
    /// colours, whose type shows only once every line is read).
    pub bytes_if_whole: &'static [&'static str],
}

/// What a streaming decode returns.
pub type Decoding = Result<Decoded, FormatError>;

/// Moves the points gathered since the last run into a new run, leaving room for `cap` more.
pub(crate) fn take_run(
    positions: &mut Vec<[f64; 3]>,
    position_type: ScalarType,
    names: &[String],
    fields: &mut [FieldData],
    cap: usize,
) -> PointCloud {
    let fields = fields
        .iter_mut()
        .map(|f| std::mem::replace(f, FieldData::with_capacity(f.scalar_type(), cap)));
    PointCloud {
        positions: std::mem::replace(positions, Vec::with_capacity(cap)),
        position_type,
        fields: named_fields(names.to_vec(), fields.collect()),
        meta: Default::default(),
    }
}

/// Gathers every run into one cloud (a single run is taken as it is, without a copy).
struct Collect {
    cloud: Option<PointCloud>,
    run: usize,
    /// Stop once more than this many points have come (`decode_at_most`).
    limit: u64,
    over: bool,
}

impl PointSink for Collect {
    fn run_points(&self) -> usize {
        self.run
    }

    fn run(&mut self, run: PointCloud) -> Result<(), FormatError> {
        let held = self.cloud.as_ref().map_or(0, |c| c.len());
        if (held + run.len()) as u64 > self.limit {
            self.over = true;
            self.cloud = None;
            return Err(FormatError::TooLarge(
                "over the limit of points to gather".into(),
            ));
        }
        match &mut self.cloud {
            None => self.cloud = Some(run),
            Some(c) => {
                c.positions.extend_from_slice(&run.positions);
                for (f, g) in c.fields.iter_mut().zip(run.fields) {
                    if f.name != g.name || !f.data.append(g.data) {
                        return Err(FormatError::Io(format!(
                            "internal: a run's field `{}` differs from the first run's",
                            g.name
                        )));
                    }
                }
            }
        }
        Ok(())
    }
}

/// Runs `decode` with a sink that gathers the whole cloud in one run.
pub(crate) fn collect(
    decode: impl FnOnce(&mut dyn PointSink) -> Decoding,
) -> Result<PointCloud, FormatError> {
    collect_runs(usize::MAX, decode)
}

/// `decode_seekable`, with the decoder passing its points on in runs of `run` (the same cloud
/// whatever `run` is: what a streaming consumer sees, gathered).
pub fn decode_runs(
    format: Format,
    reader: impl SeekRead,
    limits: DecodeLimits,
    run: usize,
) -> Result<PointCloud, FormatError> {
    collect_runs(run, |sink| {
        decode_seekable_into(format, reader, limits, sink)
    })
}

/// `decode_seekable` of a cloud of at most `max` points, or `None` as soon as the decode passes
/// `max` (having held no more than about that many): whether to run whole or tiled, in one read
/// when it is small.
pub fn decode_at_most(
    format: Format,
    reader: impl SeekRead,
    limits: DecodeLimits,
    max: u64,
) -> Result<Option<PointCloud>, FormatError> {
    let mut sink = Collect {
        cloud: None,
        run: RUN_POINTS,
        limit: max,
        over: false,
    };
    match decode_seekable_into(format, reader, limits, &mut sink) {
        Err(_) if sink.over => Ok(None),
        Err(e) => Err(e),
        Ok(d) => finish_collect(sink, d).map(Some),
    }
}

fn collect_runs(
    run: usize,
    decode: impl FnOnce(&mut dyn PointSink) -> Decoding,
) -> Result<PointCloud, FormatError> {
    let mut sink = Collect {
        cloud: None,
        run,
        limit: u64::MAX,
        over: false,
    };
    let d = decode(&mut sink)?;
    finish_collect(sink, d)
}

/// Applies the decode's whole-file decisions to the gathered cloud.
fn finish_collect(sink: Collect, d: Decoded) -> Result<PointCloud, FormatError> {
    let mut cloud = sink.cloud.unwrap_or_default();
    cloud
        .fields
        .retain(|f| !(d.drop_if_zero.contains(&f.name.as_str()) && f.data.all_zero()));
    for f in &mut cloud.fields {
        if d.bytes_if_whole.contains(&f.name.as_str())
            && let FieldData::F64(v) = &f.data
        {
            let (range, whole) = stats::column_range(&f.data);
            f.data = if stats::fits_bytes(whole, range) {
                FieldData::U8(v.iter().map(|&x| x as u8).collect())
            } else {
                FieldData::F32(v.iter().map(|&x| x as f32).collect())
            };
        }
    }
    cloud.meta = d.meta;
    Ok(cloud)
}

/// Folds every run into a `CloudStats` and drops the points.
struct Scan {
    stats: CloudStats,
    run: usize,
}

impl PointSink for Scan {
    fn run_points(&self) -> usize {
        self.run
    }

    fn run(&mut self, run: PointCloud) -> Result<(), FormatError> {
        self.stats.add(&run);
        Ok(())
    }
}

/// Runs `decode` with a sink that keeps only the statistics, in runs of `run` points.
fn scan_with(
    run: usize,
    decode: impl FnOnce(&mut dyn PointSink) -> Decoding,
) -> Result<CloudStats, FormatError> {
    let mut sink = Scan {
        stats: CloudStats::default(),
        run,
    };
    let d = decode(&mut sink)?;
    sink.stats.drop_if_zero(d.drop_if_zero);
    sink.stats.bytes_if_whole(d.bytes_if_whole);
    Ok(sink.stats)
}

/// Decodes a whole cloud from a reader, streaming. `format` comes from `sniff` or a `?format=`
/// override; every variant of a family reads every encoding of it. LAS/LAZ are buffered in memory
/// here (the crate needs `Seek`); `decode_seekable` reads them without that.
pub fn decode(
    format: Format,
    reader: impl Read,
    limits: DecodeLimits,
) -> Result<PointCloud, FormatError> {
    collect(|sink| decode_into(format, reader, limits, sink))
}

/// `decode` from a seekable reader: LAS/LAZ stream from it too, never holding the file.
pub fn decode_seekable(
    format: Format,
    reader: impl SeekRead,
    limits: DecodeLimits,
) -> Result<PointCloud, FormatError> {
    collect(|sink| decode_seekable_into(format, reader, limits, sink))
}

/// The statistics of a cloud file, decoded run by run without holding its points. Fails with the
/// same errors as `decode`. `run` is the points per run (`RUN_POINTS` unless a test says otherwise).
pub fn scan(
    format: Format,
    reader: impl SeekRead,
    limits: DecodeLimits,
    run: usize,
) -> Result<CloudStats, FormatError> {
    scan_with(run, |sink| {
        decode_seekable_into(format, reader, limits, sink)
    })
}

/// `scan` of a stream that cannot seek: every format but LAS/LAZ (whose statistics come from the
/// stored file afterwards: see `las::check_stream`).
pub fn scan_stream(
    format: Format,
    reader: impl Read,
    limits: DecodeLimits,
    run: usize,
) -> Result<CloudStats, FormatError> {
    scan_with(run, |sink| decode_into(format, reader, limits, sink))
}

/// Decodes into `sink`, run by run.
pub fn decode_into(
    format: Format,
    reader: impl Read,
    limits: DecodeLimits,
    sink: &mut dyn PointSink,
) -> Decoding {
    match format {
        Format::Ply | Format::PlyAscii | Format::PlyBe => ply::read_into(reader, limits, sink),
        Format::Pcd | Format::PcdAscii | Format::PcdCompressed => {
            pcd::read_into(reader, limits, sink)
        }
        Format::Las | Format::Laz => las::read_buffered_into(reader, limits, sink),
        Format::Xyz | Format::Csv => xyz::read_into(reader, limits, sink),
    }
}

/// `decode_into` from a seekable reader (LAS/LAZ read in place).
pub fn decode_seekable_into(
    format: Format,
    reader: impl SeekRead,
    limits: DecodeLimits,
    sink: &mut dyn PointSink,
) -> Decoding {
    match format {
        Format::Las | Format::Laz => las::read_into(reader, limits, sink),
        other => decode_into(other, reader, limits, sink),
    }
}

/// `decode_seekable_into` of the points in `ranges` only (ascending, disjoint index ranges; each
/// ends its run), for the formats that can seek to a point (LAS/LAZ); `None` for the others.
pub fn decode_ranges_into(
    format: Format,
    reader: impl SeekRead,
    limits: DecodeLimits,
    ranges: &[(u64, u64)],
    sink: &mut dyn PointSink,
) -> Option<Decoding> {
    match format {
        Format::Las | Format::Laz => {
            Some(las::read_ranges_into(reader, limits, Some(ranges), sink))
        }
        _ => None,
    }
}

/// Encodes a cloud in the given format.
pub fn encode(format: Format, cloud: &PointCloud, writer: impl Write) -> std::io::Result<()> {
    match format {
        Format::Ply => ply::write(cloud, ply::Encoding::BinaryLittleEndian, writer),
        Format::PlyAscii => ply::write(cloud, ply::Encoding::Ascii, writer),
        Format::PlyBe => ply::write(cloud, ply::Encoding::BinaryBigEndian, writer),
        Format::Pcd => pcd::write(cloud, pcd::DataMode::Binary, writer),
        Format::PcdAscii => pcd::write(cloud, pcd::DataMode::Ascii, writer),
        Format::PcdCompressed => pcd::write(cloud, pcd::DataMode::BinaryCompressed, writer),
        Format::Las => las::write(cloud, false, writer),
        Format::Laz => las::write(cloud, true, writer),
        Format::Xyz => xyz::write(cloud, xyz::Delimiter::Whitespace, writer),
        Format::Csv => xyz::write(cloud, xyz::Delimiter::Comma, writer),
    }
}
