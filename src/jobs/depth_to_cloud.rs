//! `depthToCloud` job: a depth image (and optionally its aligned colour image) → a cloud, with Open3D's
//! `create_from_depth_image` semantics (see `algo::depth`).

use nalgebra::Matrix4;
use serde::{Deserialize, Serialize};
use serde_json::json;
use utoipa::ToSchema;

use super::{JobError, JobOutput, JobResult, LoadedInputs, OutputCloud, at_least_one, positive};
use crate::algo::Progress;
use crate::algo::depth::{DepthParams, Intrinsics, depth_to_points};
use crate::cloud::{FieldData, PointCloud, names};

fn default_depth_scale() -> f64 {
    1000.0
}

fn default_depth_trunc() -> f64 {
    3.0
}

fn default_stride() -> usize {
    1
}

/// Parameters of `depthToCloud`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = DepthToCloudParams)]
#[serde(rename_all = "camelCase", deny_unknown_fields)]
pub struct Params {
    /// Focal length along x, in pixels (required).
    #[schema(exclusive_minimum = 0)]
    pub fx: f64,
    /// Focal length along y, in pixels (required).
    #[schema(exclusive_minimum = 0)]
    pub fy: f64,
    /// Principal point x, in pixels (required).
    pub cx: f64,
    /// Principal point y, in pixels (required).
    pub cy: f64,
    /// Depth units per metre: z = depth / depthScale (1000 for millimetre PNGs).
    #[serde(default = "default_depth_scale")]
    #[schema(exclusive_minimum = 0)]
    pub depth_scale: f64,
    /// Pixels with z >= depthTrunc (metres) are skipped, like pixels with depth 0.
    #[serde(default = "default_depth_trunc")]
    #[schema(exclusive_minimum = 0)]
    pub depth_trunc: f64,
    /// Use every stride-th pixel in each direction.
    #[serde(default = "default_stride")]
    #[schema(minimum = 1)]
    pub stride: usize,
    /// Optional 4×4 world-to-camera matrix, row-major (Open3D's `extrinsic`); points are mapped to
    /// the world with its inverse. Default: identity (camera coordinates).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub extrinsic: Option<[[f64; 4]; 4]>,
}

impl Params {
    pub fn normalise(&mut self) -> Result<(), JobError> {
        for (name, v) in [
            ("fx", self.fx),
            ("fy", self.fy),
            ("depthScale", self.depth_scale),
            ("depthTrunc", self.depth_trunc),
        ] {
            positive(name, v)?;
        }
        for (name, v) in [("cx", self.cx), ("cy", self.cy)] {
            if !v.is_finite() {
                return Err(JobError::invalid(
                    name,
                    format!("params.{name} must be a finite number"),
                ));
            }
        }
        at_least_one("stride", self.stride)?;
        if let Some(m) = self.extrinsic_matrix()
            && (m.iter().any(|v| !v.is_finite()) || m.try_inverse().is_none())
        {
            return Err(JobError::invalid(
                "extrinsic",
                "params.extrinsic must be a finite, invertible 4×4 matrix",
            ));
        }
        Ok(())
    }

    fn extrinsic_matrix(&self) -> Option<Matrix4<f64>> {
        self.extrinsic
            .map(|rows| Matrix4::from_fn(|r, c| rows[r][c]))
    }

    pub fn depth_params(&self) -> DepthParams {
        DepthParams {
            intrinsics: Intrinsics {
                fx: self.fx,
                fy: self.fy,
                cx: self.cx,
                cy: self.cy,
            },
            depth_scale: self.depth_scale,
            depth_trunc: self.depth_trunc,
            stride: self.stride,
            extrinsic: self.extrinsic_matrix(),
        }
    }
}

pub fn run(p: &Params, mut inputs: LoadedInputs, progress: &dyn Progress) -> JobResult {
    let depth = inputs.require_image("depth")?;
    if depth.channels != 1 {
        return Err(JobError::InvalidInput(format!(
            "the depth image must have one channel, it has {}",
            depth.channels
        )));
    }
    let color = inputs.take_image("color");
    if let Some(c) = &color
        && (c.width, c.height) != (depth.width, depth.height)
    {
        return Err(JobError::InvalidInput(format!(
            "the colour image is {}×{}, the depth image {}×{}; they must be aligned",
            c.width, c.height, depth.width, depth.height
        )));
    }
    let values = depth.first_channel();
    let pts = depth_to_points(
        &values,
        depth.width,
        depth.height,
        &p.depth_params(),
        progress,
    )?;
    let mut cloud = PointCloud::from_positions(pts.positions);
    if let Some(c) = &color {
        let rgb = c.rgb8();
        for (k, name) in names::COLORS.iter().enumerate() {
            let col: Vec<u8> = pts.pixels.iter().map(|&i| rgb[i][k]).collect();
            cloud.set_field(name, FieldData::U8(col));
        }
    }
    let stride = p.stride;
    let grid = depth.width.div_ceil(stride) * depth.height.div_ceil(stride);
    let summary = json!({
        "width": depth.width,
        "height": depth.height,
        "pixels": grid,
        "outputPoints": cloud.len(),
        "skippedPixels": grid - cloud.len(),
        "colored": color.is_some(),
    });
    Ok(JobOutput {
        summary,
        clouds: vec![OutputCloud {
            suffix: "points".into(),
            cloud,
        }],
        artifacts: vec![],
    })
}
