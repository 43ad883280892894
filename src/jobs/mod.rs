//! Job kinds: typed params (parsed and validated once, at the edge), and `run` on in-memory inputs.
//! Each kind is one file here plus its algorithm in `algo/`. No SQL, no HTTP.

pub mod downsample;
pub mod ground;

use serde::Serialize;
use serde::de::DeserializeOwned;
use serde_json::Value;

use crate::algo::{AlgoError, Progress};
use crate::cloud::PointCloud;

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

    /// The stable error code (see README).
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
pub const KINDS: &[&str] = &["downsample", "ground"];

/// Which inputs a kind needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InputSpec {
    pub cloud: bool,
    pub reference: bool,
    /// Minimum number of epochs (0 = no epochs).
    pub min_epochs: usize,
}

/// A job's parameters, parsed and validated. One variant per kind.
#[derive(Debug, Clone, PartialEq)]
pub enum JobSpec {
    Downsample(downsample::Params),
    Ground(ground::Params),
}

/// Inputs loaded in memory, by role.
#[derive(Debug, Default)]
pub struct LoadedInputs {
    pub cloud: Option<PointCloud>,
    pub reference: Option<PointCloud>,
    pub epochs: Vec<PointCloud>,
}

impl LoadedInputs {
    pub fn take_cloud(&mut self) -> Result<PointCloud, JobError> {
        self.cloud
            .take()
            .ok_or_else(|| JobError::InvalidInput("this job needs inputs.cloud".into()))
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
    /// Parses and validates `params` for `kind`.
    pub fn parse(kind: &str, params: &Value) -> Result<JobSpec, JobError> {
        let spec = match kind {
            "downsample" => JobSpec::Downsample(parse_params(params)?),
            "ground" => JobSpec::Ground(parse_params(params)?),
            other => return Err(JobError::UnknownType(other.to_string())),
        };
        spec.validate()?;
        Ok(spec)
    }

    pub fn kind(&self) -> &'static str {
        match self {
            JobSpec::Downsample(_) => "downsample",
            JobSpec::Ground(_) => "ground",
        }
    }

    fn validate(&self) -> Result<(), JobError> {
        match self {
            JobSpec::Downsample(p) => p.validate(),
            JobSpec::Ground(p) => p.validate(),
        }
    }

    /// The normalised params (defaults filled in), as stored and returned.
    pub fn params_json(&self) -> Value {
        match self {
            JobSpec::Downsample(p) => to_json(p),
            JobSpec::Ground(p) => to_json(p),
        }
    }

    pub fn inputs(&self) -> InputSpec {
        match self {
            JobSpec::Downsample(_) | JobSpec::Ground(_) => InputSpec {
                cloud: true,
                reference: false,
                min_epochs: 0,
            },
        }
    }

    /// Runs the job on loaded inputs. Called on the rayon pool; never panics on user input.
    pub fn run(
        &self,
        inputs: LoadedInputs,
        progress: &dyn Progress,
    ) -> Result<JobOutput, JobError> {
        match self {
            JobSpec::Downsample(p) => downsample::run(p, inputs, progress),
            JobSpec::Ground(p) => ground::run(p, inputs, progress),
        }
    }
}
