//! `changeDetection` job: `cloud` measured against `reference` by c2c (Open3D) or M3C2 (py4dgeo's
//! conventions), optionally after point-to-plane ICP; M3C2 also reports change regions.
//! The helpers here (params, core points, alignment, JSON) are shared with `changeSeries`.

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value, json};
use utoipa::ToSchema;

use super::{
    JobError, JobOutput, JobResult, LoadedInputs, OutputCloud, at_least_one, positive, required,
};
use crate::algo::change::{
    ChangeRegion, DistanceStats, M3c2Params, M3c2Result, MAX_NORMAL_SCALES, NormalRadii,
    Orientation as AlgoOrientation, RegionParams, c2c, centred, change_regions, distance_stats,
    m3c2, shared_origin,
};
use crate::algo::downsample::{uniform, voxel_nearest};
use crate::algo::register::{IcpParams, IcpResult, apply, icp};
use crate::algo::spatial::KdIndex;
use crate::algo::{AlgoError, Progress};
use crate::cloud::{FieldData, PointCloud};

/// The role under which a cloud-id `corePoints` is loaded (see `JobSpec::extra_inputs`).
pub const CORE_POINTS_ROLE: &str = "corePoints";

/// How change is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[schema(as = ChangeMethod)]
#[serde(rename_all = "camelCase")]
pub enum Method {
    /// Open3D `compute_point_cloud_distance`: nearest-neighbour distance of every point.
    #[default]
    C2c,
    /// M3C2 (Lague et al. 2013) with py4dgeo's conventions, on core points.
    M3c2,
}

/// How M3C2 orients the normals.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[schema(as = ChangeOrientation)]
#[serde(rename_all = "camelCase")]
pub enum Orientation {
    /// n · (0,0,1) ≥ 0 (py4dgeo's default).
    #[default]
    Up,
    /// Towards `viewpoint`.
    Viewpoint,
    /// As the eigen-solver returns them.
    None,
}

/// M3C2's normal radius: one, or a list of scales (py4dgeo's `normal_radii`, CloudCompare's
/// multi-scale mode), of which each core point uses its most planar neighbourhood.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = NormalRadius)]
#[serde(untagged)]
pub enum NormalRadius {
    /// One radius.
    One(f64),
    /// Candidate radii (1 to 16), tried in this order; the first wins a tie in planarity.
    Scales(Vec<f64>),
}

impl NormalRadius {
    fn radii(&self) -> &[f64] {
        match self {
            NormalRadius::One(r) => std::slice::from_ref(r),
            NormalRadius::Scales(v) => v,
        }
    }
}

impl From<f64> for NormalRadius {
    fn from(r: f64) -> NormalRadius {
        NormalRadius::One(r)
    }
}

/// Which points of the reference M3C2 is computed at.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = CorePoints)]
#[serde(untagged)]
pub enum CorePoints {
    /// `"all"`: every reference point.
    All(AllPoints),
    /// `{"everyN": n}`: reference points 0, n, 2n, … in file order.
    EveryN {
        #[serde(rename = "everyN")]
        every_n: usize,
    },
    /// `{"voxelSize": v}`: the reference point nearest each voxel centroid.
    VoxelSize {
        #[serde(rename = "voxelSize")]
        voxel_size: f64,
    },
    /// Any other string: the id of an uploaded cloud whose points are the core points.
    Cloud(String),
}

/// The literal `"all"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub enum AllPoints {
    All,
}

/// Change regions: DBSCAN over the significant core points.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = ChangeRegionParams)]
#[serde(rename_all = "camelCase", deny_unknown_fields)]
pub struct Regions {
    /// DBSCAN radius (default 2 × cylinderRadius).
    pub eps: Option<f64>,
    /// DBSCAN minimum neighbourhood, the point included (default 5).
    pub min_points: Option<usize>,
}

/// Registration method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[schema(as = AlignMethod)]
#[serde(rename_all = "camelCase")]
pub enum AlignMethod {
    /// Point-to-plane ICP, target normals from 30 nearest neighbours.
    #[default]
    Icp,
}

