//! `features` job: per-point normals (Open3D `estimate_normals`, hybrid search), curvature (λmin/Σλ),
//! eigenvalue features and edge flags from one neighbourhood search; the radius-neighbour line set
//! (`edges.ply`) and FPFH descriptors (`fpfh.npy`, Open3D `compute_fpfh_feature`) as artifacts;
//! ISS keypoints (Open3D `compute_iss_keypoints`) as a second cloud.

use serde::{Deserialize, Serialize};
use serde_json::json;
use utoipa::ToSchema;

use super::{
    JobError, JobOutput, JobResult, LoadedInputs, OutputArtifact, OutputCloud, at_least_one,
    positive,
};
use crate::algo::Progress;
use crate::algo::features::{self as fx, SearchParams};
use crate::algo::fpfh::{FPFH_LEN, fpfh};
use crate::algo::iss::{IssParams, iss_keypoints};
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
    /// u8 `edge`: 1 where curvature > curvatureThreshold or the largest angular gap between the
    /// neighbours in the tangent plane > edgeAngleDeg (PCL BoundaryEstimation). Needs `radius`;
    /// artifact `edges.ply`: the cloud's points (`vertex`) and every pair i < j at d < radius
    /// (`edge`, `vertex1 vertex2`).
    Edges,
    /// Artifact `fpfh.npy`: float32, shape (n, 33), Open3D `compute_fpfh_feature` with this search.
    /// Uses the normals computed by this job when `normals` is asked for, else the cloud's `nx ny nz`,
    /// else normals estimated with the same search (arbitrary sign).
    Fpfh,
    /// A second result cloud: the ISS keypoints (Open3D `compute_iss_keypoints`, params `iss`),
    /// every attribute kept, plus `lambda1 lambda2 lambda3` (their neighbourhood's covariance
    /// eigenvalues, descending) and the ratios `gamma21` = λ2/λ1, `gamma32` = λ3/λ2.
    Iss,
}

/// ISS keypoint parameters (Open3D's `compute_iss_keypoints` arguments and defaults).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = IssParams)]
#[serde(rename_all = "camelCase", deny_unknown_fields)]
pub struct Iss {
    /// Covariance neighbourhood radius, strict d < r (default: 6 × the model resolution, the mean
    /// distance to the nearest other point; Open3D's 0.0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0)]
    pub salient_radius: Option<f64>,
    /// Non-maximum suppression radius (default: 4 × the model resolution).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0)]
    pub non_max_radius: Option<f64>,
    /// Salient when λ2/λ1 < gamma21 (default 0.975).
    #[serde(default = "default_gamma")]
    #[schema(exclusive_minimum = 0)]
    pub gamma21: f64,
    /// ... and λ3/λ2 < gamma32 (default 0.975).
    #[serde(default = "default_gamma")]
    #[schema(exclusive_minimum = 0)]
    pub gamma32: f64,
    /// Fewest points in either neighbourhood, the point included (default 5).
    #[serde(default = "default_min_neighbors")]
    #[schema(minimum = 1)]
    pub min_neighbors: usize,
}

fn default_gamma() -> f64 {
    0.975
}
fn default_min_neighbors() -> usize {
    5
}

impl Default for Iss {
    fn default() -> Self {
        Iss {
            salient_radius: None,
            non_max_radius: None,
            gamma21: default_gamma(),
            gamma32: default_gamma(),
            min_neighbors: default_min_neighbors(),
        }
    }
}

pub use crate::algo::features::Orient;

