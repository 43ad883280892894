//! `downsample` job: voxel grid (Open3D `voxel_down_sample`), averaging every field.

use serde::{Deserialize, Serialize};
use serde_json::json;
use utoipa::ToSchema;

use super::{JobError, JobOutput, LoadedInputs, OutputCloud};
use crate::algo::Progress;
use crate::algo::downsample as ds;
use crate::cloud::{Field, FieldData, PointCloud, names};

/// Parameters of `downsample`, tagged by `method`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(
    tag = "method",
    rename_all = "camelCase",
    rename_all_fields = "camelCase",
    deny_unknown_fields
)]
pub enum Params {
    /// Open3D `voxel_down_sample`: one point per occupied voxel, the mean of its points (positions,
    /// normals renormalised, colours and every other field averaged).
    Voxel {
        /// Voxel edge length, > 0, in the cloud's units.
        voxel_size: f64,
    },
}

impl Params {
    pub fn validate(&self) -> Result<(), JobError> {
        match *self {
            Params::Voxel { voxel_size } => {
                if !(voxel_size.is_finite() && voxel_size > 0.0) {
                    return Err(JobError::invalid(
                        "voxelSize",
                        format!("params.voxelSize must be a finite number > 0, got {voxel_size}"),
                    ));
                }
            }
        }
        Ok(())
    }
}

pub fn run(
    p: &Params,
    mut inputs: LoadedInputs,
    progress: &dyn Progress,
) -> Result<JobOutput, JobError> {
    let cloud = inputs.take_cloud()?;
    match *p {
        Params::Voxel { voxel_size } => {
            progress.report(0.0, "voxel grid");
            let groups = ds::voxel_groups(&cloud.positions, voxel_size, progress)?;
            progress.report(0.7, "averaging");
            let out = average_groups(&cloud, &groups);
            progress.report(1.0, "done");
            Ok(JobOutput {
                summary: json!({"inputPoints": cloud.len(), "outputPoints": out.len(), "voxelSize": voxel_size}),
                clouds: vec![OutputCloud {
                    suffix: "voxel".into(),
                    cloud: out,
                }],
                artifacts: vec![],
            })
        }
    }
}

/// One output point per group: mean position and mean of every field (integer fields rounded);
/// normals are renormalised because a mean of unit vectors is shorter than unit.
fn average_groups(cloud: &PointCloud, groups: &ds::Groups) -> PointCloud {
    let positions = ds::group_mean3(&cloud.positions, groups);
    let mut out = PointCloud {
        positions,
        position_type: cloud.position_type,
        fields: Vec::with_capacity(cloud.fields.len()),
    };
    for f in &cloud.fields {
        let means = ds::group_mean(&f.data.to_f64_vec(), groups);
        let ty = f.data.scalar_type();
        let mut col = FieldData::with_capacity(ty, means.len());
        for m in means {
            col.push_f64(if ty.is_float() { m } else { m.round() });
        }
        out.fields.push(Field {
            name: f.name.clone(),
            data: col,
        });
    }
    if let Some(n) = out.normals() {
        let unit: Vec<[f64; 3]> = n
            .iter()
            .map(|v| {
                let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                if len > 0.0 {
                    [v[0] / len, v[1] / len, v[2] / len]
                } else {
                    *v
                }
            })
            .collect();
        out.set_triple(names::NORMALS, &unit, crate::cloud::ScalarType::F32);
    }
    out
}