/// Rigid alignment of `cloud` onto `reference` before measuring.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = AlignParams)]
#[serde(rename_all = "camelCase", deny_unknown_fields)]
pub struct Align {
    #[serde(default)]
    pub method: AlignMethod,
    /// Largest correspondence distance (default 1.0).
    #[serde(default = "default_max_correspondence")]
    pub max_correspondence: f64,
    /// Most ICP iterations (default 50).
    #[serde(default = "default_max_iterations")]
    pub max_iterations: usize,
}

fn default_max_correspondence() -> f64 {
    1.0
}
fn default_max_iterations() -> usize {
    50
}

/// Parameters of `changeDetection`. Only the fields of the chosen `method` may be given.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[schema(as = ChangeDetectionParams)]
#[serde(rename_all = "camelCase", default, deny_unknown_fields)]
pub struct Params {
    pub method: Method,
    /// c2c: optional cap, distances beyond it are reported as maxDistance. m3c2: the cylinder
    /// half-length (required; py4dgeo raises it to cylinderRadius when smaller).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_distance: Option<f64>,
    /// m3c2: radius of the epoch-1 neighbourhood for the normals (required), or a list of radii:
    /// then each core point uses the one whose neighbourhood is most planar (highest
    /// (λ1−λ0)/λ2, as py4dgeo) and reports it as `normalScale`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub normal_radius: Option<NormalRadius>,
    /// m3c2: cylinder radius (required).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cylinder_radius: Option<f64>,
    /// m3c2: added to the LoD95 (default 0).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub registration_error: Option<f64>,
    /// m3c2: normal orientation (default up).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub orientation: Option<Orientation>,
    /// m3c2 with orientation viewpoint: the viewpoint [x, y, z] (required then).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub viewpoint: Option<[f64; 3]>,
    /// m3c2: "all" (default), {"everyN": n}, {"voxelSize": v} or a cloud id.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub core_points: Option<CorePoints>,
    /// m3c2: change-region clustering (defaults filled in).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub regions: Option<Regions>,
    /// Optional ICP of cloud onto reference before measuring.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub align: Option<Align>,
}

impl Params {
    /// Validates and fills the method's defaults.
    pub fn normalise(&mut self) -> Result<(), JobError> {
        if let Some(a) = &self.align {
            positive("align.maxCorrespondence", a.max_correspondence)?;
            at_least_one("align.maxIterations", a.max_iterations)?;
        }
        match self.method {
            Method::C2c => {
                let given = super::given_fields(&*self, &["method"]);
                super::only_fields("c2c", &["maxDistance", "align"], &given)?;
                if let Some(m) = self.max_distance {
                    positive("maxDistance", m)?;
                }
            }
            Method::M3c2 => {
                let radii = required("normalRadius", self.normal_radius.as_ref())?;
                if let NormalRadius::Scales(v) = radii
                    && (v.is_empty() || v.len() > MAX_NORMAL_SCALES)
                {
                    return Err(JobError::invalid(
                        "normalRadius",
                        format!(
                            "params.normalRadius must be a number or a list of 1 to {MAX_NORMAL_SCALES} radii, got {} radii",
                            v.len()
                        ),
                    ));
                }
                for &r in radii.radii() {
                    positive("normalRadius", r)?;
                }
                let r = required("cylinderRadius", self.cylinder_radius)?;
                positive("cylinderRadius", r)?;
                positive("maxDistance", required("maxDistance", self.max_distance)?)?;
                let e = *self.registration_error.get_or_insert(0.0);
                if !(e.is_finite() && e >= 0.0) {
                    return Err(JobError::invalid(
                        "registrationError",
                        format!("params.registrationError must be a finite number >= 0, got {e}"),
                    ));
                }
                let o = *self.orientation.get_or_insert(Orientation::Up);
                match (o, self.viewpoint) {
                    (Orientation::Viewpoint, None) => {
                        return Err(JobError::invalid(
                            "viewpoint",
                            "params.viewpoint is required with orientation viewpoint",
                        ));
                    }
                    (Orientation::Viewpoint, Some(v)) if !v.iter().all(|c| c.is_finite()) => {
                        return Err(JobError::invalid(
                            "viewpoint",
                            "params.viewpoint must be finite",
                        ));
                    }
                    (Orientation::Up | Orientation::None, Some(_)) => {
                        return Err(JobError::invalid(
                            "viewpoint",
                            "params.viewpoint is only used with orientation viewpoint",
                        ));
                    }
                    _ => {}
                }
                match self
                    .core_points
                    .get_or_insert(CorePoints::All(AllPoints::All))
                {
                    CorePoints::EveryN { every_n: 0 } => {
                        return Err(JobError::invalid(
                            "corePoints.everyN",
                            "params.corePoints.everyN must be >= 1",
                        ));
                    }
                    CorePoints::VoxelSize { voxel_size } => {
                        positive("corePoints.voxelSize", *voxel_size)?
                    }
                    CorePoints::Cloud(id) if id.trim().is_empty() => {
                        return Err(JobError::invalid(
                            "corePoints",
                            "params.corePoints must be \"all\", {\"everyN\": n}, {\"voxelSize\": v} or a cloud id",
                        ));
                    }
                    _ => {}
                }
                let reg = self.regions.get_or_insert(Regions {
                    eps: None,
                    min_points: None,
                });
                positive("regions.eps", *reg.eps.get_or_insert(2.0 * r))?;
                at_least_one("regions.minPoints", *reg.min_points.get_or_insert(5))?;
            }
        }
        Ok(())
    }

