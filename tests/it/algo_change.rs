//! tests: algo_change — c2c vs Open3D and brute force, M3C2 vs py4dgeo and a brute-force cylinder,
//! distance statistics, change regions and point-to-plane ICP.

use pointd::algo::NoProgress;
use pointd::algo::change::{
    M3c2Params, M3c2Result, Orientation, RegionParams, c2c, centred, change_regions,
    distance_stats, m3c2, shared_origin,
};
use pointd::algo::register::{IcpParams, apply, icp, transform_difference};
use pointd::algo::spatial::KdIndex;
use proptest::prelude::*;

use crate::common::{load_positions, reference};

fn floats(v: &serde_json::Value, key: &str) -> Vec<f64> {
    v[key]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap_or(f64::NAN))
        .collect()
}

fn assert_close(name: &str, ours: &[f64], theirs: &[f64], tol: f64) {
    assert_eq!(ours.len(), theirs.len(), "{name}: length");
    let mut worst = (0.0f64, 0usize);
    for (i, (a, b)) in ours.iter().zip(theirs).enumerate() {
        assert_eq!(a.is_nan(), b.is_nan(), "{name}[{i}]: ours {a}, reference {b}");
        if a.is_finite() {
            let e = (a - b).abs();
            if e > worst.0 {
                worst = (e, i);
            }
        }
    }
    assert!(
        worst.0 <= tol,
        "{name}: worst error {} at {} (ours {}, reference {})",
        worst.0,
        worst.1,
        ours[worst.1],
        theirs[worst.1]
    );
}

#[test]
fn c2c_matches_open3d_on_street_a() {
    let a = load_positions("scenes/street_a.ply");
    let b = load_positions("scenes/street_b.ply");
    let d = c2c(&a, &b, None, &NoProgress).unwrap();
    let r = reference("street_a", "c2c");
    assert_close("street_a c2c", &d, &floats(&r, "distances"), 1e-6);
}

#[test]
fn c2c_matches_open3d_on_samp11_at_utm_scale() {
    let a = load_positions("fixtures/samp11-utm.ply");
    let b = load_positions("fixtures/samp11-utm-ground.ply");
    assert!(a[0][1] > 5e6, "the fixture is at raw UTM");
    let d = c2c(&a, &b, None, &NoProgress).unwrap();
    let r = reference("samp11-utm", "c2c");
    assert_close("samp11 c2c", &d, &floats(&r, "distances"), 1e-6);
}

/// M3C2 of street_a (epoch 1) vs street_b at every 10th point of street_a, with the reference's params.
fn street_m3c2() -> (Vec<[f64; 3]>, M3c2Result) {
    let a = load_positions("scenes/street_a.ply");
    let b = load_positions("scenes/street_b.ply");
    let core: Vec<[f64; 3]> = a.iter().step_by(10).copied().collect();
    let o = shared_origin(&[&a, &b]);
    let (ia, ib) = (
        KdIndex::new(&centred(&a, o)).unwrap(),
        KdIndex::new(&centred(&b, o)).unwrap(),
    );
    let params = M3c2Params {
        normal_radius: 0.5,
        cylinder_radius: 0.3,
        max_distance: 2.0,
        registration_error: 0.01,
        orientation: Orientation::Up,
    };
    let res = m3c2(&ia, &ib, &centred(&core, o), &params, &NoProgress).unwrap();
    (core, res)
}

#[test]
fn m3c2_matches_py4dgeo_on_street_a() {
    let (_, res) = street_m3c2();
    let r = reference("street_a", "m3c2");
    assert_close("distances", &res.distance, &floats(&r, "distances"), 1e-5);
    assert_close("lodetection", &res.lod, &floats(&r, "lodetection"), 1e-5);
    assert_close("spread1", &res.spread1, &floats(&r, "spread1"), 1e-5);
    assert_close("spread2", &res.spread2, &floats(&r, "spread2"), 1e-5);
    let n1: Vec<f64> = res.n1.iter().map(|&n| n as f64).collect();
    let n2: Vec<f64> = res.n2.iter().map(|&n| n as f64).collect();
    assert_close("num_samples1", &n1, &floats(&r, "num_samples1"), 0.0);
    assert_close("num_samples2", &n2, &floats(&r, "num_samples2"), 0.0);
}
