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
pub mod normalize;
pub mod pipeline;
pub mod register;
pub mod segment;
pub mod simulate;
pub mod stereo;
pub mod tiled;
pub mod transform;

use serde::Serialize;
use serde::de::DeserializeOwned;
use serde_json::Value;

use crate::algo::{AlgoError, Progress};
use crate::cloud::PointCloud;
use crate::cloud::image::Image;
use crate::code::{Code, ErrorCode};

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
    Failed { code: Code, message: String },
}

impl From<AlgoError> for JobError {
    fn from(e: AlgoError) -> JobError {
        match e {
            AlgoError::Canceled => JobError::Canceled,
            AlgoError::InvalidInput(m) => JobError::InvalidInput(m),
            AlgoError::InvalidParam { field, .. } => {
                JobError::invalid(field, format!("params.{e}"))
            }
        }
    }
}

impl JobError {
    /// An `internal` failure; its message is stored with the job, so it names no internals.
    pub fn internal(message: impl Into<String>) -> JobError {
        JobError::Failed {
            code: Code::Internal,
            message: message.into(),
        }
    }

    pub fn invalid(field: &str, message: impl Into<String>) -> JobError {
        JobError::InvalidParams {
            message: message.into(),
            field: Some(field.to_string()),
        }
    }

    /// `details` of the error body: the offending field, when there is one.
    pub fn details(&self) -> Option<Value> {
        match self {
            JobError::InvalidParams { field: Some(f), .. } => Some(serde_json::json!({"field": f})),
            _ => None,
        }
    }
}

impl ErrorCode for JobError {
    fn code(&self) -> Code {
        match self {
            JobError::InvalidParams { .. } | JobError::UnknownType(_) => Code::InvalidParams,
            JobError::InvalidInput(_) => Code::InvalidInput,
            JobError::Canceled => Code::Canceled,
            JobError::Failed { code, .. } => *code,
        }
    }
}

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

/// Which inputs a request gives, whatever names them (cloud and image ids over HTTP, file paths in
/// the CLI), so both front ends judge them by one rule.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct GivenInputs {
    pub cloud: bool,
    pub reference: bool,
    pub epochs: usize,
    /// Image roles given (`depth`, `color`, `left`, `right`).
    pub images: Vec<&'static str>,
}

impl InputSpec {
    /// Rejects inputs that `kind` needs and are missing, or that it does not take. `name` spells
    /// a role (`cloud`, `reference`, `epochs`, an image role) as the caller's user writes it
    /// (`inputs.cloud`, `--input`); it names the field in the error.
    pub fn check(
        &self,
        kind: &str,
        given: &GivenInputs,
        name: impl Fn(&str) -> String,
    ) -> Result<(), JobError> {
        let reject = |role: &str, what: &str| {
            let field = name(role);
            Err(JobError::invalid(
                &field,
                format!("job type {kind} {what} {field}"),
            ))
        };
        for (role, needed, present) in [
            ("cloud", self.cloud, given.cloud),
            ("reference", self.reference, given.reference),
        ] {
            if needed != present {
                return reject(role, if needed { "needs" } else { "takes no" });
            }
        }
        if self.min_epochs == 0 && given.epochs > 0 {
            return reject("epochs", "takes no");
        }
        if given.epochs < self.min_epochs {
            let field = name("epochs");
            return Err(JobError::invalid(
                &field,
                format!(
                    "job type {kind} needs at least {} {field}, got {}",
                    self.min_epochs, given.epochs
                ),
            ));
        }
        for (role, required) in self.images {
            if *required && !given.images.contains(role) {
                return reject(role, "needs");
            }
        }
        for role in &given.images {
            if !self.images.iter().any(|(r, _)| r == role) {
                return reject(role, "takes no");
            }
        }
        Ok(())
    }
}

pub const ONE_CLOUD: InputSpec = InputSpec {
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

/// The params of one job kind. Every kind follows this one convention: `parse` reads the JSON
/// strictly and checks it once, at the edge, filling defaults; `to_json` gives the normalised
/// params as stored and echoed.
pub trait KindParams: Sized {
    fn parse(params: &Value) -> Result<Self, JobError>;
    fn to_json(&self) -> Value;
}

/// The usual `KindParams`: serde with strict field names, then the type's `normalise`.
macro_rules! serde_params {
    ($($t:ty),* $(,)?) => {$(
        impl KindParams for $t {
            fn parse(params: &Value) -> Result<Self, JobError> {
                let mut p: $t = parse_params(params)?;
                p.normalise()?;
                Ok(p)
            }
            fn to_json(&self) -> Value {
                to_json(self)
            }
        }
    )*};
}

serde_params!(
    alpha_shape::Params,
    change_detection::Params,
    depth_to_cloud::Params,
    downsample::Params,
    features::Params,
    filter::Params,
    ground::Params,
    normalize::Params,
    register::Params,
    segment::Params,
    simulate::Params,
    stereo::Params,
    transform::Params,
);

/// What the registry knows of a kind without parsing params (see `kinds!`).
#[derive(Debug, Clone, Copy)]
pub struct KindInfo {
    /// The `type` string.
    pub kind: &'static str,
    /// The inputs it takes.
    pub inputs: InputSpec,
    /// The name of its params schema in the OpenAPI document.
    pub schema: fn() -> String,
    /// Params that parse: the defaults, plus any required fields.
    pub example: &'static str,
    /// Its test modules under `tests/it/` (reference or property tests among them).
    pub tests: &'static [&'static str],
}

