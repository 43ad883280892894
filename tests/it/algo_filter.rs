//! tests: algo_filter — KdIndex and SOR/ROR vs brute force and Open3D references, simple filters.

use pointd::algo::NoProgress;
use pointd::algo::filter::{
    CropBoxParams, RadiusParams, StatisticalParams, crop_box, non_finite, pass_through,
    radius_outlier, statistical_outlier,
};
use pointd::algo::spatial::{KdIndex, in_waves, to_original};
use pointd::cloud::{FieldData, PointCloud};
use proptest::prelude::*;

use crate::common::{REFERENCE_CLOUDS, load_positions, reference};

fn d2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

fn fin(p: &[f64; 3]) -> bool {
    p.iter().all(|c| c.is_finite())
}

/// Small clouds on a coarse lattice (duplicates, collinear and coplanar points) plus NaNs.
pub fn cloud(max: usize) -> impl Strategy<Value = Vec<[f64; 3]>> {
    prop::collection::vec(
        prop_oneof![
            4 => (0i32..5, 0i32..5, 0i32..2).prop_map(|(x, y, z)| [x as f64 * 0.5, y as f64 * 0.5, z as f64]),
            2 => (-3.0f64..3.0, -3.0f64..3.0, -3.0f64..3.0).prop_map(|(x, y, z)| [x, y, z]),
            1 => Just([f64::NAN, 1.0, 0.0]),
            1 => Just([0.0, f64::INFINITY, 0.0]),
        ],
        0..max,
    )
}

/// Brute-force Open3D SOR (exact Open3D formulas when `drop_zero`).
fn brute_sor(pts: &[[f64; 3]], k: usize, ratio: f64, drop_zero: bool) -> Vec<bool> {
    let f: Vec<usize> = (0..pts.len()).filter(|&i| fin(&pts[i])).collect();
    let avg: Vec<f64> = (0..pts.len())
        .map(|i| {
            if !fin(&pts[i]) {
                return -1.0;
            }
            let mut d: Vec<f64> = f.iter().map(|&j| d2(&pts[i], &pts[j])).collect();
            d.sort_by(f64::total_cmp);
            d.truncate(k);
            d.iter().map(|x| x.sqrt()).sum::<f64>() / d.len() as f64
        })
        .collect();
    let n = f.len() as f64;
    if f.is_empty() {
        return vec![true; pts.len()];
    }
    let pos = |a: f64| if drop_zero { a > 0.0 } else { a >= 0.0 };
    let mean = avg.iter().filter(|&&a| pos(a)).sum::<f64>() / n;
    let sq = avg
        .iter()
        .filter(|&&a| pos(a))
        .map(|a| (a - mean).powi(2))
        .sum::<f64>();
    let std = if f.len() > 1 {
        (sq / (n - 1.0)).sqrt()
    } else if drop_zero {
        f64::NAN
    } else {
        0.0
    };
    let thr = mean + ratio * std;
    avg.iter()
        .map(|&a| !(pos(a) && (a < thr || (!drop_zero && std == 0.0))))
        .collect()
}

