//! Delaunay and alpha-shape tests: Open3D reference counts and areas on 8 clouds, empty-sphere
//! and volume properties on random and degenerate inputs, mesh checkers.
// Tests may unwrap: a failure is the assertion.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use pointd::algo::delaunay::{NONE, Tetrahedralization, insphere, orient, tetrahedralize};
use pointd::algo::mesh::{
    AlphaShapeParams, Triangulation, alpha_shape, alpha_shape_with, check_mesh, is_watertight,
    mesh_stats, non_manifold_edges, open3d_circumradius, open3d_offset, surface_area, volume,
};
use pointd::algo::{AlgoError, FlagProgress, NoProgress};
use proptest::prelude::*;

use crate::common::data;

/// Reads a `NAME.xyz64` fixture (see tests/data/fixtures/mesh/convert.py).
fn read_xyz64(name: &str) -> Vec<[f64; 3]> {
    read_xyz64_file(&data(&format!("fixtures/mesh/{name}.xyz64")))
}

fn read_xyz64_file(path: &std::path::Path) -> Vec<[f64; 3]> {
    let bytes = std::fs::read(path).expect("xyz64 file");
    assert_eq!(&bytes[..8], b"XYZ64\0\0\0");
    let n = u64::from_le_bytes(bytes[8..16].try_into().unwrap()) as usize;
    assert_eq!(bytes.len(), 16 + n * 24);
    let f = |i: usize| f64::from_le_bytes(bytes[16 + 8 * i..24 + 8 * i].try_into().unwrap());
    (0..n)
        .map(|i| [f(3 * i), f(3 * i + 1), f(3 * i + 2)])
        .collect()
}

fn reference(name: &str) -> serde_json::Value {
    let text = std::fs::read_to_string(data(&format!("reference/{name}.alpha.json"))).unwrap();
    serde_json::from_str(&text).unwrap()
}

const CLOUDS: [&str; 8] = [
    "airplane",
    "cow",
    "big_porsche",
    "lamppost",
    "min_cut_segmentation_tutorial",
    "milk",
    "samp11-utm",
    "street_a",
];

/// Runs the alpha shape on a reference cloud; returns (ours, open3d) as (vertices, triangles,
/// area).
fn run_reference(name: &str, triangulation: Triangulation) -> ((u64, u64, f64), (u64, u64, f64)) {
    let r = reference(name);
    let pts = read_xyz64(name);
    assert_eq!(pts.len() as u64, r["points"].as_u64().unwrap(), "{name}");
    let alpha = r["params"]["alpha"].as_f64().unwrap();
    let params = AlphaShapeParams {
        alpha,
        triangulation,
    };
    let mesh = alpha_shape_with(&pts, &params, &NoProgress).unwrap();
    check_mesh(&mesh).unwrap_or_else(|e| panic!("{name}: {e}"));
    let ours = (
        mesh.vertices.len() as u64,
        mesh.triangles.len() as u64,
        surface_area(&mesh),
    );
    let o3d = (
        r["vertices"].as_u64().unwrap(),
        r["triangles"].as_u64().unwrap(),
        r["surface_area"].as_f64().unwrap(),
    );
    eprintln!("{name} ({triangulation:?}): ours {ours:?} / open3d {o3d:?}");
    (ours, o3d)
}

/// Exact match: same vertex and triangle counts, area within 1e-6 relative.
fn check_reference(name: &str, triangulation: Triangulation) {
    let (ours, o3d) = run_reference(name, triangulation);
    assert_eq!(
        (ours.0, ours.1),
        (o3d.0, o3d.1),
        "{name}: {ours:?} vs {o3d:?}"
    );
    assert!(
        ((ours.2 - o3d.2) / o3d.2).abs() < 1e-6,
        "{name}: {ours:?} vs {o3d:?}"
    );
}

/// The exact triangulation against Open3D. It differs by two Open3D artefacts (checked by
/// recounting Open3D's own tetrahedra in Python with an accurate circumradius):
/// - Qhull ("d Qbb Qt") triangulates exactly cospherical cells (CAD vertices, quantised scans) as
///   fans with flat tetrahedra, which Open3D skips ("invalid tetra"), leaving extra faces
///   (lamppost: all of the gap; airplane: 154 flat tets);
/// - Open3D's circumradius (4x4 determinants on raw coordinates) cancels catastrophically for
///   small cells, so it keeps cells bigger than alpha (milk: all of the gap).
///
/// The exact Delaunay and radius have neither, so bound the gap instead of matching it.
fn check_exact_close(name: &str) {
    let (ours, o3d) = run_reference(name, Triangulation::Exact);
    let rel = |a: f64, b: f64| ((a - b) / b).abs();
    assert!(
        rel(ours.0 as f64, o3d.0 as f64) < 0.03,
        "{name}: {ours:?} vs {o3d:?}"
    );
    assert!(
        rel(ours.1 as f64, o3d.1 as f64) < 0.05,
        "{name}: {ours:?} vs {o3d:?}"
    );
    assert!(rel(ours.2, o3d.2) < 0.01, "{name}: {ours:?} vs {o3d:?}");
    assert!(
        ours.1 <= o3d.1,
        "only Open3D's flat-tetra artefacts should add faces"
    );
}

