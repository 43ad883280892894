//! The `callback_outbox`: webhook deliveries queued with the job's terminal change, the ones due,
//! and each attempt's outcome, mirrored onto the job so clients see it.

use sqlx::{SqliteConnection, SqlitePool};

use super::jobs::JobRecord;
use super::{StoreError, new_id, now_rfc3339};

/// A delivery to attempt.
#[derive(Debug, Clone, sqlx::FromRow)]
pub struct Delivery {
    /// The idempotency id: the same on every attempt.
    pub id: String,
    pub job_id: String,
    pub url: String,
    pub secret: Option<String>,
    /// The terminal status that triggered it.
    pub event: String,
    pub body: String,
    pub attempts: i64,
    pub created_ms: i64,
}

/// What one attempt did.
#[derive(Debug, Clone)]
pub struct Attempt {
    /// The receiver's HTTP status, if it answered.
    pub status: Option<u16>,
    /// Why it failed; `None` when delivered.
    pub error: Option<String>,
    /// When to try again; `None` when delivered or given up.
    pub next_ms: Option<i64>,
}

pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| i64::try_from(d.as_millis()).unwrap_or(i64::MAX))
        .unwrap_or(0)
}

/// Queues the delivery of a job's terminal state; inside the transaction that made it terminal.
pub(crate) async fn queue(
    conn: &mut SqliteConnection,
    job: &JobRecord,
    body: &str,
) -> Result<(), StoreError> {
    let Some(cb) = &job.callback else {
        return Ok(());
    };
    let now = now_ms();
    sqlx::query(
        "insert into callback_outbox (id, job_id, tenant, url, secret, event, body, created_ms, next_attempt_ms) \
         values (?, ?, ?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(new_id("dlv"))
    .bind(&job.id)
    .bind(&job.tenant)
    .bind(&cb.url)
    .bind(&job.callback_secret)
    .bind(job.status.as_str())
    .bind(body)
    .bind(now)
    .bind(now)
    .execute(&mut *conn)
    .await?;
    Ok(())
}

/// Deliveries due at `now` (ms), oldest first.
pub async fn due(db: &SqlitePool, now: i64, limit: i64) -> Result<Vec<Delivery>, StoreError> {
    Ok(sqlx::query_as(
        "select id, job_id, url, secret, event, body, attempts, created_ms from callback_outbox \
         where delivered_at is null and gave_up_at is null and next_attempt_ms <= ? \
         order by next_attempt_ms, id limit ?",
    )
    .bind(now)
    .bind(limit)
    .fetch_all(db)
    .await?)
}

/// The earliest next attempt of a pending delivery (ms), if any.
pub async fn next_due(db: &SqlitePool) -> Result<Option<i64>, StoreError> {
    Ok(sqlx::query_scalar(
        "select min(next_attempt_ms) from callback_outbox where delivered_at is null and gave_up_at is null",
    )
    .fetch_one(db)
    .await?)
}

/// Records an attempt on the delivery and on its job, in one transaction.
pub async fn record(db: &SqlitePool, d: &Delivery, a: &Attempt) -> Result<(), StoreError> {
    let mut tx = super::write_tx(db).await?;
    let now = now_rfc3339();
    let delivered = a.error.is_none().then(|| now.clone());
    let gave_up = (a.error.is_some() && a.next_ms.is_none()).then(|| now.clone());
    let attempts = d.attempts + 1;
    sqlx::query(
        "update callback_outbox set attempts = ?, last_status = ?, last_error = ?, delivered_at = ?, \
         gave_up_at = ?, next_attempt_ms = coalesce(?, next_attempt_ms) where id = ?",
    )
    .bind(attempts)
    .bind(a.status)
    .bind(&a.error)
    .bind(&delivered)
    .bind(&gave_up)
    .bind(a.next_ms)
    .bind(&d.id)
    .execute(&mut *tx)
    .await?;
    sqlx::query(
        "update job set callback_attempts = ?, callback_last_status = ?, callback_last_error = ?, \
         callback_delivered_at = ? where id = ?",
    )
    .bind(attempts)
    .bind(a.status)
    .bind(&a.error)
    .bind(&delivered)
    .bind(&d.job_id)
    .execute(&mut *tx)
    .await?;
    tx.commit().await?;
    Ok(())
}