fn schema_name<T: utoipa::ToSchema>() -> String {
    T::name().into_owned()
}

/// The params schema of a `kinds!` row: the module's `Params`, unless the row names another.
macro_rules! schema_of {
    ($module:ident) => {
        $module::Params
    };
    ($module:ident $schema:ident) => {
        $module::$schema
    };
}

/// Declares every job kind, one row each; `KINDS`, `REGISTRY`, `JobSpec` and its parse and
/// dispatch, and the OpenAPI params schemas all come from these rows. Adding a kind is one row
/// here plus its module (see CONTRIBUTING.md).
macro_rules! kinds {
    ($(
        $variant:ident = $name:literal in $module:ident $(as $schema:ident)?:
            $inputs:expr, $example:literal, [$($test:literal),+ $(,)?];
    )*) => {
        /// Every job type, as written in `type`.
        pub const KINDS: &[&str] = &[$($name),*];

        /// Every kind's static facts, in `KINDS` order.
        pub const REGISTRY: &[KindInfo] = &[$(KindInfo {
            kind: $name,
            inputs: $inputs,
            schema: schema_name::<schema_of!($module $($schema)?)>,
            example: $example,
            tests: &[$($test),+],
        }),*];

        /// A job's parameters, parsed and validated. One variant per kind.
        #[derive(Debug, Clone, PartialEq)]
        pub enum JobSpec {
            $($variant($module::Params)),*
        }

        /// Adds every kind's params schema, and the schemas they use, to the OpenAPI document.
        pub fn params_schemas(
            out: &mut Vec<(String, utoipa::openapi::RefOr<utoipa::openapi::schema::Schema>)>,
        ) {
            $(
                out.push((
                    schema_name::<schema_of!($module $($schema)?)>(),
                    <schema_of!($module $($schema)?) as utoipa::PartialSchema>::schema(),
                ));
                <schema_of!($module $($schema)?) as utoipa::ToSchema>::schemas(out);
            )*
        }

        impl JobSpec {
            /// Parses and validates `params` for `kind`, filling defaults.
            pub fn parse(kind: &str, params: &Value) -> Result<JobSpec, JobError> {
                Ok(match kind {
                    $($name => JobSpec::$variant(<$module::Params as KindParams>::parse(params)?),)*
                    other => return Err(JobError::UnknownType(other.to_string())),
                })
            }

            pub fn kind(&self) -> &'static str {
                match self {
                    $(JobSpec::$variant(_) => $name,)*
                }
            }

            /// The normalised params (defaults filled in), as stored and returned.
            pub fn params_json(&self) -> Value {
                match self {
                    $(JobSpec::$variant(p) => KindParams::to_json(p),)*
                }
            }

            pub fn inputs(&self) -> InputSpec {
                match self {
                    $(JobSpec::$variant(_) => $inputs,)*
                }
            }

            /// Runs the job on loaded inputs. Called on the rayon pool; never panics on user input.
            pub fn run(&self, inputs: LoadedInputs, progress: &dyn Progress) -> JobResult {
                match self {
                    $(JobSpec::$variant(p) => $module::run(p, inputs, progress),)*
                }
            }
        }
    };
}