proptest! {
    #[test]
    fn algo_kdindex_matches_brute_force(pts in cloud(80), q in (-3.0f64..3.0, -3.0f64..3.0, -1.0f64..2.0), k in 1usize..12, r in 0.05f64..3.0) {
        let q = [q.0, q.1, q.2];
        let idx = KdIndex::new(&pts).unwrap();
        let mut all: Vec<(f64, usize)> = (0..pts.len()).filter(|&i| fin(&pts[i])).map(|i| (d2(&q, &pts[i]), i)).collect();
        all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        prop_assert_eq!(idx.len(), all.len());
        let mut out = Vec::new();
        idx.knn(&q, k, &mut out);
        prop_assert_eq!(out.len(), k.min(all.len()));
        let dk: Vec<f64> = out.iter().map(|n| n.dist2).collect();
        let want: Vec<f64> = all.iter().take(k).map(|a| a.0).collect();
        prop_assert_eq!(&dk, &want);
        for n in &out {
            prop_assert_eq!(n.dist2, d2(&q, &pts[n.index]));
        }
        idx.hybrid(&q, k, r, &mut out);
        let want: Vec<f64> = all.iter().take(k).map(|a| a.0).filter(|&d| d < r * r).collect();
        prop_assert_eq!(out.iter().map(|n| n.dist2).collect::<Vec<_>>(), want);
        // Strict radius: a lattice point at exactly r is excluded.
        let within: Vec<usize> = all.iter().filter(|a| a.0 < r * r).map(|a| a.1).collect();
        prop_assert_eq!(idx.radius_count(&q, r), within.len());
        idx.radius(&q, r, &mut out);
        let mut got: Vec<usize> = out.iter().map(|n| n.index).collect();
        got.sort_unstable();
        let mut w = within.clone();
        w.sort_unstable();
        prop_assert_eq!(got, w);
        for p in &pts {
            if fin(p) {
                prop_assert_eq!(idx.radius_count(p, 0.5), all.iter().filter(|a| d2(p, &pts[a.1]) < 0.25).count());
            }
        }
    }

    /// Clouds big enough for a deep tree (LEAF is 32): the slot-order queries the algorithms use.
    #[test]
    fn algo_kdindex_slot_queries_match_brute_force(pts in cloud(700), k in 1usize..40, r in 0.05f64..2.0, cap in 0usize..30, below_frac in 0.0f64..1.0) {
        let idx = KdIndex::new(&pts).unwrap();
        let sp = idx.points();
        let ids = idx.slot_ids();
        prop_assert_eq!(sp.len(), idx.len());
        for (s, &i) in ids.iter().enumerate() {
            prop_assert_eq!(sp[s], pts[i as usize]);
        }
        let r2 = r * r;
        let below = (below_frac * sp.len() as f64) as usize;
        let mut out = Vec::new();
        for q in sp.iter().step_by(7) {
            let mut all: Vec<f64> = sp.iter().map(|p| d2(q, p)).collect();
            all.sort_by(f64::total_cmp);
            idx.knn_slots(q, k, Some(r2), &mut out);
            let want: Vec<f64> = all.iter().copied().filter(|&d| d < r2).take(k).collect();
            prop_assert_eq!(out.iter().map(|n| n.dist2).collect::<Vec<_>>(), want);
            for n in &out {
                prop_assert_eq!(n.dist2, d2(q, &sp[n.slot as usize]));
            }
            idx.knn_slots(q, k, None, &mut out);
            prop_assert_eq!(out.iter().map(|n| n.dist2).collect::<Vec<_>>(), all.iter().copied().take(k).collect::<Vec<_>>());
            let within = all.iter().filter(|&&d| d < r2).count();
            prop_assert_eq!(idx.radius_count_capped(q, r2, cap), within.min(cap));
            let mut got = Vec::new();
            idx.slots_within(q, r2, below, |s| got.push(s as usize));
            got.sort_unstable();
            let want: Vec<usize> = (0..below).filter(|&s| d2(q, &sp[s]) < r2).collect();
            prop_assert_eq!(got, want);
        }
    }

    #[test]
    fn algo_sor_ror_match_brute_force(pts in cloud(70), k in 1usize..10, ratio in -1.0f64..3.0, nb in 0usize..6, r in 0.2f64..2.0, dz: bool) {
        let got = statistical_outlier(&pts, StatisticalParams { nb_neighbors: k, std_ratio: ratio, drop_zero_distance: dz }, &NoProgress).unwrap();
        prop_assert_eq!(got, brute_sor(&pts, k, ratio, dz));
        let got = radius_outlier(&pts, RadiusParams { nb_points: nb, radius: r }, &NoProgress).unwrap();
        let want: Vec<bool> = pts.iter().map(|p| !(fin(p) && pts.iter().filter(|q| fin(q) && d2(p, q) < r * r).count() > nb)).collect();
        prop_assert_eq!(got, want);
    }
}

