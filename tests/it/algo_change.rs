//! tests: algo_change — c2c vs Open3D and brute force, M3C2 vs py4dgeo and a brute-force cylinder,
//! distance statistics, change regions and point-to-plane ICP.

use pointd::algo::NoProgress;
use pointd::algo::change::{
    M3c2Params, M3c2Result, NormalRadii, Orientation, RegionParams, c2c, centred, change_regions,
    distance_stats, m3c2, shared_origin,
};
use pointd::algo::register::{IcpParams, apply, icp, transform_difference};
use pointd::algo::spatial::KdIndex;
use proptest::prelude::*;

use crate::common::{data, load_positions, reference};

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
        assert_eq!(
            a.is_nan(),
            b.is_nan(),
            "{name}[{i}]: ours {a}, reference {b}"
        );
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
        normal_radii: 0.5.into(),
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

fn fixture(name: &str) -> serde_json::Value {
    let text = std::fs::read_to_string(data(&format!("fixtures/m3c2/{name}.json"))).unwrap();
    serde_json::from_str(&text).unwrap()
}

/// M3C2 on raw coordinates, centred on a shared origin as the job does.
fn run_street(
    a: &[[f64; 3]],
    b: &[[f64; 3]],
    core: &[[f64; 3]],
    params: &M3c2Params,
) -> M3c2Result {
    let o = shared_origin(&[a, b]);
    let (ia, ib) = (
        KdIndex::new(&centred(a, o)).unwrap(),
        KdIndex::new(&centred(b, o)).unwrap(),
    );
    m3c2(&ia, &ib, &centred(core, o), params, &NoProgress).unwrap()
}

