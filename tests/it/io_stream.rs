//! io_stream: decoding in runs equals the whole decode, streaming statistics equal the statistics of
//! the decoded cloud (every format and encoding, fixtures and proptest clouds), the blob reader seeks
//! like a cursor, and a streaming scan holds none of the cloud (counted heap).

use std::io::{Cursor, Read, Seek, SeekFrom};

use proptest::prelude::*;

use crate::alloc::peak_bytes;
use crate::common::{TestServer, data, synthetic_cloud, upload};
use pointd::cloud::stats::CloudStats;
use pointd::cloud::{FieldData, LasMeta, PointCloud, ScalarType};
use pointd::io::{self, DecodeLimits, Format};

const ALL: [Format; 10] = Format::ALL;

fn limits(bytes: &[u8]) -> DecodeLimits {
    DecodeLimits {
        max_points: 100_000_000,
        body_len: Some(bytes.len() as u64),
    }
}

fn encode(format: Format, c: &PointCloud) -> Vec<u8> {
    let mut out = Vec::new();
    io::encode(format, c, &mut out).expect("encode");
    out
}

/// Exact equality that also holds for NaN coordinates (`Debug` prints every f64 distinctly).
fn same(a: &PointCloud, b: &PointCloud) -> bool {
    format!("{a:?}") == format!("{b:?}")
}

/// Checks, for one encoded file, that every run size gives the whole decode and its statistics.
fn check_runs(format: Format, bytes: &[u8], what: &str) {
    let whole = io::decode_seekable(format, Cursor::new(bytes.to_vec()), limits(bytes))
        .unwrap_or_else(|e| panic!("{what} as {format:?}: {e}"));
    if format.family() == "las" {
        // The plain-stream path buffers the file; it must read the same cloud.
        let buffered = io::decode(format, bytes, limits(bytes)).expect("buffered");
        assert!(
            same(&buffered, &whole),
            "{what} {format:?}: buffered differs"
        );
    }
    let stats = CloudStats::of(&whole);
    for run in [1, 7, 4096] {
        let runs = io::decode_runs(format, Cursor::new(bytes.to_vec()), limits(bytes), run)
            .unwrap_or_else(|e| panic!("{what} {format:?} run {run}: {e}"));
        assert!(
            same(&runs, &whole),
            "{what} {format:?}: runs of {run} differ"
        );
        let scanned = io::scan(format, Cursor::new(bytes.to_vec()), limits(bytes), run)
            .unwrap_or_else(|e| panic!("{what} {format:?} scan {run}: {e}"));
        assert_eq!(scanned, stats, "{what} {format:?}: scan with runs of {run}");
        if format.family() != "las" {
            let streamed = io::scan_stream(format, bytes, limits(bytes), run).expect("stream");
            assert_eq!(
                streamed, stats,
                "{what} {format:?}: stream scan, runs of {run}"
            );
        }
    }
}

/// A cloud with every column type, non-finite points, LAS attributes and a colour that is not bytes.
fn varied_cloud(n: usize) -> PointCloud {
    let mut c = synthetic_cloud(n, [500_000.0, 4_000_000.0, 100.0]);
    let f = |k: usize| (0..n).map(move |i| (i * 7 + k) % 256);
    c.set_field(
        "classification",
        FieldData::U8(f(1).map(|v| v as u8).collect()),
    );
    c.set_field(
        "point_source_id",
        FieldData::U16(f(2).map(|v| v as u16 * 3).collect()),
    );
    c.set_field("i8s", FieldData::I8(f(3).map(|v| v as i8).collect()));
    c.set_field(
        "i32s",
        FieldData::I32(f(4).map(|v| v as i32 - 100).collect()),
    );
    c.set_field(
        "gps_time",
        FieldData::F64(f(5).map(|v| v as f64 * 0.25).collect()),
    );
    c.set_field("red", FieldData::U8(f(6).map(|v| v as u8).collect()));
    c.set_field("green", FieldData::U8(f(7).map(|v| v as u8).collect()));
    c.set_field("blue", FieldData::U8(f(8).map(|v| v as u8).collect()));
    c.set_field(
        "withheld",
        FieldData::U8((0..n).map(|i| (i == n / 2) as u8).collect()),
    );
    if n > 3 {
        c.positions[1] = [f64::NAN, 1.0, 2.0];
        c.positions[n - 1][2] = f64::INFINITY;
    }
    c
}

