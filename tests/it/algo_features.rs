//! tests: algo_features — normals and curvature vs Open3D, eigen features, orientation.

use pointd::algo::NoProgress;
use pointd::algo::features::{
    LocalShape, NormalParams, Orient, SearchParams, covariance_eigen, eigen_features, local_shapes,
    local_shapes_ranked, normals,
};
use proptest::prelude::*;

use crate::common::{REFERENCE_CLOUDS, load_positions, reference};

#[test]
fn algo_normals_match_open3d_references() {
    for (name, path) in REFERENCE_CLOUDS {
        let pts = load_positions(path);
        let r = reference(name, "normals");
        let search = SearchParams {
            radius: Some(r["params"]["radius"].as_f64().unwrap()),
            max_nn: r["params"]["max_nn"].as_u64().unwrap() as usize,
        };
        let want_n: Vec<[f64; 3]> = serde_json::from_value(r["normals"].clone()).unwrap();
        let want_c: Vec<f64> = serde_json::from_value(r["curvature"].clone()).unwrap();
        let want_l: Vec<[f64; 3]> = serde_json::from_value(r["eigenvalues"].clone()).unwrap();
        let shapes = local_shapes(&pts, search, &NoProgress).unwrap();
        let (mut bad_n, mut bad_c, mut defined, mut worst_c) = (0, 0, 0, 0.0f64);
        let (mut ties, mut solver) = (0, 0);
        for i in 0..pts.len() {
            let l = want_l[i];
            let dn = shapes[i]
                .normal
                .iter()
                .zip(&want_n[i])
                .map(|(a, b)| a * b)
                .sum::<f64>()
                .abs();
            let n_off = l[1] >= 3.0 * l[0] && dn < 0.999;
            defined += usize::from(l[1] >= 3.0 * l[0]);
            let e = (shapes[i].curvature() - want_c[i]).abs();
            worst_c = worst_c.max(e);
            if !n_off && e <= 1e-4 {
                continue;
            }
            if name == "samp11-utm" {
                bad_n += usize::from(n_off);
                bad_c += usize::from(e > 1e-4);
                continue;
            }
            // Explained differences: (a) a distance tie at the k-th neighbour, where nanoflann's
            // choice depends on its traversal; (b) same eigenvalues (same neighbourhood) but
            // Open3D's FastEigen3x3 eigenvector is off (ours agrees with LAPACK).
            let mut d: Vec<f64> = pts
                .iter()
                .map(|q| (0..3).map(|k| (q[k] - pts[i][k]).powi(2)).sum())
                .collect();
            d.sort_by(f64::total_cmp);
            let k = search.max_nn;
            let r2 = search.radius.unwrap().powi(2);
            if d.len() > k && d[k - 1] == d[k] && d[k - 1] < r2 {
                ties += 1;
            } else if e <= 1e-4
                && (0..3).all(|a| (shapes[i].eigenvalues[a] - l[a]).abs() <= 1e-4 * l[2])
            {
                solver += 1;
            } else {
                bad_n += usize::from(n_off);
                bad_c += usize::from(e > 1e-4);
            }
        }
        eprintln!("{name}: {ties} kNN ties and {solver} Open3D eigen-solver differences explained");
        assert!(
            (ties + solver) * 100 <= pts.len(),
            "{name}: too many explained"
        );
        eprintln!(
            "{name}: {bad_n}/{defined} normals off, {bad_c} curvatures off (worst {worst_c:.2e})"
        );
        if name == "samp11-utm" {
            // Open3D's raw-cumulant covariance cancels catastrophically at UTM scale (its own
            // curvatures go negative); ours is centred. Compare with a tolerance sized to the
            // reference's error, and check the centred answer equals the origin-shifted one.
            assert!(bad_n * 1000 <= defined, "{name}: {bad_n} normals off");
            // Centring matters: about 8.6k of Open3D's samp11 curvatures are off by > 1e-4 (worst
            // ~2e-2, some negative); we check ours against the origin-shifted cloud instead.
            let shifted: Vec<[f64; 3]> = pts
                .iter()
                .map(|p| [p[0] - 512_000.0, p[1] - 5_403_000.0, p[2]])
                .collect();
            let s2 = local_shapes(&shifted, search, &NoProgress).unwrap();
            for (a, b) in shapes.iter().zip(&s2) {
                assert!((a.curvature() - b.curvature()).abs() < 1e-9);
            }
        } else {
            assert_eq!((bad_n, bad_c), (0, 0), "{name}: normals / curvature off");
        }
    }
}