/// Parameters of `features`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = FeaturesParams)]
#[serde(rename_all = "camelCase", default, deny_unknown_fields)]
pub struct Params {
    /// Which features to write (default `[normals, curvature]`).
    pub features: Vec<Feature>,
    /// Hybrid search: at most `maxNn` neighbours at d < radius. Omit for plain kNN of `maxNn`.
    #[schema(exclusive_minimum = 0)]
    pub radius: Option<f64>,
    /// Neighbour cap, the point itself included (default 30; Open3D's KDTreeSearchParamHybrid max_nn).
    #[schema(minimum = 1)]
    pub max_nn: usize,
    pub orient: Orient,
    /// For `orient: viewpoint` (default the origin).
    pub viewpoint: [f64; 3],
    /// For `orient: direction` (default +z).
    pub direction: [f64; 3],
    /// edges: largest tangent-plane gap between neighbours, in degrees, above which a point is a
    /// boundary (default 90, PCL's π/2).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 0)]
    pub edge_angle_deg: Option<f64>,
    /// edges: curvature above which a point is on a sharp feature (default 0.05).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 0)]
    pub curvature_threshold: Option<f64>,
    /// iss: keypoint parameters (defaults filled in when `iss` is asked for).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub iss: Option<Iss>,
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
            edge_angle_deg: None,
            curvature_threshold: None,
            iss: None,
        }
    }
}

