//! The `job_event` log: every job change is appended in the transaction that makes it, read back in
//! id order by the SSE streams, and trimmed to a bound; a terminal change also queues its webhook.

use serde_json::json;
use sqlx::{SqliteConnection, SqlitePool};

use super::jobs::{self, JobRecord};
use super::{StoreError, now_rfc3339};

/// One logged event, as the streams send it.
#[derive(Debug, Clone)]
pub struct Event {
    pub id: i64,
    pub job_id: String,
    /// `progress`, `status` or `result`.
    pub kind: String,
    /// The job's status when it happened.
    pub status: String,
    /// The SSE `data` line: JSON.
    pub data: String,
}

/// What a stream wants to see; every read is scoped to one tenant.
#[derive(Debug, Clone, Default)]
pub struct EventFilter {
    pub tenant: String,
    pub job: Option<String>,
    pub job_type: Option<String>,
    pub status: Option<String>,
}

/// Appends the job's state after a status change: a `status` event with the whole job, and when the
/// job is terminal a `result` event (the last of every job) and the delivery of its callback, if it
/// asked for this status. Call inside the transaction that made the change.
pub(crate) async fn transition(conn: &mut SqliteConnection, id: &str) -> Result<(), StoreError> {
    let job = jobs::get_in(&mut *conn, id).await?;
    let data = json!(job).to_string();
    append(&mut *conn, &job, "status", &data).await?;
    if job.status.is_terminal() {
        append(&mut *conn, &job, "result", &data).await?;
        if let Some(cb) = &job.callback
            && cb.events.contains(&job.status)
        {
            super::callbacks::queue(&mut *conn, &job, &data).await?;
        }
    }
    Ok(())
}

async fn append(
    conn: &mut SqliteConnection,
    job: &JobRecord,
    kind: &str,
    data: &str,
) -> Result<(), StoreError> {
    sqlx::query(
        "insert into job_event (job_id, tenant, job_type, kind, status, data, created_at) values (?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(&job.id)
    .bind(&job.tenant)
    .bind(&job.kind)
    .bind(kind)
    .bind(job.status.as_str())
    .bind(data)
    .bind(now_rfc3339())
    .execute(&mut *conn)
    .await?;
    Ok(())
}

/// The tile a tiled job's stage names (`tile 3/16: ...`), as `{index, count}` (1-based).
pub fn tile_of(stage: &str) -> Option<serde_json::Value> {
    let rest = stage.strip_prefix("tile ")?;
    let end = rest
        .find(|c: char| !(c.is_ascii_digit() || c == '/'))
        .unwrap_or(rest.len());
    let (index, count) = rest.get(..end)?.split_once('/')?;
    Some(json!({"index": index.parse::<u64>().ok()?, "count": count.parse::<u64>().ok()?}))
}

/// Appends a `progress` event for a running job (nothing if it is no longer running).
pub(crate) async fn progress(
    conn: &mut SqliteConnection,
    id: &str,
    fraction: f64,
    stage: &str,
) -> Result<(), StoreError> {
    let mut p = json!({"fraction": fraction, "stage": stage});
    if let Some(t) = tile_of(stage) {
        p["tile"] = t;
    }
    sqlx::query(
        "insert into job_event (job_id, tenant, job_type, kind, status, data, created_at) \
         select id, tenant, type, 'progress', status, \
           json_object('id', id, 'type', type, 'status', status, 'progress', json(?)), ? \
         from job where id = ? and status = 'running'",
    )
    .bind(p.to_string())
    .bind(now_rfc3339())
    .bind(id)
    .execute(&mut *conn)
    .await?;
    Ok(())
}

/// Up to `limit` events after `after` that `f` lets through, oldest first.
pub async fn after(
    db: &SqlitePool,
    f: &EventFilter,
    after: i64,
    limit: i64,
) -> Result<Vec<Event>, StoreError> {
    let rows: Vec<(i64, String, String, String, String)> = sqlx::query_as(
        "select id, job_id, kind, status, data from job_event \
         where tenant = ?1 and id > ?2 and (?3 is null or job_id = ?3) \
         and (?4 is null or job_type = ?4) and (?5 is null or status = ?5) \
         order by id limit ?6",
    )
    .bind(&f.tenant)
    .bind(after)
    .bind(&f.job)
    .bind(&f.job_type)
    .bind(&f.status)
    .bind(limit)
    .fetch_all(db)
    .await?;
    Ok(rows
        .into_iter()
        .map(|(id, job_id, kind, status, data)| Event {
            id,
            job_id,
            kind,
            status,
            data,
        })
        .collect())
}

/// (oldest id the log still holds, newest id ever given). On an empty log the oldest is one past
/// the newest, so every earlier id reads as trimmed.
pub async fn bounds(db: &SqlitePool) -> Result<(i64, i64), StoreError> {
    let newest: Option<i64> =
        sqlx::query_scalar("select seq from sqlite_sequence where name = 'job_event'")
            .fetch_optional(db)
            .await?;
    let newest = newest.unwrap_or(0);
    let oldest: Option<i64> = sqlx::query_scalar("select min(id) from job_event")
        .fetch_one(db)
        .await?;
    Ok((oldest.unwrap_or(newest + 1), newest))
}

/// Keeps the newest `keep` events; returns how many went.
pub async fn trim(db: &SqlitePool, keep: u64) -> Result<u64, StoreError> {
    let (oldest, newest) = bounds(db).await?;
    let cut = newest.saturating_sub(i64::try_from(keep).unwrap_or(i64::MAX));
    if cut < oldest {
        return Ok(0);
    }
    let r = sqlx::query("delete from job_event where id <= ?")
        .bind(cut)
        .execute(db)
        .await?;
    Ok(r.rows_affected())
}
