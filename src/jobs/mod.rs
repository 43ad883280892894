//! Job kinds: typed params (parsed and validated once, at the edge), and `run` on in-memory inputs.
//! Each kind is one file here plus its algorithm in `algo/`. No SQL, no HTTP.

pub mod alpha_shape;
pub mod change_detection;
pub mod change_series;
pub mod depth_to_cloud;
pub mod downsample;
pub mod features;
pub mod filter;
pub mod ground;
pub mod pipeline;
pub mod segment;
pub mod simulate;
pub mod stereo;

use serde::Serialize;
use serde::de::DeserializeOwned;
use serde_json::Value;

use crate::algo::{AlgoError, Progress};
use crate::cloud::PointCloud;
use crate::cloud::image::Image;

/// Why a job could not be created or did not succeed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JobError {
    /// Params are invalid: the message names the field.
    #[error("{message}")]
    InvalidParams {
        message: String,
        field: Option<String>,
    },
    /// Unknown `type`.
    #[error("unknown job type `{0}`; known types: {known}", known = KINDS.join(", "))]
    UnknownType(String),
    /// The inputs do not suit the job (missing input, empty cloud, ...).
    #[error("{0}")]
    InvalidInput(String),
    #[error("canceled")]
    Canceled,
    /// Any other failure, with a stable code.
    #[error("{message}")]
    Failed { code: &'static str, message: String },
}

impl From<AlgoError> for JobError {
    fn from(e: AlgoError) -> JobError {
        match e {
            AlgoError::Canceled => JobError::Canceled,
            AlgoError::InvalidInput(m) => JobError::InvalidInput(m),
        }
    }
}

impl JobError {
    pub fn invalid(field: &str, message: impl Into<String>) -> JobError {
        JobError::InvalidParams {
            message: message.into(),
            field: Some(field.to_string()),
        }
    }

    /// The stable error code (see docs/api.md).
    pub fn code(&self) -> &'static str {
        match self {
            JobError::InvalidParams { .. } | JobError::UnknownType(_) => "invalid_params",
            JobError::InvalidInput(_) => "invalid_input",
            JobError::Canceled => "canceled",
            JobError::Failed { code, .. } => code,
        }
    }
}

/// Every job type, as written in `type`.
pub const KINDS: &[&str] = &[
    "alphaShape",
    "changeDetection",
    "changeSeries",
    "depthToCloud",
    "downsample",
    "features",
    "filter",
    "ground",
    "pipeline",
    "segment",
    "simulate",
    "stereo",
];

/// Which inputs a kind needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InputSpec {
    pub cloud: bool,
    pub reference: bool,
    /// Minimum number of epochs (0 = no epochs).
    pub min_epochs: usize,
    /// Image inputs by role (`depth`, `color`, `left`, `right`), each with whether it is required.
    pub images: &'static [(&'static str, bool)],
}

const ONE_CLOUD: InputSpec = InputSpec {
    cloud: true,
    reference: false,
    min_epochs: 0,
    images: &[],
};

const CLOUD_AND_REFERENCE: InputSpec = InputSpec {
    cloud: true,
    reference: true,
    min_epochs: 0,
    images: &[],
};

const EPOCHS: InputSpec = InputSpec {
    cloud: false,
    reference: false,
    min_epochs: 2,
    images: &[],
};

/// Kinds that make data from nothing (`simulate`).
const NO_INPUTS: InputSpec = InputSpec {
    cloud: false,
    reference: false,
    min_epochs: 0,
    images: &[],
};

const DEPTH_IMAGE: InputSpec = InputSpec {
    cloud: false,
    reference: false,
    min_epochs: 0,
    images: &[("depth", true), ("color", false)],
};

const STEREO_PAIR: InputSpec = InputSpec {
    cloud: false,
    reference: false,
    min_epochs: 0,
    images: &[("left", true), ("right", true)],
};

