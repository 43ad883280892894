//! `register` job: rigid ICP of `cloud` onto `reference` with Open3D 0.20's semantics and defaults
//! (`registration_icp` point-to-point or point-to-plane, `registration_generalized_icp`); the
//! result is `cloud` moved onto `reference`, and the summary carries the transform, fitness,
//! inlier RMSE and information matrix.

use serde::{Deserialize, Serialize};
use serde_json::json;
use utoipa::ToSchema;

use super::{JobError, JobOutput, JobResult, LoadedInputs, OutputCloud, only_fields, positive};
use crate::algo::Progress;
use crate::algo::register::{Cloud, Estimation, IDENTITY, RegisterParams, Transform, register};
use crate::algo::transform::{apply_cloud, check_affine, is_rigid};
use crate::cloud::PointCloud;

/// Registration method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[schema(as = RegisterMethod)]
#[serde(rename_all = "camelCase")]
pub enum Method {
    /// Iterative closest point from `initial` (Open3D `registration_icp`, or
    /// `registration_generalized_icp` with estimation `generalized`).
    #[default]
    Icp,
}

/// Most ICP iterations a job may ask for.
pub const MAX_ITERATIONS: usize = 10_000;

/// Parameters of `register`. `epsilon` is taken by estimation `generalized` only, and
/// `normalNeighbors` by `pointToPlane` and `generalized`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = RegisterParams)]
#[serde(rename_all = "camelCase", deny_unknown_fields)]
pub struct Params {
    #[serde(default)]
    pub method: Method,
    /// How each step estimates the update (default pointToPoint, as Open3D's `registration_icp`).
    #[serde(default)]
    pub estimation: Estimation,
    /// Largest correspondence distance, strict (required; Open3D's `max_correspondence_distance`).
    #[schema(exclusive_minimum = 0)]
    pub max_correspondence: f64,
    /// Initial 4×4 transform of `cloud`, row-major, rigid (default the identity).
    #[serde(default = "identity")]
    #[schema(schema_with = matrix4_schema)]
    pub initial: Transform,
    /// Stop when fitness changes by less than this (default 1e-6).
    #[serde(default = "default_relative")]
    #[schema(minimum = 0)]
    pub relative_fitness: f64,
    /// ... and inlier RMSE by less than this (default 1e-6).
    #[serde(default = "default_relative")]
    #[schema(minimum = 0)]
    pub relative_rmse: f64,
    /// Most iterations (default 30); 0 only evaluates `initial`.
    #[serde(default = "default_max_iterations")]
    #[schema(minimum = 0, maximum = 10000)]
    pub max_iterations: usize,
    /// generalized: the covariance of a point is diag(epsilon, 1, 1) turned onto its normal
    /// (default 1e-3, Open3D's).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0)]
    pub epsilon: Option<f64>,
    /// pointToPlane, generalized: a cloud without normals gets them from this many nearest points,
    /// itself included (default 30 for pointToPlane, 20 for generalized, as Open3D).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 3)]
    pub normal_neighbors: Option<usize>,
}

/// The OpenAPI schema of a 4×4 matrix: four rows of four numbers.
pub(crate) fn matrix4_schema() -> utoipa::openapi::schema::Array {
    use utoipa::openapi::schema::{ArrayBuilder, KnownFormat, ObjectBuilder, SchemaFormat, Type};
    let row = ArrayBuilder::new()
        .items(
            ObjectBuilder::new()
                .schema_type(Type::Number)
                .format(Some(SchemaFormat::KnownFormat(KnownFormat::Double))),
        )
        .min_items(Some(4))
        .max_items(Some(4));
    ArrayBuilder::new()
        .items(row)
        .min_items(Some(4))
        .max_items(Some(4))
        .description(Some("A 4×4 matrix, row-major: four rows of four numbers."))
        .build()
}

fn identity() -> Transform {
    IDENTITY
}
fn default_relative() -> f64 {
    1e-6
}
fn default_max_iterations() -> usize {
    30
}

