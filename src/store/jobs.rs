//! The `job`, `job_input` and `artifact` tables: enqueue, atomic claim, progress, terminal states, recovery.

use serde::{Deserialize, Serialize};
use serde_json::Value;
use sqlx::SqlitePool;
use utoipa::ToSchema;

use super::clouds::{self, CloudRecord};
use super::{StoreError, now_rfc3339};

/// Where a job is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum JobStatus {
    Queued,
    Running,
    Succeeded,
    Failed,
    Canceled,
}

impl JobStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            JobStatus::Queued => "queued",
            JobStatus::Running => "running",
            JobStatus::Succeeded => "succeeded",
            JobStatus::Failed => "failed",
            JobStatus::Canceled => "canceled",
        }
    }

    pub fn parse(s: &str) -> Option<JobStatus> {
        Some(match s {
            "queued" => JobStatus::Queued,
            "running" => JobStatus::Running,
            "succeeded" => JobStatus::Succeeded,
            "failed" => JobStatus::Failed,
            "canceled" => JobStatus::Canceled,
            _ => return None,
        })
    }

    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            JobStatus::Succeeded | JobStatus::Failed | JobStatus::Canceled
        )
    }
}

/// The clouds and images a job reads.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub struct JobInputs {
    /// The cloud to process.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cloud: Option<String>,
    /// The reference cloud (change detection).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference: Option<String>,
    /// Survey epochs in time order (change series).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub epochs: Vec<String>,
    /// A depth image (depthToCloud).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth: Option<String>,
    /// A colour image aligned with the depth image (depthToCloud, optional).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub color: Option<String>,
    /// The left view of a rectified stereo pair (stereo).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub left: Option<String>,
    /// The right view of a rectified stereo pair (stereo).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub right: Option<String>,
}

impl JobInputs {
    /// (cloud id, role) pairs, in a stable order.
    pub fn roles(&self) -> Vec<(String, String)> {
        let mut v = Vec::new();
        if let Some(c) = &self.cloud {
            v.push((c.clone(), "cloud".to_string()));
        }
        if let Some(c) = &self.reference {
            v.push((c.clone(), "reference".to_string()));
        }
        for (i, c) in self.epochs.iter().enumerate() {
            v.push((c.clone(), format!("epoch{i}")));
        }
        v
    }

    /// (role, image id) pairs of the image inputs, in the order of `images::IMAGE_ROLES`.
    pub fn image_roles(&self) -> Vec<(&'static str, String)> {
        [
            ("depth", &self.depth),
            ("color", &self.color),
            ("left", &self.left),
            ("right", &self.right),
        ]
        .into_iter()
        .filter_map(|(role, id)| id.clone().map(|id| (role, id)))
        .collect()
    }
}

/// Progress of a running job.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct JobProgress {
    /// 0..1 within the current stage.
    pub fraction: f64,
    pub stage: String,
}

/// A downloadable artifact of a job (mesh, report, CSV).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub struct ArtifactInfo {
    pub name: String,
    pub media_type: String,
    pub size_bytes: u64,
    pub href: String,
}

/// What a finished job produced.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct JobResult {
    /// Job-specific summary (e.g. `inputPoints`, `outputPoints`).
    #[schema(value_type = Object)]
    pub summary: Value,
    /// Result cloud ids, each downloadable at /v1/clouds/{id}/data.
    pub clouds: Vec<String>,
    pub artifacts: Vec<ArtifactInfo>,
}

/// The error of a failed job (same inner shape as an API error body).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ErrorInfo {
    pub code: String,
    pub message: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub details: Option<Value>,
}

/// The webhook a job was posted with, as stored (the secret included).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CallbackRegistration {
    pub url: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub secret: Option<String>,
    /// The terminal statuses that are delivered.
    pub events: Vec<JobStatus>,
}

/// A job's webhook and what its delivery did so far (the secret is never shown).
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub struct CallbackState {
    pub url: String,
    /// The terminal statuses that are delivered.
    pub events: Vec<JobStatus>,
    /// Delivery attempts made (0 until the job reaches one of `events`).
    pub attempts: u32,
    /// The HTTP status of the last attempt; null if the receiver did not answer.
    pub last_status: Option<u16>,
    /// Why the last attempt failed; null once delivered.
    pub last_error: Option<String>,
    /// When the receiver accepted it (a 2xx answer).
    pub delivered_at: Option<String>,
}

