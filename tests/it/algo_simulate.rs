//! Ray casting and the LiDAR simulator: primitive hits against closed forms, BVH against brute
//! force, and scans against geometry counted independently (ground residuals, a box's returns).

use pointd::algo::NoProgress;
use pointd::algo::raycast::{GROUND_ID, Ground, Hit, Scene, Shape, Terrain, V3};
use pointd::algo::simulate::{
    Materials, Pose, Scan, Sensor, intensity, lidar, random_cube, sensor_model,
};
use proptest::prelude::*;
use std::f64::consts::TAU;

fn norm(v: V3) -> V3 {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    [v[0] / n, v[1] / n, v[2] / n]
}

fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// A direction from two angles.
fn dir(theta: f64, phi: f64) -> V3 {
    [phi.cos() * theta.cos(), phi.cos() * theta.sin(), phi.sin()]
}

fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// A unit direction `tilt` radians away from the unit normal `n`, at angle `azimuth` around it.
/// Built inside the cone rather than filtered with `prop_assume`, so no case is ever rejected
/// (rejection made the run depend on luck: one CI run hit proptest's global reject limit).
fn off_normal(n: V3, tilt: f64, azimuth: f64) -> V3 {
    let helper = if n[0].abs() < 0.9 {
        [1.0, 0.0, 0.0]
    } else {
        [0.0, 1.0, 0.0]
    };
    let t1 = norm(cross(n, helper));
    let t2 = cross(n, t1);
    let (st, ct) = tilt.sin_cos();
    let (sa, ca) = azimuth.sin_cos();
    norm([
        ct * n[0] + st * (ca * t1[0] + sa * t2[0]),
        ct * n[1] + st * (ca * t1[1] + sa * t2[1]),
        ct * n[2] + st * (ca * t1[2] + sa * t2[2]),
    ])
}

/// Largest tilt from the normal the hit checks use: cos(1.47) > 0.1 keeps grazing rays out,
/// whose hit distance is ill-conditioned.
const MAX_TILT: f64 = 1.47;

