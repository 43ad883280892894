//! `filter` job: statistical and radius outlier removal (Open3D-exact), pass-through, crop box, non-finite,
//! and `smooth` (MLS / RBF), which moves points instead of removing them.
//! `mode: remove` keeps the inliers; `mode: label` keeps every point and adds a u8 `outlier` field.

use serde::{Deserialize, Serialize};
use serde_json::json;
use utoipa::ToSchema;

use super::{
    JobError, JobOutput, JobResult, LoadedInputs, OutputCloud, only_fields, positive, required,
};
use crate::algo::Progress;
use crate::algo::filter as f;
use crate::algo::smooth as sm;
use crate::cloud::{FieldData, ScalarType, names};

/// Which points count as outliers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[schema(as = FilterMethod)]
#[serde(rename_all = "camelCase")]
pub enum Method {
    /// Open3D `remove_statistical_outlier(nbNeighbors, stdRatio)`.
    #[default]
    StatisticalOutlier,
    /// Open3D `remove_radius_outlier(nbPoints, radius)`: keep iff more than nbPoints points (itself
    /// included) lie at d < radius.
    RadiusOutlier,
    /// Keep points whose `axis` (x, y, z or a field name) is within [min, max].
    PassThrough,
    /// Keep points inside [minBound, maxBound] (or outside, with invert).
    CropBox,
    /// Drop points with a NaN or infinite coordinate.
    NonFinite,
    /// Move every point onto a local surface fit (`smoothMethod` mls | rbf, `radius`,
    /// `polynomialOrder`); removes nothing, so only `mode: remove` (the default) applies.
    Smooth,
}

/// The smoother of `method: smooth`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[schema(as = SmoothMethod)]
#[serde(rename_all = "camelCase")]
pub enum SmoothMethod {
    /// PCL MovingLeastSquares (SIMPLE projection): PCA plane of the radius neighbours, Gaussian-
    /// weighted polynomial height field exp(−d²/radius²), the point projected onto it; writes the
    /// surface normal to `nx ny nz`.
    #[default]
    Mls,
    /// Gaussian average of the radius neighbours' positions, weights exp(−d²/radius²).
    Rbf,
}

/// What to do with outliers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[schema(as = FilterMode)]
#[serde(rename_all = "camelCase")]
pub enum Mode {
    /// Output only the kept points, in input order.
    #[default]
    Remove,
    /// Output every point, in input order, with a u8 field `outlier` (1 = would be removed).
    Label,
}

/// Parameters of `filter`. Only the fields of the chosen `method` may be given.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[schema(as = FilterParams)]
#[serde(rename_all = "camelCase", default, deny_unknown_fields)]
pub struct Params {
    pub method: Method,
    pub mode: Mode,
    /// statisticalOutlier: k of the kNN, the point included (default 20).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1)]
    pub nb_neighbors: Option<usize>,
    /// statisticalOutlier: threshold in standard deviations (default 2.0).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub std_ratio: Option<f64>,
    /// statisticalOutlier: also drop exact duplicates (zero mean distance), as Open3D does (default false).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub drop_zero_distance: Option<bool>,
    /// radiusOutlier: required neighbour count (required).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub nb_points: Option<usize>,
    /// radiusOutlier, smooth: search radius (required).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0)]
    pub radius: Option<f64>,
    /// smooth: `mls` (default) or `rbf`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub smooth_method: Option<SmoothMethod>,
    /// smooth with mls: 1 (project on the PCA plane) or 2 (quadratic fit; default).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1, maximum = 2)]
    pub polynomial_order: Option<u32>,
    /// passThrough: `x`, `y`, `z` or the name of a scalar field (required).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub axis: Option<String>,
    /// passThrough: lower bound, inclusive (default -infinity).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub min: Option<f64>,
    /// passThrough: upper bound, inclusive (default +infinity).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max: Option<f64>,
    /// cropBox: lower corner (required).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub min_bound: Option<[f64; 3]>,
    /// cropBox: upper corner (required).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_bound: Option<[f64; 3]>,
    /// cropBox: keep the points outside the box instead (default false).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub invert: Option<bool>,
}

