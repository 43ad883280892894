//! Fuzzing's tests: every crash input the fuzzers found (`tests/data/fuzz/<target>/`) replayed
//! through the same harness the fuzz targets run (`fuzz/src/lib.rs`), the fuzz seeds (written by
//! `fuzz_seeds_decode` when asked), and headers claiming 10^12 points refused before allocating.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};

use pointd::cloud::image::{Image, Pixels};
use pointd::cloud::{FieldData, LasMeta, Organized, PointCloud, ScalarType};
use pointd::io::image::ImageError;
use pointd::io::{self, DecodeLimits, Format, FormatError};

use crate::alloc::peak_bytes;
use crate::common::data;

#[path = "../../fuzz/src/lib.rs"]
mod harness;

/// A fuzz target's name in `fuzz/Cargo.toml`, and its harness.
type Target = (&'static str, fn(&[u8]));

/// Every fuzz target.
const TARGETS: [Target; 7] = [
    ("ply", harness::ply),
    ("pcd", harness::pcd),
    ("las", harness::las),
    ("xyz", harness::xyz),
    ("image", harness::image),
    ("job_params", harness::job_params),
    ("pipeline", harness::pipeline),
];

fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|d| d.map(|e| e.unwrap().path()).collect())
        .unwrap_or_default();
    out.sort();
    out
}

/// Heap one replay may hold: far below the fuzzers' 512 MiB limit, and below what the crash inputs
/// made the decoders allocate (784 MB to 1.57 GB), which an ordinary allocator grants lazily, so
/// only counting shows it.
const REPLAY_BOUND: usize = 64 << 20;

/// Runs `target` on every file of `dir`; the files it panicked on or held too much heap for.
fn replay(target: fn(&[u8]), dir: &Path) -> (usize, Vec<String>) {
    let inputs = files(dir);
    let failed = inputs
        .iter()
        .filter_map(|path| {
            let bytes = std::fs::read(path).unwrap();
            let (r, peak) = peak_bytes(|| catch_unwind(AssertUnwindSafe(|| target(&bytes))));
            if peak > REPLAY_BOUND {
                return Some(format!("{}: held {peak} bytes", path.display()));
            }
            r.err().map(|e| {
                let msg = e
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                format!("{}: {msg}", path.display())
            })
        })
        .collect();
    (inputs.len(), failed)
}

/// Each input a fuzzer crashed on is kept under `tests/data/fuzz/<target>/` after its fix; all of
/// them must now decode or fail cleanly, within `REPLAY_BOUND`.
#[test]
fn fuzz_crash_inputs_replay_cleanly() {
    let mut failed = Vec::new();
    for (name, target) in TARGETS {
        failed.extend(replay(target, &data(&format!("fuzz/{name}"))).1);
    }
    assert!(failed.is_empty(), "{failed:#?}");
}

/// A small cloud with every kind of field the decoders know: normals, colours, intensity, a label.
fn seed_cloud(n: usize) -> PointCloud {
    let ant = io::decode(
        Format::Ply,
        &std::fs::read(data("ply/ant.ply")).unwrap()[..],
        DecodeLimits::default(),
    )
    .unwrap();
    let mut c = PointCloud::from_positions(ant.positions[..n].to_vec());
    c.position_type = ScalarType::F32;
    let unit = |i: usize| (i as f32 * 0.37).sin();
    c.set_field("nx", FieldData::F32((0..n).map(unit).collect()));
    c.set_field("ny", FieldData::F32((0..n).map(|i| unit(i + 1)).collect()));
    c.set_field("nz", FieldData::F32((0..n).map(|i| unit(i + 2)).collect()));
    for (k, name) in ["red", "green", "blue"].into_iter().enumerate() {
        c.set_field(
            name,
            FieldData::U8((0..n).map(|i| (i * 7 + k * 50) as u8).collect()),
        );
    }
    c.set_field(
        "intensity",
        FieldData::U16((0..n).map(|i| i as u16 * 100).collect()),
    );
    c.set_field(
        "label",
        FieldData::I32((0..n).map(|i| i as i32 % 3 - 1).collect()),
    );
    c
}

