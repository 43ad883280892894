//! All SQL and blob I/O: the metadata database (clouds, jobs) and the blob store. Nothing else runs SQL.

pub mod blobs;
pub mod callbacks;
pub mod clouds;
pub mod events;
pub mod images;
pub mod jobs;
pub mod keys;
pub mod space;
pub mod usage;

use std::path::Path;
use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;

use sqlx::SqlitePool;
use sqlx::sqlite::{
    SqliteAutoVacuum, SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous,
};

pub use blobs::{BlobInfo, BlobStore, BlobWriter, SqliteBlobStore};
pub use clouds::{Bounds, CloudRecord, FieldInfo};
pub use jobs::{JobRecord, JobStatus, NewJob};
pub use space::{Space, SpaceConfig, StorageHealth};

/// Storage errors. `http/` maps them to responses; the worker maps them to job failures.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{what} {id} not found")]
    NotFound { what: &'static str, id: String },
    #[error("{0}")]
    Conflict(String),
    #[error("the queue is full ({limit} jobs queued)")]
    QueueFull { limit: u64 },
    #[error("this tenant has {limit} jobs queued, its quota")]
    TenantQueueFull { limit: u64 },
    #[error("insufficient storage: {0}")]
    InsufficientStorage(String),
    #[error("database error: {0}")]
    Db(sqlx::Error),
    #[error("migration error: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("corrupt data: {0}")]
    Corrupt(String),
}

impl StoreError {
    pub fn not_found(what: &'static str, id: &str) -> StoreError {
        StoreError::NotFound {
            what,
            id: id.to_string(),
        }
    }

    /// Maps SQLite's "disk full" to `InsufficientStorage`, so clients get 507 rather than 500.
    fn classify(e: sqlx::Error) -> StoreError {
        if let sqlx::Error::Database(db) = &e {
            let msg = db.message().to_ascii_lowercase();
            // 13 is SQLITE_FULL; 4874 (SQLITE_IOERR_SHMSIZE) is the WAL index failing to grow,
            // which on a full disk is the same condition.
            let code = db.code();
            if msg.contains("database or disk is full")
                || matches!(code.as_deref(), Some("13" | "4874"))
            {
                space::note_disk_full();
                return StoreError::InsufficientStorage(db.message().to_string());
            }
        }
        StoreError::Db(e)
    }

    pub fn is_storage(&self) -> bool {
        matches!(self, StoreError::InsufficientStorage(_))
    }
}

/// Every `?` on a database call classifies, so no write path can turn a full disk into a 500.
impl From<sqlx::Error> for StoreError {
    fn from(e: sqlx::Error) -> StoreError {
        StoreError::classify(e)
    }
}

/// Opens (creating if needed) a SQLite database in WAL mode with busy_timeout and foreign keys on.
pub async fn open_sqlite(
    url_or_path: &str,
    max_connections: u32,
) -> Result<SqlitePool, StoreError> {
    let opts = if url_or_path.starts_with("sqlite:") {
        SqliteConnectOptions::from_str(url_or_path)?
    } else {
        SqliteConnectOptions::new().filename(url_or_path)
    };
    let opts = opts
        .create_if_missing(true)
        .journal_mode(SqliteJournalMode::Wal)
        .synchronous(SqliteSynchronous::Normal)
        .busy_timeout(Duration::from_secs(10))
        // After a checkpoint the WAL file is cut back to this size; without it a WAL once grown by a
        // large write keeps its size on disk forever, space a full disk then lacks.
        .pragma("journal_size_limit", (64u64 << 20).to_string())
        // Takes effect only when the file is created; lets freed pages go back to the filesystem.
        .auto_vacuum(SqliteAutoVacuum::Incremental)
        .foreign_keys(true);
    // One connection alone creates the file and switches it to WAL: eight connections opening a
    // new database at once race for the lock that change needs, and one fails with "database is
    // locked" (3 of 300 stores opened 30 at a time failed so, none with this first connection). It
    // stays open until the pool has its own: closing the only connection would checkpoint and
    // delete the WAL, which changes what a restart on a full disk finds.
    use sqlx::Connection;
    let first = sqlx::SqliteConnection::connect_with(&opts).await?;
    // Every connection is opened at start and kept: opening one reads and may extend the WAL index
    // (`-shm`), which on a full disk fails, and reads must keep working there.
    let pool = SqlitePoolOptions::new()
        .max_connections(max_connections)
        .min_connections(max_connections)
        .idle_timeout(None)
        .max_lifetime(None)
        .connect_with(opts)
        .await?;
    first.close().await?;
    Ok(pool)
}

