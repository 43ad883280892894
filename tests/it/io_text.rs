//! PCD and XYZ reader internals: LZF fallback, typed value ranges, header and cell errors naming
//! their line and column, and XYZ sniffing.

use pointd::cloud::{FieldData, PointCloud};
use pointd::io::{DecodeLimits, FormatError, pcd, xyz};

fn pcd_bytes(b: &[u8]) -> Result<PointCloud, FormatError> {
    pcd::read(
        b,
        DecodeLimits {
            max_points: 1_000_000,
            body_len: Some(b.len() as u64),
        },
    )
}

#[test]
fn lzf_literal_fallback_decodes() {
    let data: Vec<u8> = (0..1000u32)
        .map(|i| (i.wrapping_mul(2654435761) >> 13) as u8)
        .collect();
    let c = pcd::lzf_compress(&data);
    assert_eq!(lzf::decompress(&c, data.len()).unwrap(), data);
}

#[test]
fn parse_value_checks_integer_range() {
    assert_eq!(pcd::parse_value(b'U', 1, "255"), Some(255.0));
    assert_eq!(pcd::parse_value(b'U', 1, "256"), None);
    assert_eq!(pcd::parse_value(b'I', 2, "-32768"), Some(-32768.0));
    assert_eq!(pcd::parse_value(b'I', 2, "32768"), None);
    assert!(pcd::parse_value(b'F', 4, "-nan").is_some_and(f64::is_nan));
    assert_eq!(pcd::parse_value(b'I', 4, "1.5"), None);
}

#[test]
fn header_errors_name_the_line() {
    let e = pcd_bytes(
        b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\nDATA ascii\n1 2 3\n",
    )
    .unwrap_err();
    match e {
        FormatError::Malformed { line, message, .. } => {
            assert_eq!(line, Some(3), "{message}");
        }
        other => panic!("{other:?}"),
    }
}

fn xyz_str(s: &str) -> Result<PointCloud, FormatError> {
    xyz::read(s.as_bytes(), DecodeLimits::default())
}

#[test]
fn delimiters_and_header() {
    for sep in [" ", "\t", ",", ";", " , "] {
        let text = format!(
            "# c\n// c\nX{sep}Y{sep}Z{sep}r{sep}g{sep}b{sep}dist\n1{sep}2{sep}3{sep}255{sep}0{sep}7{sep}0.5\n"
        );
        let c = xyz_str(&text).unwrap();
        assert_eq!(c.positions, vec![[1.0, 2.0, 3.0]], "{sep:?}");
        assert_eq!(c.field("red").unwrap().data, FieldData::U8(vec![255]));
        assert_eq!(c.field("dist").unwrap().data, FieldData::F64(vec![0.5]));
    }
}

#[test]
fn errors_name_line_and_column() {
    let e = xyz_str("1 2 3\n4 5 6\n7 x 9\n").unwrap_err();
    match e {
        FormatError::Malformed { line, message, .. } => {
            assert_eq!(line, Some(3));
            assert!(message.contains("column 2"), "{message}");
        }
        other => panic!("{other:?}"),
    }
    let e = xyz_str("1 2 3\n4 5\n").unwrap_err();
    assert!(
        matches!(e, FormatError::Malformed { line: Some(2), .. }),
        "{e:?}"
    );
}

#[test]
fn sniffs_numbers_and_headers() {
    assert!(xyz::sniff(b"1 2 3\n"));
    assert!(xyz::sniff(b"x,y,z,intensity\n1,2,3,4\n"));
    assert!(!xyz::sniff(b"hello world\n"));
    assert!(!xyz::sniff(b"1 2\n"));
}
