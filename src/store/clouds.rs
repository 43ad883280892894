//! The `cloud` table: metadata of uploaded and result clouds.

use serde::{Deserialize, Serialize};
use sqlx::SqlitePool;
use utoipa::ToSchema;

use super::{StoreError, now_rfc3339};

/// Axis-aligned bounds of the finite points.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Bounds {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

/// One per-point field beyond x, y, z.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FieldInfo {
    pub name: String,
    /// Scalar type: i8 u8 i16 u16 i32 u32 f32 f64.
    #[serde(rename = "type")]
    pub ty: String,
    /// The smallest finite value (null when there is none, and on clouds stored before it was kept).
    #[serde(default)]
    pub min: Option<f64>,
    /// The largest finite value (null when there is none).
    #[serde(default)]
    pub max: Option<f64>,
}

/// Cloud metadata as the API returns it.
#[derive(Debug, Clone, Serialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub struct CloudRecord {
    pub id: String,
    pub name: String,
    /// The stored format (`ply`, ...): downloads default to it.
    pub format: String,
    pub point_count: u64,
    /// Points with a NaN or infinite coordinate (kept, ignored by algorithms).
    pub nan_count: u64,
    /// Null when the cloud has no finite point.
    pub bounds: Option<Bounds>,
    pub fields: Vec<FieldInfo>,
    pub size_bytes: u64,
    /// sha256 of the stored bytes (what a same-format download returns).
    pub sha256: String,
    /// The job that produced this cloud, or null for uploads.
    pub source_job: Option<String>,
    pub created_at: String,
    #[serde(skip)]
    pub blob_id: String,
    /// The tenant that owns it (never shown: a caller only ever sees its own).
    #[serde(skip)]
    pub tenant: String,
}

#[derive(sqlx::FromRow)]
struct Row {
    id: String,
    name: String,
    format: String,
    point_count: i64,
    nan_count: i64,
    bounds: Option<String>,
    fields: String,
    size_bytes: i64,
    sha256: String,
    blob_id: String,
    source_job: Option<String>,
    created_at: String,
    tenant: String,
}

impl Row {
    fn into_record(self) -> Result<CloudRecord, StoreError> {
        let bounds = match self.bounds {
            Some(b) => {
                Some(serde_json::from_str(&b).map_err(|e| StoreError::Corrupt(e.to_string()))?)
            }
            None => None,
        };
        Ok(CloudRecord {
            fields: serde_json::from_str(&self.fields)
                .map_err(|e| StoreError::Corrupt(e.to_string()))?,
            id: self.id,
            name: self.name,
            format: self.format,
            point_count: self.point_count as u64,
            nan_count: self.nan_count as u64,
            bounds,
            size_bytes: self.size_bytes as u64,
            sha256: self.sha256,
            source_job: self.source_job,
            created_at: self.created_at,
            blob_id: self.blob_id,
            tenant: self.tenant,
        })
    }
}

const COLUMNS: &str = "id, name, format, point_count, nan_count, bounds, fields, size_bytes, sha256, blob_id, source_job, created_at, tenant";

