//! `alphaShape` job: Open3D `create_from_point_cloud_alpha_shape`, on our exact Delaunay (default)
//! or on Qhull's tetrahedra as Open3D runs it (Open3D's counts); the mesh is an artifact in PLY
//! (binary, with faces), OBJ and GLB.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::{JobError, JobOutput, JobResult, LoadedInputs, OutputArtifact, positive};
use crate::algo::Progress;
use crate::algo::mesh::{AlphaShapeParams, Triangulation, alpha_shape_used, mesh_stats};
use crate::io::mesh::{write_glb, write_obj};
use crate::io::ply::{Encoding, write_mesh};

/// Parameters of `alphaShape`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = AlphaShapeParams)]
#[serde(rename_all = "camelCase", deny_unknown_fields)]
pub struct Params {
    /// Keep the tetrahedra whose circumradius is <= alpha (in the cloud's units; required).
    #[schema(exclusive_minimum = 0)]
    pub alpha: f64,
    /// `exact` (default): our exact Delaunay and an accurate radius: robust, deterministic, faster
    /// than `qhull`, and the true alpha shape on cospherical points, where Qhull and Open3D leave
    /// extra faces (so it can differ from Open3D's counts on CAD-like or quantised clouds).
    /// `qhull`: the Open3D-parity mode, the same counts as Open3D 0.20 at Open3D's speed (Qhull
    /// with Open3D's options and circumradius; clouds far from the origin are centred first,
    /// where Open3D itself fails).
    #[serde(default)]
    pub triangulation: TriangulationParam,
}

/// The tetrahedralisation the alpha shape filters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[schema(as = AlphaTriangulation)]
#[serde(rename_all = "lowercase")]
pub enum TriangulationParam {
    /// Qhull `d Qbb Qt` and Open3D's circumradius: the same counts as Open3D 0.20, at Open3D's
    /// speed.
    Qhull,
    /// Exact incremental Delaunay (robust predicates) and an accurate circumradius (default).
    #[default]
    Exact,
}

impl Params {
    pub fn normalise(&mut self) -> Result<(), JobError> {
        positive("alpha", self.alpha)
    }
}

pub fn run(p: &Params, mut inputs: LoadedInputs, progress: &dyn Progress) -> JobResult {
    let cloud = inputs.take_cloud()?;
    progress.report(0.0, "tetrahedralising");
    let params = AlphaShapeParams {
        alpha: p.alpha,
        triangulation: match p.triangulation {
            TriangulationParam::Qhull => Triangulation::Qhull,
            TriangulationParam::Exact => Triangulation::Exact,
        },
    };
    let (mesh, used) = alpha_shape_used(&cloud.positions, &params, progress)?;
    progress.report(0.9, "encoding");
    let stats = mesh_stats(&mesh);
    let encode = |name: &str, media: &str, f: &dyn Fn(&mut Vec<u8>) -> std::io::Result<()>| {
        let mut bytes = Vec::new();
        f(&mut bytes).map_err(|e| JobError::Failed {
            code: crate::code::Code::Internal,
            message: format!("encoding {name} failed: {e}"),
        })?;
        Ok::<_, JobError>(OutputArtifact {
            name: name.into(),
            media_type: media.into(),
            bytes,
        })
    };
    let artifacts = vec![
        encode("mesh.ply", "application/x-ply", &|b| {
            write_mesh(&mesh, Encoding::BinaryLittleEndian, b)
        })?,
        encode("mesh.obj", "model/obj", &|b| write_obj(&mesh, b))?,
        encode("mesh.glb", "model/gltf-binary", &|b| write_glb(&mesh, b))?,
    ];
    let mut summary = serde_json::to_value(stats).unwrap_or_default();
    summary["inputPoints"] = cloud.len().into();
    summary["alpha"] = p.alpha.into();
    // `exact` also when `qhull` was asked for but Qhull rejected the input as degenerate.
    summary["triangulation"] = match used {
        Triangulation::Qhull => "qhull",
        Triangulation::Exact => "exact",
    }
    .into();
    Ok(JobOutput {
        summary,
        clouds: vec![],
        artifacts,
    })
}
