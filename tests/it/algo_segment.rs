//! tests: algo_segment — DBSCAN vs brute force and Open3D, RANSAC planes, Euclidean clusters,
//! region growing and voxel connected components.

use std::collections::HashMap;

use pointd::algo::NoProgress;
use pointd::algo::segment::{
    ComponentsParams, DbscanParams, EuclideanParams, PlaneParams, RegionGrowingParams,
    connected_components, dbscan, euclidean, region_growing, segment_plane, segment_planes,
};
use proptest::prelude::*;

use crate::algo_filter::cloud;
use crate::common::{REFERENCE_CLOUDS, load_positions, reference};

fn d2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

fn fin(p: &[f64; 3]) -> bool {
    p.iter().all(|c| c.is_finite())
}

/// Open3D's DBSCAN, transcribed (sequential expansion with stored neighbourhoods).
fn open3d_dbscan(pts: &[[f64; 3]], eps: f64, min_points: usize) -> Vec<i32> {
    let n = pts.len();
    let nbs: Vec<Vec<usize>> = (0..n)
        .map(|i| {
            if fin(&pts[i]) {
                (0..n)
                    .filter(|&j| fin(&pts[j]) && d2(&pts[i], &pts[j]) < eps * eps)
                    .collect()
            } else {
                vec![]
            }
        })
        .collect();
    let mut labels = vec![-2i32; n];
    let mut c = 0;
    for i in 0..n {
        if labels[i] != -2 {
            continue;
        }
        if !fin(&pts[i]) || nbs[i].len() < min_points {
            labels[i] = -1;
            continue;
        }
        labels[i] = c;
        let mut next: Vec<usize> = nbs[i].clone();
        let mut visited = vec![false; n];
        visited[i] = true;
        while let Some(nb) = next.pop() {
            visited[nb] = true;
            if labels[nb] == -1 {
                labels[nb] = c;
            }
            if labels[nb] != -2 {
                continue;
            }
            labels[nb] = c;
            if nbs[nb].len() >= min_points {
                next.extend(nbs[nb].iter().copied().filter(|&q| !visited[q]));
            }
        }
        c += 1;
    }
    labels
}

/// Same partition up to renaming, and the same noise set.
fn same_partition(a: &[i32], b: &[i32]) -> Result<(), String> {
    if a.len() != b.len() {
        return Err(format!("lengths {} vs {}", a.len(), b.len()));
    }
    let (mut ab, mut ba) = (HashMap::new(), HashMap::new());
    let mut bad = 0;
    for (&x, &y) in a.iter().zip(b) {
        if (x < 0) != (y < 0)
            || (x >= 0 && (*ab.entry(x).or_insert(y) != y || *ba.entry(y).or_insert(x) != x))
        {
            bad += 1;
        }
    }
    if bad == 0 {
        Ok(())
    } else {
        Err(format!("{bad} of {} points disagree", a.len()))
    }
}

proptest! {
    #[test]
    fn algo_dbscan_matches_open3d_transcription(pts in cloud(90), eps in 0.3f64..1.5, min_points in 0usize..7) {
        let got = dbscan(&pts, DbscanParams { eps, min_points }, &NoProgress).unwrap();
        // Exactly Open3D's labels, numbering included (border points go to the first cluster).
        prop_assert_eq!(got, open3d_dbscan(&pts, eps, min_points));
    }

    #[test]
    fn algo_euclidean_is_connected_components(pts in cloud(60), tol in 0.3f64..1.5, min_size in 1usize..4) {
        let got = euclidean(&pts, EuclideanParams { tolerance: tol, min_size, max_size: 20 }, &NoProgress).unwrap();
        // min_points = 1 DBSCAN is exactly the d < tol connectivity; compare the kept partition.
        let comp = open3d_dbscan(&pts, tol, 1);
        let mut size: HashMap<i32, usize> = HashMap::new();
        for &c in &comp { *size.entry(c).or_default() += 1; }
        let want: Vec<i32> = comp.iter().map(|&c| if c >= 0 && (min_size..=20).contains(&size[&c]) { c } else { -1 }).collect();
        prop_assert!(same_partition(&got, &want).is_ok());
        // Labels are ordered by size, largest first.
        let mut gs: HashMap<i32, usize> = HashMap::new();
        for &c in got.iter().filter(|&&c| c >= 0) { *gs.entry(c).or_default() += 1; }
        for l in 1..gs.len() as i32 { prop_assert!(gs[&(l - 1)] >= gs[&l]); }
    }
}