impl Params {
    pub fn normalise(&mut self) -> Result<(), JobError> {
        if self.features.is_empty() {
            return Err(JobError::invalid(
                "features",
                "params.features must name at least one feature",
            ));
        }
        if let Some(r) = self.radius {
            positive("radius", r)?;
        }
        at_least_one("maxNn", self.max_nn)?;
        let edges = self.features.contains(&Feature::Edges);
        for (name, v) in [
            ("edgeAngleDeg", self.edge_angle_deg),
            ("curvatureThreshold", self.curvature_threshold),
        ] {
            if let Some(v) = v {
                if !edges {
                    return Err(JobError::invalid(
                        name,
                        format!("params.{name} applies to the `edges` feature only"),
                    ));
                }
                if !v.is_finite() || v < 0.0 {
                    return Err(JobError::invalid(
                        name,
                        format!("params.{name} must be a finite number >= 0, got {v}"),
                    ));
                }
            }
        }
        if self.features.contains(&Feature::Iss) {
            let iss = self.iss.get_or_insert_with(Iss::default);
            for (name, v) in [
                ("iss.salientRadius", iss.salient_radius),
                ("iss.nonMaxRadius", iss.non_max_radius),
                ("iss.gamma21", Some(iss.gamma21)),
                ("iss.gamma32", Some(iss.gamma32)),
            ] {
                if let Some(v) = v {
                    positive(name, v)?;
                }
            }
            at_least_one("iss.minNeighbors", iss.min_neighbors)?;
        } else if self.iss.is_some() {
            return Err(JobError::invalid(
                "iss",
                "params.iss applies to the `iss` feature only",
            ));
        }
        if edges && self.radius.is_none() {
            return Err(JobError::invalid(
                "radius",
                "params.radius is required for the `edges` feature (its line set joins the pairs at d < radius)",
            ));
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

pub fn run(p: &Params, mut inputs: LoadedInputs, progress: &dyn Progress) -> JobResult {
    let mut cloud = inputs.take_cloud()?;
    progress.report(0.0, "neighbourhoods");
    let search = SearchParams {
        radius: p.radius,
        max_nn: p.max_nn,
    };
    let shapes = fx::local_shapes(&cloud.positions, search, progress)?;
    progress.check()?;
    let mut undefined = 0usize;
    let mut oriented: Option<Vec<[f64; 3]>> = None;
    let mut artifacts = Vec::new();
    let mut keypoints = None;
    let mut summary = json!({
        "inputPoints": cloud.len(),
        "features": p.features,
    });
    // FPFH last, so it sees this job's normals whatever the order of `features`.
    let fpfh_last = p
        .features
        .iter()
        .filter(|f| **f != Feature::Fpfh)
        .chain(p.features.iter().filter(|f| **f == Feature::Fpfh));
    for feature in fpfh_last {
        match feature {
            Feature::Normals | Feature::Curvature | Feature::Eigen => {
                if let Some(n) = point_columns(*feature, p, &mut cloud, &shapes, progress)? {
                    undefined = shapes.iter().filter(|s| s.neighbors < 3).count();
                    // Only FPFH reads them again (in f64); the cloud holds the f32 columns.
                    if p.features.contains(&Feature::Fpfh) {
                        oriented = Some(n);
                    }
                }
            }
            Feature::Edges => {
                let ep = fx::EdgeParams {
                    edge_angle_deg: p.edge_angle_deg.unwrap_or(90.0),
                    curvature_threshold: p.curvature_threshold.unwrap_or(0.05),
                };
                let flags = fx::edges(&cloud.positions, &shapes, search, ep, progress)?;
                let radius = p.radius.unwrap_or(0.0);
                let pairs = fx::radius_pairs(&cloud.positions, radius, progress)?;
                progress.check()?;
                summary["edgePoints"] = flags.iter().filter(|&&e| e).count().into();
                summary["lineSetEdges"] = pairs.len().into();
                cloud.set_field(
                    "edge",
                    FieldData::U8(flags.iter().map(|&e| u8::from(e)).collect()),
                );
                artifacts.push(OutputArtifact {
                    name: "edges.ply".into(),
                    media_type: "application/x-ply".into(),
                    bytes: line_set_ply(&cloud.positions, &pairs),
                });
            }
            Feature::Fpfh => {
                let normals = match (&oriented, cloud.normals()) {
                    (Some(n), _) => n.clone(),
                    (None, Some(n)) => n,
                    (None, None) => shapes.iter().map(|s| s.normal).collect(),
                };
                let f = fpfh(&cloud.positions, &normals, search, progress)?;
                progress.check()?;
                artifacts.push(OutputArtifact {
                    name: "fpfh.npy".into(),
                    media_type: "application/octet-stream".into(),
                    bytes: npy_f32(&f),
                });
            }
            Feature::Iss => {
                let o = p.iss.unwrap_or_default();
                let r = iss_keypoints(
                    &cloud.positions,
                    &IssParams {
                        salient_radius: o.salient_radius,
                        non_max_radius: o.non_max_radius,
                        gamma21: o.gamma21,
                        gamma32: o.gamma32,
                        min_neighbors: o.min_neighbors,
                    },
                    progress,
                )?;
                let mut iss = json!({
                    "keypoints": r.indices.len(),
                    "salientRadius": r.salient_radius,
                    "nonMaxRadius": r.non_max_radius,
                });
                if let Some(res) = r.resolution {
                    iss["resolution"] = res.into();
                }
                summary["iss"] = iss;
                keypoints = Some(r);
            }
        }
    }
    let total: u64 = shapes.iter().map(|s| u64::from(s.neighbors)).sum();
    neighbor_summary(&mut summary, total, shapes.len(), undefined);
    progress.report(1.0, "done");
    // The keypoints come from the cloud with this job's features, so they carry them too.
    let iss_cloud = keypoints.map(|r| {
        let mut k = cloud.select(&r.indices);
        let col = |f: fn(&[f64; 3]) -> f64| FieldData::F64(r.eigenvalues.iter().map(f).collect());
        k.set_field("lambda1", col(|l| l[0]));
        k.set_field("lambda2", col(|l| l[1]));
        k.set_field("lambda3", col(|l| l[2]));
        k.set_field("gamma21", col(|l| l[1] / l[0]));
        k.set_field("gamma32", col(|l| l[2] / l[1]));
        OutputCloud {
            suffix: "iss".into(),
            cloud: k,
        }
    });
    let mut clouds = vec![OutputCloud {
        suffix: "features".into(),
        cloud,
    }];
    clouds.extend(iss_cloud);
    Ok(JobOutput {
        summary,
        clouds,
        artifacts,
    })
}

/// Whether `p` asks only for per-point columns whose neighbourhoods a tile can hold (normals,
/// curvature, eigen features; normals not MST-oriented): what `jobs::tiled` runs tile by tile.
pub fn tileable(p: &Params) -> bool {
    p.orient != fx::Orient::Consistent
        && p.features
            .iter()
            .all(|f| matches!(f, Feature::Normals | Feature::Curvature | Feature::Eigen))
}

/// Writes the columns of a per-point feature (normals, curvature or eigen) from `shapes` onto
/// `cloud`, which may be a run of a larger cloud (every orientation but `consistent` is per point);
/// returns the oriented normals for `normals`. The whole run and the tiled merge both write
/// through here, so their columns agree.
pub fn point_columns(
    feature: Feature,
    p: &Params,
    cloud: &mut crate::cloud::PointCloud,
    shapes: &[fx::LocalShape],
    progress: &dyn Progress,
) -> Result<Option<Vec<[f64; 3]>>, JobError> {
    match feature {
        Feature::Normals => {
            let mut n: Vec<[f64; 3]> = shapes.iter().map(|s| s.normal).collect();
            let orient = fx::NormalParams {
                orient: p.orient,
                viewpoint: p.viewpoint,
                direction: p.direction,
                ..Default::default()
            };
            fx::orient_normals(&cloud.positions, &mut n, &orient, progress)?;
            cloud.set_triple(names::NORMALS, &n, ScalarType::F32);
            return Ok(Some(n));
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
        _ => {}
    }
    Ok(None)
}

/// The summary's neighbour figures from the total neighbour count (summed as integers: the same
/// f64 whatever the order) and the points below 3 neighbours (counted when normals are asked for).
pub fn neighbor_summary(
    summary: &mut serde_json::Value,
    total: u64,
    points: usize,
    undefined: usize,
) {
    let mean = if points == 0 {
        0.0
    } else {
        total as f64 / points as f64
    };
    summary["meanNeighbors"] = mean.into();
    summary["pointsWithFewerThan3Neighbors"] = undefined.into();
}

/// Binary little-endian PLY line set: `vertex` (x y z double, every input point, so indices are the
/// cloud's) and `edge` (uint vertex1, uint vertex2).
pub fn line_set_ply(positions: &[[f64; 3]], pairs: &[[u32; 2]]) -> Vec<u8> {
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment radius-neighbour line set written by pointd\n\
         element vertex {}\nproperty double x\nproperty double y\nproperty double z\n\
         element edge {}\nproperty uint vertex1\nproperty uint vertex2\nend_header\n",
        positions.len(),
        pairs.len()
    );
    let mut b = Vec::with_capacity(header.len() + positions.len() * 24 + pairs.len() * 8);
    b.extend_from_slice(header.as_bytes());
    for p in positions {
        for c in p {
            b.extend_from_slice(&c.to_le_bytes());
        }
    }
    for e in pairs {
        b.extend_from_slice(&e[0].to_le_bytes());
        b.extend_from_slice(&e[1].to_le_bytes());
    }
    b
}

/// NumPy `.npy` v1.0: little-endian float32, C order, shape (n, 33).
pub fn npy_f32(rows: &[[f64; FPFH_LEN]]) -> Vec<u8> {
    let dict = format!(
        "{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, {FPFH_LEN}), }}",
        rows.len()
    );
    // Magic (6) + version (2) + header length (2) + dict, padded with spaces to a multiple of 64
    // and ended by a newline.
    let unpadded = 10 + dict.len() + 1;
    let pad = (64 - unpadded % 64) % 64;
    let hlen = (dict.len() + pad + 1) as u16;
    let mut b = Vec::with_capacity(unpadded + pad + rows.len() * FPFH_LEN * 4);
    b.extend_from_slice(b"\x93NUMPY\x01\x00");
    b.extend_from_slice(&hlen.to_le_bytes());
    b.extend_from_slice(dict.as_bytes());
    b.extend(std::iter::repeat_n(b' ', pad));
    b.push(b'\n');
    for r in rows {
        for v in r {
            b.extend_from_slice(&(*v as f32).to_le_bytes());
        }
    }
    b
}