impl Params {
    /// Validates and fills the method's defaults, so stored params show what ran.
    pub fn normalise(&mut self) -> Result<(), JobError> {
        let given = super::given_fields(&*self, &["method", "mode"]);
        match self.method {
            Method::StatisticalOutlier => {
                only_fields(
                    "statisticalOutlier",
                    &["nbNeighbors", "stdRatio", "dropZeroDistance"],
                    &given,
                )?;
                let k = *self.nb_neighbors.get_or_insert(20);
                if k == 0 {
                    return Err(JobError::invalid(
                        "nbNeighbors",
                        "params.nbNeighbors must be >= 1, got 0",
                    ));
                }
                let r = *self.std_ratio.get_or_insert(2.0);
                if !r.is_finite() {
                    return Err(JobError::invalid(
                        "stdRatio",
                        format!("params.stdRatio must be finite, got {r}"),
                    ));
                }
                self.drop_zero_distance.get_or_insert(false);
            }
            Method::RadiusOutlier => {
                only_fields("radiusOutlier", &["nbPoints", "radius"], &given)?;
                required("nbPoints", self.nb_points)?;
                positive("radius", required("radius", self.radius)?)?;
            }
            Method::PassThrough => {
                only_fields("passThrough", &["axis", "min", "max"], &given)?;
                if self.axis.is_none() {
                    return Err(JobError::invalid(
                        "axis",
                        "params.axis is required (x, y, z or a field name)",
                    ));
                }
                let (lo, hi) = (
                    self.min.unwrap_or(f64::NEG_INFINITY),
                    self.max.unwrap_or(f64::INFINITY),
                );
                if lo.is_nan() || hi.is_nan() || lo > hi {
                    return Err(JobError::invalid(
                        "min",
                        format!("params.min must be <= params.max, got {lo} > {hi}"),
                    ));
                }
            }
            Method::CropBox => {
                only_fields("cropBox", &["minBound", "maxBound", "invert"], &given)?;
                let lo = required("minBound", self.min_bound)?;
                let hi = required("maxBound", self.max_bound)?;
                if (0..3).any(|a| lo[a].is_nan() || hi[a].is_nan() || lo[a] > hi[a]) {
                    return Err(JobError::invalid(
                        "minBound",
                        "params.minBound must be <= params.maxBound on every axis",
                    ));
                }
                self.invert.get_or_insert(false);
            }
            Method::NonFinite => only_fields("nonFinite", &[], &given)?,
            Method::Smooth => {
                only_fields(
                    "smooth",
                    &["radius", "smoothMethod", "polynomialOrder"],
                    &given,
                )?;
                positive("radius", required("radius", self.radius)?)?;
                if self.mode == Mode::Label {
                    return Err(JobError::invalid(
                        "mode",
                        "params.mode: method smooth moves points and removes none, so mode label \
                         does not apply; omit mode (or use remove)",
                    ));
                }
                let m = *self.smooth_method.get_or_insert(SmoothMethod::Mls);
                match m {
                    SmoothMethod::Mls => {
                        let o = *self.polynomial_order.get_or_insert(2);
                        if !(1..=2).contains(&o) {
                            return Err(JobError::invalid(
                                "polynomialOrder",
                                format!("params.polynomialOrder must be 1 or 2, got {o}"),
                            ));
                        }
                    }
                    SmoothMethod::Rbf => {
                        if self.polynomial_order.is_some() {
                            return Err(JobError::invalid(
                                "polynomialOrder",
                                "params.polynomialOrder applies to smoothMethod mls only",
                            ));
                        }
                    }
                }
            }
        }
        Ok(())
    }
}

pub fn run(p: &Params, mut inputs: LoadedInputs, progress: &dyn Progress) -> JobResult {
    let cloud = inputs.take_cloud()?;
    progress.report(0.0, "filtering");
    if p.method == Method::Smooth {
        return run_smooth(p, cloud, progress);
    }
    let outlier = match p.method {
        Method::StatisticalOutlier => f::statistical_outlier(
            &cloud.positions,
            f::StatisticalParams {
                nb_neighbors: p.nb_neighbors.unwrap_or(20),
                std_ratio: p.std_ratio.unwrap_or(2.0),
                drop_zero_distance: p.drop_zero_distance.unwrap_or(false),
            },
            progress,
        )?,
        Method::RadiusOutlier => f::radius_outlier(
            &cloud.positions,
            f::RadiusParams {
                nb_points: p.nb_points.unwrap_or(0),
                radius: p.radius.unwrap_or(1.0),
            },
            progress,
        )?,
        Method::PassThrough => {
            let axis = p.axis.as_deref().unwrap_or("z");
            let values: Vec<f64> = match axis {
                "x" | "y" | "z" => {
                    let k = usize::from(axis == "y") + 2 * usize::from(axis == "z");
                    cloud.positions.iter().map(|q| q[k]).collect()
                }
                name => match cloud.field(name) {
                    Some(field) => field.data.to_f64_vec(),
                    None => {
                        let known: Vec<&str> =
                            cloud.fields.iter().map(|f| f.name.as_str()).collect();
                        return Err(JobError::InvalidInput(format!(
                            "params.axis: the cloud has no field `{name}`; it has x, y, z and {known:?}"
                        )));
                    }
                },
            };
            let mut out = f::pass_through(
                &values,
                p.min.unwrap_or(f64::NEG_INFINITY),
                p.max.unwrap_or(f64::INFINITY),
            )?;
            // A point with a non-finite coordinate is never kept by a geometric filter.
            for (i, o) in out.iter_mut().enumerate() {
                *o |= !cloud.is_finite(i);
            }
            out
        }
        Method::CropBox => f::crop_box(
            &cloud.positions,
            f::CropBoxParams {
                min_bound: p.min_bound.unwrap_or([f64::NEG_INFINITY; 3]),
                max_bound: p.max_bound.unwrap_or([f64::INFINITY; 3]),
                invert: p.invert.unwrap_or(false),
            },
        )?,
        Method::NonFinite => f::non_finite(&cloud.positions),
        Method::Smooth => vec![false; cloud.len()],
    };
    progress.check()?;
    let outliers = outlier.iter().filter(|&&o| o).count();
    let summary = json!({
        "inputPoints": cloud.len(),
        "outliers": outliers,
        "outputPoints": match p.mode { Mode::Remove => cloud.len() - outliers, Mode::Label => cloud.len() },
        "method": p.method,
        "mode": p.mode,
    });
    let out = match p.mode {
        Mode::Remove => {
            let mut c = cloud;
            let keep: Vec<bool> = outlier.into_iter().map(|o| !o).collect();
            c.retain_mask(&keep);
            c
        }
        Mode::Label => {
            let mut c = cloud;
            c.set_field(
                "outlier",
                FieldData::U8(outlier.iter().map(|&o| u8::from(o)).collect()),
            );
            c
        }
    };
    progress.report(1.0, "done");
    Ok(JobOutput {
        summary,
        clouds: vec![OutputCloud {
            suffix: "filtered".into(),
            cloud: out,
        }],
        artifacts: vec![],
    })
}