/// Lattice clouds for the grid DBSCAN: many duplicates, points exactly on cell boundaries, eps an
/// exact lattice distance (ties at d == eps must stay non-neighbours: strict <), dense cells of
/// more than minPoints points, optionally at UTM scale; plus NaN/inf points.
fn lattice_cloud() -> impl Strategy<Value = (Vec<[f64; 3]>, f64)> {
    (
        prop_oneof![Just(0.1f64), Just(0.25), Just(0.3), Just(0.5)],
        prop_oneof![
            Just(1.0f64),
            Just(2.0),
            Just(3f64.sqrt()),
            Just(2f64.sqrt()),
            Just(0.5),
            0.4f64..3.0
        ],
        prop_oneof![Just([0.0, 0.0, 0.0]), Just([512_000.0, 5_403_000.0, 100.0])],
        prop::collection::vec(
            prop_oneof![
                8 => (0i32..6, 0i32..6, 0i32..3).prop_map(|(x, y, z)| [x as f64, y as f64, z as f64]),
                1 => Just([f64::NAN, 0.0, 0.0]),
            ],
            0..160,
        ),
    )
        .prop_map(|(sp, k, off, v)| {
            let pts = v
                .iter()
                .map(|q| [off[0] + q[0] * sp, off[1] + q[1] * sp, off[2] + q[2] * sp])
                .collect();
            (pts, sp * k)
        })
}

proptest! {
    #[test]
    fn algo_dbscan_matches_open3d_transcription_on_lattices((pts, eps) in lattice_cloud(), min_points in 0usize..14) {
        let got = dbscan(&pts, DbscanParams { eps, min_points }, &NoProgress).unwrap();
        prop_assert_eq!(got, open3d_dbscan(&pts, eps, min_points));
    }
}

/// More points than one parallel work unit of the grid (4096), so cluster links and border choices
/// cross unit boundaries: dense ground patches, walls, a sparse volume of noise and duplicates.
#[test]
fn algo_dbscan_matches_open3d_transcription_across_work_units() {
    let mut rng = pointd::algo::spatial::SplitMix64(7);
    let mut next = || (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
    let mut pts = Vec::new();
    for i in 0..9000 {
        let (x, y) = (next() * 12.0, next() * 12.0);
        let p = match i % 9 {
            0..=5 => [x, y, next() * 0.05],
            6 => [x.floor(), y, next() * 3.0],
            7 => [x, y, next() * 6.0],
            _ => [(x * 4.0).round() / 4.0, (y * 4.0).round() / 4.0, 0.5],
        };
        pts.push(p);
    }
    for (eps, min_points) in [(0.3, 8), (0.25, 4), (0.15, 3)] {
        let got = dbscan(&pts, DbscanParams { eps, min_points }, &NoProgress).unwrap();
        let want = open3d_dbscan(&pts, eps, min_points);
        let clusters = want.iter().copied().max().unwrap_or(-1);
        assert!(
            clusters > 3,
            "eps {eps}: only {clusters} clusters, the test is too easy"
        );
        assert_eq!(got, want, "eps {eps}, minPoints {min_points}");
    }
}

#[test]
fn algo_dbscan_matches_open3d_references() {
    for (name, path) in REFERENCE_CLOUDS {
        let pts = load_positions(path);
        let r = reference(name, "dbscan");
        let p = DbscanParams {
            eps: r["params"]["eps"].as_f64().unwrap(),
            min_points: r["params"]["min_points"].as_u64().unwrap() as usize,
        };
        let want: Vec<i32> = serde_json::from_value(r["labels"].clone()).unwrap();
        let got = dbscan(&pts, p, &NoProgress).unwrap();
        same_partition(&got, &want).unwrap_or_else(|e| panic!("{name}: {e}"));
        // Open3D's numbering and border choices too, label for label.
        assert_eq!(got, want, "{name}: labels");
        if name == "samp11-utm" {
            let shifted: Vec<[f64; 3]> = pts
                .iter()
                .map(|p| [p[0] - 512_000.0, p[1] - 5_403_000.0, p[2]])
                .collect();
            assert_eq!(
                dbscan(&shifted, p, &NoProgress).unwrap(),
                got,
                "UTM vs shifted"
            );
        }
    }
}

fn angle_deg(a: &[f64], b: &[f64]) -> f64 {
    let d = (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).abs();
    let na = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    let nb = (b[0] * b[0] + b[1] * b[1] + b[2] * b[2]).sqrt();
    (d / (na * nb)).min(1.0).acos().to_degrees()
}

#[test]
fn algo_plane_matches_open3d_references() {
    for (name, path) in REFERENCE_CLOUDS {
        let pts = load_positions(path);
        let r = reference(name, "plane");
        let p = PlaneParams {
            distance_threshold: r["params"]["distance_threshold"].as_f64().unwrap(),
            seed: 42,
            ..Default::default()
        };
        let want = r["inlier_count"].as_u64().unwrap() as f64;
        let model: Vec<f64> = serde_json::from_value(r["model"].clone()).unwrap();
        let got = segment_plane(&pts, p, &NoProgress).unwrap().unwrap();
        let ratio = got.inliers.len() as f64 / want;
        let ang = angle_deg(&got.model, &model);
        eprintln!(
            "{name}: inliers {} vs {want} ({ratio:.3}), angle {ang:.2}°",
            got.inliers.len()
        );
        assert!(
            ratio >= 0.97,
            "{name}: {} inliers vs Open3D {want}",
            got.inliers.len()
        );
        if name == "street_a" || name == "min_cut_segmentation_tutorial" {
            assert!(ang <= 2.0, "{name}: normal {ang}° off");
        }
        assert_eq!(
            segment_plane(&pts, p, &NoProgress).unwrap().unwrap(),
            got,
            "{name}: same seed, same plane"
        );
    }
}

/// RANSAC abandons a sample once it provably has fewer inliers than the best so far; which chunks
/// are counted before that depends on scheduling, so the plane must not depend on the threads.
#[test]
fn algo_plane_is_the_same_on_any_thread_count() {
    let pts = load_positions("scenes/street_a.ply");
    let p = PlaneParams {
        distance_threshold: 0.05,
        seed: 7,
        ..Default::default()
    };
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| segment_plane(&pts, p, &NoProgress).unwrap().unwrap())
    };
    let one = run(1);
    for threads in [2, 3, 4] {
        assert_eq!(run(threads), one, "{threads} threads");
    }
    // The reported RMSE is that of the returned inliers to the returned model.
    let m = &one.model;
    let sq: f64 = one
        .inliers
        .iter()
        .map(|&i| {
            let q = pts[i];
            (m[0] * q[0] + m[1] * q[1] + m[2] * q[2] + m[3]).powi(2)
        })
        .sum();
    let rmse = (sq / one.inliers.len() as f64).sqrt();
    assert!((rmse - one.rmse).abs() <= 1e-12, "{rmse} vs {}", one.rmse);
    assert!(one.inliers.windows(2).all(|w| w[0] < w[1]), "ascending");
}

