//! `stereo` job: a rectified pair → disparity by semi-global matching (`algo::stereo`) → depth
//! z = f·B/d → a cloud coloured from the left view; the disparity map is a 16-bit PNG artifact
//! (value = 16·d as OpenCV's fixed point, 0 = invalid).

use serde::{Deserialize, Serialize};
use serde_json::json;
use utoipa::ToSchema;

use super::{JobError, JobOutput, JobResult, LoadedInputs, OutputArtifact, OutputCloud, positive};
use crate::algo::Progress;
use crate::algo::stereo::{SgmParams, disparity_to_points, sgm};
use crate::cloud::image::{Image, Pixels};
use crate::cloud::{FieldData, PointCloud, names};

/// The largest cost volume (pixels × disparities) a job may allocate: about 3 bytes each.
pub const MAX_VOLUME: u64 = 1_000_000_000;

/// Stereo matching method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub enum StereoMethod {
    /// Semi-global matching: census cost, 8 paths.
    #[default]
    Sgm,
}

fn d_min_disparity() -> usize {
    0
}
fn d_num_disparities() -> usize {
    64
}
fn d_block_size() -> usize {
    5
}
fn d_p1() -> u16 {
    SgmParams::default().p1
}
fn d_p2() -> u16 {
    SgmParams::default().p2
}
fn d_true() -> bool {
    true
}
fn d_uniqueness() -> u32 {
    SgmParams::default().uniqueness
}
fn d_texture() -> f32 {
    SgmParams::default().texture_threshold
}
fn d_disp12() -> f64 {
    1.0
}

/// Parameters of `stereo`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = StereoParams)]
#[serde(rename_all = "camelCase", deny_unknown_fields)]
pub struct Params {
    /// Focal length in pixels (required).
    #[schema(exclusive_minimum = 0)]
    pub focal_length: f64,
    /// Distance between the camera centres, in metres (required); sets the cloud's scale.
    #[schema(exclusive_minimum = 0)]
    pub baseline: f64,
    /// Principal point x in pixels; null = (width − 1) / 2.
    #[serde(default)]
    pub cx: Option<f64>,
    /// Principal point y in pixels; null = (height − 1) / 2.
    #[serde(default)]
    pub cy: Option<f64>,
    #[serde(default)]
    pub method: StereoMethod,
    /// Smallest disparity searched, in pixels (>= 0).
    #[serde(default = "d_min_disparity")]
    #[schema(maximum = 4096)]
    pub min_disparity: usize,
    /// How many disparities are searched (1..=512; any count, not only multiples of 16).
    #[serde(default = "d_num_disparities")]
    #[schema(minimum = 1, maximum = 512)]
    pub num_disparities: usize,
    /// Odd side (1..=11) of the window over which census Hamming costs are averaged.
    #[serde(default = "d_block_size")]
    #[schema(minimum = 1, maximum = 11)]
    pub block_size: usize,
    /// Penalty for a ±1 disparity step between neighbours, in quarter bits of Hamming cost.
    #[serde(default = "d_p1")]
    pub p1: u16,
    /// Penalty for larger disparity jumps (> p1, <= 4000), same unit.
    #[serde(default = "d_p2")]
    #[schema(maximum = 4000)]
    pub p2: u16,
    /// Lower P2 across intensity edges: P2 / (1 + |ΔI| / 16), at least p1 + 1.
    #[serde(default = "d_true")]
    pub adaptive_p2: bool,
    /// Percent by which the best cost must beat the second best, 0..=100.
    #[serde(default = "d_uniqueness")]
    #[schema(maximum = 100)]
    pub uniqueness_ratio: u32,
    /// Left-right consistency check.
    #[serde(default = "d_true")]
    pub lr_check: bool,
    /// Largest |d_left − d_right| (pixels) the consistency check keeps.
    #[serde(default = "d_disp12")]
    #[schema(minimum = 0)]
    pub disp12_max_diff: f64,
    /// 3×3 median filter over the valid disparities.
    #[serde(default = "d_true")]
    pub median_filter: bool,
    /// Pixels whose 9×7 window in the left image spans fewer grey levels than this stay invalid
    /// (0 disables the test).
    #[serde(default = "d_texture")]
    #[schema(minimum = 0)]
    pub texture_threshold: f32,
}

