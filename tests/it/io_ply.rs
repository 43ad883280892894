//! PLY reader/writer: fixtures, round trips in every encoding, malformed input, no-panic fuzzing.
// Tests fail loudly by design.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use pointd::cloud::{Field, FieldData, PointCloud, ScalarType, TriMesh};
use pointd::io::ply::{self, Encoding};
use pointd::io::{self as pio, DecodeLimits, Format, FormatError};
use proptest::prelude::*;

use crate::alloc::peak_bytes;
use crate::common::data;

const ENCODINGS: [Encoding; 3] = [
    Encoding::Ascii,
    Encoding::BinaryLittleEndian,
    Encoding::BinaryBigEndian,
];

fn bytes_of(rel: &str) -> Vec<u8> {
    std::fs::read(data(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"))
}

fn limits_for(bytes: &[u8]) -> DecodeLimits {
    DecodeLimits {
        body_len: Some(bytes.len() as u64),
        ..DecodeLimits::default()
    }
}

fn read(bytes: &[u8]) -> Result<PointCloud, FormatError> {
    ply::read(bytes, limits_for(bytes))
}

fn read_ok(bytes: &[u8]) -> PointCloud {
    read(bytes).unwrap_or_else(|e| panic!("read failed: {e:?}"))
}

fn write(cloud: &PointCloud, enc: Encoding) -> Vec<u8> {
    let mut out = Vec::new();
    ply::write(cloud, enc, &mut out).expect("write");
    out
}

fn field_types(c: &PointCloud) -> Vec<(String, ScalarType)> {
    c.fields
        .iter()
        .map(|f| (f.name.clone(), f.data.scalar_type()))
        .collect()
}

/// Values as raw bits so NaN (and its sign) and -0.0 compare exactly.
fn column_bits(d: &FieldData) -> Vec<u64> {
    match d {
        FieldData::I8(v) => v.iter().map(|&x| x as u8 as u64).collect(),
        FieldData::U8(v) => v.iter().map(|&x| x as u64).collect(),
        FieldData::I16(v) => v.iter().map(|&x| x as u16 as u64).collect(),
        FieldData::U16(v) => v.iter().map(|&x| x as u64).collect(),
        FieldData::I32(v) => v.iter().map(|&x| x as u32 as u64).collect(),
        FieldData::U32(v) => v.iter().map(|&x| x as u64).collect(),
        FieldData::F32(v) => v.iter().map(|x| x.to_bits() as u64).collect(),
        FieldData::F64(v) => v.iter().map(|x| x.to_bits()).collect(),
    }
}

fn assert_same(a: &PointCloud, b: &PointCloud, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: point count");
    assert_eq!(a.position_type, b.position_type, "{what}: position type");
    for (i, (p, q)) in a.positions.iter().zip(&b.positions).enumerate() {
        let pb: Vec<u64> = p.iter().map(|c| c.to_bits()).collect();
        let qb: Vec<u64> = q.iter().map(|c| c.to_bits()).collect();
        assert_eq!(pb, qb, "{what}: position {i}: {p:?} vs {q:?}");
    }
    assert_eq!(field_types(a), field_types(b), "{what}: fields");
    for (f, g) in a.fields.iter().zip(&b.fields) {
        assert_eq!(
            column_bits(&f.data),
            column_bits(&g.data),
            "{what}: values of '{}'",
            f.name
        );
    }
}

fn malformed_parts(e: FormatError) -> (String, Option<u64>, Option<u64>) {
    match e {
        FormatError::Malformed {
            message,
            line,
            byte,
            ..
        } => (message, line, byte),
        other => panic!("expected Malformed, got {other:?}"),
    }
}

/// (file, points, fields)
type Fixture = (&'static str, usize, &'static [(&'static str, ScalarType)]);
const FIXTURES: &[Fixture] = &[
    ("ply/airplane.ply", 1335, &[]),
    ("ply/ant.ply", 486, &[]),
    ("ply/apple.ply", 867, &[]),
    ("ply/big_porsche.ply", 5247, &[]),
    ("ply/cow.ply", 2903, &[]),
    (
        "scenes/street_a.ply",
        27595,
        &[("intensity", ScalarType::F32)],
    ),
    (
        "scenes/street_b.ply",
        27633,
        &[("intensity", ScalarType::F32)],
    ),
];

#[test]
fn fixtures_read_with_counts_fields_and_types() {
    for &(file, n, fields) in FIXTURES {
        let c = read_ok(&bytes_of(file));
        assert_eq!(c.len(), n, "{file}");
        assert_eq!(c.position_type, ScalarType::F32, "{file}");
        let want: Vec<(String, ScalarType)> =
            fields.iter().map(|&(n, t)| (n.to_string(), t)).collect();
        assert_eq!(field_types(&c), want, "{file}");
        for f in &c.fields {
            assert_eq!(f.data.len(), n, "{file} {}", f.name);
        }
        assert_eq!(c.nan_count(), 0, "{file}");
    }
}

#[test]
fn fixture_bounds_and_first_points() {
    // Bounds computed independently (Python) from the files.
    // First points: ascii decimals keep their double value; street_a is binary float.
    type Case = (&'static str, [f64; 3], [f64; 3], [f64; 3]);
    let cases: &[Case] = &[
        (
            "ply/airplane.ply",
            [139.061, 32.0943, -17.7412],
            [1654.93, 1319.95, 282.13],
            [896.994, 48.7601, 82.2656],
        ),
        (
            "ply/ant.ply",
            [-16.01, -9.385, -16.78],
            [16.01, 9.385, 16.78],
            [-1.106, 3.844, 9.073],
        ),
        (
            "ply/cow.ply",
            [-2.3015, 0.0, -0.7479],
            [2.3023, 2.8198, 0.7521],
            [0.605538, 0.183122, -0.472278],
        ),
        (
            "ply/big_porsche.ply",
            [-7.0183, -2.1833, -2.9087],
            [7.0119, 2.2208, 2.9087],
            [-6.66398, -0.589207, -1.55762],
        ),
        (
            "scenes/street_a.ply",
            [-30.4927, -30.5003, -0.0154],
            [29.0834, 30.4334, 2.2443],
            [3.8783278f32 as f64, 0.0, -0.00025989077f32 as f64],
        ),
    ];
    for &(file, lo, hi, first) in cases {
        let c = read_ok(&bytes_of(file));
        let (blo, bhi) = c.bounds().expect("bounds");
        for k in 0..3 {
            assert!(
                (blo[k] - lo[k]).abs() < 1e-3,
                "{file} min[{k}] {} vs {}",
                blo[k],
                lo[k]
            );
            assert!(
                (bhi[k] - hi[k]).abs() < 1e-3,
                "{file} max[{k}] {} vs {}",
                bhi[k],
                hi[k]
            );
            assert_eq!(c.positions[0][k], first[k], "{file} first point");
        }
    }
    let c = read_ok(&bytes_of("scenes/street_a.ply"));
    let FieldData::F32(i) = &c.field("intensity").expect("intensity").data else {
        panic!("type")
    };
    assert_eq!(i[0], 0.189_545_14);
}

#[test]
fn fixtures_round_trip_in_every_encoding() {
    for &(file, _, _) in FIXTURES {
        let orig = read_ok(&bytes_of(file));
        // The ascii models' `float` decimals are kept as doubles, which f32 cannot hold, so the
        // writer re-encodes them as `double`; street_a is binary float and stays float.
        let mut expect = orig.clone();
        expect.position_type = if file.starts_with("scenes/") {
            ScalarType::F32
        } else {
            ScalarType::F64
        };
        for enc in ENCODINGS {
            let out = write(&orig, enc);
            let back = read_ok(&out);
            assert_same(&expect, &back, &format!("{file} via {enc:?}"));
            // Writing what we read back gives the same bytes: the writer is deterministic.
            assert_eq!(
                write(&back, enc),
                out,
                "{file} via {enc:?}: rewrite differs"
            );
        }
    }
}

/// A cloud exercising every type, NaN/inf, extremes and UTM-scale doubles.
fn synthetic() -> PointCloud {
    let positions = vec![
        [512_345.678_912_3, 5_412_345.000_123_4, 123.456_789],
        [500_000.000_01, 5_400_000.999_99, -0.000_1],
        [f64::NAN, f64::INFINITY, f64::NEG_INFINITY],
        [-0.0, f64::MIN_POSITIVE, f64::MAX],
        [1e-300, -1e300, 0.1],
    ];
    let fields = vec![
        (
            "label_char",
            FieldData::I8(vec![i8::MIN, -1, 0, 1, i8::MAX]),
        ),
        ("flag_uchar", FieldData::U8(vec![0, 1, 128, 254, u8::MAX])),
        ("s16", FieldData::I16(vec![i16::MIN, -2, 0, 2, i16::MAX])),
        ("u16", FieldData::U16(vec![0, 1, 300, 65534, u16::MAX])),
        ("s32", FieldData::I32(vec![i32::MIN, -3, 0, 3, i32::MAX])),
        (
            "u32",
            FieldData::U32(vec![0, 1, 70_000, u32::MAX - 1, u32::MAX]),
        ),
        (
            "quality",
            FieldData::F32(vec![
                0.1,
                f32::NAN,
                -f32::NAN,
                f32::INFINITY,
                -f32::MIN_POSITIVE / 4.0,
            ]),
        ),
        (
            "gps_time",
            FieldData::F64(vec![
                1.0 / 3.0,
                -0.0,
                f64::NEG_INFINITY,
                4.9e-324,
                123_456_789.123_456_78,
            ]),
        ),
    ];
    PointCloud {
        positions,
        position_type: ScalarType::F64,
        fields: fields
            .into_iter()
            .map(|(n, d)| Field {
                name: n.into(),
                data: d,
            })
            .collect(),
        meta: Default::default(),
    }
}

#[test]
fn synthetic_round_trips_every_type_bit_exact() {
    let orig = synthetic();
    for enc in ENCODINGS {
        let out = write(&orig, enc);
        let back = read_ok(&out);
        assert_same(&orig, &back, &format!("synthetic via {enc:?}"));
        let text = String::from_utf8_lossy(&out[..200]);
        assert!(text.contains("comment generated by pointd"), "{text}");
        assert!(text.contains("property double x"), "{text}");
        assert!(
            text.contains("property char label_char") && text.contains("property uchar flag_uchar")
        );
    }
    // Converting between encodings keeps every value and type.
    let ascii = read_ok(&write(&orig, Encoding::Ascii));
    let be = read_ok(&write(&ascii, Encoding::BinaryBigEndian));
    assert_same(&orig, &be, "ascii -> be");
}

#[test]
fn utm_positions_keep_sub_millimetre_precision() {
    let mut c = PointCloud::from_positions(vec![[512_345.678_9, 5_412_345.123_4, 87.654_3]]);
    c.position_type = ScalarType::F32; // asked for float, but float would lose precision
    for enc in ENCODINGS {
        let out = write(&c, enc);
        assert!(String::from_utf8_lossy(&out[..120]).contains("property double x"));
        let back = read_ok(&out);
        assert_eq!(back.positions, c.positions, "{enc:?}");
    }
}

#[test]
fn f32_positions_written_as_float() {
    let c = PointCloud {
        positions: vec![[1.5, -2.25, f64::NAN], [0.1f32 as f64, 3.0, 4.0]],
        position_type: ScalarType::F32,
        fields: vec![],
        meta: Default::default(),
    };
    for enc in ENCODINGS {
        let out = write(&c, enc);
        assert!(String::from_utf8_lossy(&out[..120]).contains("property float x"));
        assert_same(&c, &read_ok(&out), &format!("{enc:?}"));
    }
}

#[test]
fn empty_cloud_round_trips() {
    let c = PointCloud {
        positions: vec![],
        position_type: ScalarType::F32,
        fields: vec![Field {
            name: "intensity".into(),
            data: FieldData::U16(vec![]),
        }],
        meta: Default::default(),
    };
    for enc in ENCODINGS {
        let out = write(&c, enc);
        let back = read_ok(&out);
        assert_same(&c, &back, &format!("empty via {enc:?}"));
    }
}

#[test]
fn both_type_spellings_and_attribute_names() {
    let text = "ply\r\nformat ascii 1.0\r\ncomment made by hand\r\nobj_info scanner x\r\n\
        element vertex 2\r\n\
        property float32 z\r\nproperty double y\r\nproperty float x\r\n\
        property char a\r\nproperty int8 b\r\nproperty uchar c\r\nproperty uint8 d\r\n\
        property short e\r\nproperty int16 f\r\nproperty ushort g\r\nproperty uint16 h\r\n\
        property int i\r\nproperty int32 j\r\nproperty uint k\r\nproperty uint32 l\r\n\
        property float32 nx\r\nproperty float64 quality\r\n\
        property uchar diffuse_red\r\nproperty uchar diffuse_green\r\nproperty uchar diffuse_blue\r\n\
        property list uchar int junk\r\n\
        end_header\r\n\
        3 2 1 -1 -2 3 4 -5 -6 7 8 -9 -10 11 12 0.5 0.25 10 20 30 2 7 7\r\n\
        \r\n\
        nan inf -inf 127 -128 255 0 32767 -32768 65535 0 2147483647 -2147483648 4294967295 0 -0.5 1e300 0 0 0 0\r\n";
    let c = read_ok(text.as_bytes());
    use ScalarType::*;
    let want = [
        ("a", I8),
        ("b", I8),
        ("c", U8),
        ("d", U8),
        ("e", I16),
        ("f", I16),
        ("g", U16),
        ("h", U16),
        ("i", I32),
        ("j", I32),
        ("k", U32),
        ("l", U32),
        ("nx", F32),
        ("quality", F64),
        ("red", U8),
        ("green", U8),
        ("blue", U8),
    ];
    let want: Vec<(String, ScalarType)> = want.iter().map(|&(n, t)| (n.to_string(), t)).collect();
    assert_eq!(field_types(&c), want);
    assert_eq!(
        c.position_type, F64,
        "a double axis makes the positions f64"
    );
    assert_eq!(c.positions[0], [1.0, 2.0, 3.0], "x y z in any order");
    assert!(c.positions[1][2].is_nan());
    assert_eq!(c.positions[1][1], f64::INFINITY);
    assert_eq!(c.positions[1][0], f64::NEG_INFINITY);
    assert_eq!(c.nan_count(), 1);
    assert_eq!(c.field("l").unwrap().data, FieldData::U32(vec![12, 0]));
    assert_eq!(c.field("e").unwrap().data, FieldData::I16(vec![-5, 32767]));
    assert_eq!(c.field("blue").unwrap().data, FieldData::U8(vec![30, 0]));
    assert_eq!(
        c.field("quality").unwrap().data,
        FieldData::F64(vec![0.25, 1e300])
    );
    let h = ply::read_header(text.as_bytes()).unwrap();
    assert_eq!(h.comments, vec!["made by hand"]);
    assert_eq!(h.obj_info, vec!["scanner x"]);
    assert_eq!(h.len as usize, text.find("end_header\r\n").unwrap() + 12);
}

/// Builds a binary PLY by hand: the header, then the body bytes.
fn binary_ply(be: bool, header_body: &str, body: &[u8]) -> Vec<u8> {
    let fmt = if be {
        "binary_big_endian"
    } else {
        "binary_little_endian"
    };
    let mut out = format!("ply\nformat {fmt} 1.0\n{header_body}end_header\n").into_bytes();
    out.extend_from_slice(body);
    out
}

fn push_f32(out: &mut Vec<u8>, v: f32, be: bool) {
    out.extend_from_slice(&if be { v.to_be_bytes() } else { v.to_le_bytes() });
}

fn push_i32(out: &mut Vec<u8>, v: i32, be: bool) {
    out.extend_from_slice(&if be { v.to_be_bytes() } else { v.to_le_bytes() });
}

/// Faces before and after the vertices, float32 list counts, a list inside the vertex.
fn mesh_ply(be: bool) -> Vec<u8> {
    let header = "element face 2\nproperty list float32 int32 vertex_indices\nproperty uchar tag\n\
                  element vertex 3\nproperty float x\nproperty list uint16 uchar extra\nproperty float y\nproperty float z\n\
                  property ushort intensity\n\
                  element edge 1\nproperty int v1\nproperty int v2\n";
    let mut body = Vec::new();
    for (n, tag) in [(3, 7u8), (4, 8)] {
        push_f32(&mut body, n as f32, be);
        for i in 0..n {
            push_i32(&mut body, i, be);
        }
        body.push(tag);
    }
    for v in 0..3 {
        push_f32(&mut body, v as f32, be);
        let n = v as u16; // list of v uchars
        body.extend_from_slice(&if be { n.to_be_bytes() } else { n.to_le_bytes() });
        body.extend(std::iter::repeat_n(9u8, v));
        push_f32(&mut body, v as f32 + 0.5, be);
        push_f32(&mut body, -(v as f32), be);
        let i = 1000 + v as u16;
        body.extend_from_slice(&if be { i.to_be_bytes() } else { i.to_le_bytes() });
    }
    push_i32(&mut body, 0, be);
    push_i32(&mut body, 1, be);
    binary_ply(be, header, &body)
}

#[test]
fn binary_lists_and_elements_in_any_order() {
    for be in [false, true] {
        let bytes = mesh_ply(be);
        let c = read_ok(&bytes);
        assert_eq!(
            c.positions,
            vec![[0.0, 0.5, -0.0], [1.0, 1.5, -1.0], [2.0, 2.5, -2.0]],
            "be={be}"
        );
        assert_eq!(c.fields.len(), 1);
        assert_eq!(
            c.field("intensity").unwrap().data,
            FieldData::U16(vec![1000, 1001, 1002])
        );
        // Dropping the last byte of the trailing edge element is an error, with its offset.
        let cut = &bytes[..bytes.len() - 1];
        let (msg, _, byte) = malformed_parts(ply::read(cut, DecodeLimits::default()).unwrap_err());
        assert_eq!(byte, Some(cut.len() as u64), "{msg}");
        assert!(msg.contains("edge"), "{msg}");
    }
}

#[test]
fn ant_float_list_counts_in_ascii() {
    let c = read_ok(&bytes_of("ply/ant.ply"));
    assert_eq!(c.len(), 486);
}

#[test]
fn big_endian_values_decode() {
    let mut body = Vec::new();
    for v in [1.5f32, -2.0, 1e-3] {
        push_f32(&mut body, v, true);
    }
    body.extend_from_slice(&0x0102u16.to_be_bytes());
    let bytes = binary_ply(
        true,
        "element vertex 1\nproperty float x\nproperty float y\nproperty float z\nproperty uint16 label\n",
        &body,
    );
    let c = read_ok(&bytes);
    assert_eq!(c.positions, vec![[1.5, -2.0, 1e-3f32 as f64]]);
    assert_eq!(c.field("label").unwrap().data, FieldData::U16(vec![0x0102]));
}

#[test]
fn binary_mixed_axis_types_decode() {
    let mut body = Vec::new();
    for k in 0..3i16 {
        body.extend_from_slice(&(512_345.25 + k as f64).to_le_bytes());
        body.extend_from_slice(&(k as f32 * 0.5).to_le_bytes());
        body.extend_from_slice(&(-7 * k).to_le_bytes());
        body.push(k as u8);
    }
    let header = "element vertex 3\nproperty double x\nproperty float y\nproperty int16 z\nproperty uchar tag\n";
    let c = read_ok(&binary_ply(false, header, &body));
    assert_eq!(c.position_type, ScalarType::F64);
    assert_eq!(
        c.positions,
        vec![
            [512_345.25, 0.0, 0.0],
            [512_346.25, 0.5, -7.0],
            [512_347.25, 1.0, -14.0]
        ]
    );
    assert_eq!(c.field("tag").unwrap().data, FieldData::U8(vec![0, 1, 2]));
}

#[test]
fn mesh_writer_output_reads_back() {
    let mesh = TriMesh {
        vertices: vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 512_345.123_456],
        ],
        triangles: vec![[0, 1, 2], [2, 1, 0]],
        vertex_normals: Some(vec![[0.0, 0.0, 1.0]; 3]),
    };
    for enc in ENCODINGS {
        let mut out = Vec::new();
        ply::write_mesh(&mesh, enc, &mut out).unwrap();
        let h = ply::read_header(&out[..]).unwrap();
        assert_eq!(h.element("face").unwrap().count, 2);
        let c = read_ok(&out);
        assert_eq!(c.positions, mesh.vertices, "{enc:?}");
        assert_eq!(c.normals().unwrap(), vec![[0.0, 0.0, 1.0]; 3]);
    }
    let bad = TriMesh {
        triangles: vec![[0, 1, 5]],
        ..mesh
    };
    assert!(ply::write_mesh(&bad, Encoding::Ascii, &mut Vec::new()).is_err());
}

#[test]
fn io_module_sniffs_decodes_and_encodes() {
    let bytes = bytes_of("scenes/street_a.ply");
    assert_eq!(pio::sniff(&bytes), Some(Format::Ply));
    assert_eq!(pio::sniff(b"VERSION .7"), Some(Format::Pcd));
    let c = pio::decode(Format::Ply, &bytes[..], limits_for(&bytes)).unwrap();
    let mut out = Vec::new();
    pio::encode(Format::PlyAscii, &c, &mut out).unwrap();
    assert!(out.starts_with(b"ply\nformat ascii 1.0\n"));
    assert_same(&c, &read_ok(&out), "encode ascii");
}

// ---------- malformed input ----------

#[test]
fn truncated_binary_names_the_byte() {
    let bytes = bytes_of("scenes/street_a.ply");
    let header_len = ply::read_header(&bytes[..]).unwrap().len as usize;
    let cut = &bytes[..header_len + 1000];
    let (msg, line, byte) = malformed_parts(ply::read(cut, DecodeLimits::default()).unwrap_err());
    assert_eq!(byte, Some(cut.len() as u64));
    assert_eq!(line, None);
    assert_eq!(
        msg,
        format!(
            "unexpected end of data at byte {}: expected 27595 vertex records of 16 bytes, got 62",
            cut.len()
        )
    );
}

#[test]
fn header_counts_beyond_body_len_rejected_up_front() {
    let bytes = bytes_of("scenes/street_a.ply");
    let header_len = ply::read_header(&bytes[..]).unwrap().len;
    let cut = &bytes[..bytes.len() - 1];
    let e = read(cut).unwrap_err();
    let FormatError::Malformed {
        message,
        byte,
        expected,
        ..
    } = e
    else {
        panic!("{e:?}")
    };
    assert_eq!(byte, Some(header_len));
    assert!(
        message.contains("27595 vertex records of 16 bytes"),
        "{message}"
    );
    assert!(expected.unwrap().contains("441520"));
    // An ascii header claiming more values than the body can hold is rejected the same way.
    let text = b"ply\nformat ascii 1.0\nelement vertex 1000\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n";
    let (_, _, byte) = malformed_parts(read(text).unwrap_err());
    assert_eq!(byte, Some(text.len() as u64 - 6));
}

#[test]
fn truncated_and_garbled_ascii_name_the_line() {
    let bytes = bytes_of("ply/airplane.ply");
    let text = String::from_utf8(bytes).unwrap();
    let lines: Vec<&str> = text.split_inclusive('\n').collect();
    // Header is 9 lines, so vertex k is on line 10 + k. Keep 500 lines in all.
    let cut: String = lines[..500].concat();
    let (msg, line, _) =
        malformed_parts(ply::read(cut.as_bytes(), DecodeLimits::default()).unwrap_err());
    assert_eq!(line, Some(501), "{msg}");
    assert!(
        msg.contains("expected 1335 vertex records, got 491"),
        "{msg}"
    );

    let mut garbled: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
    garbled[19] = "896.994 4x8.7601 82.2656\r\n".into();
    let (msg, line, _) = malformed_parts(read(garbled.concat().as_bytes()).unwrap_err());
    assert_eq!(line, Some(20), "{msg}");
    assert!(
        msg.contains("'4x8.7601'") && msg.contains("property 'y'"),
        "{msg}"
    );

    garbled[19] = "896.994 48.7601 82.2656 7\n".into();
    let (msg, line, _) = malformed_parts(read(garbled.concat().as_bytes()).unwrap_err());
    assert_eq!(line, Some(20), "{msg}");

    garbled[19] = "896.994 48.7601\n".into();
    let (msg, line, _) = malformed_parts(read(garbled.concat().as_bytes()).unwrap_err());
    assert_eq!(line, Some(20), "{msg}");
    assert!(msg.contains("property 'z'"), "{msg}");

    // A face line with fewer indices than its count says.
    let face_line = 10 + 1335 + 3;
    garbled = lines.iter().map(|s| s.to_string()).collect();
    garbled[face_line - 1] = "3 1 2\n".into();
    let (msg, line, _) = malformed_parts(read(garbled.concat().as_bytes()).unwrap_err());
    assert_eq!(line, Some(face_line as u64), "{msg}");
}

fn header_error(header: &str) -> (String, Option<u64>, Option<u64>) {
    let text = format!("ply\n{header}");
    malformed_parts(read(text.as_bytes()).unwrap_err())
}

#[test]
fn bad_header_lines_are_named() {
    let xyz = "property float x\nproperty float y\nproperty float z\n";
    let cases: Vec<(String, u64, &str)> = vec![
        (
            format!("format ascii 1.0\nelement vertex\n{xyz}end_header\n"),
            3,
            "bad element line",
        ),
        (
            format!("format ascii 1.0\nelement vertex -4\n{xyz}end_header\n"),
            3,
            "'-4'",
        ),
        (
            "format ascii 1.0\nelement vertex 1\nproperty float\nend_header\n".to_string(),
            4,
            "bad property line",
        ),
        (
            "format ascii 1.0\nelement vertex 1\nproperty float16 x\nend_header\n".to_string(),
            4,
            "unknown property type 'float16'",
        ),
        (
            "format ascii 1.0\nelement vertex 1\nproperty list uchar half x\nend_header\n".to_string(),
            4,
            "unknown type",
        ),
        (
            format!("format binary_middle_endian 1.0\nelement vertex 1\n{xyz}end_header\n"),
            2,
            "unknown PLY format 'binary_middle_endian'",
        ),
        (
            format!("format ascii 2.0\nelement vertex 1\n{xyz}end_header\n"),
            2,
            "version",
        ),
        (
            "format ascii 1.0\nproperty float x\nend_header\n".to_string(),
            3,
            "property before any element",
        ),
        (
            format!("format ascii 1.0\nelement vertex 1\n{xyz}frobnicate\nend_header\n"),
            7,
            "unknown keyword 'frobnicate'",
        ),
        (
            format!("format ascii 1.0\nelement vertex 1\n{xyz}property float x\nend_header\n"),
            7,
            "twice",
        ),
        (
            format!("element vertex 1\n{xyz}end_header\n"),
            6,
            "before any format",
        ),
        (
            format!("format ascii 1.0\nelement vertex 1\n{xyz}"),
            7,
            "no end_header",
        ),
        (
            "format ascii 1.0\nelement vertex 1\nproperty float x\nproperty float z\nend_header\n0 0\n".to_string(),
            3,
            "'y' is missing",
        ),
        (
            "format ascii 1.0\nelement vertex 1\nproperty float x\nproperty list uchar float y\nproperty float z\nend_header\n".to_string(),
            3,
            "'y' is a list",
        ),
        (
            "format ascii 1.0\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n3 0 1 2\n".to_string(),
            5,
            "no 'vertex' element",
        ),
    ];
    for (h, want_line, needle) in cases {
        let (msg, line, _) = header_error(&h);
        assert_eq!(line, Some(want_line), "{h:?}: {msg}");
        assert!(msg.contains(needle), "{h:?}: {msg}");
    }
}

#[test]
fn garbage_and_empty_are_unsupported() {
    for input in [
        &b""[..],
        b"\x89PNG\r\n\x1a\n",
        b"VERSION .7\nFIELDS x y z\n",
        b"plywood\n",
    ] {
        match read(input) {
            Err(FormatError::Unsupported(msg)) => assert!(!msg.is_empty()),
            other => panic!("{input:?}: {other:?}"),
        }
    }
    // A header and nothing after it, when vertices are claimed.
    let text = b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nproperty float y\nproperty float z\nend_header\n";
    let (msg, _, byte) =
        malformed_parts(ply::read(&text[..], DecodeLimits::default()).unwrap_err());
    assert_eq!(byte, Some(text.len() as u64), "{msg}");
}

#[test]
fn bad_binary_list_count_names_the_byte() {
    let header = "element vertex 1\nproperty float x\nproperty float y\nproperty float z\n\
                  element face 1\nproperty list float int vertex_indices\n";
    let mut body = Vec::new();
    for v in [0.0f32, 0.0, 0.0, 2.5] {
        push_f32(&mut body, v, false);
    }
    body.extend_from_slice(&[0; 16]);
    let bytes = binary_ply(false, header, &body);
    let (msg, _, byte) = malformed_parts(read(&bytes).unwrap_err());
    assert_eq!(byte, Some((bytes.len() - body.len() + 12) as u64), "{msg}");
    assert!(msg.contains("2.5"), "{msg}");
}

/// A header may claim any count; the reader must refuse it without allocating for it. The bound is
/// on the heap the reader holds, not on milliseconds: reserving for the claimed 10^12 vertices
/// (12 TB of positions), or any share of them, would show here whatever the machine's speed. The
/// reader's own up-front reserve for a body of unknown length is 65 536 records (1.5 MB of f64
/// positions), which the 4 MiB bound leaves room for.
#[test]
fn huge_vertex_count_rejected_without_allocating() {
    const BOUND: usize = 4 << 20;
    let text = b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n\0\0\0\0";
    let (e, peak) = peak_bytes(|| read(text).unwrap_err());
    assert!(peak < BOUND, "the reader held {peak} bytes");
    let FormatError::TooLarge(msg) = e else {
        panic!("{e:?}")
    };
    assert!(
        msg.contains("1000000000000") && msg.contains("500000000") && msg.contains("line 3"),
        "{msg}"
    );

    // With no point limit the body check rejects it; with no body length either, it streams to EOF.
    let unlimited = DecodeLimits {
        max_points: u64::MAX,
        body_len: Some(text.len() as u64),
    };
    let (e, peak) = peak_bytes(|| ply::read(&text[..], unlimited).unwrap_err());
    assert!(peak < BOUND, "the reader held {peak} bytes");
    let (_, _, byte) = malformed_parts(e);
    assert_eq!(byte, Some(text.len() as u64 - 4));
    let unknown = DecodeLimits {
        max_points: u64::MAX,
        body_len: None,
    };
    let (e, peak) = peak_bytes(|| ply::read(&text[..], unknown).unwrap_err());
    assert!(peak < BOUND, "the reader held {peak} bytes");
    let (msg, _, byte) = malformed_parts(e);
    assert_eq!(byte, Some(text.len() as u64), "{msg}");
}

#[test]
fn point_limit_is_enforced() {
    let bytes = bytes_of("ply/airplane.ply");
    let limits = DecodeLimits {
        max_points: 1000,
        body_len: None,
    };
    assert!(matches!(
        ply::read(&bytes[..], limits),
        Err(FormatError::TooLarge(_))
    ));
}

// ---------- never panic ----------

fn small_valid_files() -> Vec<Vec<u8>> {
    let mut files = vec![mesh_ply(false), mesh_ply(true)];
    for enc in ENCODINGS {
        files.push(write(&synthetic(), enc));
    }
    let air = bytes_of("ply/airplane.ply");
    files.push(air[..3000].to_vec());
    files
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]

    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..600), ply_prefix in any::<bool>()) {
        let mut input = if ply_prefix { b"ply\nformat binary_little_endian 1.0\n".to_vec() } else { Vec::new() };
        input.extend_from_slice(&bytes);
        let _ = ply::read(&input[..], DecodeLimits::default());
        let _ = read(&input);
    }

    #[test]
    fn mutated_valid_files_never_panic(
        which in 0usize..6,
        flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..6),
        cut in any::<prop::sample::Index>(),
    ) {
        let files = small_valid_files();
        let mut bytes = files[which % files.len()].clone();
        for (at, v) in flips {
            let i = at.index(bytes.len());
            bytes[i] = v;
        }
        let _ = read(&bytes);
        let _ = ply::read(&bytes[..], DecodeLimits::default());
        let cut = cut.index(bytes.len() + 1);
        let _ = read(&bytes[..cut]);
    }

    #[test]
    fn truncations_of_real_files_error_cleanly(cut in any::<prop::sample::Index>(), ascii in any::<bool>()) {
        let file = if ascii { "ply/cow.ply" } else { "scenes/street_a.ply" };
        let bytes = bytes_of(file);
        let cut = cut.index(bytes.len());
        let r = ply::read(&bytes[..cut], DecodeLimits::default());
        // Cutting only the tail of an ascii file's last line can leave a valid file.
        let last_line = bytes[..bytes.len() - 1].iter().rposition(|&b| b == b'\n').unwrap_or(0);
        if !ascii || cut <= last_line {
            prop_assert!(r.is_err(), "a file cut at {} of {} bytes must not decode", cut, bytes.len());
        }
    }
}