/// Casts from `p + s v` back along -v, where `v` is `tilt` away from the outward normal `n` at
/// `p`: for a convex shape the first surface point on the way is `p` itself, at distance `s`.
fn check_first_hit(
    shape: Shape,
    p: V3,
    n: V3,
    (tilt, azimuth): (f64, f64),
    s: f64,
) -> Result<(), TestCaseError> {
    let v = off_normal(n, tilt, azimuth);
    prop_assert!(dot(v, n) > 0.1);
    let o = [p[0] + s * v[0], p[1] + s * v[1], p[2] + s * v[2]];
    let d = [-v[0], -v[1], -v[2]];
    let scene = Scene::new(vec![shape], None);
    let hit = scene.closest_hit(&o, &d, 0.0, 1e9);
    let Some(Hit { t, id, normal }) = hit else {
        return Err(TestCaseError::fail(format!(
            "no hit on {shape:?} from {o:?} towards {p:?}"
        )));
    };
    prop_assert_eq!(id, 0);
    prop_assert!((t - s).abs() <= 1e-9 * s.max(1.0), "t {} vs {}", t, s);
    prop_assert!(
        dot(normal, n) > 1.0 - 1e-9,
        "normal {:?} vs {:?}",
        normal,
        n
    );
    // Looking away from the shape finds nothing.
    prop_assert!(scene.closest_hit(&o, &v, 0.0, 1e9).is_none());
    // A range shorter than the distance finds nothing either.
    prop_assert!(scene.closest_hit(&o, &d, 0.0, s * 0.999).is_none());
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn sphere_hits_match_closed_form(
        c in prop::array::uniform3(-50.0f64..50.0), r in 0.05f64..10.0,
        th in 0.0f64..TAU, ph in -1.5f64..1.5, vt in 0.0f64..TAU, vp in 0.0f64..MAX_TILT, s in 0.1f64..80.0,
    ) {
        let n = dir(th, ph);
        let p = [c[0] + r * n[0], c[1] + r * n[1], c[2] + r * n[2]];
        check_first_hit(Shape::Sphere { center: c, radius: r }, p, n, (vp, vt), s)?;
    }

    #[test]
    fn yawed_box_hits_match_closed_form(
        c in prop::array::uniform3(-50.0f64..50.0), h in prop::array::uniform3(0.1f64..5.0),
        yaw in -3.2f64..3.2, face in 0usize..6, u in -0.99f64..0.99, w in -0.99f64..0.99,
        vt in 0.0f64..TAU, vp in 0.0f64..MAX_TILT, s in 0.1f64..80.0,
    ) {
        // A point on face `face` in the box frame, then rotated by yaw.
        let axis = face / 2;
        let sign = if face % 2 == 1 { 1.0 } else { -1.0 };
        let (a1, a2) = ((axis + 1) % 3, (axis + 2) % 3);
        let mut local = [0.0; 3];
        local[axis] = sign * h[axis];
        local[a1] = u * h[a1];
        local[a2] = w * h[a2];
        let mut ln = [0.0; 3];
        ln[axis] = sign;
        let rot = |q: V3| [yaw.cos() * q[0] - yaw.sin() * q[1], yaw.sin() * q[0] + yaw.cos() * q[1], q[2]];
        let lp = rot(local);
        let p = [c[0] + lp[0], c[1] + lp[1], c[2] + lp[2]];
        check_first_hit(Shape::Box { center: c, half: h, yaw }, p, rot(ln), (vp, vt), s)?;
    }

    #[test]
    fn cylinder_hits_match_closed_form(
        b in prop::array::uniform3(-50.0f64..50.0), r in 0.05f64..3.0, height in 0.1f64..10.0,
        side in 0usize..3, ang in 0.0f64..TAU, f in 0.01f64..0.99,
        vt in 0.0f64..TAU, vp in 0.0f64..MAX_TILT, s in 0.1f64..80.0,
    ) {
        let (p, n) = match side {
            0 => ([b[0] + r * ang.cos(), b[1] + r * ang.sin(), b[2] + f * height], [ang.cos(), ang.sin(), 0.0]),
            1 => ([b[0] + f * r * ang.cos(), b[1] + f * r * ang.sin(), b[2]], [0.0, 0.0, -1.0]),
            _ => ([b[0] + f * r * ang.cos(), b[1] + f * r * ang.sin(), b[2] + height], [0.0, 0.0, 1.0]),
        };
        check_first_hit(Shape::Cylinder { base: b, radius: r, height }, p, n, (vp, vt), s)?;
    }

    #[test]
    fn triangle_hits_match_closed_form(
        a in prop::array::uniform3(-20.0f64..20.0), bb in prop::array::uniform3(-20.0f64..20.0),
        cc in prop::array::uniform3(-20.0f64..20.0), u in 0.01f64..0.97, wf in 0.0f64..1.0,
        vt in 0.0f64..TAU, vp in 0.0f64..MAX_TILT, s in 0.1f64..80.0, flip in any::<bool>(),
    ) {
        // Inside the triangle with a margin: u, w > 0.01 and u + w < 0.99.
        let w = 0.01 + wf * (0.98 - u - 0.01);
        let e1 = [bb[0] - a[0], bb[1] - a[1], bb[2] - a[2]];
        let e2 = [cc[0] - a[0], cc[1] - a[1], cc[2] - a[2]];
        let cr = [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]];
        let area2 = dot(cr, cr).sqrt();
        prop_assume!(area2 > 1.0);
        let mut n = norm(cr);
        if flip { n = [-n[0], -n[1], -n[2]]; }
        let p = [a[0] + u * e1[0] + w * e2[0], a[1] + u * e1[1] + w * e2[1], a[2] + u * e1[2] + w * e2[2]];
        check_first_hit(Shape::Triangle { a, b: bb, c: cc }, p, n, (vp, vt), s)?;
    }

    #[test]
    fn bvh_equals_brute_force_on_random_scenes(seed in any::<u64>(), n in 0usize..60, terrain in any::<bool>()) {
        let mut rng = pointd::algo::spatial::SplitMix64(seed);
        let mut u = |lo: f64, hi: f64| lo + (hi - lo) * pointd::algo::raycast::unit(&mut rng);
        let mut shapes = Vec::new();
        for i in 0..n {
            let c = [u(-30.0, 30.0), u(-30.0, 30.0), u(0.0, 5.0)];
            shapes.push(match i % 4 {
                0 => Shape::Box { center: c, half: [u(0.1, 3.0), u(0.1, 3.0), u(0.1, 3.0)], yaw: u(-3.0, 3.0) },
                1 => Shape::Sphere { center: c, radius: u(0.1, 3.0) },
                2 => Shape::Cylinder { base: c, radius: u(0.05, 1.0), height: u(0.5, 8.0) },
                _ => Shape::Triangle { a: c, b: [c[0] + u(-3.0, 3.0), c[1] + u(-3.0, 3.0), c[2] + u(-3.0, 3.0)],
                                      c: [c[0] + u(-3.0, 3.0), c[1] + u(-3.0, 3.0), c[2] + u(-3.0, 3.0)] },
            });
        }
        let ground = Ground { z: 0.0, terrain: terrain.then(|| Terrain::new(0.4, 15.0, seed)) };
        let scene = Scene::new(shapes, Some(ground));
        for _ in 0..200 {
            let o = [u(-35.0, 35.0), u(-35.0, 35.0), u(1.0, 6.0)];
            let d = dir(u(0.0, TAU), u(-1.5, 1.5));
            let a = scene.closest_hit(&o, &d, 0.0, 200.0);
            let b = scene.closest_hit_brute(&o, &d, 0.0, 200.0);
            match (a, b) {
                (None, None) => {}
                (Some(a), Some(b)) => {
                    prop_assert!((a.t - b.t).abs() < 1e-9, "{:?} vs {:?}", a, b);
                    prop_assert_eq!(a.id, b.id);
                    prop_assert!(dot(a.normal, b.normal) > 1.0 - 1e-9);
                }
                (a, b) => prop_assert!(false, "bvh {:?} vs brute {:?}", a, b),
            }
        }
    }
}

