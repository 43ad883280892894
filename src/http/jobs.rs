//! Job routes: create (validate, enqueue, wake), list, get with long-poll, cancel, artifacts.

use std::time::Duration;

use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::{IntoParams, ToSchema};

use super::AppState;
use super::auth::Caller;
use super::error::{ApiError, ErrorBody};
use super::extract::{Json, Path, Query, empty_as_none};
use super::shared::{blob_response, check_kind_filter, check_quota, located, page_limit};
use crate::jobs::{GivenInputs, JobSpec};
use crate::store::jobs::{
    self as jobstore, CallbackRegistration, CancelOutcome, JobFilter, JobInputs, JobRecord,
    JobStatus, NewJob,
};
use crate::store::new_id;

/// A job request.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateJob {
    /// The job kind, e.g. `downsample`.
    #[serde(rename = "type")]
    #[schema(value_type = crate::jobs::JobType)]
    pub kind: String,
    #[serde(default, deserialize_with = "inputs_object")]
    pub inputs: JobInputs,
    /// Kind-specific parameters (see the `*Params` schemas); omitted fields take their defaults.
    #[serde(default, deserialize_with = "params_object")]
    #[schema(value_type = Object)]
    pub params: Value,
    /// Optional label; result clouds are named after it.
    #[serde(default)]
    pub name: Option<String>,
    /// A webhook: pointd POSTs the job to it when the job reaches one of `events` (docs/events.md).
    #[serde(default)]
    pub callback: Option<CallbackRequest>,
}

/// Where and when to deliver a job's terminal state.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CallbackRequest {
    /// An http URL. Hosts resolving to loopback, private, link-local or other internal addresses
    /// are refused unless the service runs with `--callback-allow-private`.
    #[schema(max_length = 2048)]
    pub url: String,
    /// Signs every body: `X-Pointd-Signature: sha256=<hex HMAC-SHA256 of the body>`. Without a
    /// secret the header is left out.
    #[serde(default)]
    #[schema(min_length = 1, max_length = 256)]
    pub secret: Option<String>,
    /// The terminal statuses to deliver (default: all three).
    #[serde(default)]
    #[schema(min_items = 1)]
    pub events: Option<Vec<CallbackEvent>>,
}

/// A terminal status a callback can be delivered on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum CallbackEvent {
    Succeeded,
    Failed,
    Canceled,
}

impl CallbackEvent {
    fn status(self) -> JobStatus {
        match self {
            CallbackEvent::Succeeded => JobStatus::Succeeded,
            CallbackEvent::Failed => JobStatus::Failed,
            CallbackEvent::Canceled => JobStatus::Canceled,
        }
    }
}

/// The callback as stored, once its URL passed the target check.
async fn checked_callback(
    cb: CallbackRequest,
    allow_private: bool,
) -> Result<CallbackRegistration, ApiError> {
    if cb.url.len() > 2048 {
        return Err(ApiError::invalid_params(
            "callback.url is longer than 2048 bytes",
            "callback.url",
        ));
    }
    if let Some(s) = &cb.secret
        && (s.is_empty() || s.len() > 256)
    {
        return Err(ApiError::invalid_params(
            "callback.secret must be 1 to 256 bytes",
            "callback.secret",
        ));
    }
    let wanted: Vec<JobStatus> = match cb.events {
        None => vec![JobStatus::Succeeded, JobStatus::Failed, JobStatus::Canceled],
        Some(e) if e.is_empty() => {
            return Err(ApiError::invalid_params(
                "callback.events must name at least one of succeeded, failed, canceled (or be left out for all three)",
                "callback.events",
            ));
        }
        Some(e) => e.into_iter().map(CallbackEvent::status).collect(),
    };
    let mut events = Vec::new();
    for e in wanted {
        if !events.contains(&e) {
            events.push(e);
        }
    }
    crate::callback::check_target(&cb.url, allow_private)
        .await
        .map_err(|m| ApiError::invalid_params(m, "callback.url"))?;
    Ok(CallbackRegistration {
        url: cb.url,
        secret: cb.secret,
        events,
    })
}

impl CreateJob {
    /// Which inputs the request names, for `InputSpec::check`.
    pub fn given_inputs(&self) -> GivenInputs {
        GivenInputs {
            cloud: self.inputs.cloud.is_some(),
            reference: self.inputs.reference.is_some(),
            epochs: self.inputs.epochs.len(),
            images: self
                .inputs
                .image_roles()
                .into_iter()
                .map(|(r, _)| r)
                .collect(),
        }
    }
}

/// `inputs` as a JSON object only: serde would also read a struct from an array (`[null, null]`),
/// which the spec does not allow.
fn inputs_object<'de, D: serde::Deserializer<'de>>(de: D) -> Result<JobInputs, D::Error> {
    let v = object_or_null(de, "inputs", false)?;
    serde_json::from_value(v).map_err(serde::de::Error::custom)
}

/// `params` as a JSON object, or null (the same as absent).
fn params_object<'de, D: serde::Deserializer<'de>>(de: D) -> Result<Value, D::Error> {
    object_or_null(de, "params", true)
}

