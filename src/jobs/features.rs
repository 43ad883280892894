//! `features` job: per-point normals (Open3D `estimate_normals`, hybrid search), curvature (λmin/Σλ)
//! and eigenvalue features, from one neighbourhood search.

use serde::{Deserialize, Serialize};
use serde_json::json;
use utoipa::ToSchema;

use super::{JobError, JobOutput, LoadedInputs, OutputCloud, positive};
use crate::algo::Progress;
use crate::algo::features::{self as fx, SearchParams};
use crate::cloud::{FieldData, ScalarType, names};

/// A feature to compute.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub enum Feature {
    /// `nx ny nz`: smallest eigenvector of the neighbourhood covariance.
    Normals,
    /// `curvature`: λmin / (λ0 + λ1 + λ2), surface variation.
    Curvature,
    /// `linearity planarity sphericity omnivariance anisotropy eigenentropy verticality`.
    Eigen,
}

/// How to choose each normal's sign.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[schema(as = NormalOrient)]
#[serde(rename_all = "camelCase")]
pub enum Orient {
    /// As the eigen-solver returns it (Open3D's default: arbitrary sign).
    #[default]
    None,
    /// Towards `viewpoint` (Open3D `orient_normals_towards_camera_location`).
    Viewpoint,
    /// Along `direction` (Open3D `orient_normals_to_align_with_direction`).
    Direction,
    /// Consistent over a minimum spanning tree of the kNN graph (Hoppe et al.).
    Consistent,
}

/// Parameters of `features`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = FeaturesParams)]
#[serde(rename_all = "camelCase", default, deny_unknown_fields)]
pub struct Params {
    /// Which features to write (default `[normals, curvature]`).
    pub features: Vec<Feature>,
    /// Hybrid search: at most `maxNn` neighbours at d < radius. Omit for plain kNN of `maxNn`.
    pub radius: Option<f64>,
    /// Neighbour cap, the point itself included (default 30; Open3D's KDTreeSearchParamHybrid max_nn).
    pub max_nn: usize,
    pub orient: Orient,
    /// For `orient: viewpoint` (default the origin).
    pub viewpoint: [f64; 3],
    /// For `orient: direction` (default +z).
    pub direction: [f64; 3],
}

impl Default for Params {
    fn default() -> Self {
        Params {
            features: vec![Feature::Normals, Feature::Curvature],
            radius: None,
            max_nn: 30,
            orient: Orient::None,
            viewpoint: [0.0; 3],
            direction: [0.0, 0.0, 1.0],
        }
    }
}

impl Params {
    pub fn validate(&self) -> Result<(), JobError> {
        if self.features.is_empty() {
            return Err(JobError::invalid(
                "features",
                "params.features must name at least one feature",
            ));
        }
        if let Some(r) = self.radius {
            positive("radius", r)?;
        }
        if self.max_nn == 0 {
            return Err(JobError::invalid("maxNn", "params.maxNn must be >= 1"));
        }
        if self.orient == Orient::Direction && self.direction.iter().all(|&c| c == 0.0) {
            return Err(JobError::invalid(
                "direction",
                "params.direction must not be the zero vector",
            ));
        }
        Ok(())
    }
}

pub fn run(
    p: &Params,
    mut inputs: LoadedInputs,
    progress: &dyn Progress,
) -> Result<JobOutput, JobError> {
    let mut cloud = inputs.take_cloud()?;
    progress.report(0.0, "neighbourhoods");
    let search = SearchParams {
        radius: p.radius,
        max_nn: p.max_nn,
    };
    let shapes = fx::local_shapes(&cloud.positions, search, progress)?;
    progress.check()?;
    let mut undefined = 0usize;
    for feature in &p.features {
        match feature {
            Feature::Normals => {
                let mut n: Vec<[f64; 3]> = shapes.iter().map(|s| s.normal).collect();
                match p.orient {
                    Orient::None => {}
                    Orient::Viewpoint => fx::orient_towards(&cloud.positions, &mut n, p.viewpoint),
                    Orient::Direction => fx::orient_along(&mut n, p.direction),
                    Orient::Consistent => {
                        fx::orient_consistent(&cloud.positions, &mut n, 10, progress)?
                    }
                }
                undefined = shapes.iter().filter(|s| s.neighbors < 3).count();
                cloud.set_triple(names::NORMALS, &n, ScalarType::F32);
            }
            Feature::Curvature => {
                let c: Vec<f32> = shapes.iter().map(|s| s.curvature() as f32).collect();
                cloud.set_field("curvature", FieldData::F32(c));
            }
            Feature::Eigen => {
                let e: Vec<fx::EigenFeatures> = shapes.iter().map(fx::eigen_features).collect();
                let col = |f: fn(&fx::EigenFeatures) -> f64| {
                    FieldData::F32(e.iter().map(|x| f(x) as f32).collect())
                };
                cloud.set_field("linearity", col(|x| x.linearity));
                cloud.set_field("planarity", col(|x| x.planarity));
                cloud.set_field("sphericity", col(|x| x.sphericity));
                cloud.set_field("omnivariance", col(|x| x.omnivariance));
                cloud.set_field("anisotropy", col(|x| x.anisotropy));
                cloud.set_field("eigenentropy", col(|x| x.eigenentropy));
                cloud.set_field("verticality", col(|x| x.verticality));
            }
        }
    }
    let mean_neighbors = if shapes.is_empty() {
        0.0
    } else {
        shapes.iter().map(|s| s.neighbors as f64).sum::<f64>() / shapes.len() as f64
    };
    progress.report(1.0, "done");
    Ok(JobOutput {
        summary: json!({
            "inputPoints": cloud.len(),
            "features": p.features,
            "meanNeighbors": mean_neighbors,
            "pointsWithFewerThan3Neighbors": undefined,
        }),
        clouds: vec![OutputCloud {
            suffix: "features".into(),
            cloud,
        }],
        artifacts: vec![],
    })
}