/// Opens only the metadata database (migrated), for commands that work beside a running server
/// (`pointd keys`): the blob store and the space reserve stay the server's.
pub async fn open_meta(data_dir: &Path, meta_url: Option<&str>) -> Result<SqlitePool, StoreError> {
    let meta = match meta_url {
        Some(u) => u.to_string(),
        None => {
            std::fs::create_dir_all(data_dir).map_err(|e| {
                StoreError::Corrupt(format!(
                    "cannot create data dir {}: {e}",
                    data_dir.display()
                ))
            })?;
            data_dir.join("pointd.db").to_string_lossy().into_owned()
        }
    };
    let db = open_sqlite(&meta, 1).await?;
    sqlx::migrate!("./migrations/meta").run(&db).await?;
    Ok(db)
}

/// The metadata database plus the blob store behind its trait.
#[derive(Clone)]
pub struct Store {
    pub db: SqlitePool,
    pub blobs: Arc<dyn BlobStore>,
    pub space: Arc<Space>,
    /// Bumped after every commit that appends job events, so streams wake without polling.
    pub events: Arc<tokio::sync::watch::Sender<u64>>,
}

impl Store {
    /// Opens the embedded default: `meta_url` (or `DIR/pointd.db`) for metadata and `DIR/blobs.db` for payloads.
    pub async fn open(data_dir: &Path, meta_url: Option<&str>) -> Result<Store, StoreError> {
        Store::open_with(data_dir, meta_url, SpaceConfig::default()).await
    }

    /// `open` with an explicit watermark and reserve size. When space is short the reserve is released
    /// first, so the databases can open (WAL and shm files) and recovery can commit.
    pub async fn open_with(
        data_dir: &Path,
        meta_url: Option<&str>,
        space_cfg: SpaceConfig,
    ) -> Result<Store, StoreError> {
        std::fs::create_dir_all(data_dir).map_err(|e| {
            StoreError::Corrupt(format!(
                "cannot create data dir {}: {e}",
                data_dir.display()
            ))
        })?;
        let space = Arc::new(Space::new(data_dir, &["pointd.db", "blobs.db"], space_cfg));
        space.prepare_start();
        let meta_path = data_dir.join("pointd.db");
        let meta = meta_url
            .map(str::to_string)
            .unwrap_or_else(|| meta_path.to_string_lossy().into_owned());
        let db = open_sqlite(&meta, 8).await?;
        sqlx::migrate!("./migrations/meta").run(&db).await?;
        let blob_path = data_dir.join("blobs.db");
        let blobs = SqliteBlobStore::open(&blob_path.to_string_lossy()).await?;
        Ok(Store {
            db,
            blobs: Arc::new(blobs),
            space,
            events: Arc::new(tokio::sync::watch::channel(0).0),
        })
    }

    /// Wakes the event streams and the webhook sender: call after a commit that changed a job.
    pub fn events_changed(&self) {
        self.events.send_modify(|n| *n = n.wrapping_add(1));
    }

    /// Runs a write that must succeed on a full disk (deletes, failure updates, recovery): when it
    /// fails for lack of space, releases the reserve and tries once more.
    pub async fn critical<T, F, Fut>(&self, mut op: F) -> Result<T, StoreError>
    where
        F: FnMut() -> Fut,
        Fut: std::future::Future<Output = Result<T, StoreError>>,
    {
        match op().await {
            Err(e) if e.is_storage() => {
                if self.space.release_reserve() {
                    op().await
                } else {
                    Err(e)
                }
            }
            r => r,
        }
    }

    /// Deletes a blob on any disk, then wakes the reclaimer so the pages go back to the filesystem.
    pub async fn delete_blob(&self, id: &str) -> Result<(), StoreError> {
        let r = self.critical(|| self.blobs.delete(id)).await;
        self.space.freed.notify_one();
        r
    }