/// The normal radius py4dgeo's criterion picks at `q`, recomputed over every point: for each radius
/// in order, the sample covariance of the points at d < r, planarity (λ1 − λ0) / λ2 of its
/// ascending eigenvalues, and the first radius with the highest planarity > 0. Returns (radius,
/// planarity, normal oriented to n·z ≥ 0), NaN when no radius defines one.
fn brute_normal(e: &[[f64; 3]], q: [f64; 3], radii: &[f64]) -> (f64, f64, [f64; 3]) {
    let mut best = (f64::NAN, 0.0, [f64::NAN; 3]);
    for &r in radii {
        let hood: Vec<[f64; 3]> = e
            .iter()
            .filter(|p| (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>() < r * r)
            .copied()
            .collect();
        if hood.len() < 2 {
            continue;
        }
        let n = hood.len() as f64;
        let mean: Vec<f64> = (0..3)
            .map(|k| hood.iter().map(|p| p[k]).sum::<f64>() / n)
            .collect();
        let mut c = nalgebra::Matrix3::<f64>::zeros();
        for p in &hood {
            let d = nalgebra::Vector3::new(p[0] - mean[0], p[1] - mean[1], p[2] - mean[2]);
            c += d * d.transpose();
        }
        c /= n - 1.0;
        let eig = c.symmetric_eigen();
        let mut order = [0usize, 1, 2];
        order.sort_by(|&x, &y| eig.eigenvalues[x].total_cmp(&eig.eigenvalues[y]));
        let w = order.map(|k| eig.eigenvalues[k]);
        let planarity = (w[1] - w[0]) / w[2];
        if planarity > best.1 {
            let v = eig.eigenvectors.column(order[0]);
            let s = if v[2] < 0.0 { -1.0 } else { 1.0 };
            best = (r, planarity, [s * v[0], s * v[1], s * v[2]]);
        }
    }
    best
}

/// Multi-scale normals (py4dgeo `normal_radii` [0.15, 0.3, 0.6, 1.0]) on street_a against a
/// brute-force recomputation of py4dgeo's own criterion, and against py4dgeo 1.2.0.
///
/// pointd equals the brute force at every core point: the same radius, the same normal. py4dgeo's
/// multi-radius mode does not: measured with numpy on 2026-12-17, its chosen radius differs from the
/// brute force at 57 of the 1104 core points (planarity gaps up to 0.06, not ties), reversing the
/// order of its radii changes its choice at hundreds of points, and where it chooses the same
/// radius its normal can still differ from its own single-radius normal at that radius (which
/// equals the brute force exactly). Its multi-radius neighbourhoods are not the balls of the
/// radii. Where py4dgeo's radius and normal agree with pointd, distances, LoD, spreads and counts
/// equal its figures.
#[test]
fn m3c2_multiscale_normals_match_py4dgeo_on_street_a() {
    let r = fixture("multiscale");
    let p = &r["params"];
    let radii: Vec<f64> = floats(p, "normal_radii");
    let params = M3c2Params {
        normal_radii: NormalRadii::new(&radii).unwrap(),
        cylinder_radius: p["cyl_radius"].as_f64().unwrap(),
        max_distance: p["max_distance"].as_f64().unwrap(),
        registration_error: p["registration_error"].as_f64().unwrap(),
        orientation: Orientation::Up,
    };
    let a = load_positions("scenes/street_a.ply");
    let b = load_positions("scenes/street_b.ply");
    let stride = p["stride"].as_u64().unwrap() as usize;
    let core: Vec<[f64; 3]> = a.iter().step_by(stride).copied().collect();
    let res = run_street(&a, &b, &core, &params);
    let same = |x: f64, y: f64| x == y || (x.is_nan() && y.is_nan());
    let off = |n: &[f64], t: &[f64]| (0..3).map(|k| (n[k] - t[k]).abs()).fold(0.0, f64::max);
    for (i, q) in core.iter().enumerate() {
        let (want, _, normal) = brute_normal(&a, *q, &radii);
        assert!(
            same(res.normal_scale[i], want),
            "core {i}: ours {} vs brute force {want}",
            res.normal_scale[i]
        );
        if want.is_finite() {
            assert!(
                off(&res.normals[i], &normal) < 1e-9,
                "core {i}: normal {:?} vs brute force {normal:?}",
                res.normals[i]
            );
        }
    }
    // Every scale is chosen somewhere, so the choice is really exercised.
    for s in &radii {
        assert!(res.normal_scale.contains(s), "radius {s} never chosen");
    }
    let theirs = floats(&r, "normal_scale");
    let fixture_normals = floats(&r, "normals");
    let same_radius: Vec<usize> = (0..core.len())
        .filter(|&i| same(res.normal_scale[i], theirs[i]))
        .collect();
    let agree: Vec<usize> = same_radius
        .iter()
        .copied()
        .filter(|&i| {
            let t = &fixture_normals[i * 3..i * 3 + 3];
            !res.normals[i][0].is_finite() || off(&res.normals[i], t) <= 1e-6
        })
        .collect();
    eprintln!(
        "py4dgeo multi-scale: same radius at {} of {}, same normal at {}",
        same_radius.len(),
        core.len(),
        agree.len()
    );
    assert_eq!(
        (core.len(), same_radius.len(), agree.len()),
        (1104, 1047, AGREE_NORMALS),
        "py4dgeo's agreement changed"
    );
    let pick = |v: &[f64]| -> Vec<f64> { agree.iter().map(|&i| v[i]).collect() };
    for (name, ours) in [
        ("distances", &res.distance),
        ("lodetection", &res.lod),
        ("spread1", &res.spread1),
        ("spread2", &res.spread2),
    ] {
        // py4dgeo's spread of a cylinder whose points share one projection can come out NaN (a
        // variance that cancels to slightly below 0 under the square root); pointd's is ~0.
        let mut theirs = pick(&floats(&r, name));
        let ours = pick(ours);
        for (t, o) in theirs.iter_mut().zip(&ours) {
            if t.is_nan() && o.abs() < 1e-12 {
                *t = *o;
            }
        }
        assert_close(name, &ours, &theirs, 1e-5);
    }
    let n1: Vec<f64> = res.n1.iter().map(|&n| n as f64).collect();
    let n2: Vec<f64> = res.n2.iter().map(|&n| n as f64).collect();
    assert_close(
        "num_samples1",
        &pick(&n1),
        &pick(&floats(&r, "num_samples1")),
        0.0,
    );
    assert_close(
        "num_samples2",
        &pick(&n2),
        &pick(&floats(&r, "num_samples2")),
        0.0,
    );
}

/// Core points where py4dgeo 1.2.0's multi-scale normal equals pointd's within 1e-6 (measured).
const AGREE_NORMALS: usize = 81;

/// Points of `e` in the cylinder around `c` along unit `n`: projections, exactly as defined
/// (axis distance ≤ r, |projection| ≤ half), over every point.
fn brute_projections(e: &[[f64; 3]], c: [f64; 3], n: [f64; 3], r: f64, half: f64) -> Vec<f64> {
    e.iter()
        .filter_map(|q| {
            let d = [q[0] - c[0], q[1] - c[1], q[2] - c[2]];
            let t = d[0] * n[0] + d[1] * n[1] + d[2] * n[2];
            let axis2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2] - t * t;
            (t.abs() <= half && axis2 <= r * r).then_some(t)
        })
        .collect()
}