// The default (Qhull) triangulation equals Open3D on all 8 clouds. samp11 is raw UTM: Open3D
// itself returns an empty mesh there, the reference is Open3D on the centred cloud, and the
// service centres such far-from-origin clouds the same way (`open3d_offset`).
#[test]
fn reference_airplane_exact() {
    check_reference(CLOUDS[0], Triangulation::Qhull);
}
#[test]
fn reference_cow_exact() {
    check_reference(CLOUDS[1], Triangulation::Qhull);
}
#[test]
fn reference_big_porsche_exact() {
    check_reference(CLOUDS[2], Triangulation::Qhull);
}
#[test]
fn reference_lamppost_exact() {
    check_reference(CLOUDS[3], Triangulation::Qhull);
}
#[test]
fn reference_min_cut_exact() {
    check_reference(CLOUDS[4], Triangulation::Qhull);
}
#[test]
fn reference_milk_exact() {
    check_reference(CLOUDS[5], Triangulation::Qhull);
}
#[test]
fn reference_samp11_raw_utm_exact() {
    check_reference(CLOUDS[6], Triangulation::Qhull);
}
#[test]
fn reference_street_a_exact() {
    check_reference(CLOUDS[7], Triangulation::Qhull);
}

#[test]
fn only_far_from_origin_clouds_are_centred() {
    for name in CLOUDS {
        let pts = read_xyz64(name);
        assert_eq!(
            open3d_offset(&pts).is_some(),
            name == "samp11-utm",
            "{name}"
        );
    }
    // numpy's mean(axis=0) of samp11, as the reference note gives it.
    let c = open3d_offset(&read_xyz64("samp11-utm")).unwrap();
    for (got, want) in c.iter().zip([512767.011, 5403707.59, 356.171]) {
        assert!((got - want).abs() < 5e-3, "{c:?}");
    }
}

#[test]
fn exact_triangulation_matches_open3d_where_it_has_no_artefacts() {
    for name in ["cow", "big_porsche", "street_a"] {
        check_reference(name, Triangulation::Exact);
    }
}

#[test]
fn exact_triangulation_stays_close_on_degenerate_clouds() {
    for name in [
        "airplane",
        "lamppost",
        "min_cut_segmentation_tutorial",
        "milk",
        "samp11-utm",
    ] {
        check_exact_close(name);
    }
}

#[test]
fn qhull_failures_come_back_as_errors_and_fall_back_to_exact() {
    use pointd::algo::mesh::alpha_shape_used;
    use pointd::algo::qhull_delaunay::qhull_tetrahedra;
    // Cospherical initial simplex (duplicates of two sites): Qhull's QH6239, caught, not an abort.
    let pts = vec![
        [1.0, 3.0, 0.0],
        [1.0, 3.0, 0.0],
        [0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0],
    ];
    let f = qhull_tetrahedra(&pts).unwrap_err();
    assert!(f.degenerate && f.message.contains("QH6239"), "{f:?}");
    // Every site shares x (four copies of one point and one more): QH6013, found by the proptest
    // below in CI. It is degenerate, so the job falls back to the exact Delaunay (no tetrahedra).
    let same_x = vec![
        [1.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [1.0, 0.0, 1.0],
    ];
    let f = qhull_tetrahedra(&same_x).unwrap_err();
    assert!(f.degenerate && f.message.contains("QH6013"), "{f:?}");
    let (mesh, used) = alpha_shape_used(
        &same_x,
        &AlphaShapeParams {
            alpha: 0.5,
            triangulation: Triangulation::Qhull,
        },
        &NoProgress,
    )
    .unwrap();
    assert_eq!(used, Triangulation::Exact);
    check_mesh(&mesh).unwrap();
    assert!(mesh.triangles.is_empty());
    // Flat input: QH6154 (singular initial simplex).
    let f = qhull_tetrahedra(&lattice(5, 5, 1, 1.0, [0.0; 3])).unwrap_err();
    assert!(f.degenerate, "{f:?}");
    // The job's route falls back to the exact Delaunay there: the 8 corners of a cube are
    // cospherical (QH6239; Open3D raises), the exact alpha shape is the cube.
    let cube = lattice(2, 2, 2, 1.0, [0.0; 3]);
    assert!(qhull_tetrahedra(&cube).unwrap_err().degenerate);
    let params = AlphaShapeParams {
        alpha: 10.0,
        triangulation: Triangulation::Qhull,
    };
    let (mesh, used) = alpha_shape_used(&cube, &params, &NoProgress).unwrap();
    assert_eq!(used, Triangulation::Exact);
    check_mesh(&mesh).unwrap();
    assert_eq!((mesh.vertices.len(), mesh.triangles.len()), (8, 12));
    assert!((volume(&mesh).unwrap() - 1.0).abs() < 1e-12);
    // Not degenerate: Qhull is used.
    let (_, used) =
        alpha_shape_used(&lattice(3, 3, 3, 1.0, [0.0; 3]), &params, &NoProgress).unwrap();
    assert_eq!(used, Triangulation::Qhull);
    // Qhull runs on many threads at once (one reentrant qhT per call).
    let street = read_xyz64("street_a");
    let want = shape(&street, 1.0, Triangulation::Qhull).triangles.len();
    let counts: Vec<usize> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..4)
            .map(|_| s.spawn(|| shape(&street, 1.0, Triangulation::Qhull).triangles.len()))
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert_eq!(counts, vec![want; 4]);
}

