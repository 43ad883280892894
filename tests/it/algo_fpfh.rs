//! tests: algo_fpfh — FPFH vs Open3D, edge flags on a cube and a square, the line-set artifact.

use pointd::algo::NoProgress;
use pointd::algo::features::{
    EdgeParams, SearchParams, edges, local_shapes, max_angular_gap, radius_pairs,
};
use pointd::algo::fpfh::{FPFH_LEN, fpfh};
use pointd::jobs::{JobSpec, LoadedInputs};
use proptest::prelude::*;
use serde_json::json;

use crate::algo_filter::cloud;
use crate::common::data;

#[test]
fn algo_fpfh_matches_open3d_reference() {
    let text = std::fs::read_to_string(data("fixtures/fpfh_reference.json")).unwrap();
    let r: serde_json::Value = serde_json::from_str(&text).unwrap();
    let cases = r["cases"].as_array().unwrap();
    assert!(cases.len() >= 3);
    for case in cases {
        let name = case["name"].as_str().unwrap();
        let pts: Vec<[f64; 3]> = serde_json::from_value(case["points"].clone()).unwrap();
        let nrm: Vec<[f64; 3]> = serde_json::from_value(case["normals"].clone()).unwrap();
        let want: Vec<Vec<f64>> = serde_json::from_value(case["fpfh"].clone()).unwrap();
        let search = SearchParams {
            radius: case["radius"].as_f64(),
            max_nn: case["maxNn"].as_u64().unwrap() as usize,
        };
        let got = fpfh(&pts, &nrm, search, &NoProgress).unwrap();
        assert_eq!(got.len(), want.len());
        let mut worst = 0.0f64;
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            assert_eq!(w.len(), FPFH_LEN);
            for j in 0..FPFH_LEN {
                let e = (g[j] - w[j]).abs();
                worst = worst.max(e);
                assert!(e <= 1e-4, "{name}: point {i} bin {j}: {} vs {}", g[j], w[j]);
            }
        }
        eprintln!("{name}: {} points, worst |Δ| {worst:.1e}", pts.len());
        // Each 11-bin block of a point with neighbours sums to 200 (100 + the normalised 100).
        let full = got
            .iter()
            .filter(|f| (f[..11].iter().sum::<f64>() - 200.0).abs() < 1e-6)
            .count();
        assert!(full * 10 >= got.len() * 9, "{name}: {full}/{}", got.len());
    }
}

#[test]
fn algo_fpfh_edge_cases() {
    let s = SearchParams {
        radius: Some(1.0),
        max_nn: 10,
    };
    assert!(fpfh(&[], &[], s, &NoProgress).unwrap().is_empty());
    let one = fpfh(&[[0.0; 3]], &[[0.0, 0.0, 1.0]], s, &NoProgress).unwrap();
    assert!(one[0].iter().all(|&v| v == 0.0));
    let pts = [
        [0.0; 3],
        [0.5, 0.0, 0.0],
        [f64::NAN, 0.0, 0.0],
        [0.0, 0.5, 0.1],
    ];
    let nrm = [[0.0, 0.0, 1.0]; 4];
    let f = fpfh(&pts, &nrm, s, &NoProgress).unwrap();
    assert!(f[2].iter().all(|v| v.is_nan()));
    assert!(f[0].iter().all(|v| v.is_finite()));
    assert!(fpfh(&pts, &nrm[..3], s, &NoProgress).is_err());
    let zero = SearchParams {
        radius: None,
        max_nn: 0,
    };
    assert!(fpfh(&pts, &nrm, zero, &NoProgress).is_err());
}

/// Points of the surface of the unit cube on a 0.05 lattice.
fn cube() -> Vec<[f64; 3]> {
    let mut pts = Vec::new();
    for i in 0..=20 {
        for j in 0..=20 {
            for k in 0..=20 {
                let c = [i, j, k];
                if c.iter().any(|&v| v == 0 || v == 20) {
                    pts.push(c.map(|v| v as f64 * 0.05));
                }
            }
        }
    }
    pts
}

fn edge_flags(pts: &[[f64; 3]], search: SearchParams) -> Vec<bool> {
    let shapes = local_shapes(pts, search, &NoProgress).unwrap();
    edges(pts, &shapes, search, EdgeParams::default(), &NoProgress).unwrap()
}