/// pointd's cylinder counts equal an exact brute-force cylinder on every core point of seven
/// parameter sets (radius 0.25–0.5, half-length 1.5–2, core strides 19–43). py4dgeo 1.2's counts
/// (fixture) equal them when the cylinder splits into an odd number N = ⌈L/r⌉ of slabs; with N
/// even, a slab boundary passes through the core point, and py4dgeo (slab midpoints computed in
/// f32) counts a point lying on it twice or not at all: its epoch-1 counts are then off, by at
/// most the number of points within 1e-9 of that plane (the core point itself), never elsewhere.
#[test]
fn m3c2_cylinders_are_exact_where_py4dgeo_misses_points() {
    let r = fixture("cylinders");
    let a = load_positions("scenes/street_a.ply");
    let b = load_positions("scenes/street_b.ply");
    let mut py4dgeo_off = Vec::new();
    for set in r["sets"].as_array().unwrap() {
        let (cr, half) = (
            set["cyl_radius"].as_f64().unwrap(),
            set["max_distance"].as_f64().unwrap(),
        );
        let stride = set["stride"].as_u64().unwrap() as usize;
        let params = M3c2Params {
            normal_radii: NormalRadii::one(r["normal_radius"].as_f64().unwrap()),
            cylinder_radius: cr,
            max_distance: half,
            registration_error: 0.0,
            orientation: Orientation::Up,
        };
        let core: Vec<[f64; 3]> = a.iter().step_by(stride).copied().collect();
        let res = run_street(&a, &b, &core, &params);
        let (py1, py2) = (floats(set, "num_samples1"), floats(set, "num_samples2"));
        let even = ((half / cr).ceil() as u64).is_multiple_of(2);
        let mut off = 0;
        for (i, &c) in core.iter().enumerate() {
            let n = res.normals[i];
            assert!(n[0].is_finite(), "set {set}: core {i} has no normal");
            let (t1, t2) = (
                brute_projections(&a, c, n, cr, half),
                brute_projections(&b, c, n, cr, half),
            );
            let what = format!("r {cr} half {half} stride {stride} core {i}");
            assert_eq!(res.n1[i] as usize, t1.len(), "{what}: epoch 1");
            assert_eq!(res.n2[i] as usize, t2.len(), "{what}: epoch 2");
            let mean = |t: &[f64]| t.iter().sum::<f64>() / t.len() as f64;
            let d = mean(&t2) - mean(&t1);
            assert!(
                (res.distance[i] - d).abs() < 1e-9,
                "{what}: {} vs {d}",
                res.distance[i]
            );
            assert_eq!(py2[i], t2.len() as f64, "{what}: py4dgeo epoch 2");
            let diff = (py1[i] - t1.len() as f64).abs();
            if diff > 0.0 {
                off += 1;
                let on_plane = t1.iter().filter(|t| t.abs() < 1e-9).count() as f64;
                assert!(
                    even && diff <= on_plane,
                    "{what}: py4dgeo {} vs exact {} ({on_plane} points on the mid plane)",
                    py1[i],
                    t1.len()
                );
            }
        }
        py4dgeo_off.push((cr, half, stride, off, core.len()));
    }
    eprintln!("py4dgeo epoch-1 counts off (r, half, stride, cores off, cores): {py4dgeo_off:?}");
    // The even sets really show the difference (so this test sees what the docs describe).
    assert!(
        py4dgeo_off.iter().filter(|s| s.3 > 0).count() >= 3,
        "{py4dgeo_off:?}"
    );
}

