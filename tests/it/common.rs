//! Shared test helpers: fixture paths, loading clouds.
#![allow(dead_code)]

use std::path::PathBuf;

/// Path of a file under `tests/data`.
pub fn data(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(rel)
}

/// The eight reference clouds: (name in `tests/data/reference`, path under `tests/data`).
pub const REFERENCE_CLOUDS: [(&str, &str); 8] = [
    ("airplane", "ply/airplane.ply"),
    ("cow", "ply/cow.ply"),
    ("big_porsche", "ply/big_porsche.ply"),
    ("lamppost", "fixtures/lamppost.ply"),
    (
        "min_cut_segmentation_tutorial",
        "fixtures/min_cut_segmentation_tutorial.ply",
    ),
    ("milk", "fixtures/milk.ply"),
    ("samp11-utm", "fixtures/samp11-utm.ply"),
    ("street_a", "scenes/street_a.ply"),
];

/// Reads a reference JSON from `tests/data/reference`.
pub fn reference(name: &str, op: &str) -> serde_json::Value {
    let p = data(&format!("reference/{name}.{op}.json"));
    let s = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&s).unwrap()
}

/// Positions of a PLY vertex element (ascii or binary little-endian), for algorithm tests.
/// ASCII values are parsed straight to f64 as Open3D (rply's strtod) does, not rounded to float32.
pub fn load_positions(rel: &str) -> Vec<[f64; 3]> {
    let bytes = std::fs::read(data(rel)).unwrap();
    let at = bytes.windows(10).position(|w| w == b"end_header").unwrap() + 10;
    let end = at + bytes[at..].iter().position(|&b| b == b'\n').unwrap() + 1;
    let header = std::str::from_utf8(&bytes[..end]).unwrap();
    let mut n = 0usize;
    let mut props: Vec<(String, String)> = Vec::new();
    let mut in_vertex = false;
    let ascii = header.contains("format ascii");
    for line in header.lines() {
        let t: Vec<&str> = line.split_whitespace().collect();
        match t.as_slice() {
            ["element", "vertex", c] => {
                n = c.parse().unwrap();
                in_vertex = true;
            }
            ["element", ..] => in_vertex = false,
            ["property", ty, name] if in_vertex => props.push((ty.to_string(), name.to_string())),
            _ => {}
        }
    }
    let col = |a: &str| props.iter().position(|(_, p)| p == a).unwrap();
    let (cx, cy, cz) = (col("x"), col("y"), col("z"));
    let mut out = Vec::with_capacity(n);
    if ascii {
        let body = std::str::from_utf8(&bytes[end..]).unwrap();
        for line in body.lines().take(n) {
            let v: Vec<f64> = line
                .split_whitespace()
                .map(|s| s.parse().unwrap())
                .collect();
            out.push([v[cx], v[cy], v[cz]]);
        }
    } else {
        assert!(header.contains("binary_little_endian"));
        let size = |t: &str| match t {
            "char" | "uchar" | "int8" | "uint8" => 1,
            "short" | "ushort" | "int16" | "uint16" => 2,
            "int" | "uint" | "int32" | "uint32" | "float" | "float32" => 4,
            "double" | "float64" => 8,
            other => panic!("type {other}"),
        };
        let offs: Vec<usize> = props
            .iter()
            .scan(0, |o, (t, _)| {
                let r = *o;
                *o += size(t);
                Some(r)
            })
            .collect();
        let stride: usize = props.iter().map(|(t, _)| size(t)).sum();
        let get = |row: &[u8], c: usize| -> f64 {
            let b = &row[offs[c]..];
            match props[c].0.as_str() {
                "float" | "float32" => f32::from_le_bytes(b[..4].try_into().unwrap()) as f64,
                "double" | "float64" => f64::from_le_bytes(b[..8].try_into().unwrap()),
                other => panic!("coordinate type {other}"),
            }
        };
        for r in 0..n {
            let row = &bytes[end + r * stride..end + (r + 1) * stride];
            out.push([get(row, cx), get(row, cy), get(row, cz)]);
        }
    }
    assert_eq!(out.len(), n);
    out
}