#[test]
fn terrain_hits_lie_on_the_height_field() {
    let ground = Ground {
        z: 1.5,
        terrain: Some(Terrain::new(0.5, 12.0, 7)),
    };
    let scene = Scene::new(vec![], Some(ground));
    let mut hits = 0;
    for i in 0..2000 {
        let th = i as f64 * 0.0123;
        let ph = -0.02 - (i % 97) as f64 * 0.015;
        let o = [3.0, -2.0, 3.5];
        let d = dir(th, ph);
        if let Some(h) = scene.closest_hit(&o, &d, 0.0, 500.0) {
            hits += 1;
            assert_eq!(h.id, GROUND_ID);
            let p = [o[0] + h.t * d[0], o[1] + h.t * d[1], o[2] + h.t * d[2]];
            assert!((p[2] - ground.height(p[0], p[1])).abs() < 1e-7, "{p:?}");
            assert!(
                h.normal[2] > 0.8,
                "gentle terrain has near-vertical normals"
            );
        }
    }
    assert!(hits > 1900, "{hits} of 2000 downward rays hit");
    // The terrain really is not flat.
    let t = Terrain::new(0.5, 12.0, 7);
    let spread = (0..100)
        .map(|i| t.height(i as f64, 0.3 * i as f64))
        .fold(0.0f64, |m, h| m.max(h.abs()));
    assert!(spread > 0.15 && spread <= 0.5, "{spread}");
}

fn vlp16(res: f64, noise: f64, dropout: f64) -> Sensor {
    let m = sensor_model("vlp16").unwrap();
    Sensor {
        elevations_deg: m.elevations_deg,
        azimuth_steps: (360.0 / res).round() as usize,
        min_range: m.min_range,
        max_range: m.max_range,
        range_noise_std: noise,
        dropout,
    }
}

