//! Clouds between blobs and memory, shared by `worker/` and `http/` so neither imports the other:
//! decoding a stored or streaming cloud, encoding one into a stream, and the metadata row of a
//! decoded cloud. Blocking code: callers run it on a blocking thread.

use std::io::Read;

use bytes::Bytes;

use crate::cloud::PointCloud;
use crate::cloud::stats::CloudStats;
use crate::io::{self, DecodeLimits, Format, FormatError};
use crate::jobs::JobError;
use crate::store::blobs::{BlobReader, BlockingBlobs};
use crate::store::{BlobInfo, Bounds, CloudRecord, FieldInfo, new_id};

/// Lowers the calling thread's scheduling priority (Linux nice +10). Compute threads call it so that
/// when the cores are saturated, the async runtime's threads (health checks, polls, status updates)
/// still get the CPU first. Elsewhere it does nothing.
pub fn lower_thread_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: setpriority takes plain integers; on Linux, PRIO_PROCESS with id 0 targets the calling
    // thread only. Failure (e.g. a seccomp policy) just leaves the priority as it was.
    unsafe {
        libc::setpriority(libc::PRIO_PROCESS, 0, 10);
    }
}

/// Decodes a stored cloud from its blob.
pub fn load_cloud(
    blobs: &BlockingBlobs,
    rec: &CloudRecord,
    max_points: u64,
) -> Result<PointCloud, JobError> {
    let format = Format::parse(&rec.format).ok_or_else(|| {
        JobError::internal(format!(
            "cloud {} has an unknown stored format {}",
            rec.id, rec.format
        ))
    })?;
    let (reader, limits) = stored(blobs, &rec.blob_id, rec.size_bytes, max_points);
    io::decode_seekable(format, reader, limits)
        .map_err(|e| JobError::InvalidInput(format!("cloud {} could not be decoded: {e}", rec.id)))
}

/// A stored cloud as a tiled job's source: decoded from its blob, in place, on every pass.
pub struct StoredSource<'a> {
    pub blobs: &'a BlockingBlobs,
    pub rec: &'a CloudRecord,
}

impl StoredSource<'_> {
    fn format(&self) -> Result<Format, JobError> {
        Format::parse(&self.rec.format).ok_or_else(|| {
            JobError::internal(format!(
                "cloud {} has an unknown stored format {}",
                self.rec.id, self.rec.format
            ))
        })
    }

    fn failed(&self, e: FormatError) -> JobError {
        JobError::InvalidInput(format!("cloud {} could not be decoded: {e}", self.rec.id))
    }
}

impl crate::jobs::tiled::Source for StoredSource<'_> {
    fn decode(&self, sink: &mut dyn io::PointSink) -> Result<io::Decoded, JobError> {
        let rec = self.rec;
        let (reader, limits) = stored(self.blobs, &rec.blob_id, rec.size_bytes, u64::MAX);
        io::decode_seekable_into(self.format()?, reader, limits, sink).map_err(|e| self.failed(e))
    }

    fn decode_ranges(
        &self,
        ranges: &[(u64, u64)],
        sink: &mut dyn io::PointSink,
    ) -> Option<Result<io::Decoded, JobError>> {
        let format = match self.format() {
            Ok(f) => f,
            Err(e) => return Some(Err(e)),
        };
        let rec = self.rec;
        let (reader, limits) = stored(self.blobs, &rec.blob_id, rec.size_bytes, u64::MAX);
        io::decode_ranges_into(format, reader, limits, ranges, sink)
            .map(|r| r.map_err(|e| self.failed(e)))
    }

    fn bounds_hint(&self) -> Option<([f64; 3], [f64; 3])> {
        self.rec.bounds.as_ref().map(|b| (b.min, b.max))
    }
}

/// A blocking `Read` fed by an upload stream, so the decoder runs on a blocking thread while bytes arrive.
struct ChannelReader {
    rx: tokio::sync::mpsc::Receiver<Bytes>,
    cur: Bytes,
}

impl Read for ChannelReader {
    fn read(&mut self, out: &mut [u8]) -> std::io::Result<usize> {
        while self.cur.is_empty() {
            match self.rx.blocking_recv() {
                Some(b) => self.cur = b,
                None => return Ok(0),
            }
        }
        let n = out.len().min(self.cur.len());
        out[..n].copy_from_slice(&self.cur[..n]);
        let _ = self.cur.split_to(n);
        Ok(n)
    }
}