fn object_or_null<'de, D: serde::Deserializer<'de>>(
    de: D,
    what: &str,
    null: bool,
) -> Result<Value, D::Error> {
    match Value::deserialize(de)? {
        v @ Value::Object(_) => Ok(v),
        Value::Null if null => Ok(Value::Null),
        other => Err(serde::de::Error::custom(format!(
            "{what} must be an object, got {other}"
        ))),
    }
}

#[utoipa::path(post, path = "/v1/jobs", operation_id = "createJob", tag = "jobs", request_body = CreateJob,
    responses(
        (status = 202, description = "Queued; Location names the job", body = JobRecord),
        (status = 400, description = "invalid_json or invalid_params (details.field names the field; `callback.url` for a callback target that is not http, does not resolve, or is a loopback or private address without --callback-allow-private)", body = ErrorBody),
        (status = 404, description = "An input cloud, image or artifact does not exist (not_found)", body = ErrorBody),
        (status = 413, description = "The request is over 2 MiB (payload_too_large)", body = ErrorBody),
        (status = 429, description = "The queue, or the tenant's share of it (--quota-queued-jobs), is full (queue_full); Retry-After says when to try again", body = ErrorBody,
            headers(("Retry-After" = u64, description = "Seconds to wait"))),
        (status = 507, description = "Out of storage (insufficient_storage), or the tenant is at its --quota-bytes (over_quota)", body = ErrorBody)))]
pub async fn create(
    State(st): State<AppState>,
    caller: Caller,
    Json(req): Json<CreateJob>,
) -> Result<Response, ApiError> {
    let spec = JobSpec::parse(&req.kind, &req.params)?;
    spec.check_limits(st.cfg.max_job_points)?;
    for r in spec.artifact_inputs() {
        jobstore::artifact(&st.store.db, &caller.tenant, &r.job, &r.name).await?;
    }
    spec.inputs()
        .check(&req.kind, &req.given_inputs(), |role| {
            format!("inputs.{role}")
        })?;
    let callback = match req.callback {
        Some(cb) => Some(checked_callback(cb, st.cfg.callback_allow_private).await?),
        None => None,
    };
    let job = NewJob {
        id: new_id("job"),
        tenant: caller.tenant.clone(),
        kind: spec.kind().to_string(),
        name: req.name,
        params: spec.params_json(),
        inputs: req.inputs,
        extra_inputs: spec.extra_inputs(),
        callback,
    };
    st.store.space.check_write(0)?;
    check_quota(&st, &caller.tenant, 0).await?;
    let rec = jobstore::enqueue(
        &st.store.db,
        &job,
        st.cfg.max_queued_jobs,
        crate::config::unlimited(st.cfg.quota_queued_jobs),
    )
    .await?;
    st.store.events_changed();
    st.scheduler.wake();
    let location = format!("/v1/jobs/{}", rec.id);
    Ok(located(StatusCode::ACCEPTED, location, rec))
}

/// Listing filters. An empty `status` or `type` is the same as leaving it out.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ListJobsQuery {
    /// Only jobs in this state.
    #[serde(default, deserialize_with = "empty_as_none")]
    pub status: Option<JobStatus>,
    /// Only jobs of this kind.
    #[serde(rename = "type", default, deserialize_with = "empty_as_none")]
    #[param(rename = "type", value_type = Option<crate::jobs::JobType>)]
    pub kind: Option<String>,
    /// Only jobs that read this cloud.
    pub cloud: Option<String>,
    /// Page size (default 100).
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<u32>,
    /// The `nextCursor` of the previous page.
    pub cursor: Option<String>,
}

/// A page of jobs.
#[derive(Debug, Serialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub struct JobPage {
    pub items: Vec<JobRecord>,
    pub next_cursor: Option<String>,
}

#[utoipa::path(get, path = "/v1/jobs", operation_id = "listJobs", tag = "jobs", params(ListJobsQuery),
    responses((status = 200, description = "A page of jobs, in id order", body = JobPage), (status = 400, description = "A query parameter does not parse or is out of its range (invalid_params; details.field names it)", body = ErrorBody)))]
pub async fn list(
    State(st): State<AppState>,
    caller: Caller,
    Query(q): Query<ListJobsQuery>,
) -> Result<axum::Json<JobPage>, ApiError> {
    check_kind_filter(q.kind.as_deref())?;
    let (items, next_cursor) = jobstore::list(
        &st.store.db,
        &caller.tenant,
        &JobFilter {
            status: q.status,
            kind: q.kind,
            cloud: q.cloud,
            limit: page_limit(q.limit)?,
            cursor: q.cursor,
        },
    )
    .await?;
    Ok(axum::Json(JobPage { items, next_cursor }))
}

/// Long-poll option.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct GetJobQuery {
    /// Wait up to this many seconds for the job to reach a terminal state (capped by
    /// POINTD_MAX_WAIT_SECONDS); answers the moment it does.
    #[param(minimum = 0)]
    pub wait: Option<f64>,
}