#[test]
fn algo_planes_sequential_and_edge_cases() {
    // Two parallel planes 1 apart plus a NaN: two planes, labels 0/1, NaN unassigned.
    let mut pts = Vec::new();
    for i in 0..20 {
        for j in 0..20 {
            pts.push([i as f64 * 0.1, j as f64 * 0.1, 0.0]);
            pts.push([i as f64 * 0.1, j as f64 * 0.1 + 0.05, 1.0]);
        }
    }
    pts.push([f64::NAN; 3]);
    let p = PlaneParams {
        distance_threshold: 0.01,
        max_planes: 3,
        min_inliers: 10,
        ..Default::default()
    };
    let (labels, planes) = segment_planes(&pts, p, &NoProgress).unwrap();
    assert_eq!(planes.len(), 2);
    assert_eq!(planes[0].inliers.len(), 400);
    assert_eq!(planes[1].inliers.len(), 400);
    assert_eq!(labels[pts.len() - 1], -1);
    for pl in &planes {
        assert!(pl.model[2].abs() > 0.999_999 && pl.rmse < 1e-9, "{pl:?}");
    }
    assert!(segment_plane(&pts[..2], p, &NoProgress).unwrap().is_none());
    assert!(
        segment_plane(&[[0.0; 3]; 10], p, &NoProgress)
            .unwrap()
            .is_none(),
        "all duplicates span no plane"
    );
    assert!(
        segment_plane(
            &pts,
            PlaneParams {
                distance_threshold: 0.0,
                ..p
            },
            &NoProgress
        )
        .is_err()
    );
    assert!(
        dbscan(
            &pts,
            DbscanParams {
                eps: -1.0,
                min_points: 3
            },
            &NoProgress
        )
        .is_err()
    );
    assert!(
        dbscan(&[], DbscanParams::default(), &NoProgress)
            .unwrap()
            .is_empty()
    );
}