kinds! {
    // variant = type in module [as schema]: inputs, params example, test modules;
    AlphaShape = "alphaShape" in alpha_shape: ONE_CLOUD, r#"{"alpha": 0.2}"#, ["algo_mesh", "http_jobs"];
    ChangeDetection = "changeDetection" in change_detection: CLOUD_AND_REFERENCE, "{}", ["algo_change", "http_change"];
    ChangeSeries = "changeSeries" in change_series: EPOCHS, "{}", ["algo_change", "http_change"];
    DepthToCloud = "depthToCloud" in depth_to_cloud: DEPTH_IMAGE, r#"{"fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5}"#, ["algo_depth", "http_images"];
    Downsample = "downsample" in downsample: ONE_CLOUD, r#"{"voxelSize": 0.05}"#, ["algo_downsample", "http_jobs"];
    Features = "features" in features: ONE_CLOUD, "{}", ["algo_features", "algo_iss", "http_jobs"];
    Filter = "filter" in filter: ONE_CLOUD, "{}", ["algo_filter", "http_jobs"];
    Ground = "ground" in ground: ONE_CLOUD, "{}", ["algo_ground", "http_jobs"];
    Normalize = "normalize" in normalize: ONE_CLOUD, "{}", ["algo_register", "http_register"];
    Pipeline = "pipeline" in pipeline as PipelineRequest: ONE_CLOUD, r#"{"steps": [{"type": "downsample", "params": {"voxelSize": 0.05}}]}"#, ["http_jobs"];
    Register = "register" in register: CLOUD_AND_REFERENCE, r#"{"maxCorrespondence": 0.05}"#, ["algo_register", "http_register"];
    Segment = "segment" in segment: ONE_CLOUD, r#"{"distanceThreshold": 0.01}"#, ["algo_segment", "http_jobs"];
    Simulate = "simulate" in simulate: NO_INPUTS, "{}", ["algo_simulate", "http_simulate"];
    Stereo = "stereo" in stereo: STEREO_PAIR, r#"{"focalLength": 500.0, "baseline": 0.1}"#, ["algo_stereo", "http_images"];
    Transform = "transform" in transform: ONE_CLOUD, r#"{"matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}"#, ["algo_register", "http_register"];
}

string_enum_schema! {
    /// A job's `type`: in the OpenAPI document, a string enum of every kind in `KINDS`, so that
    /// generated clients reject a misspelt kind.
    JobType = KINDS, "The job kind; each has a page under docs/jobs/."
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

    pub fn take_reference(&mut self) -> Result<PointCloud, JobError> {
        self.reference
            .take()
            .ok_or_else(|| JobError::InvalidInput("this job needs inputs.reference".into()))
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

/// A result cloud already encoded to a file (a tiled job's PLY), with its statistics: stored like
/// an `OutputCloud`, without ever being held.
#[derive(Debug)]
pub struct EncodedCloud {
    pub suffix: String,
    pub path: std::path::PathBuf,
    pub format: crate::io::Format,
    pub stats: crate::cloud::stats::CloudStats,
}

/// What a job produces.
#[derive(Debug, Default)]
pub struct JobOutput {
    pub summary: Value,
    pub clouds: Vec<OutputCloud>,
    pub artifacts: Vec<OutputArtifact>,
}

/// What every kind's `run` returns.
pub type JobResult = Result<JobOutput, JobError>;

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
        // A missing required field is reported at its parent ("."); name the field itself.
        let missing = inner
            .strip_prefix("missing field `")
            .and_then(|rest| rest.split('`').next())
            .map(|name| match path.as_str() {
                "." => name.to_string(),
                parent => format!("{parent}.{name}"),
            });
        if let Some(f) = missing {
            return JobError::InvalidParams {
                message: format!("params.{f} is required"),
                field: Some(f),
            };
        }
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
}

/// The per-method params given, read off the serialized params: every per-method field is an
/// `Option` skipped when `None`, so what serializes, minus the `common` fields every method
/// takes, was given.
pub(crate) fn given_fields(params: &impl Serialize, common: &[&str]) -> Vec<String> {
    match to_json(params) {
        Value::Object(m) => m
            .into_iter()
            .filter(|(k, v)| !v.is_null() && !common.contains(&k.as_str()))
            .map(|(k, _)| k)
            .collect(),
        _ => Vec::new(),
    }
}

/// Rejects params that the chosen method does not take (`given` from `given_fields`).
pub(crate) fn only_fields(
    method: &str,
    allowed: &[&str],
    given: &[String],
) -> Result<(), JobError> {
    match given.iter().find(|name| !allowed.contains(&name.as_str())) {
        Some(name) => Err(JobError::invalid(
            name,
            format!("params.{name} is not a parameter of method {method}; it takes {allowed:?}"),
        )),
        None => Ok(()),
    }
}

/// The value of a required parameter, or an error naming it.
pub(crate) fn required<T: Copy>(name: &str, v: Option<T>) -> Result<T, JobError> {
    v.ok_or_else(|| JobError::invalid(name, format!("params.{name} is required")))
}

/// Checks a count of at least 1.
pub(crate) fn at_least_one(name: &str, v: usize) -> Result<(), JobError> {
    if v == 0 {
        return Err(JobError::invalid(
            name,
            format!("params.{name} must be >= 1"),
        ));
    }
    Ok(())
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