#[test]
fn algo_edges_on_cube_and_square() {
    let search = SearchParams {
        radius: Some(0.12),
        max_nn: 60,
    };
    let pts = cube();
    let flags = edge_flags(&pts, search);
    for (p, &f) in pts.iter().zip(&flags) {
        // Coordinates on the cube's faces (0 or 1).
        let on = p.iter().filter(|&&c| c == 0.0 || c == 1.0).count();
        let min2 = {
            let mut d: Vec<f64> = p.iter().map(|&c| c.min(1.0 - c)).collect();
            d.sort_by(f64::total_cmp);
            d[1]
        };
        if on >= 2 {
            assert!(f, "edge/corner point {p:?} not flagged");
        } else if min2 > 0.15 {
            assert!(!f, "face interior point {p:?} (to edge {min2}) flagged");
        }
    }
    // A flat square: exactly its border ring.
    let sq: Vec<[f64; 3]> = (0..400)
        .map(|i| [(i % 20) as f64 * 0.05, (i / 20) as f64 * 0.05, 0.0])
        .collect();
    let flags = edge_flags(&sq, search);
    for (i, &f) in flags.iter().enumerate() {
        let (x, y) = (i % 20, i / 20);
        let border = x == 0 || y == 0 || x == 19 || y == 19;
        assert_eq!(f, border, "square point ({x}, {y})");
    }
    // Gap of a border point: half the circle; of an interior one at radius 0.12 (offsets up to
    // (2, 1) steps): atan(1/2) between the (1, 0) and (2, 1) directions.
    let g = max_angular_gap(&sq[10], &[0.0, 0.0, 1.0], &sq);
    assert!((g - std::f64::consts::PI).abs() < 1e-9 || g > std::f64::consts::PI);
    let mid = 10 * 20 + 10;
    let near: Vec<[f64; 3]> = sq
        .iter()
        .filter(|p| (p[0] - sq[mid][0]).hypot(p[1] - sq[mid][1]) < 0.12)
        .copied()
        .collect();
    let g = max_angular_gap(&sq[mid], &[0.0, 0.0, 1.0], &near);
    assert!((g - 0.5f64.atan()).abs() < 1e-9, "{g}");
}

fn brute_pairs(pts: &[[f64; 3]], r: f64) -> Vec<[u32; 2]> {
    let fin = |p: &[f64; 3]| p.iter().all(|c| c.is_finite());
    let mut out = Vec::new();
    for i in 0..pts.len() {
        for j in i + 1..pts.len() {
            let d2: f64 = (0..3).map(|k| (pts[i][k] - pts[j][k]).powi(2)).sum();
            if fin(&pts[i]) && fin(&pts[j]) && d2 < r * r {
                out.push([i as u32, j as u32]);
            }
        }
    }
    out
}

proptest! {
    #[test]
    fn algo_radius_pairs_match_brute_force(pts in cloud(80), r in 0.1f64..2.0) {
        prop_assert_eq!(radius_pairs(&pts, r, &NoProgress).unwrap(), brute_pairs(&pts, r));
    }

    #[test]
    fn algo_angular_gap_is_brute_force_max_gap(angles in prop::collection::vec(-3.1f64..3.1, 1..20)) {
        // Neighbours on the unit circle of the xy plane; normal +z.
        let nb: Vec<[f64; 3]> = angles.iter().map(|a| [a.cos(), a.sin(), 0.0]).collect();
        let g = max_angular_gap(&[0.0; 3], &[0.0, 0.0, 1.0], &nb);
        let mut a: Vec<f64> = nb.iter().map(|p| p[1].atan2(p[0])).collect();
        a.sort_by(f64::total_cmp);
        let mut want = 2.0 * std::f64::consts::PI - a[a.len() - 1] + a[0];
        for w in a.windows(2) {
            want = want.max(w[1] - w[0]);
        }
        prop_assert!((g - want).abs() < 1e-9, "{} vs {}", g, want);
    }
}

fn run_features(
    params: serde_json::Value,
    cloud: pointd::cloud::PointCloud,
) -> pointd::jobs::JobOutput {
    JobSpec::parse("features", &params)
        .unwrap()
        .run(
            LoadedInputs {
                cloud: Some(cloud),
                ..Default::default()
            },
            &NoProgress,
        )
        .unwrap()
}

/// Splits a binary PLY into its header lines and body.
fn ply_header(bytes: &[u8]) -> (Vec<String>, &[u8]) {
    let end = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .unwrap()
        + 11;
    let head = std::str::from_utf8(&bytes[..end]).unwrap();
    (head.lines().map(str::to_string).collect(), &bytes[end..])
}