fn scan(scene: &Scene, sensor: &Sensor, poses: &[Pose], seed: u64) -> Scan {
    let materials = Materials {
        shapes: vec![0.5; scene.shapes().len()],
        ground: 0.2,
    };
    lidar(scene, &materials, sensor, poses, seed, &NoProgress).unwrap()
}

const POSE: Pose = Pose {
    position: [0.0, 0.0, 1.8],
    yaw_deg: 0.0,
};

#[test]
fn presets_have_the_published_tables() {
    let v = sensor_model("vlp16").unwrap().elevations_deg;
    assert_eq!(v.len(), 16);
    assert!((v[0] + 15.0).abs() < 1e-12 && (v[15] - 15.0).abs() < 1e-12);
    assert!(v.windows(2).all(|w| (w[1] - w[0] - 2.0).abs() < 1e-12));
    let h = sensor_model("hdl32").unwrap().elevations_deg;
    assert_eq!(h.len(), 32);
    assert!((h[0] + 30.67).abs() < 1e-9 && (h[31] - 10.663_333).abs() < 1e-3);
    let h64 = sensor_model("hdl64").unwrap().elevations_deg;
    assert_eq!(h64.len(), 64);
    assert!((h64[0] + 24.33).abs() < 1e-9 && (h64[63] - 2.0).abs() < 1e-9);
    assert!(h64.windows(2).all(|w| w[1] > w[0]));
    for (name, n) in [("os1-64", 64), ("os1-128", 128)] {
        let e = sensor_model(name).unwrap().elevations_deg;
        assert_eq!(e.len(), n);
        assert!((e[0] + 22.5).abs() < 1e-12 && (e[n - 1] - 22.5).abs() < 1e-12);
    }
    assert!(sensor_model("vlp32").is_none());
}

#[test]
fn flat_ground_returns_lie_on_the_plane_within_the_noise() {
    let scene = Scene::new(
        vec![],
        Some(Ground {
            z: 0.0,
            terrain: None,
        }),
    );
    let sigma = 0.02;
    let s = scan(&scene, &vlp16(0.4, sigma, 0.0), &[POSE], 3);
    // 7 of the 8 downward beams reach the plane within 100 m (the one at -1° would at 103 m).
    assert!(s.stats.returns > 6 * 900, "{:?}", s.stats);
    let mut worst: f64 = 0.0;
    let mut sum2 = 0.0;
    for (p, ring) in s.positions.iter().zip(&s.ring) {
        assert!(*ring < 8, "an upward beam hit the ground");
        worst = worst.max(p[2].abs());
        sum2 += p[2] * p[2];
    }
    assert!(worst <= 5.0 * sigma, "z residual {worst}");
    let rms = (sum2 / s.positions.len() as f64).sqrt();
    // z error = range noise × sin(elevation), so well under σ but not zero.
    assert!(rms > 0.05 * sigma && rms < sigma, "rms {rms}");
    // Without noise they lie exactly on it.
    let exact = scan(&scene, &vlp16(0.4, 0.0, 0.0), &[POSE], 3);
    assert!(exact.positions.iter().all(|p| p[2].abs() < 1e-9));
    assert_eq!(exact.stats.returns, s.stats.returns + s.stats.out_of_window);
}