#[test]
fn change_regions_find_the_moved_box() {
    let (core, res) = street_m3c2();
    let sig = res.significant();
    let regions = change_regions(
        &core,
        &res.distance,
        &sig,
        RegionParams {
            eps: 1.0,
            min_points: 5,
        },
        &NoProgress,
    )
    .unwrap();
    let big = &regions[0];
    assert!(big.count >= 100, "{regions:?}");
    // The box sits around x ∈ [6, 7], y ∈ [-2, 2] and was moved 1 m along x.
    assert!(big.min[0] > 5.0 && big.max[0] < 8.0, "{big:?}");
    assert!(big.min[1] > -2.5 && big.max[1] < 2.5, "{big:?}");
    assert!(
        big.max_change.abs() > 0.5 && big.max_change.abs() <= 2.0,
        "{big:?}"
    );
    // Every other region is much smaller (noise): the box is THE change.
    assert!(
        regions.iter().skip(1).all(|r| r.count * 5 < big.count),
        "{regions:?}"
    );
    let total: usize = regions.iter().map(|r| r.count).sum();
    assert!(total <= sig.iter().filter(|&&s| s).count());
}

#[test]
fn distance_stats_match_hand_computed_values() {
    let v = [3.0, f64::NAN, 1.0, 2.0, 4.0, f64::INFINITY];
    let s = distance_stats(&v).unwrap();
    assert_eq!((s.count, s.nan_count), (4, 2));
    assert_eq!(s.mean, 2.5);
    assert_eq!(s.median, 2.5);
    assert!((s.p95 - 3.85).abs() < 1e-12, "{}", s.p95);
    assert_eq!((s.min, s.max), (1.0, 4.0));
    assert!((s.rms - (30.0f64 / 4.0).sqrt()).abs() < 1e-12);
    assert_eq!(s.histogram_counts.iter().sum::<u64>(), 4);
    assert_eq!(
        s.histogram_counts[19], 1,
        "the maximum falls in the last bin"
    );
    assert_eq!(s.histogram_edges.len(), 21);
    assert!(distance_stats(&[f64::NAN]).is_none());
    let one = distance_stats(&[0.5]).unwrap();
    assert_eq!(
        (one.median, one.p95, one.histogram_counts[0]),
        (0.5, 0.5, 1)
    );
}

#[test]
fn c2c_edge_cases() {
    let pts = vec![[0.0, 0.0, 0.0], [f64::NAN, 0.0, 0.0], [3.0, 4.0, 0.0]];
    // Empty reference: no neighbour anywhere.
    let d = c2c(&pts, &[], None, &NoProgress).unwrap();
    assert!(d.iter().all(|x| x.is_nan()));
    // NaN points are neither queried nor anyone's neighbour.
    let d = c2c(&pts, &[[0.0, 0.0, 0.0], [f64::NAN; 3]], None, &NoProgress).unwrap();
    assert_eq!(d[0], 0.0);
    assert!(d[1].is_nan());
    assert_eq!(d[2], 5.0);
    // maxDistance caps.
    let d = c2c(&pts, &[[0.0, 0.0, 0.0]], Some(2.0), &NoProgress).unwrap();
    assert_eq!((d[0], d[2]), (0.0, 2.0));
    assert!(c2c(&pts, &pts, Some(-1.0), &NoProgress).is_err());
    // Identical clouds: zero everywhere.
    let a = load_positions("scenes/street_a.ply");
    let d = c2c(&a, &a, None, &NoProgress).unwrap();
    assert!(d.iter().all(|&x| x == 0.0));
    assert!(c2c(&[], &a, None, &NoProgress).unwrap().is_empty());
}

fn params(orientation: Orientation) -> M3c2Params {
    M3c2Params {
        normal_radii: 0.6.into(),
        cylinder_radius: 0.3,
        max_distance: 0.8,
        registration_error: 0.005,
        orientation,
    }
}

#[test]
fn m3c2_of_identical_clouds_is_zero_change() {
    let a = load_positions("scenes/street_a.ply");
    let core: Vec<[f64; 3]> = a.iter().step_by(50).copied().collect();
    let ia = KdIndex::new(&a).unwrap();
    let r = m3c2(&ia, &ia, &core, &params(Orientation::Up), &NoProgress).unwrap();
    assert!(r.distance.iter().all(|d| d.is_nan() || d.abs() < 1e-12));
    assert!(r.significant().iter().all(|s| !s));
    assert_eq!(r.n1, r.n2);
    assert_eq!(r.spread1, r.spread2);
}