/// A job as the API returns it.
#[derive(Debug, Clone, Serialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub struct JobRecord {
    pub id: String,
    #[serde(rename = "type")]
    #[schema(value_type = crate::jobs::JobType)]
    pub kind: String,
    pub name: Option<String>,
    pub status: JobStatus,
    /// Normalised parameters, defaults filled in.
    #[schema(value_type = Object)]
    pub params: Value,
    pub inputs: JobInputs,
    pub progress: JobProgress,
    pub result: Option<JobResult>,
    pub error: Option<ErrorInfo>,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    pub duration_ms: Option<i64>,
    /// How many times a worker has started this job (crash recovery re-runs it).
    pub attempts: u32,
    /// Present when the job was posted with a `callback`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub callback: Option<CallbackState>,
    #[serde(skip)]
    pub callback_secret: Option<String>,
    #[serde(skip)]
    pub cancel_requested: bool,
    /// The tenant that owns it; its result clouds belong to the same one.
    #[serde(skip)]
    pub tenant: String,
}

#[derive(sqlx::FromRow)]
struct Row {
    id: String,
    #[sqlx(rename = "type")]
    kind: String,
    name: Option<String>,
    status: String,
    params: String,
    inputs: String,
    progress: f64,
    stage: String,
    result: Option<String>,
    error: Option<String>,
    cancel_requested: i64,
    attempts: i64,
    created_at: String,
    started_at: Option<String>,
    finished_at: Option<String>,
    tenant: String,
    callback: Option<String>,
    callback_attempts: i64,
    callback_last_status: Option<i64>,
    callback_last_error: Option<String>,
    callback_delivered_at: Option<String>,
}

fn json<T: serde::de::DeserializeOwned>(s: &str) -> Result<T, StoreError> {
    serde_json::from_str(s).map_err(|e| StoreError::Corrupt(format!("job row json: {e}")))
}

fn parse_ts(s: &str) -> Option<time::OffsetDateTime> {
    time::OffsetDateTime::parse(s, &time::format_description::well_known::Rfc3339).ok()
}

impl Row {
    fn into_record(self) -> Result<JobRecord, StoreError> {
        let status = JobStatus::parse(&self.status)
            .ok_or_else(|| StoreError::Corrupt(format!("job status {}", self.status)))?;
        let duration_ms = match (self.started_at.as_deref(), self.finished_at.as_deref()) {
            (Some(a), Some(b)) => match (parse_ts(a), parse_ts(b)) {
                (Some(a), Some(b)) => Some((b - a).whole_milliseconds() as i64),
                _ => None,
            },
            _ => None,
        };
        let registration: Option<CallbackRegistration> =
            self.callback.as_deref().map(json).transpose()?;
        let callback_secret = registration.as_ref().and_then(|r| r.secret.clone());
        let callback = registration.map(|r| CallbackState {
            url: r.url,
            events: r.events,
            attempts: self.callback_attempts as u32,
            last_status: self
                .callback_last_status
                .and_then(|s| u16::try_from(s).ok()),
            last_error: self.callback_last_error,
            delivered_at: self.callback_delivered_at,
        });
        Ok(JobRecord {
            callback,
            callback_secret,
            params: json(&self.params)?,
            inputs: json(&self.inputs)?,
            result: self.result.as_deref().map(json).transpose()?,
            error: self.error.as_deref().map(json).transpose()?,
            id: self.id,
            kind: self.kind,
            name: self.name,
            status,
            progress: JobProgress {
                fraction: self.progress,
                stage: self.stage,
            },
            created_at: self.created_at,
            started_at: self.started_at,
            finished_at: self.finished_at,
            duration_ms,
            attempts: self.attempts as u32,
            cancel_requested: self.cancel_requested != 0,
            tenant: self.tenant,
        })
    }
}

const COLUMNS: &str = "id, type, name, status, params, inputs, progress, stage, result, error, cancel_requested, attempts, created_at, started_at, finished_at, tenant, callback, callback_attempts, callback_last_status, callback_last_error, callback_delivered_at";