#[test]
fn box_ten_metres_away_gives_the_counted_vlp16_returns() {
    // The front face x = 10 spans y in ±1.025 and z in [0.25, 1.75]; the sensor at z = 1 sees only
    // that face. Expected: the (beam, azimuth) pairs whose ray meets the face rectangle.
    let (w, z0, z1, h) = (1.025, 0.25, 1.75, 1.0);
    let scene = Scene::new(
        vec![Shape::Box {
            center: [11.0, 0.0, 1.0],
            half: [1.0, w, 0.75],
            yaw: 0.0,
        }],
        None,
    );
    let sensor = vlp16(0.2, 0.0, 0.0);
    let mut expected = 0;
    for e in &sensor.elevations_deg {
        for k in 0..sensor.azimuth_steps {
            let a = (k as f64 * 0.2).to_radians();
            if a.cos() <= 0.0 {
                continue;
            }
            let y = 10.0 * a.tan();
            let z = h + 10.0 * e.to_radians().tan() / a.cos();
            if y.abs() <= w && (z0..=z1).contains(&z) {
                expected += 1;
            }
        }
    }
    assert!(expected > 100, "{expected}");
    let pose = Pose {
        position: [0.0, 0.0, h],
        yaw_deg: 0.0,
    };
    let s = scan(&scene, &sensor, &[pose], 1);
    assert_eq!(s.stats.returns, expected as u64);
    assert_eq!(s.stats.rays, 16 * 1800);
    for (p, r) in s.positions.iter().zip(&s.range) {
        assert!((p[0] - 10.0).abs() < 1e-9, "{p:?}");
        let d = (p[0] * p[0] + p[1] * p[1] + (p[2] - h).powi(2)).sqrt();
        assert!((d - *r as f64).abs() < 1e-5);
    }
    // Yawing the box by 90° about its centre swaps its footprint: the face is now 1.025 m away
    // from the centre instead of 1.
    let turned = Scene::new(
        vec![Shape::Box {
            center: [11.0, 0.0, 1.0],
            half: [1.0, w, 0.75],
            yaw: std::f64::consts::FRAC_PI_2,
        }],
        None,
    );
    let t = scan(&turned, &sensor, &[pose], 1);
    assert!(t.positions.iter().all(|p| (p[0] - 9.975).abs() < 1e-9));
}

#[test]
fn same_seed_same_scan_any_thread_count_and_other_seed_other_noise() {
    let scene = Scene::new(
        vec![
            Shape::Box {
                center: [8.0, 2.0, 0.8],
                half: [2.0, 0.9, 0.8],
                yaw: 0.3,
            },
            Shape::Cylinder {
                base: [4.0, -3.0, 0.0],
                radius: 0.2,
                height: 5.0,
            },
        ],
        Some(Ground {
            z: 0.0,
            terrain: Some(Terrain::new(0.2, 20.0, 1)),
        }),
    );
    let sensor = vlp16(0.4, 0.02, 0.1);
    let poses = [
        POSE,
        Pose {
            position: [2.0, 0.5, 1.8],
            yaw_deg: 10.0,
        },
    ];
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let three = rayon::ThreadPoolBuilder::new()
        .num_threads(3)
        .build()
        .unwrap();
    let a = one.install(|| scan(&scene, &sensor, &poses, 42));
    let b = three.install(|| scan(&scene, &sensor, &poses, 42));
    assert_eq!(a, b);
    let c = scan(&scene, &sensor, &poses, 43);
    assert_ne!(a.range, c.range);
    assert_eq!(a.stats.rays, c.stats.rays);
    assert_eq!(
        a.frame.iter().filter(|&&f| f == 1).count() as u64,
        a.stats.returns_per_frame[1]
    );
}

#[test]
fn dropout_loses_the_expected_fraction() {
    let scene = Scene::new(
        vec![],
        Some(Ground {
            z: 0.0,
            terrain: None,
        }),
    );
    let p = 0.3;
    let s = scan(&scene, &vlp16(0.1, 0.0, p), &[POSE], 9);
    let would = (s.stats.returns + s.stats.dropouts) as f64;
    let frac = s.stats.dropouts as f64 / would;
    let sd = (p * (1.0 - p) / would).sqrt();
    assert!((frac - p).abs() < 4.0 * sd, "{frac} vs {p} (sd {sd})");
    let none = scan(&scene, &vlp16(0.1, 0.0, 0.0), &[POSE], 9);
    assert_eq!(none.stats.dropouts, 0);
    assert_eq!(none.stats.returns as f64, would);
}

