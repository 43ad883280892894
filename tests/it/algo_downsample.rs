//! tests: algo_downsample — voxel grouping/means vs brute force, sampling properties, edge cases.

use std::collections::BTreeMap;

use pointd::algo::NoProgress;
use pointd::algo::downsample::{
    FarthestParams, RandomParams, farthest_point, group_mean, group_mean3, random, renormalize,
    uniform, voxel_groups, voxel_nearest,
};
use proptest::prelude::*;

/// Brute-force Open3D voxel grouping: BTreeMap from key to the ascending list of indices.
fn brute_groups(pts: &[[f64; 3]], v: f64) -> BTreeMap<[i64; 3], Vec<u32>> {
    let fin: Vec<&[f64; 3]> = pts
        .iter()
        .filter(|p| p.iter().all(|c| c.is_finite()))
        .collect();
    let mut m = BTreeMap::new();
    if fin.is_empty() {
        return m;
    }
    let mut lo = [f64::INFINITY; 3];
    for p in &fin {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
        }
    }
    let o = [lo[0] - v * 0.5, lo[1] - v * 0.5, lo[2] - v * 0.5];
    for (i, p) in pts.iter().enumerate() {
        if p.iter().all(|c| c.is_finite()) {
            let k = [0, 1, 2].map(|a| ((p[a] - o[a]) / v).floor() as i64);
            m.entry(k).or_insert_with(Vec::new).push(i as u32);
        }
    }
    m
}

/// Small clouds on a coarse lattice, so duplicates, collinear and coplanar points are common.
fn cloud(max: usize) -> impl Strategy<Value = Vec<[f64; 3]>> {
    prop::collection::vec(
        prop_oneof![
            4 => (0i32..6, 0i32..6, 0i32..3).prop_map(|(x, y, z)| [x as f64 * 0.5, y as f64 * 0.5, z as f64 * 0.5]),
            2 => (-5.0f64..5.0, -5.0f64..5.0, -5.0f64..5.0).prop_map(|(x, y, z)| [x, y, z]),
            1 => Just([f64::NAN, 0.0, 0.0]),
        ],
        0..max,
    )
}

proptest! {
    #[test]
    fn algo_voxel_groups_match_brute_force(pts in cloud(120), v in prop_oneof![Just(0.5), Just(1.0), 0.1f64..3.0]) {
        let g = voxel_groups(&pts, v, &NoProgress).unwrap();
        let b = brute_groups(&pts, v);
        prop_assert_eq!(g.len(), b.len());
        prop_assert_eq!(g.offsets.len(), g.len() + 1);
        for (gi, (k, idx)) in b.iter().enumerate() {
            prop_assert_eq!(&g.keys[gi], k);
            prop_assert_eq!(g.group(gi), idx.as_slice());
        }
        let means = group_mean3(&pts, &g);
        for (gi, idx) in b.values().enumerate() {
            let n = idx.len() as f64;
            for a in 0..3 {
                let m: f64 = idx.iter().map(|&i| pts[i as usize][a]).sum::<f64>() / n;
                prop_assert!((means[gi][a] - m).abs() <= 1e-12 * (1.0 + m.abs()));
            }
            let xs: Vec<f64> = pts.iter().map(|p| p[0]).collect();
            prop_assert!((group_mean(&xs, &g)[gi] - means[gi][0]).abs() <= 1e-12);
        }
        let near = voxel_nearest(&pts, v, &NoProgress).unwrap();
        prop_assert_eq!(near.len(), b.len());
        for (gi, idx) in b.values().enumerate() {
            prop_assert!(idx.contains(&(near[gi] as u32)));
            let d = |i: usize| (0..3).map(|a| (pts[i][a] - means[gi][a]).powi(2)).sum::<f64>();
            let best = idx.iter().map(|&i| d(i as usize)).fold(f64::INFINITY, f64::min);
            prop_assert_eq!(d(near[gi]), best);
        }
    }

    #[test]
    fn algo_random_and_uniform_properties(pts in cloud(80), ratio in 0.0f64..=1.0, seed: u64, k in 1usize..7) {
        let fin: Vec<usize> = (0..pts.len()).filter(|&i| pts[i][0].is_finite()).collect();
        let r = random(&pts, RandomParams { ratio, seed }).unwrap();
        prop_assert_eq!(r.len(), (ratio * fin.len() as f64).floor() as usize);
        prop_assert!(r.windows(2).all(|w| w[0] < w[1]));
        prop_assert!(r.iter().all(|i| fin.contains(i)));
        prop_assert_eq!(&r, &random(&pts, RandomParams { ratio, seed }).unwrap());
        let u = uniform(&pts, k).unwrap();
        let want: Vec<usize> = (0..pts.len()).step_by(k).filter(|i| fin.contains(i)).collect();
        prop_assert_eq!(u, want);
    }

    #[test]
    fn algo_farthest_point_is_greedy(pts in cloud(60), count in 0usize..20) {
        let fin: Vec<usize> = (0..pts.len()).filter(|&i| pts[i][0].is_finite()).collect();
        let out = farthest_point(&pts, FarthestParams { count, seed: None }, &NoProgress).unwrap();
        prop_assert_eq!(out.len(), count.min(fin.len()));
        let mut seen = std::collections::HashSet::new();
        prop_assert!(out.iter().all(|i| seen.insert(*i)), "no index twice");
        if let Some(&first) = out.first() {
            prop_assert_eq!(first, fin[0]);
        }
        // Brute force greedy: each next pick maximises the distance to the picked set.
        let d2 = |a: usize, b: usize| (0..3).map(|x| (pts[a][x] - pts[b][x]).powi(2)).sum::<f64>();
        for s in 1..out.len() {
            let dmin = |i: usize| out[..s].iter().map(|&j| d2(i, j)).fold(f64::INFINITY, f64::min);
            let best = fin.iter().filter(|i| !out[..s].contains(i)).map(|&i| dmin(i)).fold(f64::NEG_INFINITY, f64::max);
            prop_assert_eq!(dmin(out[s]), best);
        }
    }
}

