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