/// A job to enqueue.
#[derive(Debug, Clone)]
pub struct NewJob {
    pub id: String,
    /// The tenant posting it: every input must be that tenant's.
    pub tenant: String,
    pub kind: String,
    pub name: Option<String>,
    pub params: Value,
    pub inputs: JobInputs,
    /// Clouds named in the params (cloud id, role): checked and recorded like `inputs`.
    pub extra_inputs: Vec<(String, String)>,
    /// The webhook to call on its terminal states.
    pub callback: Option<CallbackRegistration>,
}

impl NewJob {
    fn all_inputs(&self) -> Vec<(String, String)> {
        let mut v = self.inputs.roles();
        v.extend(self.extra_inputs.iter().cloned());
        v
    }
}

/// Inserts a queued job, unless `max_queued` jobs are already queued (then `QueueFull`), or its
/// tenant has `tenant_max_queued` (then `TenantQueueFull`). Every input cloud and image must be
/// the tenant's (else `NotFound`). The counts and the insert share one transaction.
pub async fn enqueue(
    db: &SqlitePool,
    job: &NewJob,
    max_queued: u64,
    tenant_max_queued: u64,
) -> Result<JobRecord, StoreError> {
    let mut tx = super::write_tx(db).await?;
    let (queued, mine): (i64, i64) = sqlx::query_as(
        "select count(*), coalesce(sum(tenant = ?), 0) from job where status = 'queued'",
    )
    .bind(&job.tenant)
    .fetch_one(&mut *tx)
    .await?;
    if queued as u64 >= max_queued {
        return Err(StoreError::QueueFull { limit: max_queued });
    }
    if mine as u64 >= tenant_max_queued {
        return Err(StoreError::TenantQueueFull {
            limit: tenant_max_queued,
        });
    }
    for (cloud, _) in job.all_inputs() {
        let exists: Option<i64> =
            sqlx::query_scalar("select 1 from cloud where id = ? and tenant = ?")
                .bind(&cloud)
                .bind(&job.tenant)
                .fetch_optional(&mut *tx)
                .await?;
        if exists.is_none() {
            return Err(StoreError::not_found("cloud", &cloud));
        }
    }
    for (_, image) in job.inputs.image_roles() {
        let exists: Option<i64> =
            sqlx::query_scalar("select 1 from image where id = ? and tenant = ?")
                .bind(&image)
                .bind(&job.tenant)
                .fetch_optional(&mut *tx)
                .await?;
        if exists.is_none() {
            return Err(StoreError::not_found("image", &image));
        }
    }
    let now = now_rfc3339();
    sqlx::query(
        "insert into job (id, type, name, status, params, inputs, created_at, tenant, callback) values (?, ?, ?, 'queued', ?, ?, ?, ?, ?)",
    )
    .bind(&job.id)
    .bind(&job.kind)
    .bind(&job.name)
    .bind(job.params.to_string())
    .bind(serde_json::json!(job.inputs).to_string())
    .bind(&now)
    .bind(&job.tenant)
    .bind(job.callback.as_ref().map(|c| serde_json::json!(c).to_string()))
    .execute(&mut *tx)
    .await
    .map_err(StoreError::classify)?;
    let image_roles = job.inputs.image_roles();
    let image_roles = image_roles
        .iter()
        .map(|(r, id)| (id.clone(), r.to_string()));
    for (cloud, role) in job.all_inputs().into_iter().chain(image_roles) {
        sqlx::query("insert or ignore into job_input (job_id, cloud_id, role) values (?, ?, ?)")
            .bind(&job.id)
            .bind(&cloud)
            .bind(&role)
            .execute(&mut *tx)
            .await?;
    }
    super::events::transition(&mut tx, &job.id).await?;
    tx.commit().await?;
    get(db, &job.tenant, &job.id).await
}

/// The job `id` read on `conn` (inside a transaction that is changing it).
pub(crate) async fn get_in(
    conn: &mut sqlx::SqliteConnection,
    id: &str,
) -> Result<JobRecord, StoreError> {
    let sql = format!("select {COLUMNS} from job where id = ?");
    let row: Option<Row> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
        .bind(id)
        .fetch_optional(&mut *conn)
        .await?;
    row.ok_or_else(|| StoreError::not_found("job", id))?
        .into_record()
}

