//! Clouds between blobs and memory, shared by `worker/` and `http/` so neither imports the other:
//! decoding a stored or streaming cloud, encoding one into a stream, and the metadata row of a
//! decoded cloud. Blocking code: callers run it on a blocking thread.

use std::io::Read;
use std::sync::Arc;

use bytes::Bytes;

use crate::cloud::PointCloud;
use crate::io::{self, DecodeLimits, Format, FormatError};
use crate::jobs::JobError;
use crate::store::blobs::BlobReader;
use crate::store::{BlobInfo, BlobStore, Bounds, CloudRecord, FieldInfo, new_id};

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
    blobs: &Arc<dyn BlobStore>,
    handle: &tokio::runtime::Handle,
    rec: &CloudRecord,
    max_points: u64,
) -> Result<PointCloud, JobError> {
    let format = Format::parse(&rec.format).ok_or_else(|| {
        JobError::internal(format!(
            "cloud {} has an unknown stored format {}",
            rec.id, rec.format
        ))
    })?;
    let reader = std::io::BufReader::with_capacity(
        1 << 20,
        BlobReader::new(blobs.clone(), handle.clone(), &rec.blob_id),
    );
    io::decode(
        format,
        reader,
        DecodeLimits {
            max_points,
            body_len: Some(rec.size_bytes),
        },
    )
    .map_err(|e| JobError::InvalidInput(format!("cloud {} could not be decoded: {e}", rec.id)))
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

/// Decodes the chunks arriving on `rx` until the sender closes.
pub fn decode_stream(
    rx: tokio::sync::mpsc::Receiver<Bytes>,
    format: Format,
    limits: DecodeLimits,
) -> Result<PointCloud, FormatError> {
    let mut reader = std::io::BufReader::with_capacity(
        1 << 20,
        ChannelReader {
            rx,
            cur: Bytes::new(),
        },
    );
    let cloud = io::decode(format, &mut reader, limits)?;
    // Keep consuming whatever follows the last element, so the stored blob holds every uploaded
    // byte (downloads in the upload's format are byte-exact) rather than stopping short.
    std::io::copy(&mut reader, &mut std::io::sink()).map_err(|e| FormatError::Io(e.to_string()))?;
    Ok(cloud)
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
    blobs: &Arc<dyn BlobStore>,
    handle: &tokio::runtime::Handle,
    rec: &CloudRecord,
    max_points: u64,
    format: Format,
    tx: tokio::sync::mpsc::Sender<Result<Bytes, std::io::Error>>,
) {
    let cloud = match load_cloud(blobs, handle, rec, max_points) {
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

/// Metadata row for a cloud held in memory, to insert (`store::clouds::insert` dates it).
pub fn cloud_row(
    cloud: &PointCloud,
    blob: &BlobInfo,
    name: String,
    format: Format,
    source_job: Option<String>,
) -> CloudRecord {
    CloudRecord {
        id: new_id("cld"),
        name,
        format: format.as_str().to_string(),
        point_count: cloud.len() as u64,
        nan_count: cloud.nan_count() as u64,
        bounds: cloud.bounds().map(|(min, max)| Bounds { min, max }),
        fields: cloud
            .fields
            .iter()
            .map(|f| FieldInfo {
                name: f.name.clone(),
                ty: f.data.scalar_type().name().to_string(),
            })
            .collect(),
        size_bytes: blob.size_bytes,
        sha256: blob.sha256.clone(),
        blob_id: blob.id.clone(),
        source_job,
        created_at: String::new(), // set by the insert
    }
}
