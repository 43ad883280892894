//! PCD, LAS/LAZ and XYZ/CSV: fixture loads against Open3D's conversions, round trips in every mode,
//! malformed input over HTTP, sniffing and 415, dropped-field reporting, proptest round trips.

use proptest::prelude::*;

use crate::common::{TestServer, client, data, download, load_ply, upload};
use pointd::cloud::{Field, FieldData, LasMeta, Organized, PointCloud, ScalarType};
use pointd::io::{self, DecodeLimits, Format, FormatError};

fn read_file(rel: &str) -> PointCloud {
    let bytes = std::fs::read(data(rel)).unwrap();
    decode_bytes(&bytes).unwrap_or_else(|e| panic!("{rel}: {e:?}"))
}

fn decode_bytes(bytes: &[u8]) -> Result<PointCloud, FormatError> {
    let format = io::sniff(&bytes[..bytes.len().min(4096)]).expect("sniffed");
    decode_as(format, bytes)
}

fn encode(format: Format, c: &PointCloud) -> Vec<u8> {
    let mut out = Vec::new();
    io::encode(format, c, &mut out).unwrap();
    out
}

fn decode_as(format: Format, bytes: &[u8]) -> Result<PointCloud, FormatError> {
    io::decode(
        format,
        bytes,
        DecodeLimits {
            max_points: 10_000_000,
            body_len: Some(bytes.len() as u64),
        },
    )
}

const PCDS: [(&str, usize, usize); 17] = [
    ("pcd/lamppost.pcd", 1771, 0),
    ("pcd/milk.pcd", 12575, 0),
    ("pcd/min_cut_segmentation_tutorial.pcd", 9311, 0),
    ("pcd/region_growing_tutorial.pcd", 108104, 0),
    ("pcd/room_scan1.pcd", 112586, 0),
    ("pcd/room_scan2.pcd", 112624, 0),
    ("pcd/table_scene_mug_stereo_textured.pcd", 307200, 97920),
    ("pcd/terrain/samp11-utm-ground.pcd", 21786, 0),
    ("pcd/terrain/samp11-utm.pcd", 38010, 0),
    ("pcd/terrain/samp12-utm-ground.pcd", 26691, 0),
    ("pcd/terrain/samp12-utm.pcd", 52119, 0),
    ("pcd/terrain/samp21-utm-ground.pcd", 10085, 0),
    ("pcd/terrain/samp21-utm.pcd", 12960, 0),
    ("pcd/terrain/samp31-utm-ground.pcd", 15556, 0),
    ("pcd/terrain/samp31-utm.pcd", 28862, 0),
    ("pcd/terrain/samp51-utm-ground.pcd", 13950, 0),
    ("pcd/terrain/samp51-utm.pcd", 17845, 0),
];

/// Counts and NaN counts as Open3D reports them (read_point_cloud without NaN removal).
#[test]
fn every_pcd_loads_with_the_right_count() {
    for (rel, n, nan) in PCDS {
        let c = read_file(rel);
        assert_eq!(c.len(), n, "{rel}");
        assert_eq!(c.nan_count(), nan, "{rel}");
        for f in &c.fields {
            assert_eq!(f.data.len(), n, "{rel} {}", f.name);
        }
    }
    let mug = read_file("pcd/table_scene_mug_stereo_textured.pcd");
    assert_eq!(
        mug.meta.organized,
        Some(Organized {
            width: 640,
            height: 480
        })
    );
    // First colours as Open3D reads them (colour × 255).
    for (rel, rgb) in [
        ("pcd/milk.pcd", [0u8, 0, 255]),
        ("pcd/region_growing_tutorial.pcd", [90, 16, 141]),
        ("pcd/table_scene_mug_stereo_textured.pcd", [192, 0, 0]),
    ] {
        let c = read_file(rel);
        let got: Vec<u8> = ["red", "green", "blue"]
            .iter()
            .map(|n| match &c.field(n).unwrap().data {
                FieldData::U8(v) => v[0],
                other => panic!("{rel} {n}: {other:?}"),
            })
            .collect();
        assert_eq!(got, rgb, "{rel}");
    }
}

/// Independent oracle: Open3D's own conversions of the same PCDs to PLY (binary f32 widened; ascii
/// parsed as double, as ours is: bit-identical either way).
#[test]
fn pcd_positions_equal_open3d_ply_fixtures() {
    for (pcd, ply, _ascii) in [
        ("pcd/lamppost.pcd", "fixtures/lamppost.ply", true),
        (
            "pcd/min_cut_segmentation_tutorial.pcd",
            "fixtures/min_cut_segmentation_tutorial.ply",
            true,
        ),
        ("pcd/milk.pcd", "fixtures/milk.ply", false),
        (
            "pcd/terrain/samp11-utm.pcd",
            "fixtures/samp11-utm.ply",
            false,
        ),
        (
            "pcd/terrain/samp11-utm.pcd",
            "fixtures/terrain/samp11.ply",
            false,
        ),
        (
            "pcd/terrain/samp12-utm.pcd",
            "fixtures/terrain/samp12.ply",
            false,
        ),
        (
            "pcd/terrain/samp21-utm.pcd",
            "fixtures/terrain/samp21.ply",
            false,
        ),
        (
            "pcd/terrain/samp31-utm.pcd",
            "fixtures/terrain/samp31.ply",
            false,
        ),
        (
            "pcd/terrain/samp51-utm.pcd",
            "fixtures/terrain/samp51.ply",
            false,
        ),
    ] {
        let a = read_file(pcd);
        let b = load_ply(ply);
        assert_eq!(a.len(), b.len(), "{pcd}");
        for (i, (p, q)) in a.positions.iter().zip(&b.positions).enumerate() {
            assert_eq!(p, q, "{pcd} point {i}");
        }
    }
}