/// A job's parameters, parsed and validated. One variant per kind.
#[derive(Debug, Clone, PartialEq)]
pub enum JobSpec {
    AlphaShape(alpha_shape::Params),
    ChangeDetection(change_detection::Params),
    ChangeSeries(change_series::Params),
    DepthToCloud(depth_to_cloud::Params),
    Downsample(downsample::Params),
    Features(features::Params),
    Filter(filter::Params),
    Ground(ground::Params),
    Pipeline(pipeline::Pipeline),
    Segment(segment::Params),
    Simulate(simulate::Params),
    Stereo(stereo::Params),
}

/// Inputs loaded in memory, by role.
#[derive(Debug, Default)]
pub struct LoadedInputs {
    pub cloud: Option<PointCloud>,
    pub reference: Option<PointCloud>,
    pub epochs: Vec<PointCloud>,
    /// Clouds named in the params (`JobSpec::extra_inputs`), by role.
    pub extra: Vec<(String, PointCloud)>,
    /// Artifact bytes of earlier jobs that the params refer to (see `JobSpec::artifact_inputs`).
    pub artifacts: Vec<(ArtifactRef, Vec<u8>)>,
    /// Decoded image inputs by role.
    pub images: std::collections::BTreeMap<String, Image>,
}

/// An artifact of an earlier job, by job id and artifact name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ArtifactRef {
    pub job: String,
    pub name: String,
}

impl LoadedInputs {
    /// The image input of `role`, or `None` when it was not given.
    pub fn take_image(&mut self, role: &str) -> Option<Image> {
        self.images.remove(role)
    }

    /// The image input of `role`, which the job requires.
    pub fn require_image(&mut self, role: &str) -> Result<Image, JobError> {
        self.take_image(role)
            .ok_or_else(|| JobError::InvalidInput(format!("this job needs inputs.{role}")))
    }

    pub fn take_cloud(&mut self) -> Result<PointCloud, JobError> {
        self.cloud
            .take()
            .ok_or_else(|| JobError::InvalidInput("this job needs inputs.cloud".into()))
    }

    /// Removes and returns the extra input loaded under `role`.
    pub fn take_extra(&mut self, role: &str) -> Option<PointCloud> {
        let at = self.extra.iter().position(|(r, _)| r == role)?;
        Some(self.extra.swap_remove(at).1)
    }

    /// The loaded bytes of an artifact reference.
    pub fn artifact(&self, job: &str, name: &str) -> Option<&[u8]> {
        self.artifacts
            .iter()
            .find(|(r, _)| r.job == job && r.name == name)
            .map(|(_, b)| b.as_slice())
    }
}

/// A result cloud, with a suffix for its name (e.g. `voxel`).
#[derive(Debug)]
pub struct OutputCloud {
    pub suffix: String,
    pub cloud: PointCloud,
}

/// A result file other than a cloud (mesh, CSV, report).
#[derive(Debug)]
pub struct OutputArtifact {
    pub name: String,
    pub media_type: String,
    pub bytes: Vec<u8>,
}

/// What a job produces.
#[derive(Debug, Default)]
pub struct JobOutput {
    pub summary: Value,
    pub clouds: Vec<OutputCloud>,
    pub artifacts: Vec<OutputArtifact>,
}

/// Parses a params object strictly: unknown fields are errors, and messages name the field path.
pub fn parse_params<T: DeserializeOwned>(params: &Value) -> Result<T, JobError> {
    let params = if params.is_null() {
        Value::Object(Default::default())
    } else {
        params.clone()
    };
    serde_path_to_error::deserialize(params).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner().to_string();
        let field = (path != ".").then_some(path);
        JobError::InvalidParams {
            message: match &field {
                Some(f) => format!("params.{f}: {inner}"),
                None => format!("params: {inner}"),
            },
            field,
        }
    })
}

fn to_json<T: Serialize>(v: &T) -> Value {
    serde_json::to_value(v).unwrap_or(Value::Null)
}

