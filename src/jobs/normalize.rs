//! `normalize` job: centres a cloud, scales it into the unit sphere or cube, or turns it onto its
//! principal axes; reports the 4×4 it applied and its inverse, so a `transform` job undoes it.

use serde::{Deserialize, Serialize};
use serde_json::json;
use utoipa::ToSchema;

use super::register::move_cloud;
use super::{JobError, JobOutput, JobResult, LoadedInputs, OutputCloud, only_fields};
use crate::algo::Progress;
use crate::algo::transform::{CentreOf, Fit, NormalizeMode, inverse, normalize_transform};

/// Parameters of `normalize`. `fit` is taken by mode `unitScale` only.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[schema(as = NormalizeParams)]
#[serde(rename_all = "camelCase", default, deny_unknown_fields)]
pub struct Params {
    /// centre (default), unitScale or pca.
    pub mode: NormalizeMode,
    /// The centre moved to the origin: centroid (default) or bboxCentre.
    pub centre: CentreOf,
    /// unitScale: sphere (default; farthest point at distance 1) or cube (within [−0.5, 0.5]³).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fit: Option<Fit>,
}

impl Params {
    pub fn normalise(&mut self) -> Result<(), JobError> {
        let given = super::given_fields(&*self, &["mode", "centre"]);
        match self.mode {
            NormalizeMode::UnitScale => {
                self.fit.get_or_insert(Fit::Sphere);
            }
            NormalizeMode::Centre => only_fields("centre", &[], &given)?,
            NormalizeMode::Pca => only_fields("pca", &[], &given)?,
        }
        Ok(())
    }
}

pub fn run(p: &Params, mut inputs: LoadedInputs, progress: &dyn Progress) -> JobResult {
    let mut cloud = inputs.take_cloud()?;
    progress.report(0.0, "normalizing");
    let t = normalize_transform(
        &cloud.positions,
        p.mode,
        p.centre,
        p.fit.unwrap_or_default(),
    )?;
    let inv =
        inverse(&t).ok_or_else(|| JobError::internal("normalize made a singular transform"))?;
    move_cloud(&mut cloud, &t);
    let summary = json!({
        "mode": p.mode,
        "points": cloud.len(),
        "transform": t,
        "inverse": inv,
    });
    Ok(JobOutput {
        summary,
        clouds: vec![OutputCloud {
            suffix: "normalized".into(),
            cloud,
        }],
        artifacts: vec![],
    })
}