    /// Cloud ids named in the params, with the role they are loaded under.
    pub fn extra_inputs(&self) -> Vec<(String, String)> {
        match &self.core_points {
            Some(CorePoints::Cloud(id)) => vec![(id.clone(), CORE_POINTS_ROLE.to_string())],
            _ => vec![],
        }
    }

    /// The algorithm's M3C2 parameters (after `normalise`).
    pub(crate) fn m3c2_params(&self) -> M3c2Params {
        M3c2Params {
            normal_radii: self
                .normal_radius
                .as_ref()
                .and_then(|r| NormalRadii::new(r.radii()).ok())
                .unwrap_or(NormalRadii::one(1.0)),
            cylinder_radius: self.cylinder_radius.unwrap_or(0.5),
            max_distance: self.max_distance.unwrap_or(2.0),
            registration_error: self.registration_error.unwrap_or(0.0),
            orientation: match (self.orientation.unwrap_or_default(), self.viewpoint) {
                (Orientation::Viewpoint, Some(v)) => AlgoOrientation::Viewpoint(v),
                (Orientation::None, _) => AlgoOrientation::None,
                _ => AlgoOrientation::Up,
            },
        }
    }

    pub(crate) fn region_params(&self) -> RegionParams {
        let r = self.regions.unwrap_or(Regions {
            eps: None,
            min_points: None,
        });
        RegionParams {
            eps: r.eps.unwrap_or(2.0 * self.cylinder_radius.unwrap_or(0.5)),
            min_points: r.min_points.unwrap_or(5),
        }
    }

    /// The core points: taken from `epoch1` (its positions), or the extra `corePoints` input.
    pub(crate) fn core_points(
        &self,
        epoch1: &PointCloud,
        inputs: &mut LoadedInputs,
        progress: &dyn Progress,
    ) -> Result<PointCloud, JobError> {
        let pick = |idx: Vec<usize>| epoch1.select(&idx);
        Ok(match &self.core_points {
            None | Some(CorePoints::All(_)) => PointCloud::from_positions(epoch1.positions.clone()),
            Some(CorePoints::EveryN { every_n }) => {
                pick(uniform(&epoch1.positions, *every_n)?).positions_only()
            }
            Some(CorePoints::VoxelSize { voxel_size }) => {
                pick(voxel_nearest(&epoch1.positions, *voxel_size, progress)?).positions_only()
            }
            Some(CorePoints::Cloud(_)) => inputs
                .take_extra(CORE_POINTS_ROLE)
                .ok_or_else(|| {
                    JobError::InvalidInput("the corePoints cloud was not loaded".into())
                })?
                .positions_only(),
        })
    }
}

trait PositionsOnly {
    fn positions_only(self) -> PointCloud;
}

impl PositionsOnly for PointCloud {
    fn positions_only(self) -> PointCloud {
        PointCloud::from_positions(self.positions)
    }
}