#[test]
fn m3c2_is_invariant_under_a_utm_shift() {
    let a = load_positions("scenes/street_a.ply");
    let b = load_positions("scenes/street_b.ply");
    let core: Vec<[f64; 3]> = a.iter().step_by(40).copied().collect();
    let run = |shift: [f64; 3]| {
        let mv = |v: &[[f64; 3]]| -> Vec<[f64; 3]> {
            v.iter()
                .map(|p| [p[0] + shift[0], p[1] + shift[1], p[2] + shift[2]])
                .collect()
        };
        let (a, b, core) = (mv(&a), mv(&b), mv(&core));
        let o = shared_origin(&[&a, &b]);
        let ia = KdIndex::new(&centred(&a, o)).unwrap();
        let ib = KdIndex::new(&centred(&b, o)).unwrap();
        m3c2(
            &ia,
            &ib,
            &centred(&core, o),
            &params(Orientation::Up),
            &NoProgress,
        )
        .unwrap()
    };
    let here = run([0.0; 3]);
    let utm = run([500_000.0, 5_400_000.0, 300.0]);
    assert_eq!(here.n1, utm.n1);
    assert_eq!(here.n2, utm.n2);
    assert_close("utm distance", &utm.distance, &here.distance, 1e-6);
    assert_close("utm lod", &utm.lod, &here.lod, 1e-6);
}

#[test]
fn m3c2_edge_cases() {
    let plane: Vec<[f64; 3]> = (0..400)
        .map(|i| [(i % 20) as f64 * 0.1, (i / 20) as f64 * 0.1, 0.0])
        .collect();
    let lifted: Vec<[f64; 3]> = plane.iter().map(|p| [p[0], p[1], 0.25]).collect();
    let (ia, ib) = (
        KdIndex::new(&plane).unwrap(),
        KdIndex::new(&lifted).unwrap(),
    );
    let core = vec![[1.0, 1.0, 0.0], [f64::NAN, 0.0, 0.0], [50.0, 50.0, 0.0]];
    let r = m3c2(&ia, &ib, &core, &params(Orientation::Up), &NoProgress).unwrap();
    // A plane lifted by 0.25 along +z: the distance is +0.25 with the normal pointing up.
    assert!((r.distance[0] - 0.25).abs() < 1e-12, "{:?}", r.distance);
    assert_eq!(r.spread1[0], 0.0);
    assert!((r.lod[0] - 1.96 * 0.005).abs() < 1e-12);
    assert!(r.significant()[0]);
    // A NaN core point and one far from every point: NaN, not significant, zero counts.
    for i in [1, 2] {
        assert!(r.distance[i].is_nan() && r.lod[i].is_nan());
        assert_eq!((r.n1[i], r.n2[i]), (0, 0));
        assert!(!r.significant()[i]);
    }
    // Viewpoint orientation from below flips the sign.
    let down = m3c2(
        &ia,
        &ib,
        &core[..1],
        &params(Orientation::Viewpoint([1.0, 1.0, -10.0])),
        &NoProgress,
    )
    .unwrap();
    assert!((down.distance[0] + 0.25).abs() < 1e-12);
    // An empty epoch 2: every cylinder there is empty.
    let empty = KdIndex::new(&[]).unwrap();
    let e = m3c2(
        &ia,
        &empty,
        &core[..1],
        &params(Orientation::Up),
        &NoProgress,
    )
    .unwrap();
    assert!(e.distance[0].is_nan() && e.n2[0] == 0 && e.n1[0] > 0);
    // NaN points in an epoch are ignored: the same result as without them.
    let mut noisy = lifted.clone();
    noisy.extend([[f64::NAN, 1.0, 0.0], [1.0, f64::INFINITY, 0.0]]);
    let inb = KdIndex::new(&noisy).unwrap();
    let rn = m3c2(&ia, &inb, &core[..1], &params(Orientation::Up), &NoProgress).unwrap();
    assert_eq!((rn.distance[0], rn.n2[0]), (r.distance[0], r.n2[0]));
    // One point: no normal can be defined.
    let one = KdIndex::new(&[[1.0, 1.0, 0.0]]).unwrap();
    let o = m3c2(
        &one,
        &one,
        &core[..1],
        &params(Orientation::Up),
        &NoProgress,
    )
    .unwrap();
    assert!(o.distance[0].is_nan() && o.normals[0][0].is_nan());
    let mut bad = params(Orientation::Up);
    bad.cylinder_radius = 0.0;
    assert!(m3c2(&ia, &ib, &core, &bad, &NoProgress).is_err());
}

