//! Depth image → point cloud with Open3D's `PointCloud::create_from_depth_image` semantics.
//!
//! For every pixel (u, v) on the `stride` grid: z = depth / depthScale computed in f32 (as Open3D's
//! `ConvertDepthToFloatImage` does, so points match it bit for bit before the f64 projection);
//! pixels with z ≤ 0, NaN, or z ≥ depthTrunc are skipped; x = (u − cx)·z/fx, y = (v − cy)·z/fy in
//! f64. Open3D's `extrinsic` is world-to-camera, so points are mapped to the world with its inverse
//! (`camera_pose = extrinsic.inverse()` in Open3D's PointCloudFactory.cpp).

use nalgebra::{Matrix4, Vector4};
use rayon::prelude::*;

use super::{AlgoError, Progress};

/// Pinhole camera intrinsics in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// How depth values become metric points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthParams {
    pub intrinsics: Intrinsics,
    /// Depth units per metre (1000 for millimetre PNGs).
    pub depth_scale: f64,
    /// Points at or beyond this distance (metres) are dropped.
    pub depth_trunc: f64,
    /// Take every `stride`-th pixel in both directions.
    pub stride: usize,
    /// World-to-camera transform (Open3D's `extrinsic`); `None` keeps camera coordinates.
    pub extrinsic: Option<Matrix4<f64>>,
}

/// The points of a depth image and, for each, the index of its pixel (to carry colours over).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DepthPoints {
    pub positions: Vec<[f64; 3]>,
    pub pixels: Vec<usize>,
}

/// Back-projects a `width`×`height` depth image (row-major). Rows run in parallel; the output is in
/// row-major pixel order, as Open3D's.
pub fn depth_to_points(
    depth: &[f32],
    width: usize,
    height: usize,
    p: &DepthParams,
    progress: &dyn Progress,
) -> Result<DepthPoints, AlgoError> {
    if depth.len() != width * height {
        return Err(AlgoError::InvalidInput(format!(
            "the depth image holds {} values, {width}×{height} expected",
            depth.len()
        )));
    }
    let pose = match p.extrinsic {
        Some(e) => Some(e.try_inverse().ok_or_else(|| {
            AlgoError::InvalidInput("the extrinsic matrix is not invertible".into())
        })?),
        None => None,
    };
    let stride = p.stride.max(1);
    let scale = p.depth_scale as f32;
    let trunc = p.depth_trunc as f32;
    let rows: Vec<usize> = (0..height).step_by(stride).collect();
    let chunk = 64usize;
    let mut out = DepthPoints::default();
    for (done, block) in rows.chunks(chunk).enumerate() {
        progress.check()?;
        progress.report(
            (done * chunk) as f64 / rows.len().max(1) as f64,
            "back-projecting",
        );
        let parts: Vec<DepthPoints> = block
            .par_iter()
            .map(|&v| {
                let mut part = DepthPoints::default();
                for u in (0..width).step_by(stride) {
                    let z = depth[v * width + u] / scale;
                    // NaN fails `z > 0`, so missing float depth is skipped too.
                    if !(z > 0.0 && z < trunc) {
                        continue;
                    }
                    let z = z as f64;
                    let x = (u as f64 - p.intrinsics.cx) * z / p.intrinsics.fx;
                    let y = (v as f64 - p.intrinsics.cy) * z / p.intrinsics.fy;
                    let q = match &pose {
                        Some(m) => {
                            let w = m * Vector4::new(x, y, z, 1.0);
                            [w.x, w.y, w.z]
                        }
                        None => [x, y, z],
                    };
                    part.positions.push(q);
                    part.pixels.push(v * width + u);
                }
                part
            })
            .collect();
        for part in parts {
            out.positions.extend(part.positions);
            out.pixels.extend(part.pixels);
        }
    }
    Ok(out)
}

/// Projects camera-frame points back to pixel coordinates (u, v) and depth: the inverse of
/// `depth_to_points` without an extrinsic.
pub fn project(point: [f64; 3], k: &Intrinsics) -> (f64, f64, f64) {
    let [x, y, z] = point;
    (k.fx * x / z + k.cx, k.fy * y / z + k.cy, z)
}