/// LAS 1.4 quantisation in millimetres, with one of the extended point formats (6 to 10).
fn las_1_4(point_format: u8) -> LasMeta {
    LasMeta {
        scale: [0.001; 3],
        offset: [0.0; 3],
        point_format,
        version: (1, 4),
    }
}

fn encoded(format: Format, cloud: &PointCloud) -> Vec<u8> {
    let mut out = Vec::new();
    io::encode(format, cloud, &mut out).unwrap();
    out
}

/// The seed corpus of every target, built from `tests/data` and the formats' own encoders: small
/// files (a few KiB), so each fuzz execution stays fast.
fn seeds() -> Vec<(&'static str, String, Vec<u8>)> {
    let mut out = Vec::new();
    let full = seed_cloud(40);
    let plain = PointCloud::from_positions(full.positions[..20].to_vec());
    for (cloud, tag) in [(&full, "fields"), (&plain, "xyz")] {
        for f in Format::ALL {
            let target = match f.family() {
                "ply" => "ply",
                "pcd" => "pcd",
                "las" => "las",
                _ => "xyz",
            };
            out.push((target, format!("{}-{tag}", f.as_str()), encoded(f, cloud)));
        }
    }
    // An organised PCD (WIDTH × HEIGHT) with a NaN point, as a depth camera writes them.
    let mut organised = PointCloud::from_positions(full.positions[..12].to_vec());
    organised.positions[5] = [f64::NAN; 3];
    organised.meta.organized = Some(Organized {
        width: 4,
        height: 3,
    });
    for f in [Format::PcdAscii, Format::Pcd, Format::PcdCompressed] {
        out.push((
            "pcd",
            format!("{}-organised", f.as_str()),
            encoded(f, &organised),
        ));
    }
    // LAS 1.4 with the extended point formats.
    let mut extended = full.clone();
    extended.meta.las = Some(las_1_4(7));
    for f in [Format::Las, Format::Laz] {
        out.push(("las", format!("{}-1.4", f.as_str()), encoded(f, &extended)));
    }
    for name in ["depth.png", "color.png"] {
        let bytes = std::fs::read(data(&format!("depth/{name}"))).unwrap();
        out.push(("image", name.to_string(), bytes));
    }
    let grey16 = Image::grey(6, 4, Pixels::U16((0..24).map(|i| i * 1000).collect())).unwrap();
    let mut png = Vec::new();
    io::image::encode_png(&grey16, &mut png).unwrap();
    out.push(("image", "grey16.png".into(), png));
    let floats: Vec<f32> = (0..24).map(|i| i as f32 * 0.25 - 1.0).collect();
    let mut pfm = Vec::new();
    io::image::encode_pfm(
        &Image::grey(6, 4, Pixels::F32(floats.clone())).unwrap(),
        &mut pfm,
    )
    .unwrap();
    out.push(("image", "grey.pfm".into(), pfm));
    let mut tiff = std::io::Cursor::new(Vec::new());
    tiff::encoder::TiffEncoder::new(&mut tiff)
        .unwrap()
        .write_image::<tiff::encoder::colortype::Gray32Float>(6, 4, &floats)
        .unwrap();
    out.push(("image", "grey32f.tiff".into(), tiff.into_inner()));
    let mut tiff = std::io::Cursor::new(Vec::new());
    let grey8: Vec<u8> = (0..24).map(|i| i * 10).collect();
    tiff::encoder::TiffEncoder::new(&mut tiff)
        .unwrap()
        .write_image::<tiff::encoder::colortype::Gray8>(6, 4, &grey8)
        .unwrap();
    out.push(("image", "grey8.tiff".into(), tiff.into_inner()));
    // Job requests: each kind's documented example, then a few with nested objects.
    for k in pointd::jobs::REGISTRY {
        let body = serde_json::json!({
            "type": k.kind,
            "inputs": {"cloud": "cld_1", "reference": "cld_2"},
            "params": serde_json::from_str::<serde_json::Value>(k.example).unwrap(),
        });
        out.push((
            "job_params",
            k.kind.to_string(),
            body.to_string().into_bytes(),
        ));
    }
    let extra = [
        r#"{"type":"changeDetection","inputs":{"cloud":"a","reference":"b"},"params":{"method":"m3c2","normalRadius":0.5,"cylinderRadius":0.3,"maxDistance":2.0,"registrationError":0.02,"corePoints":{"voxelSize":0.3},"regions":{"eps":3.0,"minPoints":8}}}"#,
        r#"{"type":"filter","inputs":{"cloud":"a"},"params":{"method":"statisticalOutlier","nbNeighbors":20,"stdRatio":2.0}}"#,
        r#"{"type":"simulate","params":{"method":"lidar","seed":1,"sensor":{"preset":"vlp16","azimuthResolutionDeg":0.2,"rangeNoiseStd":0.01},"scene":{"ground":{"z":0,"terrain":{"amplitude":0.3,"wavelength":25,"seed":7}},"boxes":[{"center":[6,4,0.75],"size":[4.2,1.8,1.5]}],"cylinders":[{"base":[-5,6,0],"radius":0.15,"height":6}],"spheres":[{"center":[0,-8,2],"radius":1.5}]},"trajectory":{"start":[-20,0,1.8],"end":[20,0,1.8],"frames":5}}}"#,
        r#"{"type":"depthToCloud","inputs":{"depth":"img_1","color":"img_2"},"params":{"fx":525.0,"fy":525.0,"cx":319.5,"cy":239.5}}"#,
    ];
    for (i, e) in extra.iter().enumerate() {
        out.push(("job_params", format!("extra-{i}"), e.as_bytes().to_vec()));
    }
    let pipelines = [
        r#"{"steps":[{"type":"downsample","params":{"voxelSize":0.05}}]}"#,
        r#"{"steps":[{"type":"filter","params":{"method":"statisticalOutlier","nbNeighbors":20,"stdRatio":2.0},"keep":true},{"type":"downsample","params":{"method":"voxel","voxelSize":0.2}},{"type":"segment","params":{"distanceThreshold":0.01,"maxPlanes":2}},{"type":"features","params":{}},{"type":"ground","params":{}}]}"#,
    ];
    for (i, p) in pipelines.iter().enumerate() {
        out.push(("pipeline", format!("steps-{i}"), p.as_bytes().to_vec()));
    }
    out
}