#[test]
fn runs_and_scans_equal_the_whole_decode_for_every_encoding() {
    for n in [0, 1, 2, 1000] {
        let c = varied_cloud(n);
        for format in ALL {
            check_runs(format, &encode(format, &c), &format!("varied cloud of {n}"));
        }
    }
    // Text colours that are not all bytes are f32 whatever the run they fall in.
    let mut c = varied_cloud(50);
    c.set_field(
        "red",
        FieldData::F32((0..50).map(|i| if i == 49 { 0.5 } else { 3.0 }).collect()),
    );
    for format in [Format::Xyz, Format::Csv] {
        let bytes = encode(format, &c);
        check_runs(format, &bytes, "fractional colour");
        let back = io::decode(format, &bytes[..], limits(&bytes)).expect("decode");
        let red = back.field("red").expect("red");
        assert_eq!(red.data.scalar_type(), ScalarType::F32);
        let s = io::scan(format, Cursor::new(bytes.clone()), limits(&bytes), 7).expect("scan");
        let f = s
            .fields
            .iter()
            .find(|f| f.name == "red")
            .expect("red stats");
        assert_eq!((f.ty, f.range), (ScalarType::F32, Some((0.5, 3.0))));
    }
}

#[test]
fn runs_and_scans_equal_the_whole_decode_on_the_fixtures() {
    let files = [
        "ply/airplane.ply",
        "ply/ant.ply",
        "ply/cow.ply",
        "scenes/street_a.ply",
        "pcd/lamppost.pcd",
        "pcd/milk.pcd",
        "pcd/room_scan1.pcd",
        "pcd/table_scene_mug_stereo_textured.pcd",
        "fixtures/samp11-utm.ply",
    ];
    for rel in files {
        let bytes = std::fs::read(data(rel)).expect("fixture");
        let format = io::sniff(&bytes[..bytes.len().min(4096)]).expect("sniff");
        check_runs(format, &bytes, rel);
        // And once re-encoded as LAZ, the format whose reader needs `Seek`.
        let cloud = io::decode(format, &bytes[..], limits(&bytes)).expect("decode");
        if cloud
            .positions
            .iter()
            .all(|p| p.iter().all(|c| c.is_finite()))
        {
            check_runs(Format::Laz, &encode(Format::Laz, &cloud), rel);
        }
    }
}