#[test]
fn open3d_circumradius_matches_the_accurate_one_on_well_conditioned_tets() {
    let p = [
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0],
    ];
    let sq = p.map(|q| q[0] * q[0] + q[1] * q[1] + q[2] * q[2]);
    let r = open3d_circumradius([&p[0], &p[1], &p[2], &p[3]], sq).unwrap();
    assert!((r - 3f64.sqrt() / 2.0).abs() < 1e-15, "{r}");
    // Flat (coplanar) tetrahedron: Open3D's "invalid tetra", skipped.
    let f = [
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [1.0, 1.0, 0.0],
    ];
    let sq = f.map(|q| q[0] * q[0] + q[1] * q[1] + q[2] * q[2]);
    assert_eq!(open3d_circumradius([&f[0], &f[1], &f[2], &f[3]], sq), None);
}

#[test]
fn delaunay_of_degenerate_reference_clouds_is_exact() {
    // Where we differ from Open3D, our tetrahedralisation is the valid one: brute-force
    // empty-sphere check on the full clouds.
    for name in ["airplane", "lamppost"] {
        let pts = read_xyz64(name);
        let dt = tetrahedralize(&pts, &NoProgress).unwrap();
        check_delaunay(&pts, &dt);
    }
}

#[test]
fn street_a_normals_point_outward_and_mesh_is_consistent() {
    let pts = read_xyz64("street_a");
    let mesh = alpha_shape(&pts, 1.0, &NoProgress).unwrap();
    let normals = mesh.vertex_normals.as_ref().unwrap();
    assert_eq!(normals.len(), mesh.vertices.len());
    for n in normals {
        let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        assert!((l - 1.0).abs() < 1e-9 || l == 0.0);
    }
    // Consistent orientation: a manifold edge is used once in each direction.
    let mut directed = std::collections::HashMap::new();
    for t in &mesh.triangles {
        for k in 0..3 {
            *directed.entry((t[k], t[(k + 1) % 3])).or_insert(0) += 1;
        }
    }
    for (&(a, b), &n) in &directed {
        let back = directed.get(&(b, a)).copied().unwrap_or(0);
        if n + back == 2 {
            assert_eq!(
                (n, back),
                (1, 1),
                "manifold edge {a}-{b} not oppositely oriented"
            );
        }
    }
    let s = mesh_stats(&mesh);
    assert_eq!(s.triangles, mesh.triangles.len());
    assert_eq!(s.watertight, s.volume.is_some());
}

// ---------- Delaunay validity ----------

