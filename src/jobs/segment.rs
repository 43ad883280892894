//! `segment` job: RANSAC planes, DBSCAN (Open3D-exact), Euclidean clusters and region growing (PCL),
//! voxel connected components. Every method writes an i32 field `label` in input order (-1 = none).

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use utoipa::ToSchema;

use super::{
    JobError, JobOutput, JobResult, LoadedInputs, OutputCloud, at_least_one, only_fields, positive,
    required,
};
use crate::algo::Progress;
use crate::algo::features::{SearchParams, local_shapes};
use crate::algo::segment as s;
use crate::cloud::FieldData;

/// Segmentation method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[schema(as = SegmentMethod)]
#[serde(rename_all = "camelCase")]
pub enum Method {
    /// Open3D `segment_plane` (RANSAC), repeated `maxPlanes` times on the remaining points.
    #[default]
    Plane,
    /// Open3D `cluster_dbscan(eps, minPoints)`.
    Dbscan,
    /// PCL Euclidean cluster extraction (`tolerance`, `minSize`, `maxSize`); labels by size, largest first.
    Euclidean,
    /// PCL region growing on normals and curvature from `knn` neighbours.
    RegionGrowing,
    /// 26-connected components of occupied voxels.
    ConnectedComponents,
}

/// Parameters of `segment`. Only the fields of the chosen `method` may be given.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[schema(as = SegmentParams)]
#[serde(rename_all = "camelCase", default, deny_unknown_fields)]
pub struct Params {
    pub method: Method,
    /// plane: inlier iff |n·p + d| < distanceThreshold (required).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0)]
    pub distance_threshold: Option<f64>,
    /// plane: points per RANSAC sample (default 3).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 3)]
    pub ransac_n: Option<usize>,
    /// plane: RANSAC iterations (default 1000).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1)]
    pub num_iterations: Option<usize>,
    /// plane: early-exit confidence (default 0.99999999).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0, maximum = 1)]
    pub probability: Option<f64>,
    /// plane: planes to extract one after another (default 1).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1)]
    pub max_planes: Option<usize>,
    /// plane: stop when a plane has fewer inliers (default 1).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub min_inliers: Option<usize>,
    /// plane: RANSAC seed (default 0); the same seed gives the same planes.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// dbscan: neighbourhood radius, strict d < eps (required).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0)]
    pub eps: Option<f64>,
    /// dbscan: core-point neighbourhood size, the point included (default 10).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub min_points: Option<usize>,
    /// euclidean: cluster tolerance (required).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0)]
    pub tolerance: Option<f64>,
    /// euclidean, regionGrowing, connectedComponents: smallest cluster kept (default 1).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub min_size: Option<usize>,
    /// euclidean, regionGrowing: largest cluster kept (default unlimited).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_size: Option<usize>,
    /// regionGrowing: neighbours for normals and growth (default 30).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1)]
    pub knn: Option<usize>,
    /// regionGrowing: largest normal angle between neighbours, degrees (default 30).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0)]
    pub angle_threshold_deg: Option<f64>,
    /// regionGrowing: largest curvature of a seed point (default 0.05).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0)]
    pub curvature_threshold: Option<f64>,
    /// connectedComponents: voxel edge (required).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0)]
    pub voxel_size: Option<f64>,
}

impl Params {
    /// Validates and fills the method's defaults.
    pub fn normalise(&mut self) -> Result<(), JobError> {
        let given = super::given_fields(&*self, &["method"]);
        match self.method {
            Method::Plane => {
                only_fields(
                    "plane",
                    &[
                        "distanceThreshold",
                        "ransacN",
                        "numIterations",
                        "probability",
                        "maxPlanes",
                        "minInliers",
                        "seed",
                    ],
                    &given,
                )?;
                positive(
                    "distanceThreshold",
                    required("distanceThreshold", self.distance_threshold)?,
                )?;
                if *self.ransac_n.get_or_insert(3) < 3 {
                    return Err(JobError::invalid("ransacN", "params.ransacN must be >= 3"));
                }
                at_least_one("numIterations", *self.num_iterations.get_or_insert(1000))?;
                let p = *self.probability.get_or_insert(0.999_999_99);
                if !(p > 0.0 && p <= 1.0) {
                    return Err(JobError::invalid(
                        "probability",
                        format!("params.probability must be in (0, 1], got {p}"),
                    ));
                }
                at_least_one("maxPlanes", *self.max_planes.get_or_insert(1))?;
                self.min_inliers.get_or_insert(1);
                self.seed.get_or_insert(0);
            }
            Method::Dbscan => {
                only_fields("dbscan", &["eps", "minPoints"], &given)?;
                positive("eps", required("eps", self.eps)?)?;
                self.min_points.get_or_insert(10);
            }
            Method::Euclidean => {
                only_fields("euclidean", &["tolerance", "minSize", "maxSize"], &given)?;
                positive("tolerance", required("tolerance", self.tolerance)?)?;
                self.min_size.get_or_insert(1);
            }
            Method::RegionGrowing => {
                only_fields(
                    "regionGrowing",
                    &[
                        "knn",
                        "angleThresholdDeg",
                        "curvatureThreshold",
                        "minSize",
                        "maxSize",
                    ],
                    &given,
                )?;
                at_least_one("knn", *self.knn.get_or_insert(30))?;
                positive(
                    "angleThresholdDeg",
                    *self.angle_threshold_deg.get_or_insert(30.0),
                )?;
                positive(
                    "curvatureThreshold",
                    *self.curvature_threshold.get_or_insert(0.05),
                )?;
                self.min_size.get_or_insert(1);
            }
            Method::ConnectedComponents => {
                only_fields("connectedComponents", &["voxelSize", "minSize"], &given)?;
                positive("voxelSize", required("voxelSize", self.voxel_size)?)?;
                self.min_size.get_or_insert(1);
            }
        }
        Ok(())
    }
}