/// The job `id` of `tenant`; another tenant's job is `NotFound`.
pub async fn get(db: &SqlitePool, tenant: &str, id: &str) -> Result<JobRecord, StoreError> {
    let sql = format!("select {COLUMNS} from job where id = ? and tenant = ?");
    let row: Option<Row> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
        .bind(id)
        .bind(tenant)
        .fetch_optional(db)
        .await?;
    row.ok_or_else(|| StoreError::not_found("job", id))?
        .into_record()
}

/// The job `id` whoever owns it: for the worker, which acts for every tenant. Requests go
/// through [`get`].
pub async fn get_any(db: &SqlitePool, id: &str) -> Result<JobRecord, StoreError> {
    let sql = format!("select {COLUMNS} from job where id = ?");
    let row: Option<Row> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
        .bind(id)
        .fetch_optional(db)
        .await?;
    row.ok_or_else(|| StoreError::not_found("job", id))?
        .into_record()
}

/// Filters for listing jobs.
#[derive(Debug, Default, Clone)]
pub struct JobFilter {
    pub status: Option<JobStatus>,
    pub kind: Option<String>,
    pub cloud: Option<String>,
    pub limit: u32,
    pub cursor: Option<String>,
}

pub async fn list(
    db: &SqlitePool,
    tenant: &str,
    f: &JobFilter,
) -> Result<(Vec<JobRecord>, Option<String>), StoreError> {
    let limit = f.limit.clamp(1, 1000) as i64;
    let sql = format!(
        "select {COLUMNS} from job where (?1 is null or status = ?1) and (?2 is null or type = ?2) \
         and (?3 is null or id in (select job_id from job_input where cloud_id = ?3)) \
         and (?4 is null or id > ?4) and tenant = ?6 order by id limit ?5"
    );
    let mut rows: Vec<Row> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
        .bind(f.status.map(JobStatus::as_str))
        .bind(&f.kind)
        .bind(&f.cloud)
        .bind(&f.cursor)
        .bind(limit + 1)
        .bind(tenant)
        .fetch_all(db)
        .await?;
    let more = rows.len() as i64 > limit;
    rows.truncate(limit as usize);
    let items = rows
        .into_iter()
        .map(Row::into_record)
        .collect::<Result<Vec<_>, _>>()?;
    let next = if more {
        items.last().map(|j| j.id.clone())
    } else {
        None
    };
    Ok((items, next))
}

/// Atomically takes the next queued job (see [`claim_next_within`]), marking it running and
/// counting the attempt.
pub async fn claim_next(db: &SqlitePool) -> Result<Option<JobRecord>, StoreError> {
    claim_next_within(db, u64::MAX, u64::MAX).await
}

/// `claim_next`, skipping jobs whose estimated output is over `budget` bytes: they stay queued until
/// space returns. The estimate is the total size of the job's input clouds (most kinds write at most
/// about that much; a job without input clouds estimates 0). Fair share: the job comes from the
/// tenant with the fewest jobs running (oldest first among equals), and never from one that runs
/// `tenant_max_running` already, so one tenant's burst cannot starve the others.
pub async fn claim_next_within(
    db: &SqlitePool,
    budget: u64,
    tenant_max_running: u64,
) -> Result<Option<JobRecord>, StoreError> {
    // The running counts are taken once (a handful of rows, by the status index), not per queued
    // job: counted per queued job through the tenant index, each claim read every job of the
    // tenant once per queued job, 556 ms with 831 queued of 1094 under the load test (#14), all
    // of it holding the write lock; this form took 2 ms on the same database.
    let sql = format!(
        "with running as (select tenant, count(*) as n from job where status = 'running' group by tenant) \
         update job set status = 'running', started_at = ?, attempts = attempts + 1, progress = 0, stage = 'starting' \
         where id = (select j.id from job j left join running r on r.tenant = j.tenant \
           where j.status = 'queued' and \
           (select coalesce(sum(c.size_bytes), 0) from job_input i join cloud c on c.id = i.cloud_id \
            where i.job_id = j.id) <= ? \
           and coalesce(r.n, 0) < ? \
         order by coalesce(r.n, 0), j.created_at, j.id limit 1) \
         returning {COLUMNS}"
    );
    // An idle server looks every 2 s; a plain read first keeps those looks from taking the write
    // lock, which `pointd keys` and other processes on the database would queue behind.
    let queued: bool =
        sqlx::query_scalar("select exists(select 1 from job where status = 'queued')")
            .fetch_one(db)
            .await?;
    if !queued {
        return Ok(None);
    }
    let mut tx = super::write_tx(db).await?;
    let row: Option<Row> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
        .bind(now_rfc3339())
        .bind(i64::try_from(budget).unwrap_or(i64::MAX))
        .bind(i64::try_from(tenant_max_running).unwrap_or(i64::MAX))
        .fetch_optional(&mut *tx)
        .await?;
    let Some(row) = row else {
        // Awaited, not left to the drop: a dropped transaction keeps its write lock until the pool
        // gets the connection back, which the other processes on the database would wait for.
        tx.rollback().await?;
        return Ok(None);
    };
    super::events::transition(&mut tx, &row.id).await?;
    tx.commit().await?;
    row.into_record().map(Some)
}