/// What [`align`] did: the moved positions and the ICP report as JSON.
pub(crate) struct Aligned {
    pub positions: Vec<[f64; 3]>,
    pub report: Value,
}

/// ICP of `moving` onto `fixed` when asked for.
pub(crate) fn align(
    spec: Option<&Align>,
    moving: &[[f64; 3]],
    fixed: &[[f64; 3]],
    progress: &dyn Progress,
) -> Result<Option<Aligned>, JobError> {
    let Some(a) = spec else {
        return Ok(None);
    };
    progress.report(0.0, "aligning (ICP)");
    let r = icp(
        moving,
        fixed,
        &IcpParams {
            max_correspondence: a.max_correspondence,
            max_iterations: a.max_iterations,
            ..IcpParams::default()
        },
        progress,
    )?;
    Ok(Some(Aligned {
        positions: apply(moving, &r.transform),
        report: icp_json(&r),
    }))
}

fn icp_json(r: &IcpResult) -> Value {
    json!({
        "method": "icp",
        "transform": r.transform,
        "fitness": r.fitness,
        "rmse": r.rmse,
        "iterations": r.iterations,
        "converged": r.converged,
    })
}

/// A JSON object of the finite entries only: NaN is omitted, never written as null.
pub(crate) fn finite_object(pairs: &[(&str, f64)]) -> Value {
    let mut m = Map::new();
    for (k, v) in pairs {
        if v.is_finite() {
            m.insert((*k).to_string(), json!(v));
        }
    }
    Value::Object(m)
}

/// Distance statistics as JSON (`{count: 0}` alone when no value is finite).
pub(crate) fn stats_json(values: &[f64]) -> Value {
    let Some(s) = distance_stats(values) else {
        return json!({"count": 0, "nanCount": values.len()});
    };
    let DistanceStats {
        count,
        nan_count,
        mean,
        median,
        p95,
        min,
        max,
        rms,
        histogram_edges,
        histogram_counts,
    } = s;
    let mut v = finite_object(&[
        ("mean", mean),
        ("median", median),
        ("p95", p95),
        ("min", min),
        ("max", max),
        ("rms", rms),
    ]);
    v["count"] = count.into();
    v["nanCount"] = nan_count.into();
    v["histogram"] = json!({"edges": histogram_edges, "counts": histogram_counts});
    v
}

pub(crate) fn region_json(r: &ChangeRegion) -> Value {
    let mut v = finite_object(&[("meanChange", r.mean_change), ("maxChange", r.max_change)]);
    v["id"] = r.id.into();
    v["count"] = r.count.into();
    v["bbox"] = json!({"min": r.min, "max": r.max});
    v["centroid"] = json!(r.centroid);
    v
}

/// Counts and mean change of the significant core points.
pub(crate) fn significance_json(res: &M3c2Result, significant: &[bool]) -> Value {
    let n = significant.len();
    let sig: Vec<f64> = (0..n)
        .filter(|&i| significant[i])
        .map(|i| res.distance[i])
        .collect();
    let valid = res.distance.iter().filter(|d| d.is_finite()).count();
    let mean = sig.iter().sum::<f64>() / sig.len() as f64;
    let mut v = finite_object(&[
        ("percent", 100.0 * sig.len() as f64 / n as f64),
        ("meanChange", mean),
    ]);
    v["count"] = sig.len().into();
    v["corePoints"] = n.into();
    v["validCorePoints"] = valid.into();
    v
}

/// M3C2 between two clouds on `core` (all raw coordinates; centred on a shared origin here).
pub(crate) fn run_m3c2(
    p: &Params,
    epoch1: &[[f64; 3]],
    epoch2: &[[f64; 3]],
    core: &[[f64; 3]],
    progress: &dyn Progress,
) -> Result<M3c2Result, AlgoError> {
    let o = shared_origin(&[epoch1, epoch2, core]);
    run_m3c2_about(p, epoch1, epoch2, core, o, progress)
}

