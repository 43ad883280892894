//! tests: algo_utm — every job kind gives the same answer on samp11 at raw UTM coordinates as on
//! the same cloud shifted to the origin (one table of job specs, run in process).

use pointd::algo::NoProgress;
use pointd::cloud::PointCloud;
use pointd::jobs::{JobOutput, JobSpec, LoadedInputs};
use serde_json::{Value, json};

use crate::common::load_ply;

/// An exact shift: samp11's coordinates are within a factor 2 of these, so p − SHIFT is exact.
const SHIFT: [f64; 3] = [512_000.0, 5_403_000.0, 0.0];

fn run(kind: &str, params: &Value, cloud: PointCloud) -> JobOutput {
    JobSpec::parse(kind, params)
        .unwrap_or_else(|e| panic!("{kind} {params}: {e}"))
        .run(
            LoadedInputs {
                cloud: Some(cloud),
                ..Default::default()
            },
            &NoProgress,
        )
        .unwrap_or_else(|e| panic!("{kind} {params}: {e}"))
}

/// Fields whose values are unit vectors with a solver-chosen sign: compared up to sign per point.
const SIGNED: [&str; 3] = ["nx", "ny", "nz"];

fn compare(what: &str, utm: &JobOutput, local: &JobOutput, n_input: usize) {
    assert_eq!(utm.clouds.len(), local.clouds.len(), "{what}");
    for (a, b) in utm.clouds.iter().zip(&local.clouds) {
        let (a, b) = (&a.cloud, &b.cloud);
        assert_eq!(a.len(), b.len(), "{what}: point counts");
        for (i, (p, q)) in a.positions.iter().zip(&b.positions).enumerate() {
            for k in 0..3 {
                let d = p[k] - SHIFT[k] - q[k];
                assert!(
                    d.abs() < 1e-6 || (p[k].is_nan() && q[k].is_nan()),
                    "{what}: point {i} axis {k}: {} vs {}",
                    p[k] - SHIFT[k],
                    q[k]
                );
            }
        }
        let names: Vec<&str> = a.fields.iter().map(|f| f.name.as_str()).collect();
        let names_b: Vec<&str> = b.fields.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(names, names_b, "{what}: fields");
        let sign: Vec<f64> = match (a.normals(), b.normals()) {
            (Some(na), Some(nb)) => na
                .iter()
                .zip(&nb)
                .map(|(x, y)| {
                    if (0..3).map(|k| x[k] * y[k]).sum::<f64>() < 0.0 {
                        -1.0
                    } else {
                        1.0
                    }
                })
                .collect(),
            _ => vec![1.0; a.len()],
        };
        for f in &a.fields {
            let x = f.data.to_f64_vec();
            let y = b.field(&f.name).unwrap().data.to_f64_vec();
            let float = f.data.scalar_type().is_float();
            let mut off = 0usize;
            for i in 0..x.len() {
                let yi = if SIGNED.contains(&f.name.as_str()) {
                    y[i] * sign[i]
                } else {
                    y[i]
                };
                let same = if float {
                    (x[i] - yi).abs() <= 1e-5 || (x[i].is_nan() && yi.is_nan())
                } else {
                    x[i] == yi
                };
                off += usize::from(!same);
            }
            assert_eq!(
                off,
                0,
                "{what}: field {}: {off} of {} values differ",
                f.name,
                x.len()
            );
        }
    }
    assert_eq!(utm.artifacts.len(), local.artifacts.len(), "{what}");
    for (a, b) in utm.artifacts.iter().zip(&local.artifacts) {
        assert_eq!(a.bytes.len(), b.bytes.len(), "{what}: artifact {}", a.name);
        let head = a.bytes.windows(11).position(|w| w == b"end_header\n");
        if a.name.ends_with(".ply")
            && let Some(h) = head
        {
            // Same header and the same line set after the (shifted) double xyz vertices.
            let edges = h + 11 + n_input * 24;
            assert_eq!(a.bytes[..h], b.bytes[..h], "{what}: {} header", a.name);
            assert!(
                a.bytes[edges..] == b.bytes[edges..],
                "{what}: {} edges",
                a.name
            );
        } else if a.name.ends_with(".npy") {
            let start = 10 + u16::from_le_bytes([a.bytes[8], a.bytes[9]]) as usize;
            let f = |bytes: &[u8]| -> Vec<f32> {
                bytes[start..]
                    .chunks(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect()
            };
            let (x, y) = (f(&a.bytes), f(&b.bytes));
            let off = x
                .iter()
                .zip(&y)
                .filter(|(p, q)| !((*p - *q).abs() <= 1e-3 || (p.is_nan() && q.is_nan())))
                .count();
            assert_eq!(off, 0, "{what}: {off} of {} fpfh values differ", x.len());
        }
    }
}

#[test]
fn algo_every_kind_is_utm_shift_invariant() {
    let utm = load_ply("fixtures/samp11-utm.ply");
    let mut local = utm.clone();
    for p in local.positions.iter_mut() {
        for k in 0..3 {
            p[k] -= SHIFT[k];
        }
    }
    let (lo, hi) = utm.bounds().unwrap();
    let mid = [0, 1, 2].map(|k| (lo[k] + hi[k]) / 2.0);
    let crop = |shift: [f64; 3]| {
        json!({"method": "cropBox",
               "minBound": [mid[0] - 20.0 - shift[0], mid[1] - 20.0 - shift[1], lo[2]],
               "maxBound": [mid[0] + 20.0 - shift[0], mid[1] + 20.0 - shift[1], hi[2]]})
    };
    // (kind, params on the UTM cloud, params on the shifted cloud when they differ).
    let table: Vec<(&str, Value, Option<Value>)> = vec![
        (
            "downsample",
            json!({"method": "voxel", "voxelSize": 1.0}),
            None,
        ),
        (
            "downsample",
            json!({"method": "voxelNearest", "voxelSize": 1.0}),
            None,
        ),
        (
            "downsample",
            json!({"method": "uniform", "everyK": 7}),
            None,
        ),
        (
            "downsample",
            json!({"method": "random", "ratio": 0.3, "seed": 3}),
            None,
        ),
        (
            "downsample",
            json!({"method": "farthestPoint", "count": 300, "seed": 3}),
            None,
        ),
        (
            "filter",
            json!({"method": "statisticalOutlier", "mode": "label"}),
            None,
        ),
        (
            "filter",
            json!({"method": "radiusOutlier", "nbPoints": 6, "radius": 1.5, "mode": "label"}),
            None,
        ),
        (
            "filter",
            json!({"method": "passThrough", "axis": "z", "min": lo[2] + 5.0, "max": hi[2] - 5.0}),
            None,
        ),
        ("filter", crop([0.0; 3]), Some(crop(SHIFT))),
        ("filter", json!({"method": "nonFinite"}), None),
        ("filter", json!({"method": "smooth", "radius": 2.0}), None),
        (
            "filter",
            json!({"method": "smooth", "radius": 2.0, "polynomialOrder": 1}),
            None,
        ),
        (
            "filter",
            json!({"method": "smooth", "radius": 2.0, "smoothMethod": "rbf"}),
            None,
        ),
        (
            "segment",
            json!({"method": "plane", "distanceThreshold": 0.3, "seed": 5}),
            None,
        ),
        (
            "segment",
            json!({"method": "dbscan", "eps": 1.5, "minPoints": 5}),
            None,
        ),
        (
            "segment",
            json!({"method": "euclidean", "tolerance": 1.5, "minSize": 10}),
            None,
        ),
        (
            "segment",
            json!({"method": "regionGrowing", "knn": 20}),
            None,
        ),
        (
            "segment",
            json!({"method": "connectedComponents", "voxelSize": 1.5}),
            None,
        ),
        (
            "features",
            json!({"features": ["normals", "curvature", "eigen", "edges"], "radius": 2.0, "maxNn": 30}),
            None,
        ),
        ("ground", json!({}), None),
    ];
    for (kind, p_utm, p_local) in &table {
        let what = format!("{kind} {p_utm}");
        let a = run(kind, p_utm, utm.clone());
        let b = run(kind, p_local.as_ref().unwrap_or(p_utm), local.clone());
        compare(&what, &a, &b, utm.len());
        eprintln!(
            "{what}: same ({} output points)",
            a.clouds.first().map_or(0, |c| c.cloud.len())
        );
    }
}