#[utoipa::path(get, path = "/v1/jobs/{id}", operation_id = "getJob", tag = "jobs", params(("id" = String, Path), GetJobQuery),
    responses((status = 200, description = "The job, once terminal or when the wait is over", body = JobRecord), (status = 400, description = "A query parameter does not parse or is out of its range (invalid_params; details.field names it)", body = ErrorBody), (status = 404, description = "No such job (not_found)", body = ErrorBody)))]
pub async fn get(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    Query(q): Query<GetJobQuery>,
) -> Result<axum::Json<JobRecord>, ApiError> {
    let wait = q.wait.unwrap_or(0.0);
    if !(wait.is_finite() && wait >= 0.0) {
        return Err(ApiError::invalid_params(
            "wait must be a number of seconds >= 0",
            "wait",
        ));
    }
    let wait = Duration::from_secs_f64(wait.min(st.cfg.max_wait_seconds as f64));
    let deadline = tokio::time::Instant::now() + wait;
    // Subscribe before reading, so a finish between the read and the wait is not missed.
    let mut changes = st.scheduler.subscribe();
    loop {
        let job = jobstore::get(&st.store.db, &caller.tenant, &id).await?;
        if job.status.is_terminal() || tokio::time::Instant::now() >= deadline {
            return Ok(axum::Json(job));
        }
        tokio::select! {
            r = changes.changed() => { if r.is_err() { return Ok(axum::Json(job)); } }
            _ = tokio::time::sleep_until(deadline) => {}
        }
    }
}

#[utoipa::path(post, path = "/v1/jobs/{id}/cancel", operation_id = "cancelJob", tag = "jobs", params(("id" = String, Path)),
    responses((status = 202, description = "Canceled if queued; a running job stops at its next cancel check", body = JobRecord),
        (status = 404, description = "No such job (not_found)", body = ErrorBody),
        (status = 507, description = "Out of storage even after releasing the reserve (insufficient_storage)", body = ErrorBody)))]
pub async fn cancel(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    // Cancelling is a way out of a full disk, so it may use the reserve.
    let outcome = st
        .store
        .critical(|| jobstore::request_cancel(&st.store.db, &caller.tenant, &id))
        .await?;
    match outcome {
        CancelOutcome::Canceled => {
            st.store.events_changed();
            st.scheduler.job_changed()
        }
        CancelOutcome::Requested => st.scheduler.cancel_running(&id),
        CancelOutcome::AlreadyFinished => {}
    }
    let job = jobstore::get(&st.store.db, &caller.tenant, &id).await?;
    Ok((StatusCode::ACCEPTED, axum::Json(job)).into_response())
}

#[utoipa::path(get, path = "/v1/jobs/{id}/artifacts/{name}", operation_id = "getJobArtifact", tag = "jobs",
    params(("id" = String, Path), ("name" = String, Path)),
    responses((status = 200, description = "The artifact, streamed", content_type = "application/octet-stream", body = Vec<u8>),
        (status = 404, description = "No such job or artifact (not_found)", body = ErrorBody)))]
pub async fn artifact(
    State(st): State<AppState>,
    caller: Caller,
    Path((id, name)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    let a = jobstore::artifact(&st.store.db, &caller.tenant, &id, &name).await?;
    Ok(blob_response(
        &st,
        [(header::CONTENT_TYPE, a.media_type)],
        a.blob_id,
        a.size_bytes,
        None,
    ))
}

/// Deletion options.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct DeleteJobQuery {
    /// Also delete the job's result clouds (default false: they stay, without `sourceJob`). Its
    /// artifacts go in either case, since only the job reaches them.
    pub results: Option<bool>,
}

#[utoipa::path(delete, path = "/v1/jobs/{id}", operation_id = "deleteJob", tag = "jobs", params(("id" = String, Path), DeleteJobQuery),
    responses((status = 204, description = "Deleted, with its artifacts (and result clouds with ?results=true); their space is reclaimed"),
        (status = 400, description = "A query parameter does not parse (invalid_params; details.field names it)", body = ErrorBody),
        (status = 404, description = "No such job (not_found)", body = ErrorBody),
        (status = 409, description = "The job is queued or running, or (with ?results=true) a result cloud is an input of an unfinished job (conflict)", body = ErrorBody),
        (status = 507, description = "Out of storage even after releasing the reserve (insufficient_storage)", body = ErrorBody)))]
pub async fn delete(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    Query(q): Query<DeleteJobQuery>,
) -> Result<StatusCode, ApiError> {
    let results = q.results.unwrap_or(false);
    let blobs = st
        .store
        .critical(|| {
            crate::store::usage::delete_job(&st.store.db, &caller.tenant, &id, results, false)
        })
        .await?;
    for blob in blobs {
        if let Err(e) = st.store.delete_blob(&blob).await {
            // The rows are gone; the orphaned blob is swept later.
            tracing::warn!(error = %e, blob, "deleting a blob failed");
        }
    }
    Ok(StatusCode::NO_CONTENT)
}