impl JobSpec {
    /// Parses and validates `params` for `kind`, filling defaults.
    pub fn parse(kind: &str, params: &Value) -> Result<JobSpec, JobError> {
        Ok(match kind {
            "alphaShape" => {
                let p: alpha_shape::Params = parse_params(params)?;
                p.validate()?;
                JobSpec::AlphaShape(p)
            }
            "changeDetection" => {
                let mut p: change_detection::Params = parse_params(params)?;
                p.normalise()?;
                JobSpec::ChangeDetection(p)
            }
            "changeSeries" => JobSpec::ChangeSeries(change_series::Params::parse(params)?),
            "depthToCloud" => {
                let p: depth_to_cloud::Params = parse_params(params)?;
                p.validate()?;
                JobSpec::DepthToCloud(p)
            }
            "downsample" => {
                let p: downsample::Params = parse_params(params)?;
                p.validate()?;
                JobSpec::Downsample(p)
            }
            "features" => {
                let p: features::Params = parse_params(params)?;
                p.validate()?;
                JobSpec::Features(p)
            }
            "filter" => {
                let mut p: filter::Params = parse_params(params)?;
                p.normalise()?;
                JobSpec::Filter(p)
            }
            "ground" => {
                let p: ground::Params = parse_params(params)?;
                p.validate()?;
                JobSpec::Ground(p)
            }
            "pipeline" => JobSpec::Pipeline(pipeline::Pipeline::parse(params)?),
            "segment" => {
                let mut p: segment::Params = parse_params(params)?;
                p.normalise()?;
                JobSpec::Segment(p)
            }
            "simulate" => {
                let mut p: simulate::Params = parse_params(params)?;
                p.normalise()?;
                JobSpec::Simulate(p)
            }
            "stereo" => {
                let p: stereo::Params = parse_params(params)?;
                p.validate()?;
                JobSpec::Stereo(p)
            }
            other => return Err(JobError::UnknownType(other.to_string())),
        })
    }