/// Full validity check of a tetrahedralisation of `pts` (returns total volume):
/// positive orientation, symmetric adjacency over shared faces, hull faces with every point on
/// the inner side (so the union is the convex hull), every distinct point used, and the
/// empty-circumsphere property by brute force with the exact insphere predicate.
fn check_delaunay(pts: &[[f64; 3]], dt: &Tetrahedralization) -> f64 {
    let p = |v: u32| &pts[v as usize];
    let mut vol = 0.0;
    let mut used = vec![false; pts.len()];
    for (t, tet) in dt.tets.iter().enumerate() {
        let o = orient(p(tet[0]), p(tet[1]), p(tet[2]), p(tet[3]));
        assert!(o > 0.0, "tet {t} {tet:?} not positive: {o}");
        let (a, b, c, d) = (p(tet[0]), p(tet[1]), p(tet[2]), p(tet[3]));
        let e1 = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let e2 = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
        let e3 = [d[0] - a[0], d[1] - a[1], d[2] - a[2]];
        vol += (e1[0] * (e2[1] * e3[2] - e2[2] * e3[1]) - e1[1] * (e2[0] * e3[2] - e2[2] * e3[0])
            + e1[2] * (e2[0] * e3[1] - e2[1] * e3[0]))
            / 6.0;
        for &v in tet {
            used[v as usize] = true;
        }
        for i in 0..4 {
            let mut face: Vec<u32> = (0..4).filter(|&k| k != i).map(|k| tet[k]).collect();
            face.sort();
            let nb = dt.neighbors[t][i];
            if nb == NONE {
                // Hull face: no point strictly beyond it.
                for (q, pt) in pts.iter().enumerate() {
                    let mut v = tet.map(|x| pts[x as usize]);
                    v[i] = *pt;
                    assert!(
                        orient(&v[0], &v[1], &v[2], &v[3]) >= 0.0,
                        "point {q} beyond hull face of tet {t}"
                    );
                }
            } else {
                let other = dt.tets[nb as usize];
                let j = dt.neighbors[nb as usize]
                    .iter()
                    .position(|&x| x == t as u32)
                    .expect("adjacency is symmetric");
                let mut f2: Vec<u32> = (0..4).filter(|&k| k != j).map(|k| other[k]).collect();
                f2.sort();
                assert_eq!(face, f2, "neighbours share the face");
            }
        }
        for (q, e) in pts.iter().enumerate() {
            assert!(
                insphere(a, b, c, d, e) <= 0.0,
                "point {q} strictly inside the circumsphere of tet {t}"
            );
        }
    }
    // Every distinct point is a vertex (Delaunay uses all points); duplicates may be unused.
    let mut distinct: Vec<[u64; 3]> = pts.iter().map(|q| q.map(|c| (c + 0.0).to_bits())).collect();
    distinct.sort();
    distinct.dedup();
    if !dt.tets.is_empty() {
        assert_eq!(used.iter().filter(|&&u| u).count(), distinct.len());
        assert_eq!(dt.unique_points, distinct.len());
    }
    vol
}

/// Local Delaunay check, O(tets): positive cells, symmetric adjacency, and for every interior
/// face the far vertex of the neighbour is not strictly inside the circumsphere (locally
/// Delaunay everywhere implies globally Delaunay for a valid triangulation).
fn check_delaunay_local(pts: &[[f64; 3]], dt: &Tetrahedralization) {
    let p = |v: u32| &pts[v as usize];
    for (t, tet) in dt.tets.iter().enumerate() {
        assert!(
            orient(p(tet[0]), p(tet[1]), p(tet[2]), p(tet[3])) > 0.0,
            "tet {t}"
        );
        for i in 0..4 {
            let nb = dt.neighbors[t][i];
            if nb == NONE {
                continue;
            }
            let j = dt.neighbors[nb as usize]
                .iter()
                .position(|&x| x == t as u32)
                .expect("adjacency is symmetric");
            let far = dt.tets[nb as usize][j];
            assert!(!tet.contains(&far), "neighbours share the face");
            let s = insphere(p(tet[0]), p(tet[1]), p(tet[2]), p(tet[3]), p(far));
            assert!(
                s <= 0.0,
                "tet {t}: neighbour vertex {far} inside circumsphere"
            );
        }
    }
}

#[test]
fn delaunay_street_a_is_locally_delaunay() {
    let pts = read_xyz64("street_a");
    let dt = tetrahedralize(&pts, &NoProgress).unwrap();
    check_delaunay_local(&pts, &dt);
}

/// Convex-hull volume by brute force (points in general position only): facets are the
/// triples with every other point strictly on one side.
fn brute_hull_volume(pts: &[[f64; 3]]) -> f64 {
    let n = pts.len();
    let c = pts
        .iter()
        .fold([0.0; 3], |s, p| [s[0] + p[0], s[1] + p[1], s[2] + p[2]]);
    let c = c.map(|x| x / n as f64);
    let mut vol = 0.0;
    for i in 0..n {
        for j in i + 1..n {
            for k in j + 1..n {
                let side: Vec<f64> = (0..n)
                    .filter(|&q| q != i && q != j && q != k)
                    .map(|q| orient(&pts[i], &pts[j], &pts[k], &pts[q]))
                    .collect();
                if side.iter().all(|&s| s > 0.0) || side.iter().all(|&s| s < 0.0) {
                    vol += orient(&pts[i], &pts[j], &pts[k], &c).abs() / 6.0;
                }
            }
        }
    }
    vol
}

