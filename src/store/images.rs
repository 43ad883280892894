//! The `image` table: metadata of uploaded images (depth maps, colour images, stereo views).

use serde::Serialize;
use sqlx::SqlitePool;
use utoipa::ToSchema;

use super::{StoreError, now_rfc3339};

/// The job input roles that name an image rather than a cloud.
pub const IMAGE_ROLES: &[&str] = &["depth", "color", "left", "right"];

/// Image metadata as the API returns it.
#[derive(Debug, Clone, Serialize, ToSchema, sqlx::FromRow)]
#[serde(rename_all = "camelCase")]
pub struct ImageRecord {
    pub id: String,
    pub name: String,
    /// png, tiff or pfm.
    pub format: String,
    pub width: i64,
    pub height: i64,
    /// 1 grey, 2 grey+alpha, 3 RGB, 4 RGBA.
    pub channels: i64,
    /// Bits per sample: 8, 16, or 32 (float).
    pub bit_depth: i64,
    pub size_bytes: i64,
    /// sha256 of the stored bytes (what a download returns).
    pub sha256: String,
    pub created_at: String,
    #[serde(skip)]
    pub blob_id: String,
    /// The tenant that owns it (never shown).
    #[serde(skip)]
    pub tenant: String,
}

const COLUMNS: &str = "id, name, format, width, height, channels, bit_depth, size_bytes, sha256, blob_id, created_at, tenant";

/// Inserts an image row; `created_at` is filled in.
pub async fn insert(db: &SqlitePool, img: &ImageRecord) -> Result<ImageRecord, StoreError> {
    let mut rec = img.clone();
    rec.created_at = now_rfc3339();
    sqlx::query(
        "insert into image (id, name, format, width, height, channels, bit_depth, size_bytes, sha256, blob_id, created_at, tenant) \
         values (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(&rec.id)
    .bind(&rec.name)
    .bind(&rec.format)
    .bind(rec.width)
    .bind(rec.height)
    .bind(rec.channels)
    .bind(rec.bit_depth)
    .bind(rec.size_bytes)
    .bind(&rec.sha256)
    .bind(&rec.blob_id)
    .bind(&rec.created_at)
    .bind(&rec.tenant)
    .execute(db)
    .await
    .map_err(StoreError::classify)?;
    Ok(rec)
}

/// The image `id` of `tenant`; another tenant's image is `NotFound`.
pub async fn get(db: &SqlitePool, tenant: &str, id: &str) -> Result<ImageRecord, StoreError> {
    let sql = format!("select {COLUMNS} from image where id = ? and tenant = ?");
    let row: Option<ImageRecord> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
        .bind(id)
        .bind(tenant)
        .fetch_optional(db)
        .await?;
    row.ok_or_else(|| StoreError::not_found("image", id))
}

/// Images in id (creation) order after `cursor`; returns the page and the next cursor.
pub async fn list(
    db: &SqlitePool,
    tenant: &str,
    limit: u32,
    cursor: Option<&str>,
) -> Result<(Vec<ImageRecord>, Option<String>), StoreError> {
    let limit = limit.clamp(1, 1000) as i64;
    let sql = format!(
        "select {COLUMNS} from image where (?1 is null or id > ?1) and tenant = ?3 order by id limit ?2"
    );
    let mut rows: Vec<ImageRecord> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
        .bind(cursor)
        .bind(limit + 1)
        .bind(tenant)
        .fetch_all(db)
        .await?;
    let more = rows.len() as i64 > limit;
    rows.truncate(limit as usize);
    let next = if more {
        rows.last().map(|r| r.id.clone())
    } else {
        None
    };
    Ok((rows, next))
}

/// Deletes an image's row; refuses (409) while a queued or running job reads it. Returns the blob id.
pub async fn delete(db: &SqlitePool, tenant: &str, id: &str) -> Result<String, StoreError> {
    let mut tx = super::write_tx(db).await?;
    let blob: Option<String> =
        sqlx::query_scalar("select blob_id from image where id = ? and tenant = ?")
            .bind(id)
            .bind(tenant)
            .fetch_optional(&mut *tx)
            .await?;
    let blob = blob.ok_or_else(|| StoreError::not_found("image", id))?;
    // job_input.cloud_id holds image ids too, under an image role.
    let busy: Option<String> = sqlx::query_scalar(
        "select j.id from job_input i join job j on j.id = i.job_id \
         where i.cloud_id = ? and i.role in ('depth', 'color', 'left', 'right') \
         and j.status in ('queued', 'running') limit 1",
    )
    .bind(id)
    .fetch_optional(&mut *tx)
    .await?;
    if let Some(job) = busy {
        return Err(StoreError::Conflict(format!(
            "image {id} is an input of job {job}, which has not finished; cancel it or wait"
        )));
    }
    sqlx::query("delete from image where id = ?")
        .bind(id)
        .execute(&mut *tx)
        .await?;
    tx.commit().await?;
    Ok(blob)
}