// ---------- bench harness ----------

#[test]
fn bench_harness_runs_the_ply_cases() {
    use pointd::bench::{BenchArgs, parse_size, run_to};
    assert_eq!(parse_size("100k"), Ok(100_000));
    assert_eq!(parse_size("10M"), Ok(10_000_000));
    assert_eq!(parse_size("2500"), Ok(2500));
    assert!(parse_size("ten").is_err() && parse_size("-1k").is_err());

    let args = BenchArgs {
        sizes: vec![2000],
        only: vec!["ply-read".into()],
        repeat: 1,
        seed: 7,
        out_dir: None,
        write_laz: None,
        scene: "airborne".into(),
    };
    let mut out = Vec::new();
    let rows = run_to(&args, &mut out).unwrap();
    let names: Vec<&str> = rows.iter().map(|r| r.operation).collect();
    assert_eq!(names, ["ply-read-binary", "ply-read-ascii"]);
    assert!(
        rows.iter()
            .all(|r| r.points == 2000 && r.mb_per_second().is_some_and(|m| m > 0.0))
    );
    let table = String::from_utf8(out).unwrap();
    assert!(
        table.starts_with("operation") && table.contains("MB/s"),
        "{table}"
    );

    let none = BenchArgs {
        only: vec!["no-such-case".into()],
        ..args
    };
    assert!(run_to(&none, &mut Vec::new()).is_err());
}