fn lattice(nx: usize, ny: usize, nz: usize, h: f64, origin: [f64; 3]) -> Vec<[f64; 3]> {
    let mut v = Vec::new();
    for i in 0..nx {
        for j in 0..ny {
            for k in 0..nz {
                v.push([
                    origin[0] + i as f64 * h,
                    origin[1] + j as f64 * h,
                    origin[2] + k as f64 * h,
                ]);
            }
        }
    }
    v
}

#[test]
fn delaunay_grid_6x6x6() {
    let pts = lattice(6, 6, 6, 1.0, [0.0; 3]);
    let dt = tetrahedralize(&pts, &NoProgress).unwrap();
    let vol = check_delaunay(&pts, &dt);
    assert!((vol - 125.0).abs() < 1e-9, "volume {vol}");
}

#[test]
fn delaunay_grid_at_utm_offset() {
    // The same lattice far from the origin, with a step that is exact in f32 there.
    let pts = lattice(5, 5, 4, 0.5, [512_767.0, 5_403_707.5, 356.0]);
    let dt = tetrahedralize(&pts, &NoProgress).unwrap();
    let vol = check_delaunay(&pts, &dt);
    assert!((vol - 2.0 * 2.0 * 1.5).abs() < 1e-6, "volume {vol}");
}

#[test]
fn delaunay_flat_box_10x10x1() {
    // 11 x 11 x 2 lattice of a 10 x 10 x 1 slab: coplanar hull faces everywhere.
    let pts = lattice(11, 11, 2, 1.0, [0.0; 3]);
    let dt = tetrahedralize(&pts, &NoProgress).unwrap();
    let vol = check_delaunay(&pts, &dt);
    assert!((vol - 100.0).abs() < 1e-9, "volume {vol}");
}

#[test]
fn delaunay_cospherical() {
    // Exactly cospherical: all integer points with x²+y²+z² = 25 (the radius-5 sphere).
    let mut pts = Vec::new();
    for x in -5i32..=5 {
        for y in -5i32..=5 {
            for z in -5i32..=5 {
                if x * x + y * y + z * z == 25 {
                    pts.push([x as f64, y as f64, z as f64]);
                }
            }
        }
    }
    assert!(pts.len() > 20);
    pts.push([0.0, 0.0, 0.0]);
    let dt = tetrahedralize(&pts, &NoProgress).unwrap();
    check_delaunay(&pts, &dt);
    let without_centre = &pts[..pts.len() - 1];
    let dt = tetrahedralize(without_centre, &NoProgress).unwrap();
    check_delaunay(without_centre, &dt);
}

