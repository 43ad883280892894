//! tests: algo_register — ICP (point-to-point, point-to-plane, generalized) against Open3D 0.20
//! fixtures, brute-force correspondences, rigid equivariance, UTM and edge cases; the transform
//! algebra (composition, inverse, UTM precision) and normalize.

use pointd::algo::NoProgress;
use pointd::algo::register::{
    Cloud, Estimation, IDENTITY, RegisterParams, Registration, Transform, apply, compose, register,
};
use proptest::prelude::*;

use crate::common::{data, load_ply};

fn fixture() -> serde_json::Value {
    let p = data("fixtures/register/open3d_icp.json");
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn matrix<const N: usize>(v: &serde_json::Value) -> [[f64; N]; N] {
    std::array::from_fn(|i| std::array::from_fn(|j| v[i][j].as_f64().unwrap()))
}

fn estimation(name: &str) -> Estimation {
    serde_json::from_value(serde_json::json!(name)).unwrap()
}

fn max_diff<const N: usize>(a: &[[f64; N]; N], b: &[[f64; N]; N]) -> f64 {
    (0..N)
        .flat_map(|i| (0..N).map(move |j| (a[i][j] - b[i][j]).abs()))
        .fold(0.0, f64::max)
}

struct Pair {
    source: pointd::cloud::PointCloud,
    target: pointd::cloud::PointCloud,
}

fn pair(name: &str) -> Pair {
    Pair {
        source: load_ply(&format!("fixtures/register/{name}_source.ply")),
        target: load_ply(&format!("fixtures/register/{name}_target.ply")),
    }
}

fn params_of(case: &serde_json::Value) -> RegisterParams {
    RegisterParams {
        estimation: estimation(case["estimation"].as_str().unwrap()),
        max_correspondence: case["maxCorrespondence"].as_f64().unwrap(),
        initial: matrix(&case["initial"]),
        max_iterations: case["maxIterations"].as_u64().unwrap() as usize,
        ..RegisterParams::default()
    }
}

fn run_case(p: &Pair, params: &RegisterParams, with_normals: bool) -> Registration {
    let (sn, tn) = (p.source.normals(), p.target.normals());
    let pick = |n: &Option<Vec<[f64; 3]>>| if with_normals { n.clone() } else { None };
    let (sn, tn) = (pick(&sn), pick(&tn));
    register(
        Cloud {
            positions: &p.source.positions,
            normals: sn.as_deref(),
        },
        Cloud {
            positions: &p.target.positions,
            normals: tn.as_deref(),
        },
        params,
        &NoProgress,
    )
    .unwrap()
}

fn assert_matches_open3d(label: &str, r: &Registration, case: &serde_json::Value) {
    let t: Transform = matrix(&case["transform"]);
    let dt = max_diff(&r.transform, &t);
    assert!(
        dt <= 1e-6,
        "{label}: transform off by {dt}: {:?} vs {t:?}",
        r.transform
    );
    let df = (r.fitness - case["fitness"].as_f64().unwrap()).abs();
    let dr = (r.inlier_rmse - case["inlierRmse"].as_f64().unwrap()).abs();
    assert!(
        df <= 1e-6 && dr <= 1e-6,
        "{label}: fitness off by {df}, rmse by {dr}"
    );
    assert_eq!(
        r.correspondences as u64,
        case["correspondences"].as_u64().unwrap(),
        "{label}"
    );
}

#[test]
fn icp_matches_open3d_on_every_fixture_case() {
    let doc = fixture();
    let pairs = [("cow", pair("cow")), ("room", pair("room"))];
    for case in doc["cases"].as_array().unwrap() {
        let name = case["pair"].as_str().unwrap();
        let p = &pairs.iter().find(|(n, _)| *n == name).unwrap().1;
        let label = format!(
            "{name} {} ({} iterations)",
            case["estimation"], case["maxIterations"]
        );
        let r = run_case(p, &params_of(case), true);
        assert_matches_open3d(&label, &r, case);
        // The fixture's count is the fewest Open3D `max_iteration` that gives its result within
        // 1e-12, one short when the last update was smaller than that.
        let theirs = case["iterations"].as_u64().unwrap() as usize;
        assert!(
            r.iterations == theirs || r.iterations == theirs + 1,
            "{label}: {} iterations, Open3D {theirs}",
            r.iterations
        );
        let info: [[f64; 6]; 6] = matrix(&case["informationMatrix"]);
        let scale = info.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
        let di = max_diff(&r.information, &info);
        assert!(
            di <= 1e-9 * scale,
            "{label}: information off by {di} (scale {scale})"
        );
    }
}

#[test]
fn point_to_plane_estimates_normals_as_open3d_does() {
    // The fixtures' normals are Open3D's estimate_normals(KNN 30): estimating them here instead
    // lands on the same result, since point-to-plane ICP ignores the sign of a normal.
    let doc = fixture();
    for case in doc["cases"].as_array().unwrap() {
        if case["estimation"] != "pointToPlane" {
            continue;
        }
        let p = pair(case["pair"].as_str().unwrap());
        let r = run_case(&p, &params_of(case), false);
        assert_matches_open3d(&format!("{} estimated normals", case["pair"]), &r, case);
    }
}

fn shifted(points: &[[f64; 3]], by: [f64; 3]) -> Vec<[f64; 3]> {
    points
        .iter()
        .map(|p| [p[0] + by[0], p[1] + by[1], p[2] + by[2]])
        .collect()
}

fn translation(by: [f64; 3]) -> Transform {
    let mut t = IDENTITY;
    for i in 0..3 {
        t[i][3] = by[i];
    }
    t
}

#[test]
fn icp_at_utm_scale_lands_where_it_does_at_the_origin() {
    let utm = [500_000.0, 5_400_000.0, 250.0];
    let back = translation([-utm[0], -utm[1], -utm[2]]);
    let p = pair("cow");
    for est in [
        Estimation::PointToPoint,
        Estimation::PointToPlane,
        Estimation::Generalized,
    ] {
        let params = RegisterParams {
            estimation: est,
            max_correspondence: 0.2,
            ..RegisterParams::default()
        };
        let local = run_case(&p, &params, true);
        let (s, t) = (
            shifted(&p.source.positions, utm),
            shifted(&p.target.positions, utm),
        );
        let (sn, tn) = (p.source.normals(), p.target.normals());
        let far = register(
            Cloud {
                positions: &s,
                normals: sn.as_deref(),
            },
            Cloud {
                positions: &t,
                normals: tn.as_deref(),
            },
            &params,
            &NoProgress,
        )
        .unwrap();
        // The UTM transform, moved back to the origin, moves the source where the local one does.
        let far_local = compose(&back, &compose(&far.transform, &translation(utm)));
        let a = apply(&p.source.positions, &local.transform);
        let b = apply(&p.source.positions, &far_local);
        let worst = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (0..3).map(|k| (x[k] - y[k]).powi(2)).sum::<f64>().sqrt())
            .fold(0.0, f64::max);
        assert!(worst < 1e-4, "{est:?}: points differ by up to {worst} m");
        assert!((far.fitness - local.fitness).abs() < 1e-6, "{est:?}");
        assert!(
            (far.inlier_rmse - local.inlier_rmse).abs() < 1e-6,
            "{est:?}"
        );
    }
}