/// A brute-force M3C2 at one core point with a given normal: (distance, lod, s1, s2, n1, n2).
fn brute_cylinder(
    e1: &[[f64; 3]],
    e2: &[[f64; 3]],
    c: [f64; 3],
    n: [f64; 3],
    p: &M3c2Params,
) -> (f64, f64, f64, f64, usize, usize) {
    let half = p.max_distance.max(p.cylinder_radius);
    let proj = |e: &[[f64; 3]]| brute_projections(e, c, n, p.cylinder_radius, half);
    let stats = |t: &[f64]| {
        let m = t.iter().sum::<f64>() / t.len() as f64;
        if t.len() < 2 {
            return (m, f64::NAN);
        }
        let v = t.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (t.len() as f64 - 1.0);
        (m, v)
    };
    let (t1, t2) = (proj(e1), proj(e2));
    let ((m1, v1), (m2, v2)) = (stats(&t1), stats(&t2));
    let lod = 1.96 * ((v1 / t1.len() as f64 + v2 / t2.len() as f64).sqrt() + p.registration_error);
    (m2 - m1, lod, v1.sqrt(), v2.sqrt(), t1.len(), t2.len())
}

fn small_cloud(max: usize) -> impl Strategy<Value = Vec<[f64; 3]>> {
    prop::collection::vec(
        (0.0..4.0f64, 0.0..4.0f64, -0.3..0.3f64).prop_map(|(x, y, z)| [x, y, z]),
        0..max,
    )
}

/// Values equal, or both NaN, or (near a cylinder boundary) counts differing: then skip.
fn same(a: f64, b: f64) -> bool {
    (a.is_nan() && b.is_nan()) || (a - b).abs() <= 1e-9 * (1.0 + b.abs())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn c2c_equals_brute_force(a in small_cloud(60), b in small_cloud(60), cap in prop::option::of(0.05..2.0f64)) {
        let d = c2c(&a, &b, cap, &NoProgress).unwrap();
        for (i, p) in a.iter().enumerate() {
            let best = b.iter().map(|q| {
                ((p[0]-q[0]).powi(2) + (p[1]-q[1]).powi(2) + (p[2]-q[2]).powi(2)).sqrt()
            }).fold(f64::INFINITY, f64::min);
            let want = match cap {
                _ if b.is_empty() => f64::NAN,
                Some(m) if best >= m => m,
                _ => best,
            };
            prop_assert!(same(d[i], want), "point {i}: {} vs {want}", d[i]);
        }
    }

    /// Multi-scale normals and cylinders against brute force: per core point, every radius's
    /// neighbourhood (d < r over all points), its planarity, the first highest one > 0, its
    /// smallest eigenvector pointing up; then every cylinder point by point.
    #[test]
    fn m3c2_equals_brute_force_cylinders(
        a in small_cloud(150),
        b in small_cloud(150),
        radii in prop::collection::vec(0.3..1.6f64, 1..4),
        r in 0.2..1.0f64,
        half in 0.1..1.5f64,
    ) {
        let p = M3c2Params {
            normal_radii: NormalRadii::new(&radii).unwrap(),
            cylinder_radius: r,
            max_distance: half,
            registration_error: 0.01,
            orientation: Orientation::Up,
        };
        let core: Vec<[f64; 3]> = a.iter().step_by(7).copied().collect();
        let (ia, ib) = (KdIndex::new(&a).unwrap(), KdIndex::new(&b).unwrap());
        let res = m3c2(&ia, &ib, &core, &p, &NoProgress).unwrap();
        for (i, &c) in core.iter().enumerate() {
            let n = res.normals[i];
            let mut best: Option<(f64, [f64; 3], f64)> = None;
            for &nr in &radii {
                let hood: Vec<[f64; 3]> = a.iter().copied().filter(|q| {
                    (q[0]-c[0]).powi(2) + (q[1]-c[1]).powi(2) + (q[2]-c[2]).powi(2) < nr * nr
                }).collect();
                if let Some((v, vecs)) = pointd::algo::features::covariance_eigen(hood.iter().copied()) {
                    let planarity = (v[1] - v[0]) / v[2];
                    if planarity > best.map_or(0.0, |b| b.0) {
                        best = Some((planarity, vecs[0], nr));
                    }
                }
            }
            prop_assert_eq!(best.is_some(), n[0].is_finite());
            let Some((_, v, scale)) = best else {
                prop_assert!(res.distance[i].is_nan() && res.normal_scale[i].is_nan());
                continue;
            };
            prop_assert_eq!(res.normal_scale[i], scale);
            let dot = v[0]*n[0] + v[1]*n[1] + v[2]*n[2];
            prop_assert!((dot.abs() - 1.0).abs() < 1e-9 && n[2] >= 0.0);
            let (d, lod, s1, s2, n1, n2) = brute_cylinder(&a, &b, c, n, &p);
            prop_assert_eq!((res.n1[i] as usize, res.n2[i] as usize), (n1, n2));
            prop_assert!(same(res.distance[i], d), "{} vs {d}", res.distance[i]);
            prop_assert!(same(res.lod[i], lod), "{} vs {lod}", res.lod[i]);
            prop_assert!(same(res.spread1[i], s1) && same(res.spread2[i], s2), "spreads {} {} vs {s1} {s2}", res.spread1[i], res.spread2[i]);
        }
    }
}