/// The smoother's params of `method: smooth`.
pub(crate) fn smooth_params(p: &Params) -> sm::SmoothParams {
    sm::SmoothParams {
        radius: p.radius.unwrap_or(1.0),
        method: match p.smooth_method.unwrap_or_default() {
            SmoothMethod::Mls => sm::SmoothMethod::Mls,
            SmoothMethod::Rbf => sm::SmoothMethod::Rbf,
        },
        polynomial_order: p.polynomial_order.unwrap_or(2),
    }
}

/// How far `smooth` moved the points, gathered over any number of runs.
#[derive(Debug, Default)]
pub(crate) struct Shift {
    pub moved: usize,
    pub max: f64,
}

impl Shift {
    pub(crate) fn summary(&self, p: &Params, n: usize) -> serde_json::Value {
        json!({
            "inputPoints": n,
            "outputPoints": n,
            "outliers": 0,
            "movedPoints": self.moved,
            "maxShift": self.max,
            "method": p.method,
            "smoothMethod": p.smooth_method.unwrap_or_default(),
            "mode": p.mode,
        })
    }
}

/// Moves `cloud`'s points to `out` (one per point, in order), counting the shifts; MLS also
/// writes the fitted normal, turned to agree with the input normal when there was one.
pub(crate) fn apply_smoothed(
    cloud: &mut crate::cloud::PointCloud,
    out: &[sm::Smoothed],
    method: SmoothMethod,
    shift: &mut Shift,
) {
    for (o, q) in out.iter().zip(&cloud.positions) {
        let d = (0..3)
            .map(|k| (o.position[k] - q[k]).powi(2))
            .sum::<f64>()
            .sqrt();
        if d > 0.0 {
            shift.moved += 1;
            shift.max = shift.max.max(d);
        }
    }
    if method == SmoothMethod::Mls {
        let old = cloud.normals();
        let normals: Vec<[f64; 3]> = out
            .iter()
            .enumerate()
            .map(|(i, o)| match old.as_ref().map(|n| n[i]) {
                // No surface fit (isolated or non-finite point): the point did not move either.
                Some(m) if o.normal[0].is_nan() => m,
                Some(m) if m[0] * o.normal[0] + m[1] * o.normal[1] + m[2] * o.normal[2] < 0.0 => {
                    o.normal.map(|c| -c)
                }
                _ => o.normal,
            })
            .collect();
        cloud.set_triple(names::NORMALS, &normals, ScalarType::F32);
    }
    cloud.positions = out.iter().map(|o| o.position).collect();
}

/// `method: smooth`: every point in input order, moved; other fields kept. MLS also writes the
/// fitted surface normal (`nx ny nz`, turned to agree with the input normal when there was one).
fn run_smooth(
    p: &Params,
    mut cloud: crate::cloud::PointCloud,
    progress: &dyn Progress,
) -> JobResult {
    let method = p.smooth_method.unwrap_or_default();
    let out = sm::smooth(&cloud.positions, smooth_params(p), progress)?;
    progress.check()?;
    let mut shift = Shift::default();
    apply_smoothed(&mut cloud, &out, method, &mut shift);
    let summary = shift.summary(p, cloud.len());
    progress.report(1.0, "done");
    Ok(JobOutput {
        summary,
        clouds: vec![OutputCloud {
            suffix: "smoothed".into(),
            cloud,
        }],
        artifacts: vec![],
    })
}