#[test]
fn algo_region_growing_and_components() {
    // Two perpendicular planes meeting at an edge: region growing with exact normals separates them.
    let mut pts = Vec::new();
    let mut nrm = Vec::new();
    for i in 0..15 {
        for j in 0..15 {
            pts.push([i as f64 * 0.1, j as f64 * 0.1, 0.0]);
            nrm.push([0.0, 0.0, 1.0]);
            pts.push([i as f64 * 0.1, -0.1, j as f64 * 0.1 + 0.1]);
            nrm.push([0.0, 1.0, 0.0]);
        }
    }
    let curv = vec![0.0; pts.len()];
    let p = RegionGrowingParams {
        knn: 10,
        min_size: 5,
        ..Default::default()
    };
    let labels = region_growing(&pts, &nrm, &curv, p, &NoProgress).unwrap();
    for (k, &l) in labels.iter().enumerate() {
        assert_eq!(l, labels[k % 2], "point {k}");
    }
    assert_ne!(labels[0], labels[1]);
    assert!(labels[0] >= 0 && labels[1] >= 0);
    // Voxel components: two blobs far apart plus one lonely point below minSize.
    let mut c: Vec<[f64; 3]> = (0..50).map(|i| [i as f64 * 0.05, 0.0, 0.0]).collect();
    c.extend((0..30).map(|i| [10.0 + i as f64 * 0.05, 0.0, 0.0]));
    c.push([5.0, 5.0, 5.0]);
    let l = connected_components(
        &c,
        ComponentsParams {
            voxel_size: 0.2,
            min_size: 2,
        },
        &NoProgress,
    )
    .unwrap();
    assert!(l[..50].iter().all(|&x| x == 0));
    assert!(l[50..80].iter().all(|&x| x == 1));
    assert_eq!(l[80], -1);
}

/// Brute-force kNN of point `i` among the finite points: (index, d²) ascending by distance.
fn brute_knn(pts: &[[f64; 3]], i: usize, k: usize) -> Vec<(usize, f64)> {
    let mut d: Vec<(usize, f64)> = (0..pts.len())
        .filter(|&j| fin(&pts[j]))
        .map(|j| (j, d2(&pts[i], &pts[j])))
        .collect();
    d.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
    d.truncate(k);
    d
}

/// True when some finite point's k-th and (k+1)-th nearest are at the same distance: then which
/// one is "the" kNN depends on the search, and the brute force cannot be compared point for point.
fn knn_tie(pts: &[[f64; 3]], k: usize) -> bool {
    (0..pts.len()).filter(|&i| fin(&pts[i])).any(|i| {
        let d = brute_knn(pts, i, k + 1);
        d.len() > k && d[k - 1].1 == d[k].1
    })
}

/// PCL's region growing, transcribed with brute-force kNN: seeds by ascending curvature (then
/// index); a neighbour joins if |n·n'| ≥ cos θ and grows the region further if its curvature is at
/// most the threshold; regions outside [min, max] are −1, the rest numbered in creation order.
fn brute_region_growing(
    pts: &[[f64; 3]],
    nrm: &[[f64; 3]],
    curv: &[f64],
    p: &RegionGrowingParams,
) -> Vec<i32> {
    let n = pts.len();
    let ok = |i: usize| fin(&pts[i]) && fin(&nrm[i]) && curv[i].is_finite();
    let cos_t = p.angle_threshold_deg.to_radians().cos();
    let mut order: Vec<usize> = (0..n).filter(|&i| ok(i)).collect();
    order.sort_by(|&a, &b| curv[a].total_cmp(&curv[b]).then(a.cmp(&b)));
    let mut region = vec![-1i64; n];
    let mut sizes = Vec::new();
    for &seed in &order {
        if region[seed] >= 0 {
            continue;
        }
        let r = sizes.len() as i64;
        region[seed] = r;
        let mut size = 1;
        let mut queue = std::collections::VecDeque::from([seed]);
        while let Some(cur) = queue.pop_front() {
            for (j, _) in brute_knn(pts, cur, p.knn) {
                if region[j] >= 0 || !ok(j) {
                    continue;
                }
                let d: f64 = (0..3).map(|k| nrm[cur][k] * nrm[j][k]).sum();
                if d.abs() < cos_t {
                    continue;
                }
                region[j] = r;
                size += 1;
                if curv[j] <= p.curvature_threshold {
                    queue.push_back(j);
                }
            }
        }
        sizes.push(size);
    }
    let mut label_of = vec![-1i32; sizes.len()];
    let mut next = 0;
    for (r, &s) in sizes.iter().enumerate() {
        if s >= p.min_size && s <= p.max_size {
            label_of[r] = next;
            next += 1;
        }
    }
    region
        .iter()
        .map(|&r| if r < 0 { -1 } else { label_of[r as usize] })
        .collect()
}