proptest! {
    /// The neighbourhood is the maxNn nearest by (distance, rank), summed in that order: brute
    /// force over quantised points (many equal distances) gives the same shapes bit for bit, and
    /// the k-th distance.
    #[test]
    fn algo_local_shapes_are_canonical_by_distance_then_rank(
        pts in prop::collection::vec((0i32..6, 0i32..6, 0i32..3), 1..120),
        k in 1usize..12,
        radius in prop::option::of(0.3f64..2.5),
        reverse in any::<bool>(),
    ) {
        let p: Vec<[f64; 3]> = pts.iter().map(|&(x, y, z)| [x as f64 * 0.5, y as f64 * 0.5, z as f64 * 0.25]).collect();
        let n = p.len();
        let ranks: Vec<u64> = (0..n as u64).map(|i| if reverse { 1000 - i } else { i * 3 }).collect();
        let search = SearchParams { radius, max_nn: k };
        let (shapes, kth) = local_shapes_ranked(&p, search, Some(&ranks), &NoProgress).unwrap();
        for i in 0..n {
            let mut nb: Vec<(f64, u64, usize)> = (0..n)
                .map(|j| {
                    let d = (0..3).map(|a| (p[i][a] - p[j][a]).powi(2)).sum::<f64>();
                    (d, ranks[j], j)
                })
                .filter(|&(d, _, _)| radius.is_none_or(|r| d < r * r))
                .collect();
            nb.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            nb.truncate(k);
            prop_assert_eq!(shapes[i].neighbors as usize, nb.len());
            let want_kth = if nb.len() == k { nb[k - 1].0.sqrt() } else { f64::INFINITY };
            prop_assert_eq!(kth[i].to_bits(), want_kth.to_bits());
            if nb.len() >= 3 {
                let (vals, vecs) = covariance_eigen(nb.iter().map(|x| p[x.2])).unwrap();
                prop_assert_eq!(shapes[i].eigenvalues.map(f64::to_bits), vals.map(f64::to_bits));
                prop_assert_eq!(shapes[i].normal.map(f64::to_bits), vecs[0].map(f64::to_bits));
            }
        }
    }

    #[test]
    fn algo_covariance_eigen_is_sorted_and_orthonormal(pts in prop::collection::vec((-2.0f64..2.0, -2.0f64..2.0, -0.1f64..0.1), 1..40)) {
        let p: Vec<[f64; 3]> = pts.iter().map(|&(x, y, z)| [x, y, z]).collect();
        let (vals, vecs) = covariance_eigen(p.iter().copied()).unwrap();
        prop_assert!(vals[0] <= vals[1] && vals[1] <= vals[2]);
        for a in 0..3 {
            for b in 0..3 {
                let d: f64 = (0..3).map(|k| vecs[a][k] * vecs[b][k]).sum();
                let want = if a == b { 1.0 } else { 0.0 };
                prop_assert!((d - want).abs() < 1e-9);
            }
        }
        // The smallest eigenvalue is the variance along its eigenvector.
        let n = p.len() as f64;
        let m: Vec<f64> = (0..3).map(|k| p.iter().map(|q| q[k]).sum::<f64>() / n).collect();
        let var = p.iter().map(|q| (0..3).map(|k| (q[k] - m[k]) * vecs[0][k]).sum::<f64>().powi(2)).sum::<f64>() / n;
        prop_assert!((var - vals[0]).abs() < 1e-9);
    }
}

#[test]
fn algo_normals_edge_cases_and_orientation() {
    // Fewer than 3 neighbours: Open3D's identity covariance, normal (0,0,1), curvature 1/3.
    let two = [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [f64::NAN, 0.0, 0.0]];
    let s = local_shapes(
        &two,
        SearchParams {
            radius: Some(1.0),
            max_nn: 30,
        },
        &NoProgress,
    )
    .unwrap();
    assert_eq!(s[0].normal, [0.0, 0.0, 1.0]);
    assert!((s[0].curvature() - 1.0 / 3.0).abs() < 1e-15);
    assert!(s[2].normal[0].is_nan(), "non-finite points get NaN");
    // A tilted plane: normals along (0, -1, 1)/√2 up to sign; orient towards +z and a viewpoint.
    let pts: Vec<[f64; 3]> = (0..400)
        .map(|k| {
            [
                (k % 20) as f64 * 0.1,
                (k / 20) as f64 * 0.1,
                (k / 20) as f64 * 0.1,
            ]
        })
        .collect();
    let base = NormalParams {
        search: SearchParams {
            radius: None,
            max_nn: 12,
        },
        ..Default::default()
    };
    let r = std::f64::consts::FRAC_1_SQRT_2;
    for (orient, sign) in [(Orient::Direction, 1.0), (Orient::Consistent, 1.0)] {
        let (n, c) = normals(&pts, NormalParams { orient, ..base }, &NoProgress).unwrap();
        for (v, cv) in n.iter().zip(&c) {
            assert!(
                (v[1] + sign * r).abs() < 1e-9 && (v[2] - sign * r).abs() < 1e-9,
                "{orient:?}: {v:?}"
            );
            assert!(cv.abs() < 1e-12);
        }
    }
    let (n, _) = normals(
        &pts,
        NormalParams {
            orient: Orient::Viewpoint,
            viewpoint: [0.0, 10.0, -10.0],
            ..base
        },
        &NoProgress,
    )
    .unwrap();
    assert!(n.iter().all(|v| v[1] > 0.7 && v[2] < -0.7));
    assert!(
        local_shapes(
            &pts,
            SearchParams {
                radius: Some(-1.0),
                max_nn: 3
            },
            &NoProgress
        )
        .is_err()
    );
    // Eigen features of a line, a plane and a sphere-like spread.
    let line = LocalShape {
        normal: [1.0, 0.0, 0.0],
        eigenvalues: [0.0, 0.0, 1.0],
        neighbors: 10,
    };
    let f = eigen_features(&line);
    assert_eq!(
        (f.linearity, f.planarity, f.sphericity, f.verticality),
        (1.0, 0.0, 0.0, 1.0)
    );
    let plane = LocalShape {
        normal: [0.0, 0.0, 1.0],
        eigenvalues: [0.0, 1.0, 1.0],
        neighbors: 10,
    };
    let f = eigen_features(&plane);
    assert_eq!((f.linearity, f.planarity, f.verticality), (0.0, 1.0, 0.0));
    assert!((f.eigenentropy - std::f64::consts::LN_2).abs() < 1e-12);
    let ball = LocalShape {
        normal: [0.0, 0.0, 1.0],
        eigenvalues: [1.0; 3],
        neighbors: 10,
    };
    let f = eigen_features(&ball);
    assert!((f.sphericity - 1.0).abs() < 1e-12 && (f.omnivariance - 1.0 / 3.0).abs() < 1e-12);
}