    /// Runs until `shutdown` flips: watches free space (leaving the full state and re-creating the reserve
    /// when space returns) and gives deleted blob pages back to the filesystem in bounded steps.
    pub async fn housekeeping(self, mut shutdown: tokio::sync::watch::Receiver<bool>) {
        let mut last_usage: Option<std::time::Instant> = None;
        loop {
            let space = self.space.clone();
            let _ = tokio::task::spawn_blocking(move || space.tick()).await;
            if last_usage.is_none_or(|t| t.elapsed() >= Duration::from_secs(5))
                && let Ok(u) = usage::usage(&self.db, None).await
            {
                self.space
                    .used_bytes
                    .store(u.used_bytes, std::sync::atomic::Ordering::Relaxed);
                last_usage = Some(std::time::Instant::now());
            }
            loop {
                match self.critical(|| self.blobs.reclaim_step()).await {
                    Ok(true) => {}
                    Ok(false) => break,
                    Err(e) => {
                        tracing::warn!(error = %e, "reclaiming deleted blob space failed; retrying later");
                        break;
                    }
                }
                // A pause between steps lets blob writes and reads in between.
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_millis(20)) => {}
                    _ = shutdown.changed() => return,
                }
            }
            tokio::select! {
                _ = self.space.freed.notified() => {}
                _ = tokio::time::sleep(Duration::from_millis(500)) => {}
                _ = shutdown.changed() => return,
            }
            if *shutdown.borrow() {
                return;
            }
        }
    }

    /// The sweep while serving: complete blobs that nothing references and that were made before
    /// `grace` ago (a job writes its results before it commits them, within its wall-time limit,
    /// so a younger unreferenced blob may be one about to be committed). Returns how many went.
    pub async fn sweep_old_orphans(&self, grace: Duration) -> Result<u64, StoreError> {
        let cutoff = std::time::SystemTime::now()
            .checked_sub(grace)
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map(|d| d.as_millis())
            .unwrap_or(0);
        // Blob ids start with their creation time in hex milliseconds (`new_id`), so they sort by age.
        let before = format!("blob_{cutoff:012x}");
        let referenced: Vec<String> =
            sqlx::query_scalar("select blob_id from cloud union select blob_id from artifact union select blob_id from image")
                .fetch_all(&self.db)
                .await?;
        let referenced: std::collections::HashSet<String> = referenced.into_iter().collect();
        let mut removed = 0;
        for id in self.blobs.list_complete().await? {
            if id.as_str() < before.as_str() && !referenced.contains(&id) {
                self.delete_blob(&id).await?;
                removed += 1;
            }
        }
        Ok(removed)
    }

    /// Deletes the finished jobs that ended more than `ttl` ago, with their artifacts and the
    /// result clouds no unfinished job reads, in batches; returns how many jobs went.
    pub async fn expire_results(&self, ttl: Duration) -> Result<u64, StoreError> {
        let Some(before) = time::OffsetDateTime::now_utc()
            .checked_sub(time::Duration::try_from(ttl).unwrap_or(time::Duration::MAX))
        else {
            return Ok(0);
        };
        let fmt = time::macros::format_description!(
            "[year]-[month]-[day]T[hour]:[minute]:[second].[subsecond digits:3]Z"
        );
        let before = before.format(&fmt).unwrap_or_default();
        let mut removed = 0;
        loop {
            let batch = usage::expired_jobs(&self.db, &before, 100).await?;
            if batch.is_empty() {
                return Ok(removed);
            }
            for (tenant, id) in batch {
                let blobs = self
                    .critical(|| usage::delete_job(&self.db, &tenant, &id, true, true))
                    .await?;
                for b in blobs {
                    self.delete_blob(&b).await?;
                }
                removed += 1;
            }
        }
    }

    /// Startup housekeeping: removes partial blobs and complete blobs that no cloud or artifact references
    /// (left by a crash between writing a result and committing the job). Call before serving.
    pub async fn sweep_orphans(&self) -> Result<u64, StoreError> {
        let mut removed = self.critical(|| self.blobs.sweep_partial()).await?;
        let referenced: Vec<String> =
            sqlx::query_scalar("select blob_id from cloud union select blob_id from artifact union select blob_id from image")
                .fetch_all(&self.db)
                .await?;
        let referenced: std::collections::HashSet<String> = referenced.into_iter().collect();
        for id in self.blobs.list_complete().await? {
            if !referenced.contains(&id) {
                self.delete_blob(&id).await?;
                removed += 1;
            }
        }
        Ok(removed)
    }
}

/// Begins a write transaction that takes SQLite's write lock up front. A deferred transaction that reads
/// and then writes fails at once with SQLITE_BUSY when another writer got in between; an immediate one
/// waits for the lock under busy_timeout instead.
pub async fn write_tx(
    db: &SqlitePool,
) -> Result<sqlx::Transaction<'static, sqlx::Sqlite>, StoreError> {
    Ok(db.begin_with("begin immediate").await?)
}

/// A sortable unique id: a prefix, 12 hex digits of milliseconds, 8 random hex digits.
pub fn new_id(prefix: &str) -> String {
    let ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis())
        .unwrap_or(0);
    format!("{prefix}_{ms:012x}{:08x}", rand::random::<u32>())
}

/// The current time as RFC 3339 UTC with milliseconds (sorts lexicographically).
pub fn now_rfc3339() -> String {
    let now = time::OffsetDateTime::now_utc();
    let fmt = time::macros::format_description!(
        "[year]-[month]-[day]T[hour]:[minute]:[second].[subsecond digits:3]Z"
    );
    now.format(&fmt)
        .unwrap_or_else(|_| now.unix_timestamp().to_string())
}