/// Every seed is a valid input (so the fuzzers start from files the decoders accept) and passes
/// its harness. With `POINTD_FUZZ_SEEDS=DIR`, the seeds are also written to `DIR/<target>/`
/// (`fuzz/seeds.sh` does that), with a JSON dictionary of every name the OpenAPI document uses.
#[test]
fn fuzz_seeds_decode() {
    let seeds = seeds();
    for (target, name, bytes) in &seeds {
        let ok = match *target {
            "image" => io::image::decode(bytes, u64::MAX)
                .map(drop)
                .map_err(|e| e.to_string()),
            "job_params" | "pipeline" => Ok(()),
            _ => {
                let format = io::sniff(bytes).unwrap();
                io::decode(format, &bytes[..], DecodeLimits::default())
                    .map(drop)
                    .map_err(|e| e.to_string())
            }
        };
        assert_eq!(ok, Ok(()), "{target}/{name}");
        let run = TARGETS.iter().find(|t| t.0 == *target).unwrap().1;
        run(bytes);
    }
    if let Some(dir) = std::env::var_os("POINTD_FUZZ_SEEDS") {
        let dir = PathBuf::from(dir);
        for (target, name, bytes) in &seeds {
            std::fs::create_dir_all(dir.join(target)).unwrap();
            std::fs::write(dir.join(target).join(name), bytes).unwrap();
        }
        std::fs::write(dir.join("json.dict"), json_dictionary()).unwrap();
    }
}