    pub fn kind(&self) -> &'static str {
        match self {
            JobSpec::AlphaShape(_) => "alphaShape",
            JobSpec::ChangeDetection(_) => "changeDetection",
            JobSpec::ChangeSeries(_) => "changeSeries",
            JobSpec::DepthToCloud(_) => "depthToCloud",
            JobSpec::Downsample(_) => "downsample",
            JobSpec::Features(_) => "features",
            JobSpec::Filter(_) => "filter",
            JobSpec::Ground(_) => "ground",
            JobSpec::Pipeline(_) => "pipeline",
            JobSpec::Segment(_) => "segment",
            JobSpec::Simulate(_) => "simulate",
            JobSpec::Stereo(_) => "stereo",
        }
    }

    /// The normalised params (defaults filled in), as stored and returned.
    pub fn params_json(&self) -> Value {
        match self {
            JobSpec::AlphaShape(p) => to_json(p),
            JobSpec::ChangeDetection(p) => to_json(p),
            JobSpec::ChangeSeries(p) => to_json(p),
            JobSpec::DepthToCloud(p) => to_json(p),
            JobSpec::Downsample(p) => to_json(p),
            JobSpec::Features(p) => to_json(p),
            JobSpec::Filter(p) => to_json(p),
            JobSpec::Ground(p) => to_json(p),
            JobSpec::Pipeline(p) => p.to_json(),
            JobSpec::Segment(p) => to_json(p),
            JobSpec::Simulate(p) => to_json(p),
            JobSpec::Stereo(p) => to_json(p),
        }
    }

    pub fn inputs(&self) -> InputSpec {
        match self {
            JobSpec::ChangeDetection(_) => CLOUD_AND_REFERENCE,
            JobSpec::ChangeSeries(_) => EPOCHS,
            JobSpec::Simulate(_) => NO_INPUTS,
            JobSpec::DepthToCloud(_) => DEPTH_IMAGE,
            JobSpec::Stereo(_) => STEREO_PAIR,
            _ => ONE_CLOUD,
        }
    }

    /// Input clouds named inside the params (e.g. an M3C2 `corePoints` cloud id), as
    /// (cloud id, role): checked at create time like the other inputs, loaded by the worker into
    /// `LoadedInputs::extra` under their role.
    pub fn extra_inputs(&self) -> Vec<(String, String)> {
        match self {
            JobSpec::ChangeDetection(p) => p.extra_inputs(),
            JobSpec::ChangeSeries(p) => p.measure.extra_inputs(),
            _ => vec![],
        }
    }

    /// Artifacts of earlier jobs the job reads (the worker loads them into `LoadedInputs`).
    pub fn artifact_inputs(&self) -> Vec<ArtifactRef> {
        match self {
            JobSpec::Simulate(p) => p.artifact_inputs(),
            _ => vec![],
        }
    }

    /// Rejects, before anything runs, a job that would make more than `max_points` points.
    pub fn check_limits(&self, max_points: u64) -> Result<(), JobError> {
        let JobSpec::Simulate(p) = self else {
            return Ok(());
        };
        let n = p.max_output_points();
        if n > max_points {
            let field = match p.method {
                simulate::SimulateMethod::Random => "count",
                simulate::SimulateMethod::Lidar => "sensor",
            };
            return Err(JobError::invalid(
                field,
                format!(
                    "this simulation would produce up to {n} points (rays), over the limit of {max_points}; use fewer poses, beams or a coarser azimuthResolutionDeg"
                ),
            ));
        }
        Ok(())
    }

    /// Whether the job's first output is a cloud (so it can be a pipeline step).
    pub fn produces_cloud(&self) -> bool {
        !matches!(self, JobSpec::AlphaShape(_))
    }

    /// Runs the job on loaded inputs. Called on the rayon pool; never panics on user input.
    pub fn run(
        &self,
        inputs: LoadedInputs,
        progress: &dyn Progress,
    ) -> Result<JobOutput, JobError> {
        match self {
            JobSpec::AlphaShape(p) => alpha_shape::run(p, inputs, progress),
            JobSpec::ChangeDetection(p) => change_detection::run(p, inputs, progress),
            JobSpec::ChangeSeries(p) => change_series::run(p, inputs, progress),
            JobSpec::DepthToCloud(p) => depth_to_cloud::run(p, inputs, progress),
            JobSpec::Downsample(p) => downsample::run(p, inputs, progress),
            JobSpec::Features(p) => features::run(p, inputs, progress),
            JobSpec::Filter(p) => filter::run(p, inputs, progress),
            JobSpec::Ground(p) => ground::run(p, inputs, progress),
            JobSpec::Pipeline(p) => pipeline::run(p, inputs, progress),
            JobSpec::Segment(p) => segment::run(p, inputs, progress),
            JobSpec::Simulate(p) => simulate::run(p, inputs, progress),
            JobSpec::Stereo(p) => stereo::run(p, inputs, progress),
        }
    }
}

/// Rejects params that the chosen method does not take: `given` lists (name, present) pairs.
pub(crate) fn only_fields(
    method: &str,
    allowed: &[&str],
    given: &[(&str, bool)],
) -> Result<(), JobError> {
    for (name, present) in given {
        if *present && !allowed.contains(name) {
            return Err(JobError::invalid(
                name,
                format!(
                    "params.{name} is not a parameter of method {method}; it takes {allowed:?}"
                ),
            ));
        }
    }
    Ok(())
}

/// The value of a required parameter, or an error naming it.
pub(crate) fn required<T: Copy>(name: &str, v: Option<T>) -> Result<T, JobError> {
    v.ok_or_else(|| JobError::invalid(name, format!("params.{name} is required")))
}

/// Checks a finite, strictly positive number.
pub(crate) fn positive(name: &str, v: f64) -> Result<(), JobError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(JobError::invalid(
            name,
            format!("params.{name} must be a finite number > 0, got {v}"),
        ))
    }
}
