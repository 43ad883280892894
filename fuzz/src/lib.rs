//! Fuzz harnesses: each feeds bytes to the entry points the service itself uses, with its default
//! limits, and panics only when an invariant breaks. The fuzz targets call them, and
//! `tests/it/fuzz_regressions.rs` replays every saved crash input through the same code.

use std::io::Cursor;

use bytes::Bytes;
use pointd::cloud::stats::CloudStats;
use pointd::config::{DEFAULT_MAX_JOB_POINTS, DEFAULT_MAX_POINTS};
use pointd::http::jobs::CreateJob;
use pointd::io::{self, DecodeLimits, Format, FormatError};
use pointd::jobs::JobSpec;

/// Bytes per chunk handed to the upload decoder, as if they came off the socket.
const CHUNK: usize = 4096;

/// The limits of an upload: the service's point limit, and a Content-Length when the client sent
/// one. Odd-length inputs stand for a chunked body (no length known), so both paths are fuzzed.
fn upload_limits(data: &[u8]) -> DecodeLimits {
    DecodeLimits {
        max_points: DEFAULT_MAX_POINTS,
        body_len: data.len().is_multiple_of(2).then_some(data.len() as u64),
    }
}

/// The limits of a job loading a stored cloud: its size is known, and the job point limit holds.
fn job_limits(data: &[u8]) -> DecodeLimits {
    DecodeLimits {
        max_points: DEFAULT_MAX_JOB_POINTS,
        body_len: Some(data.len() as u64),
    }
}

/// The statistics an upload of `data` stores, through the service's path: the streaming check while
/// the bytes arrive, then for LAS/LAZ the scan of the stored blob.
fn upload(format: Format, data: &[u8]) -> Result<CloudStats, FormatError> {
    let chunks: Vec<Bytes> = data.chunks(CHUNK).map(Bytes::copy_from_slice).collect();
    let (tx, rx) = tokio::sync::mpsc::channel(chunks.len().max(1));
    for c in chunks {
        // Cannot fail: the channel has room for every chunk and the receiver is alive.
        let _ = tx.try_send(c);
    }
    drop(tx);
    let limits = upload_limits(data);
    match pointd::codec::scan_stream(rx, format, limits)? {
        Some(stats) => Ok(stats),
        None => {
            let stored = DecodeLimits {
                body_len: Some(data.len() as u64),
                ..limits
            };
            io::scan(format, Cursor::new(data.to_vec()), stored, io::RUN_POINTS)
        }
    }
}

/// One cloud format: what an upload accepts, a job must be able to load, with the same point count.
fn cloud(format: Format, data: &[u8]) {
    let uploaded = upload(format, data);
    let loaded = io::decode_seekable(format, Cursor::new(data.to_vec()), job_limits(data));
    match (uploaded, loaded) {
        (Ok(stats), Ok(cloud)) => assert_eq!(
            stats.points,
            cloud.len() as u64,
            "the upload's point count differs from the loaded cloud's"
        ),
        // Over the job limit but under the upload limit: a job refuses what an upload stored.
        (Ok(_), Err(FormatError::TooLarge(_))) => {}
        (Ok(_), Err(e)) => panic!("an accepted upload does not load: {e:?}"),
        (Err(_), _) => {}
    }
}

/// PLY, every encoding (the `format` line picks it).
pub fn ply(data: &[u8]) {
    cloud(Format::Ply, data);
}

/// PCD, every `DATA` mode: ascii, binary, binary_compressed.
pub fn pcd(data: &[u8]) {
    cloud(Format::Pcd, data);
}

/// LAS and LAZ (the header's point format says which).
pub fn las(data: &[u8]) {
    let_laz_panics_unwind();
    cloud(Format::Las, data);
    las_ranges(data);
}

/// Counts the points a decode delivers.
pub struct Count(pub u64);

impl io::PointSink for Count {
    fn run_points(&self) -> usize {
        io::RUN_POINTS
    }
    fn run(&mut self, run: pointd::cloud::PointCloud) -> Result<(), FormatError> {
        self.0 += run.len() as u64;
        Ok(())
    }
}

/// A tiled job's read of point ranges (`io::decode_ranges_into`, which seeks by the LAZ chunk
/// table): of a cloud a job loads, two ranges deliver exactly their points, or the read fails
/// cleanly.
fn las_ranges(data: &[u8]) {
    let Ok(whole) = io::decode_seekable(Format::Las, Cursor::new(data.to_vec()), job_limits(data))
    else {
        return;
    };
    let n = whole.len() as u64;
    drop(whole);
    let ranges = [(0, n / 3), (n / 2, n)];
    let mut count = Count(0);
    let read = io::decode_ranges_into(
        Format::Las,
        Cursor::new(data.to_vec()),
        job_limits(data),
        &ranges,
        &mut count,
    )
    .expect("LAS/LAZ reads ranges");
    if read.is_ok() {
        assert_eq!(count.0, n / 3 + (n - n / 2), "the points the ranges hold");
    }
}

/// libFuzzer's panic hook aborts on every panic, before it unwinds. pointd turns a panic inside
/// the `laz` crate's decoder into a malformed-input error (`io::las::decoding`: corrupt data makes
/// it index its models out of bounds), so such a panic must unwind to that boundary. Any other
/// panic still aborts, and so does a `laz` panic outside the boundary: libfuzzer-sys aborts on a
/// panic that reaches it.
fn let_laz_panics_unwind() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let abort = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !info.location().is_some_and(|l| l.file().contains("/laz-")) {
                abort(info);
            }
        }));
    });
}

/// XYZ and CSV text (one decoder reads both).
pub fn xyz(data: &[u8]) {
    cloud(Format::Xyz, data);
}

/// PNG, TIFF and PFM, sniffed as an image upload is, with the service's pixel limit.
pub fn image(data: &[u8]) {
    if let Ok((_, img)) = io::image::decode(data, DEFAULT_MAX_JOB_POINTS) {
        assert_eq!(
            img.sample_count(),
            img.width * img.height * img.channels,
            "the decoded sample count does not match the image's size"
        );
    }
}

/// A job request body, as `POST /v1/jobs` parses and checks it.
pub fn job_params(data: &[u8]) {
    let Ok(req) = serde_json::from_slice::<CreateJob>(data) else {
        return;
    };
    let Ok(spec) = JobSpec::parse(&req.kind, &req.params) else {
        return;
    };
    let _ = spec.check_limits(DEFAULT_MAX_JOB_POINTS);
    let _ = spec.inputs().check(&req.kind, &req.given_inputs(), |role| {
        format!("inputs.{role}")
    });
    let _ = (spec.extra_inputs(), spec.artifact_inputs());
    round_trip(&spec);
}

/// `pipeline` params alone (`{"steps": [...]}`), so the fuzzer spends its time on steps.
pub fn pipeline(data: &[u8]) {
    let Ok(params) = serde_json::from_slice::<serde_json::Value>(data) else {
        return;
    };
    if let Ok(spec) = JobSpec::parse("pipeline", &params) {
        let _ = spec.check_limits(DEFAULT_MAX_JOB_POINTS);
        round_trip(&spec);
    }
}

/// The worker parses the stored, normalised params again: they must give back the same spec.
fn round_trip(spec: &JobSpec) {
    let stored = spec.params_json();
    match JobSpec::parse(spec.kind(), &stored) {
        Ok(again) => assert_eq!(
            &again, spec,
            "normalised params parse to another spec: {stored}"
        ),
        Err(e) => panic!("normalised params do not parse again: {e:?}\n{stored}"),
    }
}