impl Params {
    pub fn normalise(&mut self) -> Result<(), JobError> {
        positive("maxCorrespondence", self.max_correspondence)?;
        for (name, v) in [
            ("relativeFitness", self.relative_fitness),
            ("relativeRmse", self.relative_rmse),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(JobError::invalid(
                    name,
                    format!("params.{name} must be a finite number >= 0, got {v}"),
                ));
            }
        }
        if self.max_iterations > MAX_ITERATIONS {
            return Err(JobError::invalid(
                "maxIterations",
                format!(
                    "params.maxIterations must be at most {MAX_ITERATIONS}, got {}",
                    self.max_iterations
                ),
            ));
        }
        check_affine(&self.initial)
            .map_err(|m| JobError::invalid("initial", format!("params.initial {m}")))?;
        if !is_rigid(&self.initial, 1e-6) {
            return Err(JobError::invalid(
                "initial",
                "params.initial must be rigid: its 3×3 part a rotation (orthonormal, determinant 1) within 1e-6",
            ));
        }
        let given = super::given_fields(&*self, COMMON);
        match self.estimation {
            Estimation::PointToPoint => only_fields("icp (pointToPoint)", &[], &given)?,
            Estimation::PointToPlane => {
                only_fields("icp (pointToPlane)", &["normalNeighbors"], &given)?;
                self.normal_neighbors.get_or_insert(30);
            }
            Estimation::Generalized => {
                only_fields("icp (generalized)", &["epsilon", "normalNeighbors"], &given)?;
                positive("epsilon", *self.epsilon.get_or_insert(1e-3))?;
                self.normal_neighbors.get_or_insert(20);
            }
        }
        if let Some(k) = self.normal_neighbors
            && k < 3
        {
            return Err(JobError::invalid(
                "normalNeighbors",
                format!("params.normalNeighbors must be >= 3, got {k}"),
            ));
        }
        Ok(())
    }

    fn algo(&self) -> RegisterParams {
        RegisterParams {
            estimation: self.estimation,
            max_correspondence: self.max_correspondence,
            initial: self.initial,
            relative_fitness: self.relative_fitness,
            relative_rmse: self.relative_rmse,
            max_iterations: self.max_iterations,
            epsilon: self.epsilon.unwrap_or(1e-3),
            normal_neighbors: self.normal_neighbors,
        }
    }
}

/// The fields every estimation takes (all but `epsilon` and `normalNeighbors`).
const COMMON: &[&str] = &[
    "method",
    "estimation",
    "maxCorrespondence",
    "initial",
    "relativeFitness",
    "relativeRmse",
    "maxIterations",
];

pub fn run(p: &Params, mut inputs: LoadedInputs, progress: &dyn Progress) -> JobResult {
    let mut cloud = inputs.take_cloud()?;
    let reference = inputs.take_reference()?;
    progress.report(0.0, "registering (ICP)");
    let (cloud_normals, reference_normals) = (cloud.normals(), reference.normals());
    let r = register(
        Cloud {
            positions: &cloud.positions,
            normals: cloud_normals.as_deref(),
        },
        Cloud {
            positions: &reference.positions,
            normals: reference_normals.as_deref(),
        },
        &p.algo(),
        progress,
    )?;
    move_cloud(&mut cloud, &r.transform);
    let summary = json!({
        "method": p.method,
        "estimation": p.estimation,
        "cloudPoints": cloud.len(),
        "referencePoints": reference.len(),
        "transform": r.transform,
        "fitness": r.fitness,
        "inlierRmse": r.inlier_rmse,
        "correspondences": r.correspondences,
        "iterations": r.iterations,
        "converged": r.converged,
        "informationMatrix": r.information,
    });
    Ok(JobOutput {
        summary,
        clouds: vec![OutputCloud {
            suffix: "registered".into(),
            cloud,
        }],
        artifacts: vec![],
    })
}

/// Moves a cloud's positions and normals by `t` (see `algo::transform::apply_cloud`).
pub(crate) fn move_cloud(cloud: &mut PointCloud, t: &Transform) {
    let mut normals = cloud.normals();
    apply_cloud(&mut cloud.positions, normals.as_deref_mut(), t);
    if let Some(n) = normals {
        cloud.set_normals(&n);
    }
}
