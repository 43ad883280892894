//! tests: algo_iss — ISS keypoints against Open3D 0.20 (`compute_iss_keypoints`, default and
//! explicit radii), brute-force neighbourhoods, UTM and edge cases, and the `features` job's `iss`.

use pointd::algo::NoProgress;
use pointd::algo::iss::{IssParams, iss_keypoints};
use pointd::jobs::JobSpec;
use proptest::prelude::*;

use crate::common::{data, load_ply};

fn fixture() -> serde_json::Value {
    let p = data("fixtures/iss/open3d_iss.json");
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn params_of(c: &serde_json::Value) -> IssParams {
    let radius = |k: &str| Some(c[k].as_f64().unwrap()).filter(|r| *r > 0.0);
    IssParams {
        salient_radius: radius("salientRadius"),
        non_max_radius: radius("nonMaxRadius"),
        gamma21: c["gamma21"].as_f64().unwrap(),
        gamma32: c["gamma32"].as_f64().unwrap(),
        min_neighbors: c["minNeighbors"].as_u64().unwrap() as usize,
    }
}

#[test]
fn iss_matches_open3d_on_every_fixture_case() {
    for c in fixture()["cases"].as_array().unwrap() {
        let cloud = load_ply(&format!(
            "fixtures/register/{}",
            c["cloud"].as_str().unwrap()
        ));
        let r = iss_keypoints(&cloud.positions, &params_of(c), &NoProgress).unwrap();
        let theirs: Vec<usize> = c["keypoints"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect();
        // Equal, but for exact ties: points whose salient neighbourhoods are the same set have the
        // same score, and pointd keeps every tied maximum, where Open3D's raw-sum covariance
        // rounds differently per point and so keeps one or none of them (explicit radii: cow 930
        // ties 925, 2017 ties 2013 and 2015; room 4609). Every extra point must be such a tie.
        let missing: Vec<_> = theirs.iter().filter(|i| !r.indices.contains(i)).collect();
        assert!(missing.is_empty(), "{c}: Open3D's {missing:?} missing");
        let p = params_of(c);
        let extra: Vec<usize> = r
            .indices
            .iter()
            .copied()
            .filter(|i| !theirs.contains(i))
            .collect();
        if !extra.is_empty() {
            let pts = &cloud.positions;
            let nr = r.non_max_radius;
            let scores = brute_scores(
                pts,
                &IssParams {
                    salient_radius: Some(r.salient_radius),
                    ..p
                },
            );
            for &i in &extra {
                let tie = (0..pts.len()).any(|j| {
                    j != i
                        && (0..3).map(|k| (pts[i][k] - pts[j][k]).powi(2)).sum::<f64>() < nr * nr
                        && (scores[j] - scores[i]).abs() <= 1e-12 * scores[i]
                });
                assert!(tie, "{c}: extra keypoint {i} has no tied neighbour");
            }
        }
        assert!(extra.len() <= 2, "{c}: {extra:?}");
        for l in &r.eigenvalues {
            assert!(l[0] >= l[1] && l[1] >= l[2] && l[2] > 0.0, "{l:?}");
        }
    }
}

#[test]
fn iss_at_utm_scale_finds_the_same_keypoints() {
    let cloud = load_ply("fixtures/register/room_target.ply");
    let p = IssParams {
        salient_radius: Some(0.6),
        non_max_radius: Some(0.4),
        ..IssParams::default()
    };
    let here = iss_keypoints(&cloud.positions, &p, &NoProgress).unwrap();
    let utm: Vec<[f64; 3]> = cloud
        .positions
        .iter()
        .map(|q| [q[0] + 500_000.0, q[1] + 5_400_000.0, q[2] + 250.0])
        .collect();
    let there = iss_keypoints(&utm, &p, &NoProgress).unwrap();
    assert_eq!(here.indices, there.indices);
    assert!(!here.indices.is_empty());
}

#[test]
fn iss_edge_cases() {
    let p = IssParams::default();
    let none = iss_keypoints(&[], &p, &NoProgress).unwrap();
    assert!(none.indices.is_empty());
    // Duplicates only: resolution 0, no shape, no keypoint.
    let same = vec![[1.0, 2.0, 3.0]; 50];
    assert!(
        iss_keypoints(&same, &p, &NoProgress)
            .unwrap()
            .indices
            .is_empty()
    );
    // NaN points take no part and are never keypoints.
    let mut cow = load_ply("fixtures/register/cow_target.ply").positions;
    let base = iss_keypoints(&cow, &p, &NoProgress).unwrap();
    cow.extend([[f64::NAN; 3]; 10]);
    let with_nan = iss_keypoints(&cow, &p, &NoProgress).unwrap();
    assert_eq!(base.indices, with_nan.indices);
    for bad in [
        IssParams {
            salient_radius: Some(-1.0),
            ..p
        },
        IssParams { gamma21: 0.0, ..p },
    ] {
        assert!(iss_keypoints(&cow, &bad, &NoProgress).is_err());
    }
}

fn brute_near(pts: &[[f64; 3]], i: usize, r: f64) -> Vec<usize> {
    (0..pts.len())
        .filter(|&j| (0..3).map(|k| (pts[i][k] - pts[j][k]).powi(2)).sum::<f64>() < r * r)
        .collect()
}

/// Every point's ISS score (λ3 when salient, else 0) with brute-force neighbourhoods (O(n²)).
fn brute_scores(pts: &[[f64; 3]], p: &IssParams) -> Vec<f64> {
    let sr = p.salient_radius.unwrap();
    let near = |i: usize, r: f64| brute_near(pts, i, r);
    (0..pts.len())
        .map(|i| {
            let nb = near(i, sr);
            if nb.len() < p.min_neighbors {
                return 0.0;
            }
            let n = nb.len() as f64;
            let mean: [f64; 3] =
                std::array::from_fn(|k| nb.iter().map(|&j| pts[j][k]).sum::<f64>() / n);
            let cov = nalgebra::Matrix3::from_fn(|a, b| {
                nb.iter()
                    .map(|&j| (pts[j][a] - mean[a]) * (pts[j][b] - mean[b]))
                    .sum::<f64>()
                    / n
            });
            if cov.iter().all(|v| v.abs() <= 1e-12) {
                return 0.0;
            }
            let mut l: Vec<f64> = cov.symmetric_eigenvalues().iter().copied().collect();
            l.sort_by(|a, b| b.total_cmp(a));
            if l[2] <= pointd::algo::iss::FLAT * l[0] {
                l[2] = 0.0;
            }
            if l[1] / l[0] < p.gamma21 && l[2] / l[1] < p.gamma32 {
                l[2]
            } else {
                0.0
            }
        })
        .collect()
}

/// The ISS rule with brute-force neighbourhoods.
fn brute_iss(pts: &[[f64; 3]], p: &IssParams) -> Vec<usize> {
    let score = brute_scores(pts, p);
    let nr = p.non_max_radius.unwrap();
    (0..pts.len())
        .filter(|&i| {
            let nb = brute_near(pts, i, nr);
            score[i] > 0.0
                && nb.len() >= p.min_neighbors
                && nb.iter().all(|&j| score[i] >= score[j])
        })
        .collect()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]

    /// Random blobs: the keypoints equal the brute-force rule's (scores far from ties on random
    /// input, so the centred and the brute-force covariance agree on every comparison).
    #[test]
    fn iss_equals_brute_force(
        pts in prop::collection::vec([-1.0..1.0f64, -1.0..1.0f64, -0.3..0.3f64], 20..150),
        sr in 0.2..0.8f64, nr in 0.1..0.5f64, g in 0.5..0.99f64, mn in 3usize..8,
    ) {
        let p = IssParams { salient_radius: Some(sr), non_max_radius: Some(nr), gamma21: g, gamma32: g, min_neighbors: mn };
        let ours = iss_keypoints(&pts, &p, &NoProgress).unwrap();
        prop_assert_eq!(ours.indices, brute_iss(&pts, &p));
    }
}

#[test]
fn features_job_iss_adds_a_keypoint_cloud() {
    let cloud = load_ply("fixtures/register/cow_target.ply");
    let c = &fixture()["cases"][0];
    let spec = JobSpec::parse("features", &serde_json::json!({"features": ["iss"]})).unwrap();
    assert_eq!(
        spec.params_json()["iss"]["gamma21"],
        0.975,
        "defaults are filled in"
    );
    let out = crate::common::run_on_cloud(&spec, cloud);
    assert_eq!(out.clouds.len(), 2);
    let k = &out.clouds[1].cloud;
    assert_eq!(k.len(), c["keypoints"].as_array().unwrap().len());
    assert_eq!(out.summary["iss"]["keypoints"], k.len());
    let g21 = k.field("gamma21").unwrap().data.to_f64_vec();
    assert!(g21.iter().all(|g| *g < 0.975));
    assert!(k.field("lambda3").is_some() && k.normals().is_some());
    assert!(JobSpec::parse("features", &serde_json::json!({"iss": {"gamma21": 0.5}})).is_err());
    assert!(
        JobSpec::parse(
            "features",
            &serde_json::json!({"features": ["iss"], "iss": {"minNeighbors": 0}})
        )
        .is_err()
    );
}