/// A libFuzzer dictionary for the JSON targets: every property name and enum value of the OpenAPI
/// document, quoted, plus JSON's punctuation.
fn json_dictionary() -> String {
    fn walk(v: &serde_json::Value, out: &mut std::collections::BTreeSet<String>) {
        match v {
            serde_json::Value::Object(m) => {
                for (k, v) in m {
                    if k == "properties"
                        && let Some(props) = v.as_object()
                    {
                        out.extend(props.keys().cloned());
                    }
                    if k == "enum"
                        && let Some(vals) = v.as_array()
                    {
                        out.extend(vals.iter().filter_map(|s| s.as_str().map(str::to_string)));
                    }
                    walk(v, out);
                }
            }
            serde_json::Value::Array(a) => a.iter().for_each(|v| walk(v, out)),
            _ => {}
        }
    }
    let spec: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi/openapi.json"),
        )
        .unwrap(),
    )
    .unwrap();
    let mut names = std::collections::BTreeSet::new();
    walk(&spec, &mut names);
    let mut dict: String = names
        .iter()
        .filter(|n| {
            n.chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
        })
        .map(|n| format!("\"\\\"{n}\\\"\"\n"))
        .collect();
    for tok in [
        "{", "}", "[", "]", ":", ",", "null", "true", "false", "-1", "0", "1e308", "0.5",
    ] {
        dict.push_str(&format!("\"{tok}\"\n"));
    }
    dict
}

const TRILLION: u64 = 1_000_000_000_000;

/// Heap a rejection may hold: the readers' fixed buffers (a 1 MiB upload buffer, a first run of
/// 65 536 records), nowhere near the 12 TB that 10^12 points of f32 xyz would take.
const BOUND: usize = 8 << 20;

/// Runs a cloud through the service's two paths (the upload check, then a job's load) and returns
/// each error with the heap the call held.
fn rejected(format: Format, bytes: &[u8]) -> Vec<(FormatError, usize)> {
    let upload = DecodeLimits {
        max_points: pointd::config::DEFAULT_MAX_POINTS,
        body_len: Some(bytes.len() as u64),
    };
    let chunked = DecodeLimits {
        body_len: None,
        ..upload
    };
    let job = DecodeLimits {
        max_points: pointd::config::DEFAULT_MAX_JOB_POINTS,
        body_len: Some(bytes.len() as u64),
    };
    let mut out = Vec::new();
    for limits in [upload, chunked] {
        let (tx, rx) = tokio::sync::mpsc::channel(1);
        tx.try_send(bytes::Bytes::copy_from_slice(bytes)).unwrap();
        drop(tx);
        let (r, peak) = peak_bytes(|| pointd::codec::scan_stream(rx, format, limits));
        out.push((r.unwrap_err(), peak));
    }
    let (r, peak) =
        peak_bytes(|| io::decode_seekable(format, std::io::Cursor::new(bytes.to_vec()), job));
    out.push((r.unwrap_err(), peak));
    out
}

fn assert_refused(what: &str, format: Format, bytes: &[u8]) {
    for (e, peak) in rejected(format, bytes) {
        assert!(
            peak < BOUND,
            "{what}: the reader held {peak} bytes before {e:?}"
        );
        let msg = e.to_string();
        assert!(
            matches!(e, FormatError::TooLarge(_) | FormatError::Malformed { .. })
                && msg.contains("1000000000000"),
            "{what}: {e:?}"
        );
    }
}

