//! tests: algo_smooth — MLS / RBF smoothing: noise reduction, exact surfaces, brute force, edge cases, job.

use pointd::algo::NoProgress;
use pointd::algo::smooth::{SmoothMethod, SmoothParams, Smoothed, smooth, smooth_point};
use pointd::jobs::{JobSpec, LoadedInputs};
use proptest::prelude::*;
use serde_json::json;

use crate::algo_filter::cloud;

/// Deterministic uniform numbers in [-1, 1).
fn noise(seed: u64) -> impl FnMut() -> f64 {
    let mut s = seed.wrapping_mul(0x9e3779b97f4a7c15) | 1;
    move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }
}

fn mls(radius: f64, order: u32) -> SmoothParams {
    SmoothParams {
        radius,
        method: SmoothMethod::Mls,
        polynomial_order: order,
    }
}

fn rbf(radius: f64) -> SmoothParams {
    SmoothParams {
        radius,
        method: SmoothMethod::Rbf,
        polynomial_order: 2,
    }
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for x in v {
        s += x;
        n += 1;
    }
    s / n as f64
}

#[test]
fn algo_smooth_reduces_noise_on_plane_and_sphere() {
    // Plane z = 0, 40 × 40 at 5 cm, ±1 cm noise in z.
    let mut r = noise(1);
    let plane: Vec<[f64; 3]> = (0..1600)
        .map(|i| [(i % 40) as f64 * 0.05, (i / 40) as f64 * 0.05, 0.01 * r()])
        .collect();
    let before = mean(plane.iter().map(|p| p[2].abs()));
    for params in [mls(0.15, 1), mls(0.15, 2), rbf(0.1)] {
        let out = smooth(&plane, params, &NoProgress).unwrap();
        let after = mean(out.iter().map(|o| o.position[2].abs()));
        eprintln!("plane {params:?}: mean |z| {before:.5} -> {after:.5}");
        assert!(after * 2.0 <= before, "{params:?}: {before} -> {after}");
    }
    // Unit sphere, Fibonacci points, ±1 cm radial noise.
    let n = 4000;
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    let sphere: Vec<[f64; 3]> = (0..n)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let rho = (1.0 - z * z).sqrt();
            let t = golden * i as f64;
            let s = 1.0 + 0.01 * r();
            [s * rho * t.cos(), s * rho * t.sin(), s * z]
        })
        .collect();
    let resid = |p: &[f64; 3]| ((p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() - 1.0).abs();
    let before = mean(sphere.iter().map(resid));
    // Order 1 (the PCA plane) flattens a curved surface by ~r²/4R, more than the noise here: only
    // the quadratic fit is expected to follow the sphere.
    for params in [mls(0.2, 2)] {
        let out = smooth(&sphere, params, &NoProgress).unwrap();
        let after = mean(out.iter().map(|o| resid(&o.position)));
        eprintln!("sphere {params:?}: mean residual {before:.5} -> {after:.5}");
        assert!(after * 2.0 <= before, "{params:?}: {before} -> {after}");
        // MLS normals are radial.
        for (o, p) in out.iter().zip(&sphere) {
            let l = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            let d = (0..3).map(|k| o.normal[k] * p[k] / l).sum::<f64>().abs();
            assert!(d > 0.99, "normal {:?} at {p:?}", o.normal);
        }
    }
}

/// Rotation about axis (1, 2, 3) by 0.7 rad.
fn rotate(p: [f64; 3]) -> [f64; 3] {
    let a = [1.0, 2.0, 3.0].map(|c: f64| c / 14f64.sqrt());
    let (s, c) = 0.7f64.sin_cos();
    let d = a[0] * p[0] + a[1] * p[1] + a[2] * p[2];
    let x = [
        a[1] * p[2] - a[2] * p[1],
        a[2] * p[0] - a[0] * p[2],
        a[0] * p[1] - a[1] * p[0],
    ];
    [0, 1, 2].map(|k| p[k] * c + x[k] * s + a[k] * d * (1.0 - c))
}