#[test]
fn algo_voxel_edge_cases() {
    let none = voxel_groups(&[], 1.0, &NoProgress).unwrap();
    assert!(none.is_empty());
    assert_eq!(none.offsets, vec![0]);
    let nan = voxel_groups(
        &[[f64::NAN, 0.0, 0.0], [0.0, f64::INFINITY, 0.0]],
        1.0,
        &NoProgress,
    )
    .unwrap();
    assert!(nan.is_empty());
    let one = voxel_groups(&[[3.0, 4.0, 5.0]], 1.0, &NoProgress).unwrap();
    assert_eq!((one.len(), one.keys[0]), (1, [0, 0, 0]));
    let dup = vec![[1.0, 2.0, 3.0]; 1000];
    let g = voxel_groups(&dup, 0.01, &NoProgress).unwrap();
    assert_eq!(g.len(), 1);
    assert_eq!(group_mean3(&dup, &g), vec![[1.0, 2.0, 3.0]]);
    for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        assert!(voxel_groups(&dup, bad, &NoProgress).is_err(), "voxel {bad}");
    }
    // Open3D's "voxel_size is too small" check: more than i32::MAX voxels along an axis.
    assert!(voxel_groups(&[[0.0; 3], [1e9, 0.0, 0.0]], 1e-3, &NoProgress).is_err());
    assert!(uniform(&dup, 0).is_err());
    assert!(
        random(
            &dup,
            RandomParams {
                ratio: 1.5,
                seed: 0
            }
        )
        .is_err()
    );
}

#[test]
fn algo_voxel_utm_offset_matches_origin() {
    // A float32-like cloud at UTM scale and the same cloud shifted by an exactly representable
    // offset give the same groups, and means that agree to 1e-9 m after shifting back.
    let mut s = 1u64;
    let mut rnd = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let off = [500_000.0, 5_400_000.0, 300.0];
    let local: Vec<[f64; 3]> = (0..5000)
        .map(|_| [rnd() * 100.0, rnd() * 100.0, rnd() * 10.0].map(|c| (c * 32.0).round() / 32.0))
        .collect();
    let utm: Vec<[f64; 3]> = local
        .iter()
        .map(|p| [p[0] + off[0], p[1] + off[1], p[2] + off[2]])
        .collect();
    let a = voxel_groups(&local, 2.0, &NoProgress).unwrap();
    let b = voxel_groups(&utm, 2.0, &NoProgress).unwrap();
    assert_eq!(a.indices, b.indices);
    assert_eq!(a.offsets, b.offsets);
    let ma = group_mean3(&local, &a);
    let mb = group_mean3(&utm, &b);
    for (p, q) in ma.iter().zip(&mb) {
        for k in 0..3 {
            assert!((p[k] + off[k] - q[k]).abs() < 1e-9, "{p:?} vs {q:?}");
        }
    }
}

#[test]
fn algo_renormalize_unit_and_zero() {
    let mut n = vec![[0.0, 0.0, 2.0], [0.0, 0.0, 0.0], [1.0, 1.0, 0.0]];
    renormalize(&mut n);
    assert_eq!(n[0], [0.0, 0.0, 1.0]);
    assert_eq!(n[1], [0.0, 0.0, 0.0]);
    assert!((n[2][0] - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-15);
}

#[test]
fn algo_voxel_matches_open3d_references() {
    use crate::common::{REFERENCE_CLOUDS, load_positions, reference};
    for (name, path) in REFERENCE_CLOUDS {
        let pts = load_positions(path);
        let r = reference(name, "voxel");
        let v = r["params"]["voxel_size"].as_f64().unwrap();
        let g = voxel_groups(&pts, v, &NoProgress).unwrap();
        let c = group_mean3(&pts, &g);
        let want: Vec<[f64; 3]> = serde_json::from_value(r["points"].clone()).unwrap();
        assert_eq!(c.len(), want.len(), "{name}: voxel count");
        // Match each centroid to its nearest reference point (the reference is rounded to 1e-7, so
        // a lexicographic sort could order ties differently); the matching must be one-to-one.
        let idx = pointd::algo::spatial::KdIndex::new(&want).unwrap();
        let mut used = vec![false; want.len()];
        for p in &c {
            let q = idx.nearest(p).unwrap();
            let w = want[q.index];
            for k in 0..3 {
                assert!(
                    (p[k] - w[k]).abs() <= 1e-6 * w[k].abs().max(1.0),
                    "{name}: {p:?} vs {w:?}"
                );
            }
            assert!(
                !std::mem::replace(&mut used[q.index], true),
                "{name}: {w:?} matched twice"
            );
        }
    }
}