#[test]
fn delaunay_duplicates_and_degenerate_small_inputs() {
    // Duplicates (including -0.0 vs 0.0) are merged.
    let mut pts = lattice(3, 3, 3, 1.0, [0.0; 3]);
    pts.extend(lattice(3, 3, 3, 1.0, [0.0; 3]));
    pts.push([-0.0, 0.0, -0.0]);
    let dt = tetrahedralize(&pts, &NoProgress).unwrap();
    assert_eq!(dt.unique_points, 27);
    let vol = check_delaunay(&pts, &dt);
    assert!((vol - 8.0).abs() < 1e-12);

    // < 4 points, all coplanar, all collinear, all identical, non-finite: no tets, no panic.
    let cases: Vec<Vec<[f64; 3]>> = vec![
        vec![],
        vec![[0.0; 3]],
        vec![[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
        lattice(5, 5, 1, 1.0, [0.0; 3]),
        lattice(7, 1, 1, 0.1, [3.0, 4.0, 5.0]),
        vec![[2.0; 3]; 50],
        vec![[f64::NAN, 0.0, 0.0], [f64::INFINITY, 1.0, 1.0]],
    ];
    for pts in cases {
        let dt = tetrahedralize(&pts, &NoProgress).unwrap();
        assert!(dt.tets.is_empty());
        for t in BOTH {
            let mesh = shape(&pts, 1.0, t);
            assert!(
                mesh.triangles.is_empty() && mesh.vertices.is_empty(),
                "{t:?}"
            );
        }
    }
    // Exactly 4 points: one tet; non-finite points around it are ignored.
    let pts = vec![
        [f64::NAN; 3],
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0],
    ];
    let dt = tetrahedralize(&pts, &NoProgress).unwrap();
    assert_eq!(dt.tets.len(), 1);
    for t in BOTH {
        let mesh = shape(&pts, 10.0, t);
        assert_eq!((mesh.vertices.len(), mesh.triangles.len()), (4, 4));
        assert!(is_watertight(&mesh));
        assert!(
            (volume(&mesh).unwrap() - 1.0 / 6.0).abs() < 1e-12,
            "outward orientation ({t:?})"
        );
    }
}

const BOTH: [Triangulation; 2] = [Triangulation::Qhull, Triangulation::Exact];

fn shape(pts: &[[f64; 3]], alpha: f64, triangulation: Triangulation) -> pointd::cloud::TriMesh {
    let params = AlphaShapeParams {
        alpha,
        triangulation,
    };
    alpha_shape_with(pts, &params, &NoProgress).unwrap()
}

#[test]
fn alpha_shape_cube_lattice_is_watertight_with_outward_normals() {
    for t in BOTH {
        cube_lattice_case(t);
    }
}

fn cube_lattice_case(t: Triangulation) {
    let pts = lattice(4, 4, 4, 1.0, [10.0, 20.0, 30.0]);
    let mesh = shape(&pts, 100.0, t);
    check_mesh(&mesh).unwrap();
    if t == Triangulation::Qhull {
        // Open3D 0.20 on the same 64 points (same order): 64 vertices, 224 triangles, area 112,
        // not watertight: Qhull fans each cospherical cube cell with flat tetrahedra, Open3D
        // skips those, and the faces around them stay. Equal to Open3D, artefact included.
        assert_eq!((mesh.vertices.len(), mesh.triangles.len()), (64, 224));
        assert!((surface_area(&mesh) - 112.0).abs() < 1e-9);
        assert!(shape(&pts, 0.1, t).triangles.is_empty());
        return;
    }
    // Alpha larger than everything: the convex hull of the cube (27 surface... 56 boundary pts).
    assert_eq!(mesh.vertices.len(), 4 * 4 * 4 - 2 * 2 * 2);
    assert!(is_watertight(&mesh));
    assert_eq!(non_manifold_edges(&mesh), 0);
    assert!((surface_area(&mesh) - 54.0).abs() < 1e-9);
    assert!((volume(&mesh).unwrap() - 27.0).abs() < 1e-9);
    let c = [11.5, 21.5, 31.5];
    for (v, n) in mesh
        .vertices
        .iter()
        .zip(mesh.vertex_normals.as_ref().unwrap())
    {
        let d = [v[0] - c[0], v[1] - c[1], v[2] - c[2]];
        assert!(
            d[0] * n[0] + d[1] * n[1] + d[2] * n[2] > 0.0,
            "normal points inward"
        );
    }
    // Tiny alpha: nothing survives.
    let mesh = shape(&pts, 0.1, t);
    assert!(mesh.triangles.is_empty());
}

#[test]
fn alpha_shape_rejects_bad_alpha_and_cancels() {
    let pts = lattice(3, 3, 3, 1.0, [0.0; 3]);
    for a in [0.0, -1.0, f64::NAN] {
        assert!(matches!(
            alpha_shape(&pts, a, &NoProgress),
            Err(AlgoError::InvalidInput(_))
        ));
    }
    let canceled = FlagProgress::default();
    canceled.0.store(true, std::sync::atomic::Ordering::Relaxed);
    assert_eq!(
        alpha_shape(&pts, 1.0, &canceled).unwrap_err(),
        AlgoError::Canceled
    );
}

#[test]
fn check_mesh_catches_bad_meshes() {
    use pointd::cloud::TriMesh;
    let v = vec![
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [2.0, 0.0, 0.0],
    ];
    let m = |t: Vec<[u32; 3]>| TriMesh {
        vertices: v.clone(),
        triangles: t,
        vertex_normals: None,
    };
    assert!(check_mesh(&m(vec![[0, 1, 2]])).is_ok());
    assert!(check_mesh(&m(vec![[0, 1, 4]])).is_err());
    assert!(check_mesh(&m(vec![[0, 1, 1]])).is_err());
    assert!(check_mesh(&m(vec![[0, 1, 3]])).is_err(), "collinear");
    assert!(
        check_mesh(&m(vec![[0, 1, 2], [2, 0, 1]])).is_err(),
        "duplicate"
    );
    assert!(!is_watertight(&m(vec![[0, 1, 2]])));
}

fn arb_points(n: std::ops::Range<usize>) -> impl Strategy<Value = Vec<[f64; 3]>> {
    prop::collection::vec(prop::array::uniform3(-100.0f64..100.0), n)
}

/// Small-integer coordinates: lots of exact coplanar, cospherical and duplicate configurations.
fn arb_int_points(n: std::ops::Range<usize>) -> impl Strategy<Value = Vec<[f64; 3]>> {
    prop::collection::vec(prop::array::uniform3((0i32..4).prop_map(f64::from)), n)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn prop_random_delaunay_is_valid_and_fills_the_hull(pts in arb_points(5..40)) {
        let dt = tetrahedralize(&pts, &NoProgress).unwrap();
        let vol = check_delaunay(&pts, &dt);
        let hull = brute_hull_volume(&pts);
        prop_assert!((vol - hull).abs() <= 1e-9 * hull.max(1.0), "{vol} vs {hull}");
    }

    #[test]
    fn prop_degenerate_integer_delaunay_is_valid(pts in arb_int_points(4..60)) {
        let dt = tetrahedralize(&pts, &NoProgress).unwrap();
        check_delaunay(&pts, &dt);
    }

    #[test]
    fn prop_sphere_points_delaunay_is_valid(
        angles in prop::collection::vec((0.0f64..std::f64::consts::TAU, -1.0f64..1.0), 5..50),
        offset in prop::array::uniform3(-1e6f64..1e6),
    ) {
        // Nearly cospherical (rounded), far from the origin.
        let pts: Vec<[f64; 3]> = angles
            .iter()
            .map(|&(t, z)| {
                let r = (1.0 - z * z).sqrt();
                [offset[0] + r * t.cos(), offset[1] + r * t.sin(), offset[2] + z]
            })
            .collect();
        let dt = tetrahedralize(&pts, &NoProgress).unwrap();
        check_delaunay(&pts, &dt);
    }

    #[test]
    fn prop_alpha_shape_mesh_is_clean(pts in arb_points(10..60), alpha in 5.0f64..200.0) {
        for t in BOTH {
            let mesh = shape(&pts, alpha, t);
            prop_assert!(check_mesh(&mesh).is_ok());
            let s = mesh_stats(&mesh);
            if let Some(v) = s.volume {
                prop_assert!(v > 0.0, "outward orientation gives positive volume");
            }
        }
    }

    #[test]
    fn prop_qhull_and_exact_agree_on_random_points(pts in arb_points(10..60), alpha in 5.0f64..200.0) {
        // Random reals: no ties, well-conditioned radii, so both routes give the same surface.
        let a = shape(&pts, alpha, Triangulation::Qhull);
        let b = shape(&pts, alpha, Triangulation::Exact);
        prop_assert_eq!(a.vertices.len(), b.vertices.len());
        prop_assert_eq!(a.triangles.len(), b.triangles.len());
        let (sa, sb) = (surface_area(&a), surface_area(&b));
        prop_assert!((sa - sb).abs() <= 1e-9 * sa.max(1.0), "{} vs {}", sa, sb);
    }

    #[test]
    fn prop_qhull_alpha_shape_is_clean_on_degenerate_integer_points(pts in arb_int_points(4..60), alpha in 0.5f64..3.0) {
        let mesh = shape(&pts, alpha, Triangulation::Qhull);
        prop_assert!(check_mesh(&mesh).is_ok(), "{:?}", check_mesh(&mesh));
    }
}

/// Timing helper, not a test: `ALPHA_BENCH=/tmp/scene300k.xyz64:0.5 cargo test --release --test it
/// algo_mesh::bench_alpha -- --ignored --nocapture` (files from fixtures/mesh/bench_open3d.py).
/// Times both triangulations, best of 3 each.
#[test]
#[ignore]
fn bench_alpha() {
    let spec = std::env::var("ALPHA_BENCH").unwrap_or_default();
    for item in spec.split(',').filter(|s| !s.is_empty()) {
        let (path, alpha) = item.rsplit_once(':').unwrap();
        let pts = read_xyz64_file(std::path::Path::new(path));
        let alpha: f64 = alpha.parse().unwrap();
        for t in BOTH {
            let mut best = f64::INFINITY;
            let mut mesh = None;
            for _ in 0..3 {
                let t0 = std::time::Instant::now();
                let m = shape(&pts, alpha, t);
                best = best.min(t0.elapsed().as_secs_f64());
                mesh = Some(m);
            }
            let m = mesh.unwrap();
            eprintln!(
                "{path} alpha={alpha} {t:?}: vertices={} triangles={} area={:.10} best_of_3={best:.3}s threads={}",
                m.vertices.len(),
                m.triangles.len(),
                surface_area(&m),
                rayon::current_num_threads()
            );
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn alpha_shape_job_qhull_equals_open3d_exact_is_the_default() {
    use crate::common::{TestServer, run_job, upload};
    let srv = TestServer::start().await;
    // The original files, six of them ascii: the readers keep Open3D's doubles (samp11 is the raw
    // UTM file, centred as Open3D's reference was).
    let mut table = Vec::new();
    for (name, rel) in CLOUDS.iter().zip(SOURCES) {
        let bytes = std::fs::read(data(rel)).unwrap();
        let id = upload(&srv, bytes, name).await["id"]
            .as_str()
            .unwrap()
            .to_string();
        let r = reference(name);
        let alpha = &r["params"]["alpha"];
        let job = run_job(
            &srv,
            serde_json::json!({"type": "alphaShape", "inputs": {"cloud": id},
                "params": {"alpha": alpha, "triangulation": "qhull"}}),
        )
        .await;
        assert_eq!(job["status"], "succeeded", "{name}: {job}");
        let s = &job["result"]["summary"];
        assert_eq!(s["triangulation"], "qhull", "{name}: {s}");
        assert_eq!(
            (&s["vertices"], &s["triangles"]),
            (&r["vertices"], &r["triangles"]),
            "{name}: {s}"
        );
        let (a, b) = (
            s["surfaceArea"].as_f64().unwrap(),
            r["surface_area"].as_f64().unwrap(),
        );
        assert!(((a - b) / b).abs() < 1e-6, "{name}: {a} vs {b}");
        // The default is `exact`: the true alpha shape, close to Open3D's counts.
        let job = run_job(
            &srv,
            serde_json::json!({"type": "alphaShape", "inputs": {"cloud": id},
                "params": {"alpha": alpha}}),
        )
        .await;
        assert_eq!(
            job["params"]["triangulation"], "exact",
            "{name}: the default"
        );
        let s = &job["result"]["summary"];
        assert_eq!(s["triangulation"], "exact", "{name}: {s}");
        let dev = |k: &str| {
            let (x, y) = (s[k].as_f64().unwrap(), r[k].as_f64().unwrap());
            (x - y) / y
        };
        table.push((*name, dev("vertices"), dev("triangles")));
    }
    for (name, v, t) in &table {
        eprintln!(
            "exact vs Open3D: {name}: vertices {:+.2} %, triangles {:+.2} %",
            v * 100.0,
            t * 100.0
        );
    }
    // Within 4 % of Open3D's counts on seven of the eight; airplane.ply (a CAD model with many
    // exactly cospherical vertices, where Qhull's flat tetrahedra give Open3D extra faces) is
    // 4.2 % under on triangles (2106 vs 2198), measured: see docs/jobs/alphaShape.md.
    for (name, v, t) in &table {
        let bound = if *name == "airplane" { 0.045 } else { 0.04 };
        assert!(v.abs() <= bound && t.abs() <= bound, "{name}: {v} {t}");
    }
    // The exact triangulation on request; an unknown one is rejected naming the field.
    let id = upload(&srv, std::fs::read(data("pcd/lamppost.pcd")).unwrap(), "l").await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let job = run_job(
        &srv,
        serde_json::json!({"type": "alphaShape", "inputs": {"cloud": id},
            "params": {"alpha": 0.1, "triangulation": "exact"}}),
    )
    .await;
    let s = &job["result"]["summary"];
    assert_eq!(s["triangulation"], "exact", "{s}");
    assert!(s["triangles"].as_u64().unwrap() < 2098, "{s}");
    crate::common::assert_invalid(
        &srv,
        &serde_json::json!({"type": "alphaShape", "inputs": {"cloud": id},
            "params": {"alpha": 0.1, "triangulation": "delaunator"}}),
        "triangulation",
    )
    .await;
}

/// The original file of each reference cloud (ascii PLY/PCD for six of them).
const SOURCES: [&str; 8] = [
    "ply/airplane.ply",
    "ply/cow.ply",
    "ply/big_porsche.ply",
    "pcd/lamppost.pcd",
    "pcd/min_cut_segmentation_tutorial.pcd",
    "pcd/milk.pcd",
    "pcd/terrain/samp11-utm.pcd",
    "scenes/street_a.ply",
];

/// The readers give the doubles Open3D reads, bit for bit, ascii `float` text included (Open3D
/// keeps strtod's double; rounding to f32 used to give airplane 2238 triangles, not 2198).
#[test]
fn reference_files_read_as_the_doubles_open3d_reads() {
    for (name, rel) in CLOUDS.iter().zip(SOURCES) {
        let bytes = std::fs::read(data(rel)).unwrap();
        let format = pointd::io::sniff(&bytes[..4096.min(bytes.len())]).unwrap();
        let limits = pointd::io::DecodeLimits {
            max_points: 1 << 24,
            body_len: Some(bytes.len() as u64),
        };
        let cloud = pointd::io::decode(format, bytes.as_slice(), limits).unwrap();
        assert_eq!(cloud.positions, read_xyz64(name), "{rel}");
    }
}