/// Voxel connected components by brute force: two points are linked when their voxel keys (Open3D's
/// grid) differ by at most 1 on every axis; components by repeated relabelling, ordered by size
/// descending then lowest point index; components under `min_size` are −1.
fn brute_components(pts: &[[f64; 3]], voxel: f64, min_size: usize) -> Vec<i32> {
    let n = pts.len();
    let Some(grid) = pointd::algo::spatial::VoxelGrid::open3d(pts, voxel).unwrap() else {
        return vec![-1; n];
    };
    let keys: Vec<Option<[i64; 3]>> = pts.iter().map(|p| fin(p).then(|| grid.key(p))).collect();
    let mut comp: Vec<usize> = (0..n).collect();
    loop {
        let mut changed = false;
        for i in 0..n {
            for j in 0..n {
                if let (Some(a), Some(b)) = (keys[i], keys[j])
                    && (0..3).all(|k| (a[k] - b[k]).abs() <= 1)
                    && comp[j] < comp[i]
                {
                    comp[i] = comp[j];
                    changed = true;
                }
            }
        }
        if !changed {
            break;
        }
    }
    let mut size: HashMap<usize, usize> = HashMap::new();
    for i in (0..n).filter(|&i| keys[i].is_some()) {
        *size.entry(comp[i]).or_default() += 1;
    }
    let mut roots: Vec<usize> = size
        .keys()
        .copied()
        .filter(|r| size[r] >= min_size)
        .collect();
    roots.sort_by(|a, b| size[b].cmp(&size[a]).then(a.cmp(b)));
    let label: HashMap<usize, i32> = roots
        .iter()
        .enumerate()
        .map(|(l, &r)| (r, l as i32))
        .collect();
    (0..n)
        .map(|i| {
            if keys[i].is_some() {
                label.get(&comp[i]).copied().unwrap_or(-1)
            } else {
                -1
            }
        })
        .collect()
}

/// Normals from a few directions (so regions form and split), sometimes NaN; curvature in [0, 0.1].
fn normals_and_curvature(n: usize) -> impl Strategy<Value = (Vec<[f64; 3]>, Vec<f64>)> {
    let dirs = [
        [0.0, 0.0, 1.0],
        [0.0, 0.0, -1.0],
        [0.0, 0.8, 0.6],
        [1.0, 0.0, 0.0],
        [0.2, 0.0, 0.98],
    ];
    (
        prop::collection::vec(
            prop_oneof![
                8 => (0usize..5).prop_map(move |k| dirs[k]),
                1 => Just([f64::NAN; 3]),
            ],
            n,
        ),
        prop::collection::vec(prop_oneof![9 => 0.0f64..0.1, 1 => Just(f64::NAN)], n),
    )
}

proptest! {
    #[test]
    fn algo_region_growing_matches_brute_force(
        (pts, (nrm, curv)) in cloud(60).prop_flat_map(|p| { let n = p.len(); (Just(p), normals_and_curvature(n)) }),
        knn in 1usize..12,
        angle in prop_oneof![Just(30.0f64), 5.0f64..80.0],
        curvature_threshold in 0.0f64..0.1,
        min_size in 1usize..4,
        max_size in 3usize..60,
    ) {
        // On a distance tie at the k-th neighbour, use every point as a neighbour instead.
        let knn = if knn_tie(&pts, knn) { pts.len().max(1) } else { knn };
        let p = RegionGrowingParams { knn, angle_threshold_deg: angle, curvature_threshold, min_size, max_size };
        let got = region_growing(&pts, &nrm, &curv, p, &NoProgress).unwrap();
        prop_assert_eq!(got, brute_region_growing(&pts, &nrm, &curv, &p));
    }

    #[test]
    fn algo_connected_components_match_brute_force(pts in cloud(70), voxel in prop_oneof![Just(0.5), Just(1.0), 0.2f64..2.0], min_size in 1usize..5) {
        let got = connected_components(&pts, ComponentsParams { voxel_size: voxel, min_size }, &NoProgress).unwrap();
        prop_assert_eq!(got, brute_components(&pts, voxel, min_size));
    }
}