/// Records a running job's progress; with `event`, also as a `progress` event (the caller
/// rate-limits those, the row it keeps current).
pub async fn set_progress(
    db: &SqlitePool,
    id: &str,
    fraction: f64,
    stage: &str,
    event: bool,
) -> Result<(), StoreError> {
    let mut tx = super::write_tx(db).await?;
    sqlx::query("update job set progress = ?, stage = ? where id = ? and status = 'running'")
        .bind(fraction)
        .bind(stage)
        .bind(id)
        .execute(&mut *tx)
        .await?;
    if event {
        super::events::progress(&mut tx, id, fraction, stage).await?;
    }
    tx.commit().await?;
    Ok(())
}

/// A result cloud or artifact ready to be committed with the job's success.
pub struct NewArtifact {
    pub name: String,
    pub media_type: String,
    pub size_bytes: u64,
    pub sha256: String,
    pub blob_id: String,
}

/// Marks a running job succeeded and inserts its result clouds and artifacts in one transaction, so a
/// crash leaves either the whole result or none of it (the job then re-runs).
pub async fn succeed(
    db: &SqlitePool,
    id: &str,
    summary: Value,
    new_clouds: &[CloudRecord],
    artifacts: &[NewArtifact],
) -> Result<Vec<CloudRecord>, StoreError> {
    let mut tx = super::write_tx(db).await?;
    let mut records = Vec::with_capacity(new_clouds.len());
    for c in new_clouds {
        records.push(clouds::insert(&mut *tx, c).await?);
    }
    for a in artifacts {
        sqlx::query(
            "insert into artifact (job_id, name, media_type, size_bytes, sha256, blob_id) values (?, ?, ?, ?, ?, ?)",
        )
        .bind(id)
        .bind(&a.name)
        .bind(&a.media_type)
        .bind(a.size_bytes as i64)
        .bind(&a.sha256)
        .bind(&a.blob_id)
        .execute(&mut *tx)
        .await
        .map_err(StoreError::classify)?;
    }
    let result = JobResult {
        summary,
        clouds: records.iter().map(|c| c.id.clone()).collect(),
        artifacts: artifacts
            .iter()
            .map(|a| ArtifactInfo {
                name: a.name.clone(),
                media_type: a.media_type.clone(),
                size_bytes: a.size_bytes,
                href: format!("/v1/jobs/{id}/artifacts/{}", a.name),
            })
            .collect(),
    };
    let done = sqlx::query(
        "update job set status = 'succeeded', progress = 1, stage = 'done', result = ?, finished_at = ? \
         where id = ? and status = 'running'",
    )
    .bind(serde_json::json!(result).to_string())
    .bind(now_rfc3339())
    .bind(id)
    .execute(&mut *tx)
    .await?;
    if done.rows_affected() != 1 {
        return Err(StoreError::Conflict(format!(
            "job {id} is no longer running"
        )));
    }
    super::events::transition(&mut tx, id).await?;
    tx.commit().await?;
    Ok(records)
}

/// Moves a running job to `failed` or `canceled` with an error.
pub async fn finish_unsuccessfully(
    db: &SqlitePool,
    id: &str,
    status: JobStatus,
    error: &ErrorInfo,
) -> Result<(), StoreError> {
    let mut tx = super::write_tx(db).await?;
    let r = sqlx::query(
        "update job set status = ?, error = ?, finished_at = ? where id = ? and status = 'running'",
    )
    .bind(status.as_str())
    .bind(serde_json::json!(error).to_string())
    .bind(now_rfc3339())
    .bind(id)
    .execute(&mut *tx)
    .await?;
    if r.rows_affected() == 1 {
        super::events::transition(&mut tx, id).await?;
    }
    tx.commit().await?;
    Ok(())
}