#[test]
fn algo_edges_and_fpfh_job_artifacts() {
    let mut pts = cube();
    pts.push([f64::NAN, 0.0, 0.0]);
    let cloud = pointd::cloud::PointCloud::from_positions(pts.clone());
    let out = run_features(
        json!({"features": ["edges", "fpfh"], "radius": 0.12, "maxNn": 60}),
        cloud,
    );
    let c = &out.clouds[0].cloud;
    let edge = c.field("edge").unwrap().data.to_f64_vec();
    assert_eq!(edge.len(), pts.len());
    assert_eq!(edge[pts.len() - 1], 0.0);
    assert_eq!(
        out.summary["edgePoints"].as_u64().unwrap() as usize,
        edge.iter().filter(|&&e| e == 1.0).count()
    );
    // edges.ply: vertex and edge elements, the edges being the brute-force radius pairs.
    let ply = out
        .artifacts
        .iter()
        .find(|a| a.name == "edges.ply")
        .unwrap();
    let (head, body) = ply_header(&ply.bytes);
    let want = brute_pairs(&pts, 0.12);
    assert!(head.contains(&format!("element vertex {}", pts.len())));
    assert!(head.contains(&format!("element edge {}", want.len())));
    assert!(head.contains(&"property uint vertex1".to_string()));
    assert_eq!(body.len(), pts.len() * 24 + want.len() * 8);
    let x0 = f64::from_le_bytes(body[24..32].try_into().unwrap());
    assert_eq!(x0, pts[1][0]);
    let e = &body[pts.len() * 24..];
    let got: Vec<[u32; 2]> = e
        .chunks(8)
        .map(|c| {
            [
                u32::from_le_bytes(c[..4].try_into().unwrap()),
                u32::from_le_bytes(c[4..].try_into().unwrap()),
            ]
        })
        .collect();
    assert_eq!(got, want);
    // Our PLY reader takes it too: the vertices, exactly (the edge element is not a cloud).
    let back = crate::common::decode_ply(&ply.bytes);
    assert_eq!(back.len(), pts.len());
    assert_eq!(back.positions[1], pts[1]);
    // fpfh.npy: float32 (n, 33).
    let npy = out.artifacts.iter().find(|a| a.name == "fpfh.npy").unwrap();
    assert_eq!(&npy.bytes[..8], b"\x93NUMPY\x01\x00");
    let hlen = u16::from_le_bytes([npy.bytes[8], npy.bytes[9]]) as usize;
    assert_eq!((10 + hlen) % 64, 0);
    let dict = std::str::from_utf8(&npy.bytes[10..10 + hlen]).unwrap();
    assert!(dict.contains("'descr': '<f4'"), "{dict}");
    assert!(
        dict.contains(&format!("'shape': ({}, 33)", pts.len())),
        "{dict}"
    );
    assert_eq!(npy.bytes.len(), 10 + hlen + pts.len() * 33 * 4);
    // Validation: edges needs a radius; edge params only with edges.
    for (params, field) in [
        (json!({"features": ["edges"]}), "radius"),
        (
            json!({"features": ["normals"], "edgeAngleDeg": 45}),
            "edgeAngleDeg",
        ),
        (
            json!({"features": ["edges"], "radius": 0.1, "curvatureThreshold": -1}),
            "curvatureThreshold",
        ),
    ] {
        let e = JobSpec::parse("features", &params).unwrap_err();
        assert!(e.to_string().contains(field), "{params} -> {e}");
    }
}

#[test]
fn algo_fpfh_job_uses_the_clouds_normals() {
    let text = std::fs::read_to_string(data("fixtures/fpfh_reference.json")).unwrap();
    let r: serde_json::Value = serde_json::from_str(&text).unwrap();
    let case = &r["cases"][0];
    let pts: Vec<[f64; 3]> = serde_json::from_value(case["points"].clone()).unwrap();
    let nrm: Vec<[f64; 3]> = serde_json::from_value(case["normals"].clone()).unwrap();
    let want: Vec<Vec<f64>> = serde_json::from_value(case["fpfh"].clone()).unwrap();
    let mut cloud = pointd::cloud::PointCloud::from_positions(pts);
    // f64 normals, so the job sees exactly Open3D's.
    cloud.set_triple(["nx", "ny", "nz"], &nrm, pointd::cloud::ScalarType::F64);
    let out = run_features(
        json!({"features": ["fpfh"], "radius": case["radius"], "maxNn": case["maxNn"]}),
        cloud,
    );
    let npy = &out.artifacts[0].bytes;
    let hlen = u16::from_le_bytes([npy[8], npy[9]]) as usize;
    let vals: Vec<f32> = npy[10 + hlen..]
        .chunks(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    for (i, w) in want.iter().enumerate() {
        for j in 0..33 {
            assert!((vals[i * 33 + j] as f64 - w[j]).abs() < 1e-3, "{i} {j}");
        }
    }
}