#[test]
fn field_ranges_are_those_of_the_finite_values() {
    let mut c = PointCloud::from_positions(vec![[0.0; 3], [1.0, 2.0, 3.0], [f64::NAN; 3]]);
    c.set_field("a", FieldData::F32(vec![f32::NAN, -2.5, f32::INFINITY]));
    c.set_field("b", FieldData::U16(vec![7, 7, 7]));
    c.set_field("c", FieldData::F64(vec![f64::NAN; 3]));
    let s = CloudStats::of(&c);
    assert_eq!((s.points, s.non_finite), (3, 1));
    assert_eq!(s.bounds, Some(([0.0; 3], [1.0, 2.0, 3.0])));
    let ranges: Vec<_> = s.fields.iter().map(|f| f.range).collect();
    assert_eq!(ranges, vec![Some((-2.5, -2.5)), Some((7.0, 7.0)), None]);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    #[test]
    fn any_cloud_decodes_the_same_in_any_runs(
        pts in prop::collection::vec((-1e3f64..1e3, -1e3f64..1e3, -50f64..50.0, any::<u8>()), 0..120),
        nan_at in prop::option::of(0usize..120),
        run in 1usize..40,
        fi in 0usize..10,
    ) {
        let format = ALL[fi];
        let mut c = PointCloud::from_positions(pts.iter().map(|p| [p.0, p.1, p.2]).collect());
        c.set_field("intensity", FieldData::U16(pts.iter().map(|p| p.3 as u16 * 10).collect()));
        c.set_field("red", FieldData::U8(pts.iter().map(|p| p.3).collect()));
        c.set_field("green", FieldData::U8(pts.iter().map(|p| p.3 / 2).collect()));
        c.set_field("blue", FieldData::U8(pts.iter().map(|p| p.3 / 3).collect()));
        if let Some(i) = nan_at.filter(|&i| i < c.len() && format.carries_non_finite()) {
            c.positions[i][1] = f64::NAN;
        }
        let bytes = encode(format, &c);
        let whole = io::decode_seekable(format, Cursor::new(bytes.clone()), limits(&bytes)).unwrap();
        let runs = io::decode_runs(format, Cursor::new(bytes.clone()), limits(&bytes), run).unwrap();
        prop_assert!(same(&runs, &whole));
        let scanned = io::scan(format, Cursor::new(bytes.clone()), limits(&bytes), run).unwrap();
        prop_assert_eq!(scanned, CloudStats::of(&whole));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_blob_reader_seeks_like_a_cursor() {
    use pointd::store::blobs::{BlobReader, BlobStore, CHUNK_BYTES, SqliteBlobStore};
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("blobs.db");
    let store: std::sync::Arc<dyn BlobStore> = std::sync::Arc::new(
        SqliteBlobStore::open(path.to_str().expect("utf-8 path"))
            .await
            .expect("open"),
    );
    // Two whole chunks and a part of a third.
    let len = 2 * CHUNK_BYTES + 12_345;
    let mut state = 1u64;
    let bytes: Vec<u8> = (0..len)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 56) as u8
        })
        .collect();
    let mut w = store.create().await.expect("create");
    w.write(&bytes).await.expect("write");
    let info = w.finish().await.expect("finish");
    let handle = tokio::runtime::Handle::current();
    tokio::task::spawn_blocking(move || {
        let mut r = BlobReader::new(store, handle, &info.id);
        let mut c = Cursor::new(bytes);
        let cb = CHUNK_BYTES as i64;
        let seeks = [
            SeekFrom::End(0),
            SeekFrom::Start(0),
            SeekFrom::Current(10),
            SeekFrom::Start(CHUNK_BYTES as u64 - 3),
            SeekFrom::Current(cb),
            SeekFrom::End(-100),
            SeekFrom::Current(-(cb + 50)),
            SeekFrom::Start(2 * CHUNK_BYTES as u64),
            SeekFrom::End(10),
            SeekFrom::Start(5),
        ];
        for s in seeks {
            assert_eq!(
                r.seek(s).expect("seek"),
                c.seek(s).expect("cursor seek"),
                "{s:?}"
            );
            let (mut a, mut b) = (vec![0u8; 9000], vec![0u8; 9000]);
            let (mut na, mut nb) = (0, 0);
            // Read across a chunk end: `read` may stop at one, so fill both buffers fully.
            while na < a.len() {
                let k = r.read(&mut a[na..]).expect("read");
                if k == 0 {
                    break;
                }
                na += k;
            }
            while nb < b.len() {
                let k = c.read(&mut b[nb..]).expect("cursor read");
                if k == 0 {
                    break;
                }
                nb += k;
            }
            assert_eq!(&a[..na], &b[..nb], "after {s:?}");
        }
        assert!(r.seek(SeekFrom::Current(-(1 << 40))).is_err());
    })
    .await
    .expect("reader thread");
}