/// What a cancel request did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CancelOutcome {
    /// It was queued and is now canceled.
    Canceled,
    /// It is running; the worker stops it at its next cancel check.
    Requested,
    /// It had already finished; nothing changed.
    AlreadyFinished,
}

pub async fn request_cancel(
    db: &SqlitePool,
    tenant: &str,
    id: &str,
) -> Result<CancelOutcome, StoreError> {
    let err = serde_json::json!(ErrorInfo {
        code: crate::code::Code::Canceled.name().into(),
        message: "canceled by request before it started".into(),
        details: None
    })
    .to_string();
    let mut tx = super::write_tx(db).await?;
    let q = sqlx::query(
        "update job set status = 'canceled', cancel_requested = 1, error = ?, finished_at = ? where id = ? and tenant = ? and status = 'queued'",
    )
    .bind(err)
    .bind(now_rfc3339())
    .bind(id)
    .bind(tenant)
    .execute(&mut *tx)
    .await?;
    if q.rows_affected() == 1 {
        super::events::transition(&mut tx, id).await?;
        tx.commit().await?;
        return Ok(CancelOutcome::Canceled);
    }
    tx.rollback().await?;
    let r = sqlx::query(
        "update job set cancel_requested = 1 where id = ? and tenant = ? and status = 'running'",
    )
    .bind(id)
    .bind(tenant)
    .execute(db)
    .await?;
    if r.rows_affected() == 1 {
        return Ok(CancelOutcome::Requested);
    }
    get(db, tenant, id).await?;
    Ok(CancelOutcome::AlreadyFinished)
}

/// Crash recovery, run at startup before the scheduler: jobs left `running` go back to `queued`, or to
/// `failed` (`interrupted`) once they have been started `max_attempts` times. Returns (requeued, failed).
pub async fn recover_interrupted(
    db: &SqlitePool,
    max_attempts: u32,
) -> Result<(u64, u64), StoreError> {
    let mut tx = super::write_tx(db).await?;
    let interrupted: Vec<String> =
        sqlx::query_scalar("select id from job where status = 'running' order by id")
            .fetch_all(&mut *tx)
            .await?;
    let err = serde_json::json!(ErrorInfo {
        code: crate::code::Code::Interrupted.name().into(),
        message: format!(
            "the service stopped while this job was running, {max_attempts} times; giving up"
        ),
        details: None
    })
    .to_string();
    let failed = sqlx::query(
        "update job set status = 'failed', error = ?, finished_at = ? where status = 'running' and attempts >= ?",
    )
    .bind(err)
    .bind(now_rfc3339())
    .bind(max_attempts as i64)
    .execute(&mut *tx)
    .await?
    .rows_affected();
    let requeued = sqlx::query(
        "update job set status = 'queued', progress = 0, stage = '', started_at = null where status = 'running'",
    )
    .execute(&mut *tx)
    .await?
    .rows_affected();
    for id in &interrupted {
        super::events::transition(&mut tx, id).await?;
    }
    tx.commit().await?;
    Ok((requeued, failed))
}

/// The blob id and media type of an artifact of `tenant`'s job.
pub async fn artifact(
    db: &SqlitePool,
    tenant: &str,
    job: &str,
    name: &str,
) -> Result<NewArtifact, StoreError> {
    let row: Option<(String, String, i64, String)> = sqlx::query_as(
        "select a.media_type, a.blob_id, a.size_bytes, a.sha256 from artifact a join job j on j.id = a.job_id \
         where a.job_id = ? and a.name = ? and j.tenant = ?",
    )
    .bind(job)
    .bind(name)
    .bind(tenant)
    .fetch_optional(db)
    .await?;
    let (media_type, blob_id, size, sha256) =
        row.ok_or_else(|| StoreError::not_found("artifact", &format!("{job}/{name}")))?;
    Ok(NewArtifact {
        name: name.to_string(),
        media_type,
        size_bytes: size as u64,
        sha256,
        blob_id,
    })
}
