//! `pipeline` job: runs single-cloud steps in memory, each on the previous output; stores the final
//! cloud, plus any step marked `keep`. One request does "clean → downsample → segment".

use serde::Deserialize;
use serde_json::{Value, json};
use utoipa::ToSchema;

use super::{JobError, JobOutput, JobResult, JobSpec, LoadedInputs, OutputCloud};
use crate::algo::Progress;

/// One step as posted.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct StepRequest {
    /// A single-cloud job type: downsample, filter, segment, ground, features, transform or normalize.
    #[serde(rename = "type")]
    pub kind: String,
    #[serde(default)]
    #[schema(value_type = Object)]
    pub params: Value,
    /// Also store this step's output cloud (default false: only the last is stored).
    #[serde(default)]
    pub keep: bool,
}

/// Parameters of `pipeline`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PipelineRequest {
    /// At least one step, at most 32.
    pub steps: Vec<StepRequest>,
}

/// Most steps a pipeline takes.
pub const MAX_STEPS: usize = 32;

/// A validated pipeline.
#[derive(Debug, Clone, PartialEq)]
pub struct Params {
    pub steps: Vec<(JobSpec, bool)>,
}

impl super::KindParams for Params {
    fn parse(params: &Value) -> Result<Params, JobError> {
        let req: PipelineRequest = super::parse_params(params)?;
        if req.steps.is_empty() || req.steps.len() > MAX_STEPS {
            return Err(JobError::invalid(
                "steps",
                format!(
                    "params.steps must hold 1 to 32 steps, got {}",
                    req.steps.len()
                ),
            ));
        }
        let mut steps = Vec::with_capacity(req.steps.len());
        for (i, step) in req.steps.iter().enumerate() {
            let spec = JobSpec::parse(&step.kind, &step.params).map_err(|e| match e {
                JobError::InvalidParams { message, field } => JobError::InvalidParams {
                    message: format!("steps[{i}] ({}): {message}", step.kind),
                    field: Some(format!(
                        "steps[{i}].{}",
                        field.unwrap_or_else(|| "params".into())
                    )),
                },
                JobError::UnknownType(t) => JobError::invalid(
                    &format!("steps[{i}].type"),
                    format!("steps[{i}].type `{t}` is not a job type"),
                ),
                other => other,
            })?;
            let inputs = spec.inputs();
            if !inputs.cloud
                || inputs.reference
                || inputs.min_epochs > 0
                || matches!(spec, JobSpec::Pipeline(_))
            {
                return Err(JobError::invalid(
                    &format!("steps[{i}].type"),
                    format!(
                        "steps[{i}]: `{}` cannot be a pipeline step (steps take one cloud and produce one)",
                        step.kind
                    ),
                ));
            }
            steps.push((spec, step.keep));
        }
        Ok(Params { steps })
    }

    fn to_json(&self) -> Value {
        let steps: Vec<Value> = self
            .steps
            .iter()
            .map(|(s, keep)| json!({"type": s.kind(), "params": s.params_json(), "keep": keep}))
            .collect();
        json!({ "steps": steps })
    }
}

/// Reports a step's progress as a slice of the whole pipeline (or series), and forwards cancel.
pub(crate) struct StepProgress<'a> {
    pub inner: &'a dyn Progress,
    pub index: usize,
    pub count: usize,
    pub stage: String,
}

impl Progress for StepProgress<'_> {
    fn report(&self, fraction: f64, stage: &str) {
        let f = (self.index as f64 + fraction.clamp(0.0, 1.0)) / self.count as f64;
        self.inner.report(f, &format!("{}: {stage}", self.stage));
    }
    fn is_canceled(&self) -> bool {
        self.inner.is_canceled()
    }
}

pub fn run(p: &Params, mut inputs: LoadedInputs, progress: &dyn Progress) -> JobResult {
    let mut cloud = inputs.take_cloud()?;
    let mut kept = Vec::new();
    let mut summaries = Vec::new();
    let count = p.steps.len();
    for (i, (spec, keep)) in p.steps.iter().enumerate() {
        progress.check()?;
        let step_progress = StepProgress {
            inner: progress,
            index: i,
            count,
            stage: format!("step {} of {count} ({})", i + 1, spec.kind()),
        };
        let out = spec.run(
            LoadedInputs {
                cloud: Some(cloud),
                ..Default::default()
            },
            &step_progress,
        )?;
        summaries.push(json!({"type": spec.kind(), "summary": out.summary}));
        let mut clouds = out.clouds.into_iter();
        let next = clouds.next().ok_or_else(|| JobError::Failed {
            code: crate::code::Code::Internal,
            message: format!("step {} produced no cloud", i + 1),
        })?;
        if *keep && i + 1 < count {
            kept.push(OutputCloud {
                suffix: format!("step{}-{}", i + 1, next.suffix),
                cloud: next.cloud.clone(),
            });
        }
        cloud = next.cloud;
    }
    let mut clouds = vec![OutputCloud {
        suffix: "pipeline".into(),
        cloud,
    }];
    clouds.extend(kept);
    let output_points = clouds[0].cloud.len();
    Ok(JobOutput {
        summary: json!({"steps": summaries, "outputPoints": output_points}),
        clouds,
        artifacts: vec![],
    })
}