/// UTM-scale ascii text, 3 decimals: x ≈ 5.1e5, y ≈ 5.4e6 (where f32's spacing is 0.5 m).
fn utm_decimals(n: usize) -> Vec<[String; 3]> {
    (0..n)
        .map(|i| {
            [
                format!("{}.{:03}", 512_345 + i * 3, (i * 137) % 1000),
                format!("{}.{:03}", 5_403_210 + i, (i * 911 + 1) % 1000),
                format!("{}.{:03}", 356 + i % 7, (i * 53 + 7) % 1000),
            ]
        })
        .collect()
}

/// An ascii file declared `float` (as export tools write them) keeps each coordinate's decimal
/// double; every re-encoding round-trips it to 1 mm (exactly but for LAS quantisation), binary
/// PLY/PCD declare the positions `double`, and attributes keep their declared `float` type.
#[test]
fn utm_ascii_declared_float_round_trips_to_1mm() {
    let pts = utm_decimals(200);
    let rows: Vec<String> = pts
        .iter()
        .enumerate()
        .map(|(i, p)| format!("{} {} {} {}", p[0], p[1], p[2], i as f64 * 0.25))
        .collect();
    let ply = format!(
        "ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty float intensity\nend_header\n{}\n",
        pts.len(),
        rows.join("\n")
    );
    let pcd = format!(
        "VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA ascii\n{}\n",
        rows.join("\n"),
        n = pts.len()
    );
    let xyz = format!("x y z intensity\n{}\n", rows.join("\n"));
    let want: Vec<[f64; 3]> = pts
        .iter()
        .map(|p| p.clone().map(|c| c.parse::<f64>().unwrap()))
        .collect();
    // f32 would have moved these points by up to 0.25 m.
    let f32_error = want
        .iter()
        .flatten()
        .map(|c| (*c as f32 as f64 - c).abs())
        .fold(0.0, f64::max);
    assert!(f32_error > 0.1, "{f32_error}");
    for (name, text) in [("ply", ply), ("pcd", pcd), ("xyz", xyz)] {
        let c = decode_bytes(text.as_bytes()).unwrap_or_else(|e| panic!("{name}: {e:?}"));
        assert_eq!(c.positions, want, "{name}: the decimals' doubles");
        // Text formats carry values, not types: xyz columns are f64.
        let intensity = &c.field("intensity").unwrap().data;
        let declared = if name == "xyz" {
            ScalarType::F64
        } else {
            ScalarType::F32
        };
        assert_eq!(intensity.scalar_type(), declared, "{name}");
        let (ply_ty, pcd_size) = if name == "xyz" {
            ("double", 8)
        } else {
            ("float", 4)
        };
        for out in Format::ALL.into_iter().filter(|f| *f != Format::Laz) {
            let what = format!("{name} -> {}", out.as_str());
            let bytes = encode(out, &c);
            let head = String::from_utf8_lossy(&bytes[..bytes.len().min(400)]).to_string();
            match out {
                Format::Ply | Format::PlyAscii | Format::PlyBe => {
                    for axis in ["x", "y", "z"] {
                        assert!(
                            head.contains(&format!("property double {axis}\n")),
                            "{what}: {head}"
                        );
                    }
                    let prop = format!("property {ply_ty} intensity\n");
                    assert!(head.contains(&prop), "{what}: {head}");
                }
                Format::Pcd | Format::PcdAscii | Format::PcdCompressed => {
                    let line =
                        |k: &str| head.lines().find(|l| l.starts_with(k)).unwrap().to_string();
                    assert_eq!(line("FIELDS"), "FIELDS x y z intensity", "{what}");
                    assert_eq!(line("SIZE"), format!("SIZE 8 8 8 {pcd_size}"), "{what}");
                    assert_eq!(line("TYPE"), "TYPE F F F F", "{what}");
                }
                _ => {}
            }
            let back = decode_as(out, &bytes).unwrap_or_else(|e| panic!("{what}: {e:?}"));
            assert_eq!(back.len(), want.len(), "{what}");
            for (i, (p, q)) in back.positions.iter().zip(&want).enumerate() {
                for k in 0..3 {
                    assert!(
                        (p[k] - q[k]).abs() <= 1e-3,
                        "{what}: point {i}: {p:?} vs {q:?}"
                    );
                    if out != Format::Las {
                        assert_eq!(p[k], q[k], "{what}: point {i}");
                    }
                }
            }
            // LAS intensity is a u16 by definition.
            if out != Format::Las {
                let vals = back.field("intensity").unwrap().data.to_f64_vec();
                assert_eq!(vals, intensity.to_f64_vec(), "{what}: intensity");
            }
        }
    }
    // Coordinates f32 holds exactly (quarter metres) stay `float` in binary output.
    let exact = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1.5 -2.25 0.125\n1024.75 3 -0.5\n";
    let c = decode_bytes(exact).unwrap();
    let head = String::from_utf8_lossy(&encode(Format::Ply, &c)[..120]).to_string();
    assert!(head.contains("property float x"), "{head}");
}