/// The summary's label figures: the input size, the cluster count, the unlabelled points and the
/// first 1000 cluster sizes (the tiled merge reports through here too).
pub fn label_summary(summary: &mut Value, method: Method, points: u64, sizes: &[u64], noise: u64) {
    if let Value::Object(m) = summary {
        m.insert("inputPoints".into(), json!(points));
        m.insert("clusters".into(), json!(sizes.len()));
        m.insert("noise".into(), json!(noise));
        m.insert(
            "clusterSizes".into(),
            json!(sizes.iter().take(1000).collect::<Vec<_>>()),
        );
        m.insert("method".into(), json!(method));
    }
}

pub fn run(p: &Params, mut inputs: LoadedInputs, progress: &dyn Progress) -> JobResult {
    let mut cloud = inputs.take_cloud()?;
    let pos = &cloud.positions;
    progress.report(0.0, "segmenting");
    let max_size = p.max_size.unwrap_or(usize::MAX);
    let min_size = p.min_size.unwrap_or(1);
    let (labels, mut summary): (Vec<i32>, Value) = match p.method {
        Method::Plane => {
            let params = s::PlaneParams {
                distance_threshold: p.distance_threshold.unwrap_or(0.01),
                ransac_n: p.ransac_n.unwrap_or(3),
                num_iterations: p.num_iterations.unwrap_or(1000),
                probability: p.probability.unwrap_or(0.999_999_99),
                max_planes: p.max_planes.unwrap_or(1),
                min_inliers: p.min_inliers.unwrap_or(1),
                seed: p.seed.unwrap_or(0),
            };
            let (labels, planes) = s::segment_planes(pos, params, progress)?;
            let planes: Vec<Value> = planes
                .iter()
                .map(|pl| json!({"model": pl.model, "inliers": pl.inliers.len(), "rmse": pl.rmse}))
                .collect();
            (labels, json!({ "planes": planes }))
        }
        Method::Dbscan => {
            let params = s::DbscanParams {
                eps: p.eps.unwrap_or(1.0),
                min_points: p.min_points.unwrap_or(10),
            };
            (s::dbscan(pos, params, progress)?, json!({}))
        }
        Method::Euclidean => {
            let params = s::EuclideanParams {
                tolerance: p.tolerance.unwrap_or(1.0),
                min_size,
                max_size,
            };
            (s::euclidean(pos, params, progress)?, json!({}))
        }
        Method::RegionGrowing => {
            let knn = p.knn.unwrap_or(30);
            let shapes = local_shapes(
                pos,
                SearchParams {
                    radius: None,
                    max_nn: knn,
                },
                progress,
            )?;
            let normals: Vec<[f64; 3]> = shapes.iter().map(|sh| sh.normal).collect();
            let curvature: Vec<f64> = shapes.iter().map(|sh| sh.curvature()).collect();
            let params = s::RegionGrowingParams {
                knn,
                angle_threshold_deg: p.angle_threshold_deg.unwrap_or(30.0),
                curvature_threshold: p.curvature_threshold.unwrap_or(0.05),
                min_size,
                max_size,
            };
            (
                s::region_growing(pos, &normals, &curvature, params, progress)?,
                json!({}),
            )
        }
        Method::ConnectedComponents => {
            let params = s::ComponentsParams {
                voxel_size: p.voxel_size.unwrap_or(1.0),
                min_size,
            };
            (s::connected_components(pos, params, progress)?, json!({}))
        }
    };
    progress.check()?;
    let clusters = labels
        .iter()
        .copied()
        .max()
        .map_or(0, |m| (m + 1).max(0) as usize);
    let mut sizes = vec![0u64; clusters];
    let mut unlabelled = 0u64;
    for &l in &labels {
        match usize::try_from(l) {
            Ok(k) if k < clusters => sizes[k] += 1,
            _ => unlabelled += 1,
        }
    }
    label_summary(
        &mut summary,
        p.method,
        cloud.len() as u64,
        &sizes,
        unlabelled,
    );
    cloud.set_field("label", FieldData::I32(labels));
    progress.report(1.0, "done");
    Ok(JobOutput {
        summary,
        clouds: vec![OutputCloud {
            suffix: "segmented".into(),
            cloud,
        }],
        artifacts: vec![],
    })
}