/// [`run_m3c2`] centred on origin `o` (a tiled job's is the whole cloud's).
pub(crate) fn run_m3c2_about(
    p: &Params,
    epoch1: &[[f64; 3]],
    epoch2: &[[f64; 3]],
    core: &[[f64; 3]],
    o: [f64; 3],
    progress: &dyn Progress,
) -> Result<M3c2Result, AlgoError> {
    let i1 = KdIndex::new(&centred(epoch1, o))?;
    let i2 = KdIndex::new(&centred(epoch2, o))?;
    let mut params = p.m3c2_params();
    if let AlgoOrientation::Viewpoint(v) = params.orientation {
        params.orientation = AlgoOrientation::Viewpoint([v[0] - o[0], v[1] - o[1], v[2] - o[2]]);
    }
    m3c2(&i1, &i2, &centred(core, o), &params, progress)
}

pub fn run(p: &Params, mut inputs: LoadedInputs, progress: &dyn Progress) -> JobResult {
    let mut cloud = inputs.take_cloud()?;
    let reference = inputs.take_reference()?;
    let aligned = align(
        p.align.as_ref(),
        &cloud.positions,
        &reference.positions,
        progress,
    )?;
    let mut summary = json!({
        "method": p.method,
        "cloudPoints": cloud.len(),
        "referencePoints": reference.len(),
    });
    if let Some(a) = aligned {
        cloud.positions = a.positions;
        summary["align"] = a.report;
    }
    match p.method {
        Method::C2c => {
            let d = c2c(
                &cloud.positions,
                &reference.positions,
                p.max_distance,
                progress,
            )?;
            summary["distance"] = stats_json(&d);
            cloud.set_field("distance", FieldData::F64(d));
            Ok(JobOutput {
                summary,
                clouds: vec![OutputCloud {
                    suffix: "c2c".into(),
                    cloud,
                }],
                artifacts: vec![],
            })
        }
        Method::M3c2 => {
            // py4dgeo's epoch 1 is the reference (before); the core points and normals come from it.
            let core = p.core_points(&reference, &mut inputs, progress)?;
            let res = run_m3c2(
                p,
                &reference.positions,
                &cloud.positions,
                &core.positions,
                progress,
            )?;
            let significant = res.significant();
            progress.report(0.95, "change regions");
            let regions = change_regions(
                &core.positions,
                &res.distance,
                &significant,
                p.region_params(),
                progress,
            )?;
            summary["distance"] = stats_json(&res.distance);
            summary["significant"] = significance_json(&res, &significant);
            summary["regions"] = regions.iter().map(region_json).collect();
            Ok(JobOutput {
                summary,
                clouds: vec![OutputCloud {
                    suffix: "m3c2".into(),
                    cloud: m3c2_cloud(core.positions, &res),
                }],
                artifacts: vec![],
            })
        }
    }
}

/// The m3c2 result cloud: the core points with their normals and M3C2 fields.
pub(crate) fn m3c2_cloud(core: Vec<[f64; 3]>, res: &M3c2Result) -> PointCloud {
    let mut cloud = PointCloud::from_positions(core);
    cloud.set_normals(&res.normals);
    put_m3c2_fields(&mut cloud, res, &res.significant(), "");
    cloud
}

/// Writes distance, lod, significant, spread1, spread2, n1, n2, normalScale (each name + `suffix`).
pub(crate) fn put_m3c2_fields(
    cloud: &mut PointCloud,
    res: &M3c2Result,
    significant: &[bool],
    suffix: &str,
) {
    let sig: Vec<u8> = significant.iter().map(|&s| u8::from(s)).collect();
    cloud.set_field(
        &format!("distance{suffix}"),
        FieldData::F64(res.distance.clone()),
    );
    cloud.set_field(&format!("lod{suffix}"), FieldData::F64(res.lod.clone()));
    cloud.set_field(&format!("significant{suffix}"), FieldData::U8(sig));
    cloud.set_field(
        &format!("spread1{suffix}"),
        FieldData::F64(res.spread1.clone()),
    );
    cloud.set_field(
        &format!("spread2{suffix}"),
        FieldData::F64(res.spread2.clone()),
    );
    cloud.set_field(&format!("n1{suffix}"), FieldData::U32(res.n1.clone()));
    cloud.set_field(&format!("n2{suffix}"), FieldData::U32(res.n2.clone()));
    cloud.set_field(
        &format!("normalScale{suffix}"),
        FieldData::F64(res.normal_scale.clone()),
    );
}
