//! `downsample` job: voxel grid (Open3D `voxel_down_sample`, every field averaged), nearest-to-centroid,
//! uniform, random and farthest-point sampling.

use serde::{Deserialize, Serialize};
use serde_json::json;
use utoipa::ToSchema;

use super::{
    JobError, JobOutput, JobResult, LoadedInputs, OutputCloud, only_fields, positive, required,
};
use crate::algo::Progress;
use crate::algo::downsample as ds;
use crate::cloud::{Field, FieldData, PointCloud, ScalarType, names};

/// How to downsample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[schema(as = DownsampleMethod)]
#[serde(rename_all = "camelCase")]
pub enum Method {
    /// One point per occupied voxel: the mean of its points (Open3D `voxel_down_sample`). Needs `voxelSize`.
    #[default]
    Voxel,
    /// One real point per voxel: the one nearest the voxel's centroid. Needs `voxelSize`.
    VoxelNearest,
    /// Every k-th point (indices 0, k, 2k, ...), as Open3D `uniform_down_sample`. Needs `everyK`.
    Uniform,
    /// A seeded random subset of `ratio` of the points (Open3D `random_down_sample`).
    Random,
    /// Farthest-point sampling of `count` points (Open3D `farthest_point_down_sample`).
    FarthestPoint,
}

/// Parameters of `downsample`. Only the fields of the chosen `method` may be given.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[schema(as = DownsampleParams)]
#[serde(rename_all = "camelCase", default, deny_unknown_fields)]
pub struct Params {
    pub method: Method,
    /// Voxel edge length (> 0) for `voxel` and `voxelNearest`.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0)]
    pub voxel_size: Option<f64>,
    /// Keep every k-th point (k ≥ 1) for `uniform`.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1)]
    pub every_k: Option<usize>,
    /// Fraction in [0, 1] to keep for `random`.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 0, maximum = 1)]
    pub ratio: Option<f64>,
    /// Number of points for `farthestPoint`.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1)]
    pub count: Option<usize>,
    /// Seed of `random` (default 0) and of `farthestPoint`'s start (default: the first point, as Open3D).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
}

impl Params {
    pub fn normalise(&mut self) -> Result<(), JobError> {
        let given = super::given_fields(&*self, &["method"]);
        match self.method {
            Method::Voxel | Method::VoxelNearest => {
                let name = if self.method == Method::Voxel {
                    "voxel"
                } else {
                    "voxelNearest"
                };
                only_fields(name, &["voxelSize"], &given)?;
                positive("voxelSize", required("voxelSize", self.voxel_size)?)
            }
            Method::Uniform => {
                only_fields("uniform", &["everyK"], &given)?;
                if required("everyK", self.every_k)? == 0 {
                    return Err(JobError::invalid(
                        "everyK",
                        "params.everyK must be >= 1, got 0",
                    ));
                }
                Ok(())
            }
            Method::Random => {
                only_fields("random", &["ratio", "seed"], &given)?;
                let r = required("ratio", self.ratio)?;
                if !(0.0..=1.0).contains(&r) {
                    return Err(JobError::invalid(
                        "ratio",
                        format!("params.ratio must be in [0, 1], got {r}"),
                    ));
                }
                Ok(())
            }
            Method::FarthestPoint => {
                only_fields("farthestPoint", &["count", "seed"], &given)?;
                if required("count", self.count)? == 0 {
                    return Err(JobError::invalid(
                        "count",
                        "params.count must be >= 1, got 0",
                    ));
                }
                Ok(())
            }
        }
    }
}

pub fn run(p: &Params, mut inputs: LoadedInputs, progress: &dyn Progress) -> JobResult {
    let cloud = inputs.take_cloud()?;
    progress.report(0.0, "downsampling");
    let (out, suffix) = match p.method {
        Method::Voxel => (
            voxel_cloud(&cloud, p.voxel_size.unwrap_or(1.0), progress)?,
            "voxel",
        ),
        Method::VoxelNearest => {
            let keep = ds::voxel_nearest(&cloud.positions, p.voxel_size.unwrap_or(1.0), progress)?;
            (cloud.select(&keep), "voxel-nearest")
        }
        Method::Uniform => (
            cloud.select(&ds::uniform(&cloud.positions, p.every_k.unwrap_or(1))?),
            "uniform",
        ),
        Method::Random => {
            let params = ds::RandomParams {
                ratio: p.ratio.unwrap_or(0.5),
                seed: p.seed.unwrap_or(0),
            };
            (
                cloud.select(&ds::random(&cloud.positions, params)?),
                "random",
            )
        }
        Method::FarthestPoint => {
            let params = ds::FarthestParams {
                count: p.count.unwrap_or(1),
                seed: p.seed,
            };
            let keep = ds::farthest_point(&cloud.positions, params, progress)?;
            (cloud.select(&keep), "farthest")
        }
    };
    progress.report(1.0, "done");
    Ok(JobOutput {
        summary: json!({"inputPoints": cloud.len(), "outputPoints": out.len(), "method": p.method}),
        clouds: vec![OutputCloud {
            suffix: suffix.into(),
            cloud: out,
        }],
        artifacts: vec![],
    })
}

/// Open3D `voxel_down_sample` on a whole cloud, every field averaged.
pub fn voxel_cloud(
    cloud: &PointCloud,
    voxel_size: f64,
    progress: &dyn Progress,
) -> Result<PointCloud, JobError> {
    let groups = ds::voxel_groups(&cloud.positions, voxel_size, progress)?;
    progress.check()?;
    Ok(average_groups(cloud, &groups))
}

/// One output point per group: the mean position and the mean of every field (integer fields rounded).
/// Normals are renormalised because a mean of unit vectors is shorter than unit (Open3D leaves them so).
pub(crate) fn average_groups(cloud: &PointCloud, groups: &ds::Groups) -> PointCloud {
    let mut out = PointCloud {
        positions: ds::group_mean3(&cloud.positions, groups),
        position_type: cloud.position_type,
        fields: Vec::with_capacity(cloud.fields.len()),
        meta: crate::cloud::CloudMeta {
            organized: None,
            ..cloud.meta
        },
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
    if let Some(mut n) = out.normals() {
        ds::renormalize(&mut n);
        out.set_triple(names::NORMALS, &n, ScalarType::F32);
    }
    out
}