/// A PLY, PCD (each DATA mode, as POINTS and as WIDTH × HEIGHT) or LAS header claiming 10^12
/// points is refused on both upload paths and on a job's load, holding a few MiB at most: the
/// limit is checked on the header's number, before any buffer is sized by it.
#[test]
fn fuzz_limits_trillion_point_headers_are_refused_before_allocating() {
    let ply = b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n\0\0\0\0\0\0\0\0\0\0\0\0";
    assert_refused("ply", Format::Ply, ply);
    for mode in ["ascii", "binary", "binary_compressed"] {
        for (w, h) in [(TRILLION, 1), (1_000_000, 1_000_000)] {
            let pcd = format!(
                "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {w}\nHEIGHT {h}\nPOINTS {TRILLION}\nDATA {mode}\n\0\0\0\0\0\0\0\0\0\0\0\0"
            );
            assert_refused(&format!("pcd {mode} {w}x{h}"), Format::Pcd, pcd.as_bytes());
        }
    }
    // LAS 1.4 keeps a 64-bit point count (byte 247); the legacy 32-bit one is 0 there.
    let mut one = PointCloud::from_positions(vec![[1.0, 2.0, 3.0]]);
    one.meta.las = Some(las_1_4(6));
    for f in [Format::Las, Format::Laz] {
        let mut las = encoded(f, &one);
        las[107..111].copy_from_slice(&0u32.to_le_bytes());
        las[247..255].copy_from_slice(&TRILLION.to_le_bytes());
        assert_refused(f.as_str(), f, &las);
    }
}

/// The CRC-32 of a PNG chunk (type and data).
fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// Images whose header claims 10^6 × 10^6 pixels: refused by the pixel limit before a pixel buffer
/// is allocated (PNG's IHDR, TIFF's ImageWidth/ImageLength, PFM's size line).
#[test]
fn fuzz_limits_trillion_pixel_images_are_refused_before_allocating() {
    let side = 1_000_000u32;
    let mut ihdr = b"IHDR".to_vec();
    ihdr.extend(side.to_be_bytes());
    ihdr.extend(side.to_be_bytes());
    ihdr.extend([8, 0, 0, 0, 0]);
    let mut png = b"\x89PNG\r\n\x1a\n\0\0\0\x0d".to_vec();
    png.extend(&ihdr);
    png.extend(crc32(&ihdr).to_be_bytes());
    png.extend(b"\0\0\0\0IEND\xae\x42\x60\x82");
    // Little-endian TIFF, one IFD of 8 entries: width, length (LONG), 32-bit float grey samples.
    let mut tiff = b"II*\0\x08\0\0\0".to_vec();
    let entries: [(u16, u16, u32); 8] = [
        (256, 4, side), // ImageWidth
        (257, 4, side), // ImageLength
        (258, 3, 32),   // BitsPerSample
        (259, 3, 1),    // Compression: none
        (262, 3, 1),    // Photometric: black is zero
        (273, 4, 200),  // StripOffsets
        (279, 4, 4),    // StripByteCounts
        (339, 3, 3),    // SampleFormat: float
    ];
    tiff.extend((entries.len() as u16).to_le_bytes());
    for (tag, ty, value) in entries {
        tiff.extend(tag.to_le_bytes());
        tiff.extend(ty.to_le_bytes());
        tiff.extend(1u32.to_le_bytes());
        tiff.extend(value.to_le_bytes());
    }
    tiff.extend(0u32.to_le_bytes());
    tiff.resize(204, 0);
    let pfm = b"Pf\n1000000 1000000\n-1.0\n\0\0\0\0".to_vec();
    for (name, bytes) in [("png", png), ("tiff", tiff), ("pfm", pfm)] {
        let (r, peak) =
            peak_bytes(|| io::image::decode(&bytes, pointd::config::DEFAULT_MAX_JOB_POINTS));
        assert!(peak < BOUND, "{name}: the decoder held {peak} bytes");
        match r {
            Err(ImageError::TooLarge(msg)) => {
                assert!(msg.contains("1000000000000"), "{name}: {msg}")
            }
            other => panic!("{name}: {other:?}"),
        }
    }
}