#[test]
fn algo_smooth_reproduces_planes_and_quadrics_exactly() {
    // A tilted plane: every MLS point stays on it.
    let plane: Vec<[f64; 3]> = (0..400)
        .map(|i| {
            let (x, y) = (
                (i % 20) as f64 * 0.1,
                (i / 20) as f64 * 0.1 + 0.013 * (i % 7) as f64,
            );
            [x, y, 0.3 * x - 0.2 * y + 1.0]
        })
        .collect();
    for params in [mls(0.35, 1), mls(0.35, 2)] {
        for (o, p) in smooth(&plane, params, &NoProgress)
            .unwrap()
            .iter()
            .zip(&plane)
        {
            let q = o.position;
            assert!(
                (q[2] - (0.3 * q[0] - 0.2 * q[1] + 1.0)).abs() < 1e-9,
                "{p:?} -> {q:?}"
            );
            assert!((q[0] - p[0]).abs() < 1e-9 && (q[1] - p[1]).abs() < 1e-9);
        }
    }
    // A quadric z = 0.5x² + 0.3y² + 0.2xy over a symmetric grid, rotated and moved: the PCA plane
    // at the centre is the tangent plane, so order 2 reproduces the surface and the point stays put.
    let f = |x: f64, y: f64| 0.5 * x * x + 0.3 * y * y + 0.2 * x * y;
    let off = [3.0, -2.0, 7.0];
    let mut pts = Vec::new();
    for i in -6..=6 {
        for j in -6..=6 {
            let (x, y) = (i as f64 * 0.05, j as f64 * 0.05);
            let r = rotate([x, y, f(x, y)]);
            pts.push([r[0] + off[0], r[1] + off[1], r[2] + off[2]]);
        }
    }
    let centre = pts.len() / 2;
    let nb: Vec<[f64; 3]> = pts.clone();
    let o2 = smooth_point(&pts[centre], &nb, &mls(0.5, 2));
    let moved = (0..3)
        .map(|k| (o2.position[k] - pts[centre][k]).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(moved < 1e-9, "order 2 moved the centre by {moved:e}");
    let n_true = rotate([0.0, 0.0, 1.0]);
    let d = (0..3).map(|k| o2.normal[k] * n_true[k]).sum::<f64>().abs();
    assert!((1.0 - d) < 1e-9, "normal {:?} vs {n_true:?}", o2.normal);
    // Order 1 projects onto the PCA plane, which the curved surface is not: it moves.
    let o1 = smooth_point(&pts[centre], &nb, &mls(0.5, 1));
    let moved1 = (0..3)
        .map(|k| (o1.position[k] - pts[centre][k]).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(moved1 > 1e-3, "order 1 moved only {moved1:e}");
}

fn same(a: &Smoothed, b: &Smoothed) -> bool {
    let eq = |x: f64, y: f64| x == y || (x.is_nan() && y.is_nan());
    (0..3).all(|k| eq(a.position[k], b.position[k]) && eq(a.normal[k], b.normal[k]))
}

proptest! {
    #[test]
    fn algo_smooth_matches_brute_force_neighbours(pts in cloud(90), r in 0.3f64..2.0, order in 1u32..=2, use_rbf: bool) {
        let params = if use_rbf { rbf(r) } else { mls(r, order) };
        let got = smooth(&pts, params, &NoProgress).unwrap();
        prop_assert_eq!(got.len(), pts.len());
        for (i, q) in pts.iter().enumerate() {
            let finite = q.iter().all(|c| c.is_finite());
            let nb: Vec<[f64; 3]> = if finite {
                pts.iter()
                    .filter(|p| p.iter().all(|c| c.is_finite()))
                    .filter(|p| (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>() < r * r)
                    .copied()
                    .collect()
            } else {
                Vec::new()
            };
            let want = smooth_point(q, &nb, &params);
            prop_assert!(same(&got[i], &want), "point {}: {:?} vs {:?}", i, got[i], want);
            if !finite {
                prop_assert!(got[i].position.iter().zip(q).all(|(a, b)| a == b || (a.is_nan() && b.is_nan())));
            }
        }
    }
}

#[test]
fn algo_smooth_edge_cases() {
    assert!(smooth(&[], mls(1.0, 2), &NoProgress).unwrap().is_empty());
    // One point, an isolated point, NaN and inf: unchanged.
    let one = smooth(&[[1.0, 2.0, 3.0]], mls(1.0, 2), &NoProgress).unwrap();
    assert_eq!(one[0].position, [1.0, 2.0, 3.0]);
    let mut pts: Vec<[f64; 3]> = (0..100)
        .map(|i| [(i % 10) as f64 * 0.1, (i / 10) as f64 * 0.1, 0.0])
        .collect();
    pts.push([50.0, 50.0, 50.0]);
    pts.push([f64::NAN, 0.0, 0.0]);
    pts.push([0.0, f64::INFINITY, 0.0]);
    for params in [mls(0.25, 1), mls(0.25, 2), rbf(0.25)] {
        let out = smooth(&pts, params, &NoProgress).unwrap();
        assert_eq!(out[100].position, [50.0, 50.0, 50.0]);
        assert!(out[101].position[0].is_nan() && out[101].position[1] == 0.0);
        assert_eq!(out[102].position[1], f64::INFINITY);
        assert!(out[100].normal[0].is_nan() && out[101].normal[0].is_nan());
        // NaN neighbours do not poison the others.
        assert!(
            out[..100]
                .iter()
                .all(|o| o.position.iter().all(|c| c.is_finite()))
        );
    }
    // All duplicates: nothing moves.
    let dup = vec![[1.0, 1.0, 1.0]; 12];
    for params in [mls(0.5, 1), mls(0.5, 2), rbf(0.5)] {
        for o in smooth(&dup, params, &NoProgress).unwrap() {
            assert_eq!(o.position, [1.0, 1.0, 1.0]);
        }
    }
    // Invalid params.
    assert!(smooth(&pts, mls(0.0, 2), &NoProgress).is_err());
    assert!(smooth(&pts, mls(f64::NAN, 2), &NoProgress).is_err());
    assert!(smooth(&pts, mls(1.0, 3), &NoProgress).is_err());
}

#[test]
fn algo_smooth_utm_offset_matches_origin() {
    let mut r = noise(7);
    let local: Vec<[f64; 3]> = (0..900)
        .map(|i| {
            let (x, y) = ((i % 30) as f64 * 0.1, (i / 30) as f64 * 0.1);
            [x, y, 0.1 * (x * 1.3).sin() + 0.02 * r()]
        })
        .collect();
    let off = [512_000.0, 5_403_000.0, 300.0];
    let utm: Vec<[f64; 3]> = local
        .iter()
        .map(|p| [p[0] + off[0], p[1] + off[1], p[2] + off[2]])
        .collect();
    for params in [mls(0.3, 1), mls(0.3, 2), rbf(0.3)] {
        let a = smooth(&local, params, &NoProgress).unwrap();
        let b = smooth(&utm, params, &NoProgress).unwrap();
        for (x, y) in a.iter().zip(&b) {
            for (k, o) in off.iter().enumerate() {
                assert!((x.position[k] + o - y.position[k]).abs() < 1e-6);
                if !x.normal[k].is_nan() {
                    assert!((x.normal[k] - y.normal[k]).abs() < 1e-6);
                }
            }
        }
    }
}

#[test]
fn algo_smooth_job_params_and_fields() {
    let bad = [
        (json!({"method": "smooth"}), "radius"),
        (
            json!({"method": "smooth", "radius": 0.1, "mode": "label"}),
            "mode",
        ),
        (
            json!({"method": "smooth", "radius": 0.1, "polynomialOrder": 3}),
            "polynomialOrder",
        ),
        (
            json!({"method": "smooth", "radius": 0.1, "smoothMethod": "rbf", "polynomialOrder": 2}),
            "polynomialOrder",
        ),
        (
            json!({"method": "smooth", "radius": 0.1, "nbPoints": 3}),
            "nbPoints",
        ),
        (
            json!({"method": "smooth", "radius": 0.1, "smoothMethod": "gauss"}),
            "smoothMethod",
        ),
    ];
    for (params, field) in bad {
        let e = JobSpec::parse("filter", &params).unwrap_err();
        assert!(e.to_string().contains(field), "{params} -> {e}");
    }
    let spec = JobSpec::parse("filter", &json!({"method": "smooth", "radius": 0.15})).unwrap();
    assert_eq!(spec.params_json()["smoothMethod"], "mls");
    assert_eq!(spec.params_json()["polynomialOrder"], 2);
    let cloud = crate::common::synthetic_cloud(900, [0.0; 3]);
    let n = cloud.len();
    let out = crate::common::run_on_cloud(&spec, cloud.clone());
    let c = &out.clouds[0].cloud;
    assert_eq!(c.len(), n);
    assert_eq!(
        c.field("intensity").unwrap().data.to_f64_vec(),
        cloud.field("intensity").unwrap().data.to_f64_vec()
    );
    assert!(c.field("nx").is_some() && c.field("nz").is_some());
    assert!(out.summary["movedPoints"].as_u64().unwrap() > 0);
    let spec = JobSpec::parse(
        "filter",
        &json!({"method": "smooth", "radius": 0.15, "smoothMethod": "rbf"}),
    )
    .unwrap();
    let out = spec
        .run(
            LoadedInputs {
                cloud: Some(cloud),
                ..Default::default()
            },
            &NoProgress,
        )
        .unwrap();
    assert!(out.clouds[0].cloud.field("nx").is_none());
}

#[test]
fn algo_smooth_and_fpfh_honour_cancel() {
    use pointd::algo::{AlgoError, FlagProgress};
    let pts: Vec<[f64; 3]> = (0..5000)
        .map(|i| [(i % 70) as f64 * 0.1, (i / 70) as f64 * 0.1, 0.0])
        .collect();
    let canceled = FlagProgress::default();
    canceled.0.store(true, std::sync::atomic::Ordering::Relaxed);
    assert_eq!(
        smooth(&pts, mls(0.3, 2), &canceled).unwrap_err(),
        AlgoError::Canceled
    );
    let nrm = vec![[0.0, 0.0, 1.0]; pts.len()];
    let s = pointd::algo::features::SearchParams {
        radius: Some(0.3),
        max_nn: 30,
    };
    assert_eq!(
        pointd::algo::fpfh::fpfh(&pts, &nrm, s, &canceled).unwrap_err(),
        AlgoError::Canceled
    );
    assert_eq!(
        pointd::algo::features::radius_pairs(&pts, 0.3, &canceled).unwrap_err(),
        AlgoError::Canceled
    );
}