fn cloud_of_every_type(n: usize) -> PointCloud {
    let mut c = PointCloud::from_positions(
        (0..n)
            .map(|i| {
                let t = i as f64;
                [512_000.0 + t * 0.37, 5_400_000.0 - t * 0.11, t.sin()]
            })
            .collect(),
    );
    if n > 2 {
        c.positions[1] = [f64::NAN, f64::NAN, f64::NAN];
    }
    let cols: Vec<(&str, FieldData)> = vec![
        (
            "i8",
            FieldData::I8((0..n).map(|i| (i as i8).wrapping_mul(37)).collect()),
        ),
        ("u8", FieldData::U8((0..n).map(|i| i as u8).collect())),
        (
            "i16",
            FieldData::I16((0..n).map(|i| (i as i16).wrapping_mul(-300)).collect()),
        ),
        (
            "u16",
            FieldData::U16((0..n).map(|i| (i as u16).wrapping_mul(999)).collect()),
        ),
        (
            "i32",
            FieldData::I32((0..n).map(|i| (i as i32).wrapping_mul(-70_000)).collect()),
        ),
        (
            "u32",
            FieldData::U32((0..n).map(|i| u32::MAX - i as u32).collect()),
        ),
        (
            "f32",
            FieldData::F32((0..n).map(|i| i as f32 / 3.0).collect()),
        ),
        (
            "f64",
            FieldData::F64((0..n).map(|i| (i as f64).sqrt() * 1e-7).collect()),
        ),
        (
            "red",
            FieldData::U8((0..n).map(|i| (i * 7) as u8).collect()),
        ),
        (
            "green",
            FieldData::U8((0..n).map(|i| (i * 13) as u8).collect()),
        ),
        (
            "blue",
            FieldData::U8((0..n).map(|i| 255 - i as u8).collect()),
        ),
        (
            "nx",
            FieldData::F32((0..n).map(|i| (i as f32).cos()).collect()),
        ),
        ("ny", FieldData::F32(vec![0.0; n])),
        (
            "nz",
            FieldData::F32((0..n).map(|i| (i as f32).sin()).collect()),
        ),
    ];
    for (name, d) in cols {
        c.set_field(name, d);
    }
    c
}

fn assert_same_cloud(a: &PointCloud, b: &PointCloud, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    for (i, (p, q)) in a.positions.iter().zip(&b.positions).enumerate() {
        for k in 0..3 {
            assert!(
                p[k].to_bits() == q[k].to_bits() || (p[k].is_nan() && q[k].is_nan()),
                "{what}: point {i} {p:?} vs {q:?}"
            );
        }
    }
    for f in &a.fields {
        let g = b
            .field(&f.name)
            .unwrap_or_else(|| panic!("{what}: field {} missing", f.name));
        assert_eq!(
            f.data.scalar_type(),
            g.data.scalar_type(),
            "{what} {}",
            f.name
        );
        for i in 0..a.len() {
            let (x, y) = (f.data.get_f64(i), g.data.get_f64(i));
            assert!(
                x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()),
                "{what} {} [{i}]: {x} vs {y}",
                f.name
            );
        }
    }
}

#[test]
fn pcd_round_trips_every_type_in_all_three_modes() {
    let c = cloud_of_every_type(300);
    for f in [Format::Pcd, Format::PcdAscii, Format::PcdCompressed] {
        let bytes = encode(f, &c);
        let text = String::from_utf8_lossy(&bytes[..400]);
        assert!(
            text.contains("FIELDS x y z i8 u8 i16 u16 i32 u32 f32 f64 rgb normal_x"),
            "{text}"
        );
        assert!(text.contains("TYPE F F F I U I U I U F F F F"), "{text}");
        let back = decode_bytes(&bytes).unwrap();
        assert_same_cloud(&c, &back, f.as_str());
        assert_eq!(io::sniff_encoding(&bytes[..400]), Some(f));
    }
}