/// Images within the pixel limit whose headers claim far more pixel data than the file holds (a
/// 74-byte PNG of 14000 × 14000 RGBA16, 200-byte TIFFs of 14000 × 14000 floats): the decoders
/// sized their buffers from the header (1.57 GB and 784 MB, over the fuzzers' 512 MiB allocation
/// limit); now the body length bounds them first.
#[test]
fn fuzz_limits_image_bombs_are_refused_before_allocating() {
    let bombs: Vec<PathBuf> = files(&data("fuzz/image"))
        .into_iter()
        .filter(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with("bomb-")
        })
        .collect();
    assert_eq!(bombs.len(), 4);
    for path in bombs {
        let bytes = std::fs::read(&path).unwrap();
        let (r, peak) =
            peak_bytes(|| io::image::decode(&bytes, pointd::config::DEFAULT_MAX_JOB_POINTS));
        assert!(
            peak < BOUND,
            "{}: the decoder held {peak} bytes",
            path.display()
        );
        match r {
            Err(ImageError::Malformed(msg)) => {
                assert!(msg.contains("more than its"), "{}: {msg}", path.display())
            }
            other => panic!("{}: {other:?}", path.display()),
        }
    }
}

/// Corrupt LAZ point data that made the `laz` crate's decoder index one of its models out of
/// bounds (a panic: a 500 and a backtrace in the log) is a malformed cloud on a job's load, as on
/// an upload's scan of the stored bytes.
#[test]
fn fuzz_corrupt_laz_that_panicked_the_decoder_is_a_malformed_cloud() {
    let bytes = std::fs::read(data("fuzz/las/laz-model-index-panic")).unwrap();
    let limits = DecodeLimits {
        body_len: Some(bytes.len() as u64),
        ..DecodeLimits::default()
    };
    let loaded = io::decode_seekable(Format::Las, std::io::Cursor::new(bytes.clone()), limits);
    let scanned = io::scan(
        Format::Las,
        std::io::Cursor::new(bytes),
        limits,
        io::RUN_POINTS,
    );
    for e in [loaded.unwrap_err(), scanned.unwrap_err()] {
        assert!(
            matches!(e, FormatError::Malformed { .. })
                && e.to_string().contains("corrupt LAS/LAZ point data"),
            "{e:?}"
        );
    }
}

/// A read that seeks (a tiled job's) refuses a LAZ 1.4 file whose chunk table puts a chunk where
/// the walk of the chunks found none (the crate would read that chunk's layer sizes unchecked);
/// the same file's whole read is not refused for it. Made from a valid three-chunk file by
/// lowering the header's point count to one chunk's worth, so the walk stops after chunk 0 while
/// the table still lists three.
#[test]
fn fuzz_limits_a_chunk_table_placing_a_chunk_off_the_chunks_is_refused_by_seeking_reads() {
    let n = 120_000;
    let mut c = PointCloud::from_positions(
        (0..n)
            .map(|i| [i as f64 * 0.01, (i % 97) as f64, (i % 13) as f64])
            .collect(),
    );
    c.meta.las = Some(las_1_4(6));
    let mut bytes = encoded(Format::Laz, &c);
    let ranges = [(0u64, 10u64), (20_000, 20_010)];
    let seek = |bytes: &[u8]| {
        let mut sink = harness::Count(0);
        let r = io::decode_ranges_into(
            Format::Laz,
            std::io::Cursor::new(bytes.to_vec()),
            DecodeLimits::default(),
            &ranges,
            &mut sink,
        )
        .unwrap();
        (r, sink.0)
    };
    let (ok, count) = seek(&bytes);
    assert!(ok.is_ok(), "{ok:?}");
    assert_eq!(count, 20);
    // LAS 1.4 keeps the point count at byte 247 (64 bits).
    bytes[247..255].copy_from_slice(&50_000u64.to_le_bytes());
    let (refused, _) = seek(&bytes);
    let e = refused.unwrap_err();
    assert!(
        matches!(e, FormatError::Malformed { .. })
            && e.to_string().contains("chunk table puts chunk 1"),
        "{e:?}"
    );
    let whole = io::decode_seekable(
        Format::Laz,
        std::io::Cursor::new(bytes.clone()),
        DecodeLimits::default(),
    )
    .unwrap();
    assert_eq!(whole.len(), 50_000);
}