#[test]
fn returns_stay_within_min_and_max_range() {
    let scene = Scene::new(
        vec![Shape::Sphere {
            center: [0.6, 0.0, 1.8],
            radius: 0.2,
        }],
        Some(Ground {
            z: 0.0,
            terrain: None,
        }),
    );
    let mut sensor = vlp16(0.5, 0.01, 0.0);
    let all = scan(&scene, &sensor, &[POSE], 5);
    sensor.min_range = 1.0;
    sensor.max_range = 12.0;
    let s = scan(&scene, &sensor, &[POSE], 5);
    assert!(s.stats.returns > 0 && s.stats.returns < all.stats.returns);
    for (p, r) in s.positions.iter().zip(&s.range) {
        let d = (p[0] * p[0] + p[1] * p[1] + (p[2] - 1.8).powi(2)).sqrt();
        assert!((1.0..=12.0).contains(&d), "{d}");
        assert!((1.0..=12.0).contains(&(*r as f64)));
    }
    // The sphere 0.4 m away blocks the beams behind it: none of them reaches the ground.
    assert!(
        s.positions
            .iter()
            .all(|p| p[0] < 0.0 || p[1].abs() > 0.05 || p[2] > 1.0)
    );
}

#[test]
fn intensity_follows_the_documented_model() {
    assert!((intensity(0.5, 1.0, 5.0) - 0.5).abs() < 1e-12);
    assert!((intensity(0.5, -0.5, 10.0) - 0.25).abs() < 1e-12);
    assert!((intensity(0.8, 1.0, 20.0) - 0.2).abs() < 1e-12);
    let scene = Scene::new(
        vec![],
        Some(Ground {
            z: 0.0,
            terrain: None,
        }),
    );
    let s = scan(&scene, &vlp16(1.0, 0.0, 0.0), &[POSE], 5);
    for ((p, i), r) in s.positions.iter().zip(&s.intensity).zip(&s.range) {
        let cos = 1.8 / *r as f64;
        assert!(
            (*i as f64 - intensity(0.2, cos, *r as f64)).abs() < 1e-6,
            "{p:?}"
        );
    }
}

#[test]
fn random_cube_is_uniform_with_the_count_asked_for() {
    let pts = random_cube(20_000, 10.0, 11);
    assert_eq!(pts.len(), 20_000);
    assert_eq!(pts, random_cube(20_000, 10.0, 11));
    assert_ne!(pts, random_cube(20_000, 10.0, 12));
    for k in 0..3 {
        let v: Vec<f64> = pts.iter().map(|p| p[k]).collect();
        assert!(v.iter().all(|x| (0.0..10.0).contains(x)));
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64;
        // Uniform on [0, 10): mean 5 (sd of the mean 0.02), variance 100/12.
        assert!((mean - 5.0).abs() < 0.1, "{mean}");
        assert!((var - 100.0 / 12.0).abs() < 0.25, "{var}");
        // Kolmogorov–Smirnov against the uniform CDF (critical value 1.63/sqrt(n) at 1%).
        let mut s = v.clone();
        s.sort_by(f64::total_cmp);
        let n = s.len() as f64;
        let ks = s
            .iter()
            .enumerate()
            .map(|(i, x)| {
                ((i + 1) as f64 / n - x / 10.0)
                    .abs()
                    .max((x / 10.0 - i as f64 / n).abs())
            })
            .fold(0.0, f64::max);
        assert!(ks < 1.63 / n.sqrt(), "KS {ks}");
    }
    assert!(random_cube(0, 10.0, 1).is_empty());
}