#[test]
fn pcd_organized_cloud_keeps_grid_and_nans_through_a_round_trip() {
    let mug = read_file("pcd/table_scene_mug_stereo_textured.pcd");
    for f in [Format::Pcd, Format::PcdAscii, Format::PcdCompressed] {
        let bytes = encode(f, &mug);
        assert!(String::from_utf8_lossy(&bytes[..300]).contains("WIDTH 640\nHEIGHT 480\n"));
        let back = decode_bytes(&bytes).unwrap();
        assert_eq!(back.nan_count(), 97920);
        assert_eq!(back.meta.organized, mug.meta.organized);
        assert_same_cloud(&mug, &back, f.as_str());
    }
    assert_eq!(
        mug.meta.viewpoint,
        Some([0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    );
    assert!(
        String::from_utf8_lossy(&encode(Format::Pcd, &mug)[..300])
            .contains("VIEWPOINT 0 0 0 0 1 0 0\n")
    );
    // Through PLY (how job results are stored) the grid and pose survive as comments.
    let back = decode_bytes(&encode(Format::Ply, &mug)).unwrap();
    assert_eq!(back.meta, mug.meta);
}

/// A hand-written header with every TYPE/SIZE pair, COUNT > 1, `_` padding, rgba and 0.6-style order.
#[test]
fn pcd_reads_every_type_count_and_padding() {
    let header = "# .PCD v0.7\nVERSION .7\nFIELDS x y z a b c d e f g h k _ rgba normal_x\nSIZE 4 4 8 1 2 4 8 1 2 4 8 4 2 4 4\nTYPE F F F I I I I U U U U F U U F\nCOUNT 1 1 1 1 1 1 1 1 1 1 1 3 1 1 1\nWIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\n";
    let ascii = format!(
        "{header}DATA ascii\n1.5 -2 3.25 -128 -32768 -2147483648 -9007199254740992 255 65535 4294967295 9007199254740992 0.5 1 2 9 {} nan\n0 0 nan 127 32767 2147483647 5 0 0 0 0 -1 -2 -3 0 16909060 1\n",
        0xFF00_80FFu32
    );
    let mut bin = format!("{header}DATA binary\n").into_bytes();
    for rec in [
        (
            1.5f32,
            -2f32,
            3.25f64,
            -128i8,
            -32768i16,
            i32::MIN,
            -(1i64 << 53),
            255u8,
            65535u16,
            u32::MAX,
            1u64 << 53,
            [0.5f32, 1.0, 2.0],
            9u16,
            0xFF00_80FFu32,
            f32::NAN,
        ),
        (
            0.0,
            0.0,
            f64::NAN,
            127,
            32767,
            i32::MAX,
            5,
            0,
            0,
            0,
            0,
            [-1.0, -2.0, -3.0],
            0,
            16909060,
            1.0,
        ),
    ] {
        bin.extend(rec.0.to_le_bytes());
        bin.extend(rec.1.to_le_bytes());
        bin.extend(rec.2.to_le_bytes());
        bin.extend(rec.3.to_le_bytes());
        bin.extend(rec.4.to_le_bytes());
        bin.extend(rec.5.to_le_bytes());
        bin.extend(rec.6.to_le_bytes());
        bin.extend(rec.7.to_le_bytes());
        bin.extend(rec.8.to_le_bytes());
        bin.extend(rec.9.to_le_bytes());
        bin.extend(rec.10.to_le_bytes());
        for v in rec.11 {
            bin.extend(v.to_le_bytes());
        }
        bin.extend(rec.12.to_le_bytes());
        bin.extend(rec.13.to_le_bytes());
        bin.extend(rec.14.to_le_bytes());
    }
    for (what, bytes) in [("ascii", ascii.into_bytes()), ("binary", bin)] {
        let c = decode_bytes(&bytes).unwrap_or_else(|e| panic!("{what}: {e:?}"));
        assert_eq!(c.len(), 2);
        assert_eq!(c.positions[0], [1.5, -2.0, 3.25], "{what}");
        assert!(c.positions[1][2].is_nan());
        assert_eq!(c.position_type, ScalarType::F32);
        let names: Vec<&str> = c.fields.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "a", "b", "c", "d", "e", "f", "g", "h", "k_0", "k_1", "k_2", "red", "green",
                "blue", "alpha", "nx"
            ],
            "{what}"
        );
        let v = |n: &str, i: usize| c.field(n).unwrap().data.get_f64(i);
        assert_eq!(c.field("a").unwrap().data, FieldData::I8(vec![-128, 127]));
        assert_eq!(
            c.field("b").unwrap().data,
            FieldData::I16(vec![-32768, 32767])
        );
        assert_eq!(
            c.field("c").unwrap().data,
            FieldData::I32(vec![i32::MIN, i32::MAX])
        );
        assert_eq!(
            c.field("d").unwrap().data,
            FieldData::F64(vec![-9007199254740992.0, 5.0])
        );
        assert_eq!(c.field("e").unwrap().data, FieldData::U8(vec![255, 0]));
        assert_eq!(c.field("f").unwrap().data, FieldData::U16(vec![65535, 0]));
        assert_eq!(
            c.field("g").unwrap().data,
            FieldData::U32(vec![u32::MAX, 0])
        );
        assert_eq!(v("h", 0), 9007199254740992.0);
        assert_eq!((v("k_0", 0), v("k_1", 0), v("k_2", 1)), (0.5, 1.0, -3.0));
        // rgba 0xFF0080FF: alpha FF, red 00, green 80, blue FF; 16909060 = 0x01020304.
        for (name, want) in [
            ("red", [0x00, 0x02]),
            ("green", [0x80, 0x03]),
            ("blue", [0xFF, 0x04]),
            ("alpha", [0xFF, 0x01]),
        ] {
            assert_eq!(
                c.field(name).unwrap().data,
                FieldData::U8(want.to_vec()),
                "{what} {name}"
            );
        }
        assert!(v("nx", 0).is_nan());
        // Writing it back (rgba as U 4) and reading again keeps everything.
        for f in [Format::Pcd, Format::PcdAscii, Format::PcdCompressed] {
            let back = decode_bytes(&encode(f, &c)).unwrap();
            assert_same_cloud(&c, &back, &format!("{what} via {}", f.as_str()));
        }
    }
}

fn malformed_line_byte(e: FormatError) -> (Option<u64>, Option<u64>, String) {
    match e {
        FormatError::Malformed {
            line,
            byte,
            message,
            ..
        } => (line, byte, message),
        other => panic!("not malformed: {other:?}"),
    }
}