/// Rz(deg) then `shift`.
fn rz(deg: f64, shift: [f64; 3]) -> Transform {
    let (s, c) = deg.to_radians().sin_cos();
    [
        [c, -s, 0.0, shift[0]],
        [s, c, 0.0, shift[1]],
        [0.0, 0.0, 1.0, shift[2]],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

fn reg(source: &[[f64; 3]], target: &[[f64; 3]], params: &RegisterParams) -> Registration {
    register(
        Cloud::bare(source),
        Cloud::bare(target),
        params,
        &NoProgress,
    )
    .unwrap()
}

#[test]
fn register_edge_cases() {
    let cow = load_ply("ply/cow.ply").positions;
    let p = RegisterParams {
        max_correspondence: 0.2,
        ..RegisterParams::default()
    };
    // Empty or all-NaN inputs are refused, not panicked on.
    for (s, t) in [
        (&cow[..], &[][..]),
        (&[][..], &cow[..]),
        (&[[f64::NAN; 3]][..], &cow[..]),
    ] {
        let e = register(Cloud::bare(s), Cloud::bare(t), &p, &NoProgress);
        assert!(e.is_err(), "{e:?}");
    }
    // Bad params name their field.
    for bad in [
        RegisterParams {
            max_correspondence: 0.0,
            ..p
        },
        RegisterParams {
            relative_rmse: f64::NAN,
            ..p
        },
        RegisterParams { epsilon: -1.0, ..p },
        RegisterParams {
            normal_neighbors: Some(2),
            ..p
        },
    ] {
        assert!(matches!(
            register(Cloud::bare(&cow), Cloud::bare(&cow), &bad, &NoProgress),
            Err(pointd::algo::AlgoError::InvalidParam { .. })
        ));
    }
    // One point onto one point: point-to-point finds the translation.
    let r = reg(&[[1.0, 2.0, 3.0]], &[[1.1, 2.0, 3.0]], &p);
    assert!((r.transform[0][3] - 0.1).abs() < 1e-12, "{r:?}");
    assert_eq!((r.fitness, r.correspondences), (1.0, 1));
    // Point-to-plane cannot solve with fewer than 6 correspondences: it stops, unconverged.
    let pl = RegisterParams {
        estimation: Estimation::PointToPlane,
        ..p
    };
    let r = reg(&[[1.0, 2.0, 3.0]], &[[1.1, 2.0, 3.0]], &pl);
    assert_eq!(
        (r.iterations, r.converged, r.transform),
        (0, false, IDENTITY)
    );
    // Nothing within reach: fitness 0, the initial transform kept.
    let far = shifted(&cow, [10.0, 0.0, 0.0]);
    for est in [
        Estimation::PointToPoint,
        Estimation::PointToPlane,
        Estimation::Generalized,
    ] {
        let r = reg(
            &far,
            &cow,
            &RegisterParams {
                estimation: est,
                ..p
            },
        );
        assert_eq!(
            (r.fitness, r.inlier_rmse, r.correspondences, r.transform),
            (0.0, 0.0, 0, IDENTITY)
        );
    }
    // NaN source points take no part: fitness counts finite points only.
    let mut with_nan = cow.clone();
    with_nan.extend([[f64::NAN; 3]; 100]);
    let a = reg(&with_nan, &cow, &p);
    assert_eq!(a.fitness, 1.0);
    assert!(max_diff(&a.transform, &IDENTITY) < 1e-12, "{a:?}");
    // Duplicated points: the same alignment as without them, every duplicate matched.
    let mut dup = cow.clone();
    dup.extend_from_slice(&cow);
    let moved = apply(&dup, &rz(3.0, [0.02, 0.0, 0.0]));
    let single = reg(&moved[..cow.len()], &cow, &p);
    let double = reg(&moved, &cow, &p);
    assert!(max_diff(&single.transform, &double.transform) < 1e-9);
    assert_eq!(double.correspondences, 2 * single.correspondences);
    // maxIterations 0 evaluates the initial transform (Open3D's evaluate_registration).
    let init = rz(-3.0, [0.0; 3]);
    let r = reg(
        &moved,
        &cow,
        &RegisterParams {
            max_iterations: 0,
            initial: init,
            ..p
        },
    );
    assert_eq!((r.iterations, r.transform), (0, init));
}

/// A small random cloud on a bumpy sheet, so every estimation is well posed.
fn sheet(max: usize) -> impl Strategy<Value = Vec<[f64; 3]>> {
    prop::collection::vec((0.0..1.0f64, 0.0..1.0f64, -0.05..0.05f64), 12..max).prop_map(|v| {
        v.into_iter()
            .map(|(x, y, e)| [x, y, 0.2 * (3.0 * x).sin() * (2.0 * y).cos() + e])
            .collect()
    })
}

fn brute_nearest(p: &[f64; 3], target: &[[f64; 3]]) -> (usize, f64) {
    target
        .iter()
        .enumerate()
        .map(|(i, q)| (i, (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>()))
        .fold((0, f64::INFINITY), |a, b| if b.1 < a.1 { b } else { a })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// With no iteration, fitness, RMSE, correspondences and the information matrix are those of
    /// brute-force nearest neighbours within the bound.
    #[test]
    fn evaluation_equals_brute_force(
        s in sheet(60), t in sheet(60), deg in -10.0..10.0f64,
        dx in -0.1..0.1f64, bound in 0.02..0.5f64,
    ) {
        let init = rz(deg, [dx, 0.0, 0.0]);
        let r = reg(&s, &t, &RegisterParams { max_correspondence: bound, initial: init, max_iterations: 0, ..RegisterParams::default() });
        let moved = apply(&s, &init);
        let mut n = 0usize;
        let mut err2 = 0.0;
        let mut info = [[0.0f64; 6]; 6];
        for p in &moved {
            let (i, d2) = brute_nearest(p, &t);
            if d2 < bound * bound {
                n += 1;
                err2 += d2;
                let [x, y, z] = t[i];
                for g in [[0.0, z, -y, 1.0, 0.0, 0.0], [-z, 0.0, x, 0.0, 1.0, 0.0], [y, -x, 0.0, 0.0, 0.0, 1.0]] {
                    for a in 0..6 { for b in 0..6 { info[a][b] += g[a] * g[b]; } }
                }
            }
        }
        prop_assert_eq!(r.correspondences, n);
        prop_assert!((r.fitness - n as f64 / s.len() as f64).abs() < 1e-12);
        let rmse = if n == 0 { 0.0 } else { (err2 / n as f64).sqrt() };
        prop_assert!((r.inlier_rmse - rmse).abs() < 1e-9);
        prop_assert!(max_diff(&r.information, &info) < 1e-9);
    }

    /// Point-to-point ICP is rigidly equivariant: moving both clouds by one rigid motion M moves
    /// the result to M·T·M⁻¹. (The linearised estimations are not, in Open3D either: their step
    /// depends on the pivot and on the Euler-angle parametrisation.)
    #[test]
    fn point_to_point_is_rigidly_equivariant(
        t in sheet(80), deg in -8.0..8.0f64, dx in -0.05..0.05f64,
        mdeg in -180.0..180.0f64, mx in -5.0..5.0f64,
    ) {
        let est = Estimation::PointToPoint;
        let s = apply(&t, &rz(deg, [dx, 0.01, 0.0]));
        let p = RegisterParams { estimation: est, max_correspondence: 0.3, ..RegisterParams::default() };
        let base = reg(&s, &t, &p);
        let m = rz(mdeg, [mx, 1.0, 0.5]);
        let m_inv = pointd::algo::transform::inverse(&m).unwrap();
        let moved = reg(&apply(&s, &m), &apply(&t, &m), &p);
        let expect = compose(&m, &compose(&base.transform, &m_inv));
        // Compared through the points they move (a matrix entry scales with the distance to the origin).
        let a = apply(&apply(&s, &m), &moved.transform);
        let b = apply(&apply(&s, &m), &expect);
        let worst = a.iter().zip(&b).map(|(x, y)| (0..3).map(|k| (x[k] - y[k]).abs()).fold(0.0, f64::max)).fold(0.0, f64::max);
        prop_assert!(worst < 1e-6 || base.correspondences != moved.correspondences, "{est:?}: {worst}");
        prop_assert!((moved.fitness - base.fitness).abs() < 1e-9);
    }
}

// The transform algebra and normalize (algo::transform).

use pointd::algo::transform::{
    CentreOf, Fit, NormalizeMode, apply_cloud, centroid, check_affine, inverse, is_rigid,
    normalize_transform,
};

const UTM: [f64; 3] = [500_000.0, 5_400_000.0, 250.0];

/// Rotation from Euler angles (radians), then `shift`; times `scale` when not rigid.
fn affine(a: [f64; 3], shift: [f64; 3], scale: [f64; 3]) -> Transform {
    let r = nalgebra::Rotation3::from_euler_angles(a[0], a[1], a[2]);
    let mut t = IDENTITY;
    for i in 0..3 {
        for j in 0..3 {
            t[i][j] = r[(i, j)] * scale[j];
        }
        t[i][3] = shift[i];
    }
    t
}

fn moved(points: &[[f64; 3]], t: &Transform) -> Vec<[f64; 3]> {
    let mut p = points.to_vec();
    apply_cloud(&mut p, None, t);
    p
}

fn worst_abs(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (0..3).map(|k| (x[k] - y[k]).abs()).fold(0.0, f64::max))
        .fold(0.0, f64::max)
}

fn utm_cloud(max: usize) -> impl Strategy<Value = Vec<[f64; 3]>> {
    prop::collection::vec((-50.0..50.0f64, -50.0..50.0f64, -5.0..5.0f64), 1..max).prop_map(|v| {
        v.into_iter()
            .map(|(x, y, z)| [UTM[0] + x, UTM[1] + y, UTM[2] + z])
            .collect()
    })
}

fn angles() -> impl Strategy<Value = [f64; 3]> {
    [-3.1..3.1f64, -1.5..1.5f64, -3.1..3.1f64]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// Applying a·b is applying b then a; applying T then T⁻¹ gives the input back to ≤ 0.1 mm
    /// at UTM scale (rigid motions and scaled ones, translations of UTM size).
    #[test]
    fn transform_composition_and_inverse_at_utm(
        pts in utm_cloud(40), a in angles(), b in angles(),
        sa in [0.2..5.0f64, 0.2..5.0f64, 0.2..5.0f64], rigid in any::<bool>(),
        sh in [-1e3..1e3f64, -1e3..1e3f64, -10.0..10.0f64],
    ) {
        let scale = if rigid { [1.0; 3] } else { sa };
        // A motion taking the UTM cloud around the UTM origin, as a survey re-projection does.
        let ta = affine(a, [UTM[0] + sh[0], UTM[1] + sh[1], sh[2]], scale);
        let tb = compose(&affine(b, sh, [1.0; 3]), &translation([-UTM[0], -UTM[1], -UTM[2]]));
        prop_assert!(check_affine(&ta).is_ok() && check_affine(&tb).is_ok());
        prop_assert_eq!(is_rigid(&ta, 1e-9), rigid);
        let two_steps = moved(&moved(&pts, &tb), &ta);
        let one_step = moved(&pts, &compose(&ta, &tb));
        prop_assert!(worst_abs(&two_steps, &one_step) <= 1e-4, "{}", worst_abs(&two_steps, &one_step));
        let there = moved(&pts, &ta);
        let back = moved(&there, &inverse(&ta).unwrap());
        prop_assert!(worst_abs(&back, &pts) <= 1e-4, "{}", worst_abs(&back, &pts));
        // Against the plain 4×4 product on exact (centred) values.
        let direct: Vec<[f64; 3]> = apply(&pts, &ta);
        prop_assert!(worst_abs(&there, &direct) <= 1e-4);
        // Translation entries are UTM-sized: 1e-6 is a micrometre.
        prop_assert!(max_diff(&compose(&ta, &inverse(&ta).unwrap()), &IDENTITY) < 1e-6);
    }

    /// Normals turn with the rotation, and under a scaled map stay perpendicular to the moved
    /// surface (inverse transpose), keeping unit length.
    #[test]
    fn transform_turns_normals(a in angles(), sa in [0.2..5.0f64, 0.2..5.0f64, 0.2..5.0f64], n in angles()) {
        let normal = nalgebra::Rotation3::from_euler_angles(n[0], n[1], n[2]) * nalgebra::Vector3::z();
        let tangent = normal.cross(&nalgebra::Vector3::x()).normalize();
        for scale in [[1.0; 3], sa] {
            let t = affine(a, UTM, scale);
            let mut p = vec![[1.0, 2.0, 3.0], [1.0 + tangent[0], 2.0 + tangent[1], 3.0 + tangent[2]]];
            let mut ns = vec![[normal[0], normal[1], normal[2]]; 2];
            apply_cloud(&mut p, Some(&mut ns), &t);
            let moved_tangent: [f64; 3] = std::array::from_fn(|k| p[1][k] - p[0][k]);
            let dot: f64 = (0..3).map(|k| moved_tangent[k] * ns[0][k]).sum();
            prop_assert!(dot.abs() < 1e-6, "{dot}");
            let len = ns[0].iter().map(|v| v * v).sum::<f64>().sqrt();
            prop_assert!((len - 1.0).abs() < 1e-12);
            if scale == [1.0; 3] {
                let rn: [f64; 3] = std::array::from_fn(|i| (0..3).map(|k| t[i][k] * normal[k]).sum());
                prop_assert!(worst_abs(&[ns[0]], &[rn]) < 1e-12);
            }
        }
    }

    /// normalize: centred on the chosen centre, scaled into the unit sphere or cube, or turned onto
    /// descending principal axes with the documented signs; its inverse restores the input.
    #[test]
    fn normalize_modes_do_what_they_say(pts in utm_cloud(60), mode in 0usize..3, bbox in any::<bool>(), cube in any::<bool>()) {
        let mode = [NormalizeMode::Centre, NormalizeMode::UnitScale, NormalizeMode::Pca][mode];
        let centre = if bbox { CentreOf::BboxCentre } else { CentreOf::Centroid };
        let fit = if cube { Fit::Cube } else { Fit::Sphere };
        let t = normalize_transform(&pts, mode, centre, fit).unwrap();
        let out = moved(&pts, &t);
        let back = moved(&out, &inverse(&t).unwrap());
        prop_assert!(worst_abs(&back, &pts) <= 1e-4);
        let c = if bbox {
            let (lo, hi) = out.iter().fold(([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]), |(lo, hi), p| {
                (std::array::from_fn(|k| lo[k].min(p[k])), std::array::from_fn(|k| hi[k].max(p[k])))
            });
            std::array::from_fn(|k| (lo[k] + hi[k]) / 2.0)
        } else {
            centroid(&out).unwrap()
        };
        match mode {
            NormalizeMode::Centre => prop_assert!(c.iter().all(|v| v.abs() < 1e-6), "{c:?}"),
            NormalizeMode::UnitScale => {
                prop_assert!(c.iter().all(|v| v.abs() < 1e-6), "{c:?}");
                let r = out.iter().map(|p| if cube { 2.0 * p.iter().fold(0.0f64, |m, v| m.max(v.abs())) } else { (p[0]*p[0] + p[1]*p[1] + p[2]*p[2]).sqrt() }).fold(0.0, f64::max);
                prop_assert!(r == 0.0 && pts.iter().all(|p| p == &pts[0]) || (r - 1.0).abs() < 1e-9, "{r}");
            }
            NormalizeMode::Pca => {
                prop_assert!(is_rigid(&t, 1e-9));
                let m = centroid(&out).unwrap();
                let cov = |a: usize, b: usize| out.iter().map(|p| (p[a] - m[a]) * (p[b] - m[b])).sum::<f64>() / out.len() as f64;
                let scale = cov(0, 0).max(1e-30);
                prop_assert!(cov(0, 1).abs() <= 1e-9 * scale && cov(0, 2).abs() <= 1e-9 * scale && cov(1, 2).abs() <= 1e-9 * scale);
                prop_assert!(cov(0, 0) >= cov(1, 1) - 1e-9 * scale && cov(1, 1) >= cov(2, 2) - 1e-9 * scale);
                for axis in 0..2 {
                    let m3: f64 = out.iter().map(|p| (p[axis] - m[axis]).powi(3)).sum();
                    let s3: f64 = out.iter().map(|p| (p[axis] - m[axis]).abs().powi(3)).sum();
                    prop_assert!(m3 >= -1e-6 * s3, "axis {axis}: third moment {m3}");
                }
            }
        }
    }
}

#[test]
fn transform_and_normalize_edge_cases() {
    // Refused matrices say why.
    let mut projective = IDENTITY;
    projective[3][2] = 1.0;
    let mut singular = IDENTITY;
    singular[2][2] = 0.0;
    let mut nan = IDENTITY;
    nan[0][3] = f64::NAN;
    for bad in [projective, singular, nan] {
        assert!(check_affine(&bad).is_err(), "{bad:?}");
    }
    assert!(inverse(&singular).is_none());
    // Empty clouds and NaN points: nothing to move, NaN stays NaN.
    let mut empty: Vec<[f64; 3]> = vec![];
    apply_cloud(&mut empty, None, &translation(UTM));
    let mut with_nan = vec![[1.0, 2.0, 3.0], [f64::NAN; 3]];
    apply_cloud(&mut with_nan, None, &translation([1.0, 0.0, 0.0]));
    assert_eq!(with_nan[0], [2.0, 2.0, 3.0]);
    assert!(with_nan[1][0].is_nan());
    assert!(
        normalize_transform(&[], NormalizeMode::Centre, CentreOf::Centroid, Fit::Sphere).is_err()
    );
    assert!(
        normalize_transform(
            &[[f64::NAN; 3]],
            NormalizeMode::Pca,
            CentreOf::Centroid,
            Fit::Sphere
        )
        .is_err()
    );
    // One point, or all duplicates: unitScale keeps scale 1, pca the identity rotation.
    let one = [[5.0, 6.0, 7.0]; 3];
    for mode in [
        NormalizeMode::Centre,
        NormalizeMode::UnitScale,
        NormalizeMode::Pca,
    ] {
        let t = normalize_transform(&one, mode, CentreOf::BboxCentre, Fit::Cube).unwrap();
        assert_eq!(moved(&one, &t), vec![[0.0; 3]; 3], "{mode:?}");
    }
    // A symmetric cloud (no third moment): the largest component of each axis is positive.
    let cross = [
        [2.0, 0.0, 0.0],
        [-2.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, -1.0, 0.0],
        [0.0, 0.0, 0.5],
        [0.0, 0.0, -0.5],
    ];
    let t =
        normalize_transform(&cross, NormalizeMode::Pca, CentreOf::Centroid, Fit::Sphere).unwrap();
    assert!(max_diff(&t, &IDENTITY) < 1e-12, "{t:?}");
}

#[test]
fn normalize_and_transform_are_pipeline_steps() {
    let cow = load_ply("ply/cow.ply");
    let spec = pointd::jobs::JobSpec::parse(
        "pipeline",
        &serde_json::json!({"steps": [
            {"type": "normalize", "params": {"mode": "centre"}},
            {"type": "transform", "params": {"matrix": translation([1.0, 2.0, 3.0])}},
        ]}),
    )
    .unwrap();
    let out = crate::common::run_on_cloud(&spec, cow.clone());
    let c = centroid(&out.clouds[0].cloud.positions).unwrap();
    for (k, want) in [1.0, 2.0, 3.0].iter().enumerate() {
        assert!((c[k] - want).abs() < 1e-9, "{c:?}");
    }
    assert_eq!(out.clouds[0].cloud.len(), cow.len());
}