#[test]
fn utm_scale_scenes_keep_millimetre_precision() {
    let off = [500_000.0, 5_400_000.0, 300.0];
    let scene = Scene::new(
        vec![Shape::Box {
            center: [off[0] + 11.0, off[1], off[2] + 1.0],
            half: [1.0, 1.025, 0.75],
            yaw: 0.0,
        }],
        None,
    );
    let pose = Pose {
        position: [off[0], off[1], off[2] + 1.0],
        yaw_deg: 0.0,
    };
    let s = scan(&scene, &vlp16(0.2, 0.0, 0.0), &[pose], 1);
    assert!(s.stats.returns > 100);
    assert!(
        s.positions
            .iter()
            .all(|p| (p[0] - off[0] - 10.0).abs() < 1e-6)
    );
}

#[test]
fn empty_scene_misses_everything() {
    let scene = Scene::new(vec![], None);
    let s = scan(&scene, &vlp16(1.0, 0.01, 0.0), &[POSE], 1);
    assert_eq!(s.stats.returns, 0);
    assert_eq!(s.stats.misses, s.stats.rays);
}

#[test]
fn mesh_ply_round_trips_through_the_reader() {
    use pointd::cloud::TriMesh;
    use pointd::io::ply::{Encoding, read_mesh, write_mesh};
    let mesh = TriMesh {
        vertices: vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
        ],
        triangles: vec![[0, 1, 2], [0, 1, 3], [1, 2, 3]],
        vertex_normals: Some(vec![[0.0, 0.0, 1.0]; 4]),
    };
    for enc in [
        Encoding::Ascii,
        Encoding::BinaryLittleEndian,
        Encoding::BinaryBigEndian,
    ] {
        let mut bytes = Vec::new();
        write_mesh(&mesh, enc, &mut bytes).unwrap();
        let back = read_mesh(&bytes, u64::MAX).unwrap();
        assert_eq!(back.vertices, mesh.vertices);
        assert_eq!(back.triangles, mesh.triangles);
    }
    // Quads are fanned; an index past the vertices is an error, not a panic.
    let quad = b"ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n";
    assert_eq!(
        read_mesh(quad, u64::MAX).unwrap().triangles,
        vec![[0, 1, 2], [0, 2, 3]]
    );
    let bad = String::from_utf8_lossy(quad).replace("4 0 1 2 3", "3 0 1 9");
    assert!(read_mesh(bad.as_bytes(), u64::MAX).is_err());
    assert!(read_mesh(b"not a ply", u64::MAX).is_err());
}

#[test]
fn moving_one_box_changes_only_the_returns_in_its_sector() {
    // Per-ray random streams: with the same seed every beam that touches neither box position
    // returns the very same point, so change detection sees only the moved object (and its shadow).
    let scene_with = |x: f64| {
        Scene::new(
            vec![
                Shape::Box {
                    center: [x, 5.0, 0.8],
                    half: [2.25, 0.9, 0.8],
                    yaw: 0.0,
                },
                Shape::Cylinder {
                    base: [-6.0, -4.0, 0.0],
                    radius: 0.2,
                    height: 6.0,
                },
            ],
            Some(Ground {
                z: 0.0,
                terrain: Some(Terrain::new(0.2, 20.0, 4)),
            }),
        )
    };
    let sensor = vlp16(0.4, 0.02, 0.05);
    let a = scan(&scene_with(8.0), &sensor, &[POSE], 77);
    let b = scan(&scene_with(11.0), &sensor, &[POSE], 77);
    let key = |p: &V3| p.map(f64::to_bits);
    let in_b: std::collections::HashSet<_> = b.positions.iter().map(key).collect();
    let changed: Vec<&V3> = a
        .positions
        .iter()
        .filter(|p| !in_b.contains(&key(p)))
        .collect();
    assert!(changed.len() > 50, "{}", changed.len());
    assert!(changed.len() * 10 < a.positions.len());
    // Both box positions lie within azimuths atan2(5 ± 0.9, 5.75 .. 13.25).
    let (lo, hi) = ((4.1f64).atan2(13.25), (5.9f64).atan2(5.75));
    for p in changed {
        let az = p[1].atan2(p[0]);
        assert!(
            az >= lo - 1e-3 && az <= hi + 1e-3,
            "{p:?} at {az} outside [{lo}, {hi}]"
        );
    }
}