/// Rz(deg) about `pivot`, then `shift`.
fn motion(deg: f64, pivot: [f64; 3], shift: [f64; 3]) -> [[f64; 4]; 4] {
    let (s, c) = deg.to_radians().sin_cos();
    let r = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
    let mut t = [[0.0; 4]; 4];
    for i in 0..3 {
        t[i][..3].copy_from_slice(&r[i]);
        let rp: f64 = (0..3).map(|k| r[i][k] * pivot[k]).sum();
        t[i][3] = pivot[i] - rp + shift[i];
    }
    t[3][3] = 1.0;
    t
}

fn inverse(t: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    let mut m = [[0.0; 4]; 4];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = t[j][i];
        }
        m[i][3] = -(0..3).map(|k| t[k][i] * t[k][3]).sum::<f64>();
    }
    m[3][3] = 1.0;
    m
}

fn icp_recovers(shift_to_utm: [f64; 3]) {
    let a: Vec<[f64; 3]> = load_positions("scenes/street_a.ply")
        .iter()
        .map(|p| {
            [
                p[0] + shift_to_utm[0],
                p[1] + shift_to_utm[1],
                p[2] + shift_to_utm[2],
            ]
        })
        .collect();
    let pivot = shared_origin(&[&a]);
    let truth = motion(5.0, pivot, [0.5, 0.0, 0.0]);
    let moved = apply(&a, &truth);
    let res = icp(
        &moved,
        &a,
        &IcpParams {
            max_correspondence: 3.0,
            max_iterations: 100,
            ..IcpParams::default()
        },
        &NoProgress,
    )
    .unwrap();
    let (deg, metres) = transform_difference(&res.transform, &inverse(&truth));
    assert!(
        deg < 0.01 && metres < 1e-3,
        "off by {deg}° and {metres} m: {res:?}"
    );
    // Translation error at the cloud itself (a rotation error far from the origin moves points).
    let back = apply(&moved, &res.transform);
    let worst = back
        .iter()
        .zip(&a)
        .map(|(p, q)| {
            ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
        })
        .fold(0.0, f64::max);
    assert!(worst < 1e-3, "worst point {worst} m");
    assert!(res.fitness > 0.99 && res.rmse < 1e-4, "{res:?}");
}

#[test]
fn icp_recovers_a_known_motion() {
    icp_recovers([0.0; 3]);
}

#[test]
fn icp_recovers_a_known_motion_at_utm_scale() {
    icp_recovers([500_000.0, 5_400_000.0, 250.0]);
}

#[test]
fn icp_rejects_bad_input() {
    let a = load_positions("scenes/street_a.ply");
    let p = IcpParams::default();
    assert!(icp(&a, &[], &p, &NoProgress).is_err());
    assert!(icp(&[[f64::NAN; 3]], &a, &p, &NoProgress).is_err());
    let bad = IcpParams {
        max_correspondence: 0.0,
        ..p
    };
    assert!(icp(&a, &a, &bad, &NoProgress).is_err());
    // Identical clouds: the identity, at once.
    let r = icp(&a, &a, &p, &NoProgress).unwrap();
    let (deg, m) = transform_difference(&r.transform, &pointd::algo::register::IDENTITY);
    assert!(deg < 1e-9 && m < 1e-9 && r.fitness == 1.0);
}