#[test]
fn malformed_pcd_names_line_or_byte() {
    let head = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 3\nHEIGHT 1\nPOINTS 3\n";
    // An unknown TYPE/SIZE pair names the TYPE line.
    let bad = head.replace("SIZE 4 4 4", "SIZE 4 4 3") + "DATA ascii\n1 2 3\n";
    let (line, _, msg) = malformed_line_byte(decode_as(Format::Pcd, bad.as_bytes()).unwrap_err());
    assert_eq!(line, Some(4), "{msg}");
    // A bad value names its line and column.
    let bad = format!("{head}DATA ascii\n1 2 3\n4 5 6\n7 eight 9\n");
    let (line, _, msg) = malformed_line_byte(decode_as(Format::Pcd, bad.as_bytes()).unwrap_err());
    assert_eq!(line, Some(12), "{msg}");
    assert!(msg.contains("column 2") && msg.contains("`y`"), "{msg}");
    // Truncated binary names the byte where it ends.
    let mut bad = format!("{head}DATA binary\n").into_bytes();
    let body_at = bad.len() as u64;
    bad.extend([0u8; 30]);
    let e = io::decode(Format::Pcd, &bad[..], DecodeLimits::default()).unwrap_err();
    let (_, byte, msg) = malformed_line_byte(e);
    assert_eq!(byte, Some(body_at + 30), "{msg}");
    // With the body length known, the same file is rejected before reading the body.
    let (_, byte, msg) = malformed_line_byte(decode_as(Format::Pcd, &bad).unwrap_err());
    assert_eq!(byte, Some(body_at), "{msg}");
    // Corrupt LZF.
    let mut bad = format!("{head}DATA binary_compressed\n").into_bytes();
    bad.extend(20u32.to_le_bytes());
    bad.extend(36u32.to_le_bytes());
    bad.extend([0xE0u8; 20]);
    let (_, byte, msg) = malformed_line_byte(decode_as(Format::Pcd, &bad).unwrap_err());
    assert!(byte.is_some(), "{msg}");
}

#[test]
fn pcd_header_claiming_a_trillion_points_is_rejected_before_allocation() {
    for data in ["ascii", "binary", "binary_compressed"] {
        let h = format!(
            "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1000000000000\nHEIGHT 1\nPOINTS 1000000000000\nDATA {data}\n1 2 3\n"
        );
        // Default limits (500M points) and no body length: only the limit can stop it.
        let e = io::decode(Format::Pcd, h.as_bytes(), DecodeLimits::default()).unwrap_err();
        assert!(matches!(e, FormatError::TooLarge(_)), "{data}: {e:?}");
        // Under a huge limit, the known body length stops it instead.
        let e = io::decode(
            Format::Pcd,
            h.as_bytes(),
            DecodeLimits {
                max_points: u64::MAX,
                body_len: Some(h.len() as u64),
            },
        )
        .unwrap_err();
        assert!(matches!(e, FormatError::Malformed { .. }), "{data}: {e:?}");
    }
}