/// Inserts a cloud row inside an open transaction or on the pool. The row's `created_at` is the
/// time of the insert, whatever `c` holds.
pub async fn insert<'e, E>(exec: E, c: &CloudRecord) -> Result<CloudRecord, StoreError>
where
    E: sqlx::Executor<'e, Database = sqlx::Sqlite>,
{
    let created_at = now_rfc3339();
    let bounds = c.bounds.as_ref().map(|b| serde_json::json!(b).to_string());
    let fields = serde_json::json!(c.fields).to_string();
    sqlx::query(
        "insert into cloud (id, name, format, point_count, nan_count, bounds, fields, size_bytes, sha256, blob_id, source_job, created_at, tenant) \
         values (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(&c.id)
    .bind(&c.name)
    .bind(&c.format)
    .bind(c.point_count as i64)
    .bind(c.nan_count as i64)
    .bind(bounds)
    .bind(fields)
    .bind(c.size_bytes as i64)
    .bind(&c.sha256)
    .bind(&c.blob_id)
    .bind(&c.source_job)
    .bind(&created_at)
    .bind(&c.tenant)
    .execute(exec)
    .await
    .map_err(StoreError::classify)?;
    Ok(CloudRecord {
        created_at,
        ..c.clone()
    })
}

/// The cloud `id` of `tenant`; another tenant's cloud is `NotFound`, as if it did not exist.
pub async fn get(db: &SqlitePool, tenant: &str, id: &str) -> Result<CloudRecord, StoreError> {
    let sql = format!("select {COLUMNS} from cloud where id = ? and tenant = ?");
    let row: Option<Row> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
        .bind(id)
        .bind(tenant)
        .fetch_optional(db)
        .await?;
    row.ok_or_else(|| StoreError::not_found("cloud", id))?
        .into_record()
}

/// Filters for listing clouds.
#[derive(Debug, Default, Clone)]
pub struct CloudFilter {
    pub name: Option<String>,
    pub source_job: Option<String>,
    /// Only uploads (true) or only results (false).
    pub uploaded: Option<bool>,
    pub limit: u32,
    /// Return items with id after this one (ids sort by creation time).
    pub cursor: Option<String>,
}

/// Lists clouds newest-last by id; returns the page and the cursor of the next page.
pub async fn list(
    db: &SqlitePool,
    tenant: &str,
    f: &CloudFilter,
) -> Result<(Vec<CloudRecord>, Option<String>), StoreError> {
    let limit = f.limit.clamp(1, 1000) as i64;
    let sql = format!(
        "select {COLUMNS} from cloud where (?1 is null or name = ?1) and (?2 is null or source_job = ?2) \
         and (?3 is null or (?3 = 1 and source_job is null) or (?3 = 0 and source_job is not null)) \
         and (?4 is null or id > ?4) and tenant = ?6 order by id limit ?5"
    );
    let rows: Vec<Row> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
        .bind(&f.name)
        .bind(&f.source_job)
        .bind(f.uploaded.map(i64::from))
        .bind(&f.cursor)
        .bind(limit + 1)
        .bind(tenant)
        .fetch_all(db)
        .await?;
    page(rows, limit as usize)
}

fn page(
    mut rows: Vec<Row>,
    limit: usize,
) -> Result<(Vec<CloudRecord>, Option<String>), StoreError> {
    let more = rows.len() > limit;
    rows.truncate(limit);
    let items = rows
        .into_iter()
        .map(Row::into_record)
        .collect::<Result<Vec<_>, _>>()?;
    let next = if more {
        items.last().map(|c| c.id.clone())
    } else {
        None
    };
    Ok((items, next))
}

/// Deletes a cloud's row; refuses (409) while a queued or running job reads it. Returns the blob id to free.
pub async fn delete(db: &SqlitePool, tenant: &str, id: &str) -> Result<String, StoreError> {
    let mut tx = super::write_tx(db).await?;
    let blob: Option<String> =
        sqlx::query_scalar("select blob_id from cloud where id = ? and tenant = ?")
            .bind(id)
            .bind(tenant)
            .fetch_optional(&mut *tx)
            .await?;
    let blob = blob.ok_or_else(|| StoreError::not_found("cloud", id))?;
    let busy: Option<String> = sqlx::query_scalar(
        "select j.id from job_input i join job j on j.id = i.job_id \
         where i.cloud_id = ? and j.status in ('queued', 'running') limit 1",
    )
    .bind(id)
    .fetch_optional(&mut *tx)
    .await?;
    if let Some(job) = busy {
        return Err(StoreError::Conflict(format!(
            "cloud {id} is an input of job {job}, which has not finished; cancel it or wait"
        )));
    }
    sqlx::query("delete from cloud where id = ?")
        .bind(id)
        .execute(&mut *tx)
        .await?;
    tx.commit().await?;
    Ok(blob)
}
