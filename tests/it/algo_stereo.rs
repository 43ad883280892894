//! Stereo SGM against rendered ground truth: bad-pixel rate and density on textured scenes, LR check
//! on occlusions, census vs brute force, edge cases.

use pointd::algo::NoProgress;
use pointd::algo::render::{Camera, Scene, StereoRender, scenes};
use pointd::algo::stereo::{Disparity, SgmParams, census, sgm};
use proptest::prelude::*;

pub const CAM: Camera = Camera {
    width: 320,
    height: 240,
    f: 300.0,
    cx: 159.5,
    cy: 119.5,
};
pub const BASELINE: f64 = 0.12;

fn params() -> SgmParams {
    SgmParams {
        num_disparities: 32,
        ..SgmParams::default()
    }
}

/// (bad-pixel rate among valid non-occluded pixels, density over non-occluded pixels).
pub fn score(r: &StereoRender, d: &Disparity) -> (f64, f64) {
    let (mut n, mut valid, mut bad) = (0usize, 0usize, 0usize);
    for i in 0..d.values.len() {
        if r.occluded[i] {
            continue;
        }
        n += 1;
        let v = d.values[i];
        if v.is_finite() {
            valid += 1;
            if (v - r.disparity[i]).abs() > 1.0 {
                bad += 1;
            }
        }
    }
    (
        bad as f64 / valid.max(1) as f64,
        valid as f64 / n.max(1) as f64,
    )
}

fn run_scene(scene: &Scene) -> (f64, f64, StereoRender, Disparity) {
    let r = scene.render_stereo(&CAM, BASELINE, 3);
    let d = sgm(
        &r.left,
        &r.right,
        CAM.width,
        CAM.height,
        &params(),
        &NoProgress,
    )
    .unwrap();
    let (bad, density) = score(&r, &d);
    (bad, density, r, d)
}

#[test]
fn boxes_scene_meets_targets() {
    let (bad, density, _, _) = run_scene(&scenes::boxes(7));
    eprintln!("boxes: bad {bad:.4} density {density:.4}");
    assert!(bad <= 0.05, "bad-pixel rate {bad}");
    assert!(density >= 0.90, "density {density}");
}

#[test]
fn slanted_scene_meets_targets() {
    let (bad, density, _, _) = run_scene(&scenes::slanted(11));
    eprintln!("slanted: bad {bad:.4} density {density:.4}");
    assert!(bad <= 0.05, "bad-pixel rate {bad}");
    assert!(density >= 0.90, "density {density}");
}

#[test]
fn disparity_count_not_multiple_of_16_is_handled() {
    let r = scenes::boxes(7).render_stereo(&CAM, BASELINE, 3);
    let p = SgmParams {
        num_disparities: 23,
        ..SgmParams::default()
    };
    let d = sgm(&r.left, &r.right, CAM.width, CAM.height, &p, &NoProgress).unwrap();
    let (bad, density) = score(&r, &d);
    assert!(bad <= 0.05 && density >= 0.9, "bad {bad} density {density}");
}

#[test]
fn lr_check_invalidates_occluded_pixels() {
    let (_, _, r, with_check) = run_scene(&scenes::boxes(7));
    let without = sgm(
        &r.left,
        &r.right,
        CAM.width,
        CAM.height,
        &SgmParams {
            lr_max_diff: None,
            median: false,
            ..params()
        },
        &NoProgress,
    )
    .unwrap();
    // The cores of the occluded strips beside the boxes (one pixel in from either side: the
    // block-size window blurs the strip's edges), not the left border the right camera never sees.
    let w = CAM.width;
    let occluded: Vec<usize> = (0..r.occluded.len())
        .filter(|&i| {
            let x = i % w;
            x > 20 && x + 1 < w && (i - 1..=i + 1).all(|j| r.occluded[j])
        })
        .collect();
    assert!(
        occluded.len() > 100,
        "the scene has occlusions: {}",
        occluded.len()
    );
    let invalid = |d: &Disparity| {
        occluded
            .iter()
            .filter(|&&i| !d.values[i].is_finite())
            .count() as f64
            / occluded.len() as f64
    };
    let (a, b) = (invalid(&with_check), invalid(&without));
    eprintln!("occluded pixels invalidated: with LR check {a:.3}, without {b:.3}");
    assert!(a >= 0.8, "LR check invalidated only {a} of occluded pixels");
    assert!(a > b + 0.5, "LR check {a} vs none {b}");
}