/// Checks the chunks arriving on `rx` until the sender closes, holding none of the points: the
/// statistics of the cloud, or `None` for LAS/LAZ, whose header and length are checked here and
/// whose points are read from the stored blob afterwards (`scan_blob`: the crate needs `Seek`).
pub fn scan_stream(
    rx: tokio::sync::mpsc::Receiver<Bytes>,
    format: Format,
    limits: DecodeLimits,
) -> Result<Option<CloudStats>, FormatError> {
    let mut reader = std::io::BufReader::with_capacity(
        1 << 20,
        ChannelReader {
            rx,
            cur: Bytes::new(),
        },
    );
    let stats = match format.family() {
        "las" => {
            io::las::check_stream(&mut reader, limits)?;
            None
        }
        _ => Some(io::scan_stream(
            format,
            &mut reader,
            limits,
            io::RUN_POINTS,
        )?),
    };
    // Keep consuming whatever follows the last element, so the stored blob holds every uploaded
    // byte (downloads in the upload's format are byte-exact) rather than stopping short.
    std::io::copy(&mut reader, &mut std::io::sink()).map_err(|e| FormatError::Io(e.to_string()))?;
    Ok(stats)
}

/// The statistics of a stored cloud, decoded from its blob run by run.
pub fn scan_blob(
    blobs: &BlockingBlobs,
    blob: &BlobInfo,
    format: Format,
    max_points: u64,
) -> Result<CloudStats, FormatError> {
    let (reader, limits) = stored(blobs, &blob.id, blob.size_bytes, max_points);
    io::scan(format, reader, limits, io::RUN_POINTS)
}

/// A reader over a stored blob and the limits its decode runs under.
fn stored(
    blobs: &BlockingBlobs,
    blob_id: &str,
    size: u64,
    max_points: u64,
) -> (BlobReader, DecodeLimits) {
    let body_len = Some(size);
    (
        blobs.reader(blob_id),
        DecodeLimits {
            max_points,
            body_len,
        },
    )
}

/// A blocking `Write` that forwards chunks to a streaming response.
struct ChannelWriter {
    tx: tokio::sync::mpsc::Sender<Result<Bytes, std::io::Error>>,
}

impl std::io::Write for ChannelWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.tx
            .blocking_send(Ok(Bytes::copy_from_slice(buf)))
            .map_err(|_| std::io::Error::new(std::io::ErrorKind::BrokenPipe, "client went away"))?;
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// Decodes a stored cloud and sends it, encoded as `format`, chunk by chunk on `tx`; any failure
/// is sent as the stream's last item.
pub fn transcode_to_channel(
    blobs: &BlockingBlobs,
    rec: &CloudRecord,
    max_points: u64,
    format: Format,
    tx: tokio::sync::mpsc::Sender<Result<Bytes, std::io::Error>>,
) {
    let cloud = match load_cloud(blobs, rec, max_points) {
        Ok(c) => c,
        Err(e) => {
            let _ = tx.blocking_send(Err(std::io::Error::other(e.to_string())));
            return;
        }
    };
    let mut w = std::io::BufWriter::with_capacity(1 << 20, ChannelWriter { tx: tx.clone() });
    let res = io::encode(format, &cloud, &mut w).and_then(|_| std::io::Write::flush(&mut w));
    if let Err(e) = res {
        tracing::error!(error = %e, "encoding a download failed");
        let _ = tx.blocking_send(Err(e));
    }
}

/// The metadata row of a stored cloud of `tenant`, to insert (`store::clouds::insert` dates it).
pub fn cloud_row(
    stats: &CloudStats,
    blob: &BlobInfo,
    name: String,
    format: Format,
    source_job: Option<String>,
    tenant: &str,
) -> CloudRecord {
    CloudRecord {
        id: new_id("cld"),
        name,
        format: format.as_str().to_string(),
        point_count: stats.points,
        nan_count: stats.non_finite,
        bounds: stats.bounds.map(|(min, max)| Bounds { min, max }),
        fields: stats
            .fields
            .iter()
            .map(|f| FieldInfo {
                name: f.name.clone(),
                ty: f.ty.name().to_string(),
                min: f.range.map(|r| r.0),
                max: f.range.map(|r| r.1),
            })
            .collect(),
        size_bytes: blob.size_bytes,
        sha256: blob.sha256.clone(),
        blob_id: blob.id.clone(),
        source_job,
        created_at: String::new(), // set by the insert
        tenant: tenant.to_string(),
    }
}
