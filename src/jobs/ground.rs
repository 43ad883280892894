//! `ground` job: SMRF ground classification, written as the ASPRS `classification` field (2 ground, 1 other).

use serde::{Deserialize, Serialize};
use serde_json::json;
use utoipa::ToSchema;

use super::{JobError, JobOutput, JobResult, LoadedInputs, OutputCloud};
use crate::algo::Progress;
use crate::algo::ground::{GroundResult, SmrfParams, smrf};
use crate::cloud::FieldData;

/// Ground classification method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub enum GroundMethod {
    /// Simple Morphological Filter (Pingel et al. 2013).
    #[default]
    Smrf,
}

/// Parameters of `ground`. The defaults are one principled set for all clouds (see docs/exactness.md: ground on ISPRS).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = GroundParams)]
#[serde(rename_all = "camelCase", default, deny_unknown_fields)]
pub struct Params {
    pub method: GroundMethod,
    /// Grid cell in metres; null = auto (the mean point spacing, at least 0.5 m).
    pub cell_size: Option<f64>,
    /// Largest terrain slope (rise/run) kept as ground.
    pub slope: f64,
    /// Radius in metres of the largest object (building) to remove.
    pub window_max: f64,
    /// Height in metres above the ground surface within which a point is ground.
    pub elevation_threshold: f64,
    /// Extra tolerance per unit of local surface slope.
    pub elevation_scaler: f64,
}

impl Default for Params {
    fn default() -> Self {
        let d = SmrfParams::default();
        Params {
            method: GroundMethod::Smrf,
            cell_size: d.cell_size,
            slope: d.slope,
            window_max: d.window_max,
            elevation_threshold: d.elevation_threshold,
            elevation_scaler: d.elevation_scaler,
        }
    }
}

impl Params {
    /// The algorithm's parameters (the tiled run takes them too).
    pub fn smrf(&self) -> SmrfParams {
        SmrfParams {
            cell_size: self.cell_size,
            slope: self.slope,
            window_max: self.window_max,
            elevation_threshold: self.elevation_threshold,
            elevation_scaler: self.elevation_scaler,
            ..SmrfParams::default()
        }
    }

    pub fn normalise(&mut self) -> Result<(), JobError> {
        Ok(self.smrf().validate()?)
    }
}

pub fn run(p: &Params, mut inputs: LoadedInputs, progress: &dyn Progress) -> JobResult {
    let mut cloud = inputs.take_cloud()?;
    let r = smrf(&cloud.positions, &p.smrf(), progress)?;
    let class: Vec<u8> = r.ground.iter().map(|&g| class(g)).collect();
    cloud.set_field("classification", FieldData::U8(class));
    Ok(JobOutput {
        summary: summary(cloud.len(), &r),
        clouds: vec![OutputCloud {
            suffix: "ground".into(),
            cloud,
        }],
        artifacts: vec![],
    })
}

/// The job's summary from a result's counts (a tiled run sums its tiles' into one `GroundResult`).
pub fn summary(points: usize, r: &GroundResult) -> serde_json::Value {
    json!({
        "inputPoints": points,
        "groundPoints": r.ground_points,
        "nonGroundPoints": points - r.ground_points - r.non_finite_points,
        "nonFinitePoints": r.non_finite_points,
        "cellSize": r.cell_size,
        "grid": {"width": r.grid_width, "height": r.grid_height, "occupiedCells": r.occupied_cells,
                 "lowCells": r.low_cells, "objectCells": r.object_cells},
    })
}

/// The ASPRS class of a point: 2 ground, 1 unclassified (non-finite points too).
pub fn class(ground: bool) -> u8 {
    if ground { 2 } else { 1 }
}