/// Clouds big enough for many kd leaves (leaf-batched kNN of SOR): a fine lattice with
/// duplicates, a dense cluster and scattered points, optionally at UTM scale.
fn leafy_cloud() -> impl Strategy<Value = Vec<[f64; 3]>> {
    (
        prop::collection::vec(
            prop_oneof![
                3 => (0i32..12, 0i32..12, 0i32..3).prop_map(|(x, y, z)| [x as f64 * 0.25, y as f64 * 0.25, z as f64 * 0.1]),
                3 => (0.0f64..0.3, 0.0f64..0.3, 0.0f64..0.3).prop_map(|(x, y, z)| [x, y, z]),
                2 => (-3.0f64..6.0, -3.0f64..6.0, -1.0f64..1.0).prop_map(|(x, y, z)| [x, y, z]),
                1 => Just([f64::NAN, 0.0, 0.0]),
            ],
            100..700,
        ),
        any::<bool>(),
    )
        .prop_map(|(pts, utm)| {
            let shift = if utm { [5.0e5, 5.4e6, 300.0] } else { [0.0; 3] };
            pts.iter().map(|p| [p[0] + shift[0], p[1] + shift[1], p[2] + shift[2]]).collect()
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn algo_sor_many_leaves_matches_brute_force(pts in leafy_cloud(), k in 1usize..30, ratio in 0.0f64..3.0, dz: bool) {
        let p = StatisticalParams { nb_neighbors: k, std_ratio: ratio, drop_zero_distance: dz };
        let got = statistical_outlier(&pts, p, &NoProgress).unwrap();
        prop_assert_eq!(got, brute_sor(&pts, k, ratio, dz));
    }
}

fn kept(mask: &[bool]) -> Vec<u64> {
    (0..mask.len())
        .filter(|&i| !mask[i])
        .map(|i| i as u64)
        .collect()
}

#[test]
fn algo_sor_matches_open3d_references() {
    for (name, path) in REFERENCE_CLOUDS {
        let pts = load_positions(path);
        let r = reference(name, "sor");
        let p = StatisticalParams {
            nb_neighbors: r["params"]["nb_neighbors"].as_u64().unwrap() as usize,
            std_ratio: r["params"]["std_ratio"].as_f64().unwrap(),
            drop_zero_distance: true,
        };
        let want: Vec<u64> = serde_json::from_value(r["kept"].clone()).unwrap();
        let got = statistical_outlier(&pts, p, &NoProgress).unwrap();
        assert_eq!(kept(&got), want, "{name}: SOR (Open3D mode)");
        // These clouds have no all-duplicate neighbourhoods, so the default mode agrees too.
        let got = statistical_outlier(
            &pts,
            StatisticalParams {
                drop_zero_distance: false,
                ..p
            },
            &NoProgress,
        )
        .unwrap();
        assert_eq!(kept(&got), want, "{name}: SOR (default mode)");
    }
}

#[test]
fn algo_ror_matches_open3d_references() {
    for (name, path) in REFERENCE_CLOUDS {
        let pts = load_positions(path);
        let r = reference(name, "ror");
        let p = RadiusParams {
            nb_points: r["params"]["nb_points"].as_u64().unwrap() as usize,
            radius: r["params"]["radius"].as_f64().unwrap(),
        };
        let want: Vec<u64> = serde_json::from_value(r["kept"].clone()).unwrap();
        assert_eq!(
            kept(&radius_outlier(&pts, p, &NoProgress).unwrap()),
            want,
            "{name}: ROR"
        );
    }
}

#[test]
fn algo_filters_utm_same_as_shifted() {
    let utm = load_positions("fixtures/samp11-utm.ply");
    // An exactly representable shift: float32 UTM values minus whole metres stay exact in f64.
    let shifted: Vec<[f64; 3]> = utm
        .iter()
        .map(|p| [p[0] - 512_000.0, p[1] - 5_403_000.0, p[2]])
        .collect();
    let sp = StatisticalParams::default();
    assert_eq!(
        statistical_outlier(&utm, sp, &NoProgress).unwrap(),
        statistical_outlier(&shifted, sp, &NoProgress).unwrap()
    );
    let rp = RadiusParams {
        nb_points: 8,
        radius: 3.0,
    };
    assert_eq!(
        radius_outlier(&utm, rp, &NoProgress).unwrap(),
        radius_outlier(&shifted, rp, &NoProgress).unwrap()
    );
}

#[test]
fn algo_filter_edge_cases() {
    let none: Vec<[f64; 3]> = vec![];
    assert!(
        statistical_outlier(&none, StatisticalParams::default(), &NoProgress)
            .unwrap()
            .is_empty()
    );
    assert!(
        radius_outlier(&none, RadiusParams::default(), &NoProgress)
            .unwrap()
            .is_empty()
    );
    let one = [[1.0, 2.0, 3.0]];
    assert_eq!(
        statistical_outlier(&one, StatisticalParams::default(), &NoProgress).unwrap(),
        vec![false]
    );
    assert_eq!(
        radius_outlier(
            &one,
            RadiusParams {
                nb_points: 0,
                radius: 1.0
            },
            &NoProgress
        )
        .unwrap(),
        vec![false]
    );
    // All duplicates: the default keeps them, Open3D's mode drops them all.
    let dup = vec![[1.0, 1.0, 1.0]; 50];
    assert!(
        statistical_outlier(&dup, StatisticalParams::default(), &NoProgress)
            .unwrap()
            .iter()
            .all(|&o| !o)
    );
    let o3d = StatisticalParams {
        drop_zero_distance: true,
        ..Default::default()
    };
    assert!(
        statistical_outlier(&dup, o3d, &NoProgress)
            .unwrap()
            .iter()
            .all(|&o| o)
    );
    let nan = [[f64::NAN, 0.0, 0.0], [0.0, 0.0, 0.0], [0.1, 0.0, 0.0]];
    assert_eq!(
        radius_outlier(
            &nan,
            RadiusParams {
                nb_points: 1,
                radius: 0.5
            },
            &NoProgress
        )
        .unwrap(),
        vec![true, false, false]
    );
    assert!(
        statistical_outlier(
            &dup,
            StatisticalParams {
                nb_neighbors: 0,
                ..Default::default()
            },
            &NoProgress
        )
        .is_err()
    );
    assert!(
        radius_outlier(
            &dup,
            RadiusParams {
                nb_points: 1,
                radius: -1.0
            },
            &NoProgress
        )
        .is_err()
    );
    let flag = pointd::algo::FlagProgress::default();
    flag.0.store(true, std::sync::atomic::Ordering::Relaxed);
    assert_eq!(
        statistical_outlier(&dup, StatisticalParams::default(), &flag),
        Err(pointd::algo::AlgoError::Canceled)
    );
    // Simple filters.
    assert_eq!(
        pass_through(&[0.0, 1.0, 2.0, f64::NAN], 0.5, 2.0).unwrap(),
        vec![true, false, false, true]
    );
    assert!(pass_through(&[0.0], 2.0, 1.0).is_err());
    let pts = [
        [0.0, 0.0, 0.0],
        [1.0, 1.0, 1.0],
        [2.0, 0.0, 0.0],
        [f64::NAN, 0.0, 0.0],
    ];
    let cb = CropBoxParams {
        min_bound: [0.0; 3],
        max_bound: [1.0; 3],
        invert: false,
    };
    assert_eq!(crop_box(&pts, cb).unwrap(), vec![false, false, true, true]);
    assert_eq!(
        crop_box(&pts, CropBoxParams { invert: true, ..cb }).unwrap(),
        vec![true, true, false, true]
    );
    assert_eq!(non_finite(&pts), vec![false, false, false, true]);
}

proptest! {
    /// The in-place permutation equals the plain scatter into a fresh vector, for any subset of
    /// named indices in any order (the non-finite points of a kd-tree are the unnamed ones).
    #[test]
    fn algo_to_original_equals_a_scatter(n in 0usize..300, seed: u64, keep_frac in 0.0f64..1.0) {
        let mut rng = seed | 1;
        let mut next = || { rng ^= rng << 13; rng ^= rng >> 7; rng ^= rng << 17; rng };
        let mut ids: Vec<u32> = (0..n as u32).filter(|_| (next() % 1000) as f64 / 1000.0 < keep_frac).collect();
        for i in (1..ids.len()).rev() {
            let j = (next() % (i as u64 + 1)) as usize;
            ids.swap(i, j);
        }
        let by_slot: Vec<i64> = (0..ids.len() as i64).map(|s| s * 7 + 1).collect();
        let mut want = vec![-1i64; n];
        for (s, &i) in ids.iter().enumerate() {
            want[i as usize] = by_slot[s];
        }
        prop_assert_eq!(to_original(by_slot, &ids, n, -1), want);
    }

    /// Wave by wave, the units' results come back concatenated in unit order.
    #[test]
    fn algo_in_waves_keeps_unit_order(units in 0usize..700, per in 0usize..5) {
        let mut out = Vec::new();
        in_waves(units, &mut out, |u| Ok((0..per).map(|k| (u, k)).collect())).unwrap();
        let want: Vec<(usize, usize)> = (0..units).flat_map(|u| (0..per).map(move |k| (u, k))).collect();
        prop_assert_eq!(out, want);
    }

    /// Compacting in place gives the cloud `select` of the kept indices gives.
    #[test]
    fn cloud_retain_mask_equals_select(mask in prop::collection::vec(any::<bool>(), 0..200)) {
        let n = mask.len();
        let mut c = PointCloud::from_positions((0..n).map(|i| [i as f64, -(i as f64), 0.5]).collect());
        c.set_field("intensity", FieldData::F32((0..n).map(|i| i as f32 * 0.5).collect()));
        c.set_field("label", FieldData::I32((0..n as i32).collect()));
        let keep: Vec<usize> = (0..n).filter(|&i| mask[i]).collect();
        let want = c.select(&keep);
        c.retain_mask(&mask);
        prop_assert_eq!(c, want);
    }
}
