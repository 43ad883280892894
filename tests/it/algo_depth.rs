//! depthToCloud: against Open3D's own output (fixtures), against rendered ground truth (every point
//! on the true surface within the depth quantisation), reprojection identity, edge cases.

use nalgebra::Matrix4;
use pointd::algo::NoProgress;
use pointd::algo::depth::{DepthParams, Intrinsics, depth_to_points, project};
use pointd::algo::render::{Camera, scenes};
use pointd::cloud::image::{Image, Pixels};
use pointd::io::image::{decode, encode_png};
use proptest::prelude::*;

use crate::common::data;

fn reference() -> serde_json::Value {
    let text = std::fs::read_to_string(data("depth/open3d_reference.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn load(name: &str) -> Image {
    decode(&std::fs::read(data(name)).unwrap(), u64::MAX)
        .unwrap()
        .1
}

fn params(r: &serde_json::Value, stride: usize, extrinsic: bool) -> DepthParams {
    let f = |k: &str| r[k].as_f64().unwrap();
    let e = &r["extrinsic"];
    DepthParams {
        intrinsics: Intrinsics {
            fx: f("fx"),
            fy: f("fy"),
            cx: f("cx"),
            cy: f("cy"),
        },
        depth_scale: 1000.0,
        depth_trunc: 3.0,
        stride,
        extrinsic: extrinsic.then(|| Matrix4::from_fn(|i, j| e[i][j].as_f64().unwrap())),
    }
}

fn assert_points(ours: &[[f64; 3]], theirs: &serde_json::Value, tol: f64) {
    let theirs = theirs.as_array().unwrap();
    assert_eq!(ours.len(), theirs.len(), "point count differs from Open3D");
    for (i, (a, b)) in ours.iter().zip(theirs).enumerate() {
        for k in 0..3 {
            let b = b[k].as_f64().unwrap();
            assert!(
                (a[k] - b).abs() <= tol,
                "point {i} coord {k}: {} vs {b}",
                a[k]
            );
        }
    }
}

#[test]
fn matches_open3d_create_from_depth_image() {
    let r = reference();
    let depth = load("depth/depth.png");
    assert_eq!((depth.width, depth.height, depth.bit_depth()), (64, 48, 16));
    let values = depth.first_channel();
    let plain = depth_to_points(&values, 64, 48, &params(&r, 1, false), &NoProgress).unwrap();
    assert_points(&plain.positions, &r["plain"], 1e-12);
    let posed = depth_to_points(&values, 64, 48, &params(&r, 2, true), &NoProgress).unwrap();
    // Open3D inverts the extrinsic with Eigen; the inverse differs from nalgebra's in the last bits.
    assert_points(&posed.positions, &r["posedStride2"], 1e-9);
}

#[test]
fn colours_match_open3d_rgbd() {
    let r = reference();
    let depth = load("depth/depth.png");
    let color = load("depth/color.png");
    let pts = depth_to_points(
        &depth.first_channel(),
        64,
        48,
        &params(&r, 1, true),
        &NoProgress,
    )
    .unwrap();
    assert_points(&pts.positions, &r["colored"], 1e-9);
    let rgb = color.rgb8();
    for (i, (&p, c)) in pts
        .pixels
        .iter()
        .zip(r["colors"].as_array().unwrap())
        .enumerate()
    {
        for k in 0..3 {
            assert_eq!(
                rgb[p][k] as i64,
                c[k].as_i64().unwrap(),
                "colour of point {i}"
            );
        }
    }
}

#[test]
fn rendered_depth_png_points_lie_on_the_true_surface() {
    let cam = Camera {
        width: 160,
        height: 120,
        f: 150.0,
        cx: 79.5,
        cy: 59.5,
    };
    let scene = scenes::boxes(3);
    let z = scene.render_depth(&cam);
    let mm: Vec<u16> = z
        .iter()
        .map(|&z| {
            if z.is_finite() {
                (z * 1000.0).round().min(65535.0) as u16
            } else {
                0
            }
        })
        .collect();
    let img = Image::grey(cam.width, cam.height, Pixels::U16(mm.clone())).unwrap();
    let mut png = Vec::new();
    encode_png(&img, &mut png).unwrap();
    let decoded = decode(&png, u64::MAX).unwrap().1;
    assert_eq!(decoded.pixels, Pixels::U16(mm.clone()));
    let p = DepthParams {
        intrinsics: Intrinsics {
            fx: cam.f,
            fy: cam.f,
            cx: cam.cx,
            cy: cam.cy,
        },
        depth_scale: 1000.0,
        depth_trunc: 10.0,
        stride: 1,
        extrinsic: None,
    };
    let pts = depth_to_points(
        &decoded.first_channel(),
        cam.width,
        cam.height,
        &p,
        &NoProgress,
    )
    .unwrap();
    let expected = mm.iter().filter(|&&d| d > 0).count();
    assert_eq!(pts.positions.len(), expected);
    let mut worst = 0.0f64;
    for (q, &pix) in pts.positions.iter().zip(&pts.pixels) {
        let (u, v) = ((pix % cam.width) as f64, (pix / cam.width) as f64);
        let dir_len =
            (((u - cam.cx) / cam.f).powi(2) + ((v - cam.cy) / cam.f).powi(2) + 1.0).sqrt();
        // Rounding to whole millimetres moves a point by at most 0.5 mm in z along its ray.
        let tol = 0.5e-3 * dir_len + 1e-6;
        let dist = scene.distance(*q);
        worst = worst.max(dist / tol);
        assert!(
            dist <= tol,
            "point {q:?} of pixel {pix} is {dist} m off the surface"
        );
    }
    eprintln!("worst distance / quantisation bound: {worst:.3}");
}

#[test]
fn trunc_zero_nan_and_stride_are_skipped() {
    let p = DepthParams {
        intrinsics: Intrinsics {
            fx: 1.0,
            fy: 1.0,
            cx: 0.0,
            cy: 0.0,
        },
        depth_scale: 1.0,
        depth_trunc: 3.0,
        stride: 1,
        extrinsic: None,
    };
    let d = [0.0, 1.0, f32::NAN, 3.0, 2.999, -1.0, f32::INFINITY, 2.0];
    let pts = depth_to_points(&d, 8, 1, &p, &NoProgress).unwrap();
    assert_eq!(pts.pixels, vec![1, 4, 7]);
    // 2 wide, 4 high, stride 2: pixels 0 (depth 0, skipped) and 4 (kept).
    let strided = depth_to_points(&d, 2, 4, &DepthParams { stride: 2, ..p }, &NoProgress).unwrap();
    assert_eq!(strided.pixels, vec![4]);
    assert!(depth_to_points(&d, 3, 3, &p, &NoProgress).is_err());
    let empty = depth_to_points(&[], 0, 0, &p, &NoProgress).unwrap();
    assert!(empty.positions.is_empty());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]
    #[test]
    fn back_projection_reprojects_to_its_pixel(
        w in 1usize..12, h in 1usize..12,
        fx in 20.0f64..800.0, fy in 20.0f64..800.0, cx in -5.0f64..15.0, cy in -5.0f64..15.0,
        seed in any::<u64>(),
    ) {
        let mut s = seed;
        let depth: Vec<f32> = (0..w * h).map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 33) % 4000) as f32
        }).collect();
        let k = Intrinsics { fx, fy, cx, cy };
        let p = DepthParams { intrinsics: k, depth_scale: 1000.0, depth_trunc: 3.0, stride: 1, extrinsic: None };
        let pts = depth_to_points(&depth, w, h, &p, &NoProgress).unwrap();
        let expected: Vec<usize> = (0..w * h).filter(|&i| depth[i] > 0.0 && depth[i] / 1000.0 < 3.0).collect();
        prop_assert_eq!(&pts.pixels, &expected);
        for (q, &i) in pts.positions.iter().zip(&pts.pixels) {
            let (u, v, z) = project(*q, &k);
            prop_assert!((u - (i % w) as f64).abs() < 1e-9);
            prop_assert!((v - (i / w) as f64).abs() < 1e-9);
            prop_assert_eq!(z, (depth[i] / 1000.0) as f64);
        }
    }
}