impl Params {
    pub fn normalise(&mut self) -> Result<(), JobError> {
        positive("focalLength", self.focal_length)?;
        positive("baseline", self.baseline)?;
        for (name, v) in [("cx", self.cx), ("cy", self.cy)] {
            if v.is_some_and(|v| !v.is_finite()) {
                return Err(JobError::invalid(
                    name,
                    format!("params.{name} must be a finite number"),
                ));
            }
        }
        if !(1..=512).contains(&self.num_disparities) {
            return Err(JobError::invalid(
                "numDisparities",
                format!(
                    "params.numDisparities must be in 1..=512, got {}",
                    self.num_disparities
                ),
            ));
        }
        if self.min_disparity > 4096 {
            return Err(JobError::invalid(
                "minDisparity",
                "params.minDisparity must be in 0..=4096",
            ));
        }
        if self.block_size.is_multiple_of(2) || !(1..=11).contains(&self.block_size) {
            return Err(JobError::invalid(
                "blockSize",
                format!(
                    "params.blockSize must be odd and in 1..=11, got {}",
                    self.block_size
                ),
            ));
        }
        if self.p2 <= self.p1 || self.p2 > 4000 {
            return Err(JobError::invalid(
                "p2",
                format!(
                    "params.p2 must be greater than p1 ({}) and at most 4000, got {}",
                    self.p1, self.p2
                ),
            ));
        }
        if self.uniqueness_ratio > 100 {
            return Err(JobError::invalid(
                "uniquenessRatio",
                "params.uniquenessRatio must be in 0..=100",
            ));
        }
        if !(self.texture_threshold.is_finite() && self.texture_threshold >= 0.0) {
            return Err(JobError::invalid(
                "textureThreshold",
                "params.textureThreshold must be a finite number >= 0",
            ));
        }
        if !(self.disp12_max_diff.is_finite() && self.disp12_max_diff >= 0.0) {
            return Err(JobError::invalid(
                "disp12MaxDiff",
                "params.disp12MaxDiff must be a finite number >= 0",
            ));
        }
        Ok(())
    }

    pub fn sgm(&self) -> SgmParams {
        SgmParams {
            min_disparity: self.min_disparity,
            num_disparities: self.num_disparities,
            block_size: self.block_size,
            p1: self.p1,
            p2: self.p2,
            adaptive_p2: self.adaptive_p2,
            uniqueness: self.uniqueness_ratio,
            lr_max_diff: self.lr_check.then_some(self.disp12_max_diff as f32),
            median: self.median_filter,
            texture_threshold: self.texture_threshold,
        }
    }
}

/// The disparity map as OpenCV's fixed point (16·d) in a 16-bit grey PNG; invalid pixels are 0.
pub fn disparity_png(values: &[f32], width: usize, height: usize) -> std::io::Result<Vec<u8>> {
    let px: Vec<u16> = values
        .iter()
        .map(|&d| {
            if d.is_finite() {
                (d * 16.0).round().clamp(0.0, 65535.0) as u16
            } else {
                0
            }
        })
        .collect();
    let img = Image::grey(width, height, Pixels::U16(px))
        .ok_or_else(|| std::io::Error::other("disparity size mismatch"))?;
    let mut out = Vec::new();
    crate::io::image::encode_png(&img, &mut out)?;
    Ok(out)
}

pub fn run(p: &Params, mut inputs: LoadedInputs, progress: &dyn Progress) -> JobResult {
    let left = inputs.require_image("left")?;
    let right = inputs.require_image("right")?;
    if (left.width, left.height) != (right.width, right.height) {
        return Err(JobError::InvalidInput(format!(
            "the left image is {}×{} but the right one {}×{}; a rectified pair has one size",
            left.width, left.height, right.width, right.height
        )));
    }
    let (w, h) = (left.width, left.height);
    let volume = (w * h) as u64 * p.num_disparities as u64;
    if volume > MAX_VOLUME {
        return Err(JobError::InvalidInput(format!(
            "{w}×{h} pixels × {} disparities = {volume} cost cells, over the limit of {MAX_VOLUME}",
            p.num_disparities
        )));
    }
    let disp = sgm(&left.luma(), &right.luma(), w, h, &p.sgm(), progress)?;
    let cx = p.cx.unwrap_or((w as f64 - 1.0) / 2.0);
    let cy = p.cy.unwrap_or((h as f64 - 1.0) / 2.0);
    let (points, pixels) = disparity_to_points(&disp, p.focal_length, p.baseline, cx, cy);
    let rgb = left.rgb8();
    let mut cloud = PointCloud::from_positions(points);
    for (k, name) in names::COLORS.iter().enumerate() {
        cloud.set_field(
            name,
            FieldData::U8(pixels.iter().map(|&i| rgb[i][k]).collect()),
        );
    }
    cloud.set_field(
        "disparity",
        FieldData::F32(pixels.iter().map(|&i| disp.values[i]).collect()),
    );
    let png = disparity_png(&disp.values, w, h).map_err(|e| JobError::Failed {
        code: crate::code::Code::Internal,
        message: format!("encoding the disparity PNG failed: {e}"),
    })?;
    let summary = json!({
        "width": w,
        "height": h,
        "numDisparities": p.num_disparities,
        "validPixels": pixels.len(),
        "density": disp.density(),
        "outputPoints": cloud.len(),
    });
    Ok(JobOutput {
        summary,
        clouds: vec![OutputCloud {
            suffix: "points".into(),
            cloud,
        }],
        artifacts: vec![OutputArtifact {
            name: "disparity.png".into(),
            media_type: "image/png".into(),
            bytes: png,
        }],
    })
}