#[test]
fn uniform_images_give_low_density_without_panic() {
    let img = vec![128.0f32; 64 * 48];
    let d = sgm(&img, &img, 64, 48, &params(), &NoProgress).unwrap();
    assert!(d.density() < 0.1, "density {}", d.density());
}

#[test]
fn tiny_images_and_bad_inputs() {
    for (w, h) in [(1, 1), (2, 3), (5, 1), (1, 7), (10, 10)] {
        let l: Vec<f32> = (0..w * h).map(|i| (i * 37 % 11) as f32).collect();
        let d = sgm(&l, &l, w, h, &params(), &NoProgress).unwrap();
        assert_eq!(d.values.len(), w * h);
    }
    let l = vec![0.0f32; 12];
    assert!(sgm(&l, &l[..8], 4, 3, &params(), &NoProgress).is_err());
    let even = SgmParams {
        block_size: 4,
        ..params()
    };
    assert!(sgm(&l, &l, 4, 3, &even, &NoProgress).is_err());
}

fn brute_census(img: &[f32], w: usize, h: usize) -> Vec<u64> {
    let mut out = Vec::new();
    for y in 0..h as i64 {
        for x in 0..w as i64 {
            let c = img[(y * w as i64 + x) as usize];
            let mut bits = Vec::new();
            for dy in -3i64..=3 {
                for dx in -4i64..=4 {
                    if dx == 0 && dy == 0 {
                        continue;
                    }
                    let xx = (x + dx).max(0).min(w as i64 - 1);
                    let yy = (y + dy).max(0).min(h as i64 - 1);
                    bits.push(img[(yy * w as i64 + xx) as usize] < c);
                }
            }
            out.push(bits.iter().fold(0u64, |acc, &b| acc * 2 + b as u64));
        }
    }
    out
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]
    #[test]
    fn census_matches_brute_force(w in 1usize..14, h in 1usize..10, seed in any::<u64>()) {
        let mut s = seed;
        let img: Vec<f32> = (0..w * h).map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 40) % 7) as f32
        }).collect();
        prop_assert_eq!(census(&img, w, h), brute_census(&img, w, h));
    }

    #[test]
    fn constant_shift_is_recovered(shift in 0usize..12, seed in any::<u64>()) {
        // Right view = left view shifted by `shift` pixels: every interior pixel has that disparity.
        let (w, h) = (64usize, 24usize);
        let scene = pointd::algo::render::Scene { surfaces: vec![], seed };
        let wide: Vec<f32> = (0..(w + shift) * h)
            .map(|i| {
                let (x, y) = ((i % (w + shift)) as f64, (i / (w + shift)) as f64);
                (255.0 * pointd::algo::render::value_noise(scene.seed, [x * 0.45, y * 0.45, 0.5])) as f32
            })
            .collect();
        let left: Vec<f32> = (0..w * h).map(|i| wide[(i / w) * (w + shift) + i % w]).collect();
        let right: Vec<f32> = (0..w * h).map(|i| wide[(i / w) * (w + shift) + i % w + shift]).collect();
        let p = SgmParams { num_disparities: 16, ..SgmParams::default() };
        let d = sgm(&left, &right, w, h, &p, &NoProgress).unwrap();
        let mut checked = 0;
        for y in 4..h - 4 {
            for x in 20..w - 5 {
                let v = d.values[y * w + x];
                if v.is_finite() {
                    checked += 1;
                    prop_assert!((v - shift as f32).abs() < 0.5, "({x},{y}): {v} vs {shift}");
                }
            }
        }
        prop_assert!(checked > 300, "only {checked} valid");
    }
}

#[test]
fn canceled_matching_stops_with_canceled() {
    let p = pointd::algo::FlagProgress::default();
    p.0.store(true, std::sync::atomic::Ordering::Relaxed);
    let img: Vec<f32> = (0..64 * 48).map(|i| (i * 7 % 13) as f32).collect();
    let r = sgm(&img, &img, 64, 48, &params(), &p);
    assert_eq!(r, Err(pointd::algo::AlgoError::Canceled));
}
