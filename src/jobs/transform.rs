//! `transform` job: applies an affine 4×4 to a cloud in f64 about its centroid (UTM coordinates
//! keep their precision); normals are turned with it.

use serde::{Deserialize, Serialize};
use serde_json::json;
use utoipa::ToSchema;

use super::register::move_cloud;
use super::{JobError, JobOutput, JobResult, LoadedInputs, OutputCloud};
use crate::algo::Progress;
use crate::algo::transform::{Transform, check_affine, is_rigid};

/// Parameters of `transform`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = TransformParams)]
#[serde(rename_all = "camelCase", deny_unknown_fields)]
pub struct Params {
    /// The 4×4 matrix, row-major (`p' = M p`): finite, last row [0, 0, 0, 1], invertible 3×3 part
    /// (required).
    #[schema(schema_with = super::register::matrix4_schema)]
    pub matrix: Transform,
}

impl Params {
    pub fn normalise(&mut self) -> Result<(), JobError> {
        check_affine(&self.matrix)
            .map_err(|m| JobError::invalid("matrix", format!("params.matrix {m}")))
    }
}

pub fn run(p: &Params, mut inputs: LoadedInputs, progress: &dyn Progress) -> JobResult {
    let mut cloud = inputs.take_cloud()?;
    progress.report(0.0, "transforming");
    move_cloud(&mut cloud, &p.matrix);
    let summary = json!({
        "points": cloud.len(),
        "matrix": p.matrix,
        "rigid": is_rigid(&p.matrix, 1e-9),
    });
    Ok(JobOutput {
        summary,
        clouds: vec![OutputCloud {
            suffix: "transformed".into(),
            cloud,
        }],
        artifacts: vec![],
    })
}
