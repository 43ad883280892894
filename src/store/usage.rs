//! Per-tenant usage and retention: the bytes a tenant stores, its job counts, deleting a finished
//! job with its results, and finding the jobs `--result-ttl` expires.

use serde::Serialize;
use sqlx::SqlitePool;
use utoipa::ToSchema;

use super::StoreError;

/// What a tenant holds and runs now.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub struct Usage {
    /// Stored bytes of its clouds, images and job artifacts.
    pub used_bytes: u64,
    pub queued_jobs: u64,
    pub running_jobs: u64,
}

/// `tenant`'s usage; every tenant's together when `None`.
pub async fn usage(db: &SqlitePool, tenant: Option<&str>) -> Result<Usage, StoreError> {
    let (bytes, queued, running): (i64, i64, i64) = sqlx::query_as(
        "select \
           (select coalesce(sum(size_bytes), 0) from cloud where ?1 is null or tenant = ?1) \
         + (select coalesce(sum(size_bytes), 0) from image where ?1 is null or tenant = ?1) \
         + (select coalesce(sum(a.size_bytes), 0) from artifact a join job j on j.id = a.job_id \
              where ?1 is null or j.tenant = ?1), \
           (select count(*) from job where status = 'queued' and (?1 is null or tenant = ?1)), \
           (select count(*) from job where status = 'running' and (?1 is null or tenant = ?1))",
    )
    .bind(tenant)
    .fetch_one(db)
    .await?;
    Ok(Usage {
        used_bytes: bytes.max(0) as u64,
        queued_jobs: queued.max(0) as u64,
        running_jobs: running.max(0) as u64,
    })
}

/// Deletes `tenant`'s finished job `id` (404 for another tenant's, 409 while it is queued or
/// running) with its artifacts, and with `results` its result clouds too. A result cloud that a
/// queued or running job reads is a conflict when `results` is asked for explicitly
/// (`keep_busy` false); with `keep_busy` it is kept (and loses its `sourceJob`). Returns the blob
/// ids to free.
pub async fn delete_job(
    db: &SqlitePool,
    tenant: &str,
    id: &str,
    results: bool,
    keep_busy: bool,
) -> Result<Vec<String>, StoreError> {
    let mut tx = super::write_tx(db).await?;
    let status: Option<String> =
        sqlx::query_scalar("select status from job where id = ? and tenant = ?")
            .bind(id)
            .bind(tenant)
            .fetch_optional(&mut *tx)
            .await?;
    let status = status.ok_or_else(|| StoreError::not_found("job", id))?;
    if matches!(status.as_str(), "queued" | "running") {
        return Err(StoreError::Conflict(format!(
            "job {id} is {status}; cancel it (POST /v1/jobs/{id}/cancel) and wait for it to end first"
        )));
    }
    let mut blobs: Vec<String> =
        sqlx::query_scalar("select blob_id from artifact where job_id = ?")
            .bind(id)
            .fetch_all(&mut *tx)
            .await?;
    if results {
        let clouds: Vec<(String, String, Option<String>)> = sqlx::query_as(
            "select c.id, c.blob_id, \
               (select j.id from job_input i join job j on j.id = i.job_id \
                where i.cloud_id = c.id and j.status in ('queued', 'running') limit 1) \
             from cloud c where c.source_job = ? and c.tenant = ?",
        )
        .bind(id)
        .bind(tenant)
        .fetch_all(&mut *tx)
        .await?;
        for (cloud, blob, busy) in clouds {
            if let Some(reader) = busy {
                if keep_busy {
                    continue;
                }
                return Err(StoreError::Conflict(format!(
                    "result cloud {cloud} of job {id} is an input of job {reader}, which has not finished; \
                     delete without ?results=true to keep the clouds, or wait"
                )));
            }
            sqlx::query("delete from cloud where id = ?")
                .bind(&cloud)
                .execute(&mut *tx)
                .await?;
            blobs.push(blob);
        }
    }
    sqlx::query("delete from job where id = ?")
        .bind(id)
        .execute(&mut *tx)
        .await?;
    tx.commit().await?;
    Ok(blobs)
}

/// Up to `limit` finished jobs that ended before `before` (RFC 3339), oldest first, as
/// (tenant, id): what `--result-ttl` expires.
pub async fn expired_jobs(
    db: &SqlitePool,
    before: &str,
    limit: u32,
) -> Result<Vec<(String, String)>, StoreError> {
    Ok(sqlx::query_as(
        "select tenant, id from job where status in ('succeeded', 'failed', 'canceled') \
         and finished_at < ? order by finished_at limit ?",
    )
    .bind(before)
    .bind(limit as i64)
    .fetch_all(db)
    .await?)
}