/// A scan's heap stays at a few runs while the decoded cloud is 58 MB (each format's scan,
/// the upload path's LAS check, and for contrast the whole decode, which shows the count can fail).
#[test]
fn a_streaming_scan_holds_none_of_the_cloud() {
    let n = 2_000_000;
    // Positions (f64 ×3), intensity (f32) and classification (u8).
    let decoded = n * (24 + 4 + 1);
    let mut c = synthetic_cloud(n, [500_000.0, 4_000_000.0, 100.0]);
    c.set_field("classification", FieldData::U8(vec![2; n]));
    c.meta.las = Some(LasMeta {
        scale: [0.001; 3],
        offset: [500_000.0, 4_000_000.0, 0.0],
        point_format: 1,
        version: (1, 2),
    });
    const BOUND: usize = 16 << 20;
    for format in [
        Format::Laz,
        Format::Las,
        Format::Ply,
        Format::Pcd,
        Format::Xyz,
    ] {
        let bytes = encode(format, &c);
        let l = limits(&bytes);
        let reader = Cursor::new(bytes.clone());
        let (stats, peak) = peak_bytes(move || io::scan(format, reader, l, io::RUN_POINTS));
        let stats = stats.expect("scan");
        assert_eq!(stats.points, n as u64);
        assert!(peak < BOUND, "{format:?}: the scan held {peak} bytes");
        eprintln!("{format:?}: scan peak {peak} bytes");
        let (whole, peak_whole) = peak_bytes(|| io::decode(format, &bytes[..], l));
        let whole = whole.expect("decode");
        assert_eq!(CloudStats::of(&whole), stats, "{format:?}");
        assert!(
            peak_whole >= decoded,
            "{format:?}: a whole decode held only {peak_whole}"
        );
        if format.family() == "las" {
            let (checked, peak) = peak_bytes(|| io::las::check_stream(&bytes[..], l));
            checked.expect("check");
            assert!(
                peak < 1 << 20,
                "{format:?}: the upload check held {peak} bytes"
            );
        }
    }
}

/// A LAZ upload's metadata comes from reading the stored blob back (the LAS reader needs `Seek`),
/// and equals the local decode's, field ranges included.
#[tokio::test]
async fn a_laz_upload_is_described_from_the_stored_file() {
    let srv = TestServer::start().await;
    let c = varied_cloud(5000);
    let mut finite = c.select(&(0..c.len()).filter(|&i| c.is_finite(i)).collect::<Vec<_>>());
    finite.meta.las = None;
    let bytes = encode(Format::Laz, &finite);
    let local = io::decode(Format::Laz, &bytes[..], limits(&bytes)).expect("decode");
    let s = CloudStats::of(&local);
    let rec = upload(&srv, bytes, "laz").await;
    assert_eq!(rec["format"], "laz");
    assert_eq!(rec["pointCount"].as_u64(), Some(s.points));
    let (lo, hi) = s.bounds.expect("bounds");
    assert_eq!(rec["bounds"]["min"], serde_json::json!(lo));
    assert_eq!(rec["bounds"]["max"], serde_json::json!(hi));
    let fields = rec["fields"].as_array().expect("fields");
    assert_eq!(fields.len(), s.fields.len(), "{rec}");
    for (f, l) in fields.iter().zip(&s.fields) {
        assert_eq!(f["name"], l.name.as_str());
        assert_eq!(f["type"], l.ty.name());
        assert_eq!(f["min"].as_f64(), l.range.map(|r| r.0), "{}", l.name);
        assert_eq!(f["max"].as_f64(), l.range.map(|r| r.1), "{}", l.name);
    }
    // `withheld` is set on one point, so it is a field; the other flags are not.
    assert!(fields.iter().any(|f| f["name"] == "withheld"));
    assert!(!fields.iter().any(|f| f["name"] == "synthetic"));
}

/// The large-upload generator writes a valid survey-like LAZ point by point.
#[test]
fn the_survey_generator_writes_a_readable_laz() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("s.laz");
    let bytes = pointd::bench::write_survey_laz(&path, 10_000, 3).expect("write");
    assert_eq!(std::fs::metadata(&path).expect("file").len(), bytes);
    let file = std::io::BufReader::new(std::fs::File::open(&path).expect("open"));
    let l = DecodeLimits {
        max_points: 1 << 20,
        body_len: Some(bytes),
    };
    let c = io::decode_seekable(Format::Laz, file, l).expect("decode");
    assert_eq!(c.len(), 10_000);
    let (lo, hi) = c.bounds().expect("bounds");
    assert!(lo[0] > 499_999.0 && hi[0] < 500_002.0 && lo[1] > 3_999_999.0 && hi[1] < 4_000_100.1);
    let class = c.field("classification").expect("class").data.to_f64_vec();
    assert!(class.iter().all(|&v| v == 2.0 || v == 6.0) && class.contains(&6.0));
    let t = c.field("gps_time").expect("gps").data.to_f64_vec();
    assert!(t.windows(2).all(|w| w[0] < w[1]));
}