#[test]
fn xyz_and_csv_round_trip_with_header_row() {
    let c = cloud_of_every_type(50);
    for f in [Format::Xyz, Format::Csv] {
        let bytes = encode(f, &c);
        let first = String::from_utf8_lossy(&bytes[..60])
            .lines()
            .next()
            .unwrap()
            .to_string();
        let sep = if f == Format::Csv { "," } else { " " };
        assert!(
            first.starts_with(&format!("x{sep}y{sep}z{sep}i8")),
            "{first}"
        );
        let back = decode_bytes(&bytes).unwrap();
        assert_eq!(back.len(), c.len());
        for (p, q) in c.positions.iter().zip(&back.positions) {
            for k in 0..3 {
                assert!(p[k] == q[k] || (p[k].is_nan() && q[k].is_nan()));
            }
        }
        // Text carries values, not types: every value comes back exactly; colours as u8.
        for fld in &c.fields {
            let g = back.field(&fld.name).unwrap();
            for i in 0..c.len() {
                let (x, y) = (fld.data.get_f64(i), g.data.get_f64(i));
                assert!(x == y || (x.is_nan() && y.is_nan()), "{} {i}", fld.name);
            }
        }
        assert_eq!(
            back.field("red").unwrap().data.scalar_type(),
            ScalarType::U8
        );
        assert_eq!(io::sniff_encoding(&bytes[..100]), Some(f));
    }
    // No header, tabs, comments: x y z then column_4.
    let c = decode_bytes(b"# scan\n// more\n1\t2\t3\t9\n4\t5\t6\t10\n").unwrap();
    assert_eq!(c.positions, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
    assert_eq!(
        c.field("column_4").unwrap().data,
        FieldData::F64(vec![9.0, 10.0])
    );
    // Semicolons and named colours/normals.
    let c = decode_bytes(b"X;Y;Z;R;G;B;Nx;Ny;Nz\n1;2;3;10;20;30;0;0;1\n").unwrap();
    assert_eq!(c.colors().unwrap(), vec![[10.0, 20.0, 30.0]]);
    assert_eq!(c.normals().unwrap(), vec![[0.0, 0.0, 1.0]]);
}

fn las_bytes_with_crate(
    points: &[(f64, f64, f64, u16, u8)],
    scale: f64,
    offset: [f64; 3],
    laz: bool,
) -> Vec<u8> {
    let mut b = las::Builder::from((1, 2));
    let mut fmt = las::point::Format::new(1).unwrap();
    fmt.is_compressed = laz;
    b.point_format = fmt;
    b.transforms = las::Vector {
        x: las::Transform {
            scale,
            offset: offset[0],
        },
        y: las::Transform {
            scale,
            offset: offset[1],
        },
        z: las::Transform {
            scale,
            offset: offset[2],
        },
    };
    let mut w =
        las::Writer::new(std::io::Cursor::new(Vec::new()), b.into_header().unwrap()).unwrap();
    for (i, &(x, y, z, intensity, class)) in points.iter().enumerate() {
        w.write_point(las::Point {
            x,
            y,
            z,
            intensity,
            classification: las::point::Classification::new(class).unwrap(),
            return_number: 1 + (i % 3) as u8,
            number_of_returns: 3,
            gps_time: Some(1e5 + i as f64 * 0.001),
            is_withheld: i % 5 == 0,
            is_synthetic: i % 7 == 0,
            is_edge_of_flight_line: i % 11 == 0,
            ..Default::default()
        })
        .unwrap();
    }
    w.close().unwrap();
    w.into_inner().unwrap().into_inner()
}

fn utm_points(n: usize) -> Vec<(f64, f64, f64, u16, u8)> {
    (0..n)
        .map(|i| {
            let t = i as f64;
            (
                512_345.67 + (t * 1.37) % 900.0,
                5_412_345.89 + (t * 0.73) % 700.0,
                87.65 + (t * 0.11) % 40.0,
                (i * 97 % 65536) as u16,
                [1, 2, 6, 9][i % 4],
            )
        })
        .collect()
}

/// Raw integers with the crate's own reader: the independent oracle for our writer.
fn raw_ints(bytes: Vec<u8>) -> (Vec<[i32; 3]>, las::Header) {
    let mut r = las::Reader::new(std::io::Cursor::new(bytes)).unwrap();
    let header = r.header().clone();
    let data = r.read_all().unwrap();
    let ints = data
        .x_raw()
        .zip(data.y_raw())
        .zip(data.z_raw())
        .map(|((x, y), z)| [x, y, z])
        .collect();
    (ints, header)
}

#[test]
fn las_and_laz_round_trip_utm_integers_exactly() {
    let pts = utm_points(5000);
    for laz in [false, true] {
        let original = las_bytes_with_crate(&pts, 0.01, [500_000.0, 5_400_000.0, 0.0], laz);
        let (want, _) = raw_ints(original.clone());
        let c = decode_bytes(&original).unwrap();
        assert_eq!(c.len(), pts.len());
        assert_eq!(
            c.meta.las,
            Some(LasMeta {
                scale: [0.01; 3],
                offset: [500_000.0, 5_400_000.0, 0.0],
                point_format: 1,
                version: (1, 2)
            })
        );
        assert_eq!(c.field("classification").unwrap().data.get_f64(2), 6.0);
        assert_eq!(c.field("return_number").unwrap().data.get_f64(2), 3.0);
        let flags = |name: &str| c.field(name).unwrap().data.to_f64_vec();
        assert_eq!(flags("withheld")[..6], [1.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!(flags("synthetic")[7], 1.0);
        assert_eq!(flags("edge_of_flight_line")[11], 1.0);
        assert!(
            c.field("key_point").is_none(),
            "all-zero flags are not kept"
        );
        for out in [Format::Las, Format::Laz] {
            let bytes = encode(out, &c);
            assert_eq!(io::sniff(&bytes[..400]), Some(out));
            let (got, header) = raw_ints(bytes.clone());
            assert_eq!(got, want, "laz input {laz}, {}", out.as_str());
            assert_eq!(header.transforms().x.offset, 500_000.0);
            let back = decode_bytes(&bytes).unwrap();
            assert_same_cloud(&c, &back, out.as_str());
        }
    }
}

#[test]
fn ply_to_las_to_ply_keeps_the_las_fields() {
    let mut c =
        PointCloud::from_positions(utm_points(200).iter().map(|p| [p.0, p.1, p.2]).collect());
    c.set_field(
        "intensity",
        FieldData::U16((0..200).map(|i| i * 300).collect()),
    );
    c.set_field(
        "classification",
        FieldData::U8((0..200).map(|i| (i % 20) as u8).collect()),
    );
    c.set_field("red", FieldData::U8((0..200).map(|i| i as u8).collect()));
    c.set_field("green", FieldData::U8(vec![7; 200]));
    c.set_field("blue", FieldData::U8(vec![255; 200]));
    c.set_field(
        "gps_time",
        FieldData::F64((0..200).map(|i| 3e5 + i as f64 / 7.0).collect()),
    );
    c.set_field("curvature", FieldData::F32(vec![0.5; 200]));
    let ply = decode_bytes(&encode(Format::Ply, &c)).unwrap();
    let las = decode_bytes(&encode(Format::Las, &ply)).unwrap();
    assert!(las.field("curvature").is_none());
    let back = decode_bytes(&encode(Format::Ply, &las)).unwrap();
    assert_eq!(
        back.meta.las, las.meta.las,
        "LAS quantisation survives PLY storage"
    );
    for (p, q) in c.positions.iter().zip(&back.positions) {
        for k in 0..3 {
            assert!((p[k] - q[k]).abs() <= 0.0005 + 1e-9, "{p:?} {q:?}");
        }
    }
    for name in ["intensity", "classification", "gps_time"] {
        assert_eq!(
            c.field(name).unwrap().data.to_f64_vec(),
            back.field(name).unwrap().data.to_f64_vec(),
            "{name}"
        );
    }
    // LAS colours are 16-bit: u8 widens by 257.
    let red: Vec<f64> = back
        .field("red")
        .unwrap()
        .data
        .to_f64_vec()
        .iter()
        .map(|v| v / 257.0)
        .collect();
    assert_eq!(red, c.field("red").unwrap().data.to_f64_vec());
}

#[test]
fn sniffing_recognises_each_format() {
    let c = cloud_of_every_type(5);
    for f in Format::ALL {
        let bytes = encode(f, &c);
        assert_eq!(
            io::sniff_encoding(&bytes[..bytes.len().min(4096)]),
            Some(f),
            "{}",
            f.as_str()
        );
    }
    assert_eq!(io::sniff(b"FIELDS x y z\nSIZE 4 4 4\n"), Some(Format::Pcd));
    assert_eq!(io::sniff(b"\x89PNG\r\n\x1a\n"), None);
    assert_eq!(io::sniff(b"hello, world\n"), None);
}

async fn post(srv: &TestServer, query: &str, body: Vec<u8>) -> (u16, serde_json::Value) {
    let r = client()
        .post(srv.url(&format!("/v1/clouds{query}")))
        .body(body)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap())
}

#[tokio::test]
async fn http_formats_upload_download_and_errors() {
    let srv = TestServer::start().await;
    // PCD upload keeps the exact encoding as the stored format; same-format download is byte-exact.
    let mug = std::fs::read(data("pcd/table_scene_mug_stereo_textured.pcd")).unwrap();
    let rec = upload(&srv, mug.clone(), "mug").await;
    assert_eq!(rec["format"], "pcd-compressed");
    assert_eq!(rec["pointCount"], 307200);
    assert_eq!(rec["nanCount"], 97920);
    let id = rec["id"].as_str().unwrap();
    assert_eq!(download(&srv, id, None).await, mug);
    // Converted download keeps the organized grid.
    let ascii = download(&srv, id, Some("pcd-ascii")).await;
    assert!(String::from_utf8_lossy(&ascii[..300]).contains("WIDTH 640\nHEIGHT 480\n"));
    // LAS drops fields it cannot carry, and says so.
    let r = client()
        .get(srv.url(&format!("/v1/clouds/{id}/data?format=las")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(
        r.headers()["content-disposition"],
        "attachment; filename=\"mug.las\""
    );
    assert!(
        r.headers().get("x-pointd-dropped-fields").is_none(),
        "rgb is carried"
    );
    assert_eq!(r.headers()["x-pointd-dropped-points"], "97920");
    let las = r.bytes().await.unwrap().to_vec();
    let back = decode_bytes(&las).unwrap();
    assert_eq!(back.len(), 307200 - 97920, "NaN points cannot be quantised");

    let c = cloud_of_every_type(20);
    let rec = upload(&srv, encode(Format::Ply, &c), "every").await;
    let id = rec["id"].as_str().unwrap();
    let r = client()
        .get(srv.url(&format!("/v1/clouds/{id}/data?format=laz")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.headers()["content-type"], "application/vnd.laszip");
    assert_eq!(r.headers()["x-pointd-dropped-points"], "1");
    assert_eq!(
        r.headers()["x-pointd-dropped-fields"],
        "i8,u8,i16,u16,i32,u32,f32,f64,nx,ny,nz"
    );
    // LAZ upload decodes.
    let laz = r.bytes().await.unwrap().to_vec();
    let rec = upload(&srv, laz, "laz").await;
    assert_eq!(rec["format"], "laz");
    assert_eq!(rec["pointCount"], 19);
    // XYZ upload.
    let (status, body) = post(
        &srv,
        "?name=t",
        b"x,y,z,intensity\n1,2,3,4\n5,6,7,8\n".to_vec(),
    )
    .await;
    assert_eq!(status, 201, "{body}");
    assert_eq!(body["format"], "csv");
    assert_eq!(body["pointCount"], 2);

    // Malformed bodies: 422 with the line or byte.
    let (status, body) = post(&srv, "", b"x y z\n1 2 3\n4 5 six\n".to_vec()).await;
    assert_eq!(status, 422, "{body}");
    assert_eq!(body["error"]["code"], "malformed_cloud");
    assert_eq!(body["error"]["details"]["line"], 3, "{body}");
    let pcd = b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n1.0 2.0 3.0\n4 5\n".to_vec();
    let (status, body) = post(&srv, "", pcd).await;
    assert_eq!(status, 422, "{body}");
    assert_eq!(body["error"]["details"]["line"], 11, "{body}");
    let mut las = encode(Format::Las, &c);
    las.truncate(las.len() - 10);
    let (status, body) = post(&srv, "", las).await;
    assert_eq!(status, 422, "{body}");
    assert!(body["error"]["details"]["byte"].is_u64(), "{body}");
    // A trillion-point header is refused as too large.
    let pcd = b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1000000000000\nHEIGHT 1\nPOINTS 1000000000000\nDATA binary\n".to_vec();
    let (status, body) = post(&srv, "", pcd).await;
    assert_eq!(status, 413, "{body}");

    // Unknown bytes: 415 naming what was seen; ?format= overrides sniffing.
    let (status, body) = post(&srv, "", b"\x89PNG\r\n\x1a\nrest".to_vec()).await;
    assert_eq!(status, 415, "{body}");
    assert_eq!(body["error"]["code"], "unsupported_format");
    assert!(
        body["error"]["message"].as_str().unwrap().contains("PNG"),
        "{body}"
    );
    let (status, body) = post(&srv, "?format=xyz", b"# only a comment\n".to_vec()).await;
    assert_eq!(status, 201, "{body}");
    assert_eq!(body["pointCount"], 0);
    let (status, _) = post(&srv, "?format=pcd", b"ply\nformat ascii 1.0\n".to_vec()).await;
    assert_eq!(status, 422);
    let r = client()
        .get(srv.url(&format!("/v1/clouds/{id}/data?format=e57")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 415);
    srv.stop().await;
}

fn arb_cloud() -> impl Strategy<Value = PointCloud> {
    (0usize..40, any::<u64>()).prop_map(|(n, seed)| {
        let mut s = seed | 1;
        let mut next = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        let mut c = PointCloud::from_positions(
            (0..n)
                .map(|_| {
                    [
                        5e5 + (next() % 100_000) as f64 * 0.01,
                        5.4e6 + (next() % 100_000) as f64 * 0.01,
                        (next() % 10_000) as f64 * 0.01 - 20.0,
                    ]
                })
                .collect(),
        );
        let v: Vec<u64> = (0..n).map(|_| next()).collect();
        c.set_field(
            "intensity",
            FieldData::U16(v.iter().map(|x| *x as u16).collect()),
        );
        c.set_field(
            "classification",
            FieldData::U8(v.iter().map(|x| (x % 19) as u8).collect()),
        );
        c.set_field(
            "gps_time",
            FieldData::F64(v.iter().map(|x| (x % 1_000_000) as f64 / 8.0).collect()),
        );
        c.set_field(
            "red",
            FieldData::U16(v.iter().map(|x| (x >> 16) as u16).collect()),
        );
        c.set_field(
            "green",
            FieldData::U16(v.iter().map(|x| (x >> 32) as u16).collect()),
        );
        c.set_field(
            "blue",
            FieldData::U16(v.iter().map(|x| (x >> 48) as u16).collect()),
        );
        c.fields.push(Field {
            name: "weird".into(),
            data: FieldData::F32(
                v.iter()
                    .map(|x| f32::from_bits(*x as u32 & 0x7F7F_FFFF))
                    .collect(),
            ),
        });
        c
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn prop_pcd_xyz_round_trip(c in arb_cloud()) {
        for f in [Format::Pcd, Format::PcdAscii, Format::PcdCompressed, Format::Xyz, Format::Csv] {
            let bytes = encode(f, &c);
            let back = decode_as(f, &bytes).unwrap();
            prop_assert_eq!(back.len(), c.len());
            prop_assert_eq!(&back.positions, &c.positions);
            for fld in &c.fields {
                let g = back.field(&fld.name).unwrap();
                prop_assert_eq!(g.data.to_f64_vec(), fld.data.to_f64_vec(), "{} {}", f.as_str(), &fld.name);
                if f.family() == "pcd" {
                    prop_assert_eq!(g.data.scalar_type(), fld.data.scalar_type());
                }
            }
        }
    }

    #[test]
    fn prop_las_round_trip_is_integer_exact(c in arb_cloud()) {
        for f in [Format::Las, Format::Laz] {
            let first = encode(f, &c);
            let once = decode_as(f, &first).unwrap();
            prop_assert_eq!(once.len(), c.len());
            // Centimetre inputs quantised to millimetres come back exactly (well below the 0.5 mm step).
            for (p, q) in c.positions.iter().zip(&once.positions) {
                for k in 0..3 {
                    prop_assert!((p[k] - q[k]).abs() < 1e-6);
                }
            }
            for name in ["intensity", "classification", "gps_time", "red", "green", "blue"] {
                prop_assert_eq!(once.field(name).unwrap().data.to_f64_vec(), c.field(name).unwrap().data.to_f64_vec());
            }
            let second = encode(f, &once);
            let (a, _) = raw_ints(first);
            let (b, _) = raw_ints(second);
            prop_assert_eq!(a, b);
        }
    }
}

fn small_files() -> Vec<Vec<u8>> {
    let c = cloud_of_every_type(12);
    let mut files: Vec<Vec<u8>> = [
        Format::Pcd,
        Format::PcdAscii,
        Format::PcdCompressed,
        Format::Las,
        Format::Laz,
        Format::Csv,
    ]
    .iter()
    .map(|f| encode(*f, &c))
    .collect();
    files.push(std::fs::read(data("pcd/lamppost.pcd")).unwrap()[..3000].to_vec());
    files
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    /// Flipped, inserted or cut bytes give an error or a cloud, never a panic or a huge allocation.
    #[test]
    fn prop_mutated_files_never_panic(
        which in 0usize..7,
        edits in proptest::collection::vec((any::<usize>(), any::<u8>(), 0u8..3), 1..6),
        cut in any::<usize>(),
        known_len in any::<bool>(),
    ) {
        let mut bytes = small_files().swap_remove(which);
        for (at, b, kind) in edits {
            let i = at % bytes.len().max(1);
            match kind {
                0 if !bytes.is_empty() => bytes[i] = b,
                1 => bytes.insert(i, b),
                _ => {}
            }
        }
        bytes.truncate(cut % (bytes.len() + 1));
        for f in [Format::PcdCompressed, Format::Las, Format::Xyz] {
            let limits = DecodeLimits {
                max_points: 1_000_000,
                body_len: known_len.then_some(bytes.len() as u64),
            };
            let _ = io::decode(f, &bytes[..], limits);
        }
        let _ = io::sniff_encoding(&bytes);
    }
}

/// `pointd run` reads PCD input and writes the output format its extension names.
#[test]
fn pointd_run_reads_pcd_and_writes_laz_by_extension() {
    let dir = tempfile::tempdir().unwrap();
    let job = dir.path().join("job.json");
    std::fs::write(
        &job,
        r#"{"type":"downsample","params":{"method":"voxel","voxelSize":0.5}}"#,
    )
    .unwrap();
    let out = dir.path().join("out.laz");
    let r = std::process::Command::new(env!("CARGO_BIN_EXE_pointd"))
        .arg("run")
        .args(["--job".as_ref(), job.as_os_str()])
        .args([
            "--input".as_ref(),
            data("pcd/terrain/samp21-utm.pcd").as_os_str(),
        ])
        .args(["--output".as_ref(), out.as_os_str()])
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let bytes = std::fs::read(&out).unwrap();
    assert_eq!(io::sniff(&bytes[..400]), Some(Format::Laz));
    let summary: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    let (ints, _) = raw_ints(bytes);
    assert_eq!(Some(ints.len() as u64), summary["outputPoints"].as_u64());
    assert!(ints.len() > 1000 && ints.len() < 12960);
}
