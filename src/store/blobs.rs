//! Blob storage: the `BlobStore` trait and its embedded SQLite backend (4 MiB chunk rows in a file of its own).

use async_trait::async_trait;
use bytes::Bytes;
use sha2::{Digest, Sha256};
use sqlx::SqlitePool;

use super::{StoreError, new_id, now_rfc3339, open_sqlite};

/// Chunk size of the SQLite backend: large enough for throughput, small enough that one write is brief.
pub const CHUNK_BYTES: usize = 4 << 20;

/// A committed blob.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BlobInfo {
    pub id: String,
    pub size_bytes: u64,
    pub sha256: String,
}

/// Where payload bytes live. The SQLite backend is the embedded default; a filesystem or object-store
/// backend implements the same trait for multi-node deployments.
#[async_trait]
pub trait BlobStore: Send + Sync {
    /// Starts a new blob; it is invisible to readers until `finish`.
    async fn create(&self) -> Result<Box<dyn BlobWriter>, StoreError>;
    /// Chunk `seq` (0-based) of a complete blob, or `None` past the end.
    async fn read_chunk(&self, id: &str, seq: u64) -> Result<Option<Bytes>, StoreError>;
    /// Size and hash of a complete blob.
    async fn info(&self, id: &str) -> Result<BlobInfo, StoreError>;
    async fn delete(&self, id: &str) -> Result<(), StoreError>;
    /// Deletes blobs that were never finished (a crash mid-write); returns how many.
    async fn sweep_partial(&self) -> Result<u64, StoreError>;
    /// Ids of all complete blobs (for the orphan sweep).
    async fn list_complete(&self) -> Result<Vec<String>, StoreError>;
    /// One bounded step of giving deleted space back to the filesystem; returns whether more is left.
    /// Backends whose deletes free space by themselves keep this default.
    async fn reclaim_step(&self) -> Result<bool, StoreError> {
        Ok(false)
    }
}

/// Pages (4 KiB) one reclaim step gives back: about 1 MiB, so a step holds the blob database's write
/// lock briefly and needs at most about that much WAL on a full disk.
pub const RECLAIM_PAGES: u32 = 256;

/// An in-progress blob. Bytes are hashed as they arrive; `finish` commits size and sha256 atomically.
#[async_trait]
pub trait BlobWriter: Send {
    fn id(&self) -> &str;
    async fn write(&mut self, data: &[u8]) -> Result<(), StoreError>;
    async fn finish(self: Box<Self>) -> Result<BlobInfo, StoreError>;
    /// Drops what was written. Errors are ignored: the startup sweep removes leftovers anyway.
    async fn abort(self: Box<Self>);
}

/// The embedded backend: `blob` and `blob_chunk` tables in their own database file, so a long payload
/// write never holds the metadata database's write lock.
pub struct SqliteBlobStore {
    db: SqlitePool,
}

impl SqliteBlobStore {
    pub async fn open(path: &str) -> Result<SqliteBlobStore, StoreError> {
        let db = open_sqlite(path, 8).await?;
        sqlx::migrate!("./migrations/blobs").run(&db).await?;
        Ok(SqliteBlobStore { db })
    }
}

#[async_trait]
impl BlobStore for SqliteBlobStore {
    async fn create(&self) -> Result<Box<dyn BlobWriter>, StoreError> {
        let id = new_id("blob");
        sqlx::query("insert into blob (id, state, created_at) values (?, 'partial', ?)")
            .bind(&id)
            .bind(now_rfc3339())
            .execute(&self.db)
            .await
            .map_err(StoreError::classify)?;
        Ok(Box::new(SqliteBlobWriter {
            db: self.db.clone(),
            id,
            buf: Vec::with_capacity(CHUNK_BYTES),
            seq: 0,
            size: 0,
            hasher: Sha256::new(),
        }))
    }

    async fn read_chunk(&self, id: &str, seq: u64) -> Result<Option<Bytes>, StoreError> {
        let row: Option<Vec<u8>> = sqlx::query_scalar(
            "select c.data from blob_chunk c join blob b on b.id = c.blob_id \
             where c.blob_id = ? and c.seq = ? and b.state = 'complete'",
        )
        .bind(id)
        .bind(seq as i64)
        .fetch_optional(&self.db)
        .await?;
        Ok(row.map(Bytes::from))
    }

    async fn info(&self, id: &str) -> Result<BlobInfo, StoreError> {
        let row: Option<(i64, Option<String>)> = sqlx::query_as(
            "select size_bytes, sha256 from blob where id = ? and state = 'complete'",
        )
        .bind(id)
        .fetch_optional(&self.db)
        .await?;
        match row {
            Some((size, Some(sha))) => Ok(BlobInfo {
                id: id.to_string(),
                size_bytes: size as u64,
                sha256: sha,
            }),
            _ => Err(StoreError::not_found("blob", id)),
        }
    }

    async fn delete(&self, id: &str) -> Result<(), StoreError> {
        // Chunks first in their own statement: cascading a multi-GB delete is the same work, but this
        // keeps the intent obvious and works even with foreign keys off.
        sqlx::query("delete from blob_chunk where blob_id = ?")
            .bind(id)
            .execute(&self.db)
            .await?;
        sqlx::query("delete from blob where id = ?")
            .bind(id)
            .execute(&self.db)
            .await?;
        Ok(())
    }

    async fn sweep_partial(&self) -> Result<u64, StoreError> {
        let ids: Vec<String> = sqlx::query_scalar("select id from blob where state = 'partial'")
            .fetch_all(&self.db)
            .await?;
        for id in &ids {
            self.delete(id).await?;
        }
        Ok(ids.len() as u64)
    }

    async fn list_complete(&self) -> Result<Vec<String>, StoreError> {
        Ok(
            sqlx::query_scalar("select id from blob where state = 'complete'")
                .fetch_all(&self.db)
                .await?,
        )
    }

    async fn reclaim_step(&self) -> Result<bool, StoreError> {
        let free: i64 = sqlx::query_scalar("pragma freelist_count")
            .fetch_one(&self.db)
            .await?;
        if free == 0 {
            return Ok(false);
        }
        // A no-op on a file created before auto_vacuum was on; the freelist is then reused instead.
        let sql = format!("pragma incremental_vacuum({RECLAIM_PAGES})");
        sqlx::query(sqlx::AssertSqlSafe(sql))
            .execute(&self.db)
            .await?;
        // The truncation reaches the file only at a checkpoint; TRUNCATE also gives the WAL's own
        // space back, so the next step on a full disk starts from an empty WAL.
        sqlx::query("pragma wal_checkpoint(truncate)")
            .execute(&self.db)
            .await?;
        let left: i64 = sqlx::query_scalar("pragma freelist_count")
            .fetch_one(&self.db)
            .await?;
        Ok(left > 0 && left < free)
    }
}

struct SqliteBlobWriter {
    db: SqlitePool,
    id: String,
    buf: Vec<u8>,
    seq: u64,
    size: u64,
    hasher: Sha256,
}

impl SqliteBlobWriter {
    async fn flush_chunk(&mut self) -> Result<(), StoreError> {
        if self.buf.is_empty() {
            return Ok(());
        }
        sqlx::query("insert into blob_chunk (blob_id, seq, data) values (?, ?, ?)")
            .bind(&self.id)
            .bind(self.seq as i64)
            .bind(std::mem::take(&mut self.buf))
            .execute(&self.db)
            .await
            .map_err(StoreError::classify)?;
        self.buf = Vec::with_capacity(CHUNK_BYTES);
        self.seq += 1;
        Ok(())
    }
}

#[async_trait]
impl BlobWriter for SqliteBlobWriter {
    fn id(&self) -> &str {
        &self.id
    }

    async fn write(&mut self, mut data: &[u8]) -> Result<(), StoreError> {
        self.hasher.update(data);
        self.size += data.len() as u64;
        while !data.is_empty() {
            let room = CHUNK_BYTES - self.buf.len();
            let take = room.min(data.len());
            self.buf.extend_from_slice(&data[..take]);
            data = &data[take..];
            if self.buf.len() == CHUNK_BYTES {
                self.flush_chunk().await?;
            }
        }
        Ok(())
    }

    async fn finish(mut self: Box<Self>) -> Result<BlobInfo, StoreError> {
        self.flush_chunk().await?;
        let sha = hex::encode(std::mem::take(&mut self.hasher).finalize());
        sqlx::query("update blob set state = 'complete', size_bytes = ?, sha256 = ? where id = ?")
            .bind(self.size as i64)
            .bind(&sha)
            .bind(&self.id)
            .execute(&self.db)
            .await
            .map_err(StoreError::classify)?;
        Ok(BlobInfo {
            id: self.id.clone(),
            size_bytes: self.size,
            sha256: sha,
        })
    }

    async fn abort(self: Box<Self>) {
        let _ = sqlx::query("delete from blob_chunk where blob_id = ?")
            .bind(&self.id)
            .execute(&self.db)
            .await;
        let _ = sqlx::query("delete from blob where id = ?")
            .bind(&self.id)
            .execute(&self.db)
            .await;
    }
}

/// A blob store as blocking code reaches it (decoders, encoders on blocking threads): the store and
/// the handle of the runtime its async calls run on, which always travel together.
#[derive(Clone)]
pub struct BlockingBlobs {
    pub store: std::sync::Arc<dyn BlobStore>,
    pub handle: tokio::runtime::Handle,
}

impl BlockingBlobs {
    /// The store, reached through the current runtime; call it from async code, use the result on
    /// a blocking thread.
    pub fn current(store: std::sync::Arc<dyn BlobStore>) -> BlockingBlobs {
        BlockingBlobs {
            store,
            handle: tokio::runtime::Handle::current(),
        }
    }

    /// A reader over the complete blob `id`.
    pub fn reader(&self, id: &str) -> BlobReader {
        BlobReader::new(self.store.clone(), self.handle.clone(), id)
    }
}

/// A blocking `Read + Seek` over a complete blob, for decoders running on blocking threads. It
/// fetches one chunk at a time through the runtime handle, so memory stays at one chunk; a seek
/// outside the chunk in hand fetches the chunk that holds the target (chunks are `CHUNK_BYTES`
/// long, all but the last).
pub struct BlobReader {
    blobs: std::sync::Arc<dyn BlobStore>,
    handle: tokio::runtime::Handle,
    id: String,
    /// The next chunk to fetch.
    seq: u64,
    /// The unread rest of the chunk in hand.
    chunk: Bytes,
    /// Offset of `chunk`'s first byte in the blob.
    pos: u64,
    done: bool,
    /// The blob's size, once a seek from the end asked for it.
    size: Option<u64>,
}

impl BlobReader {
    /// Must be used from a blocking thread (spawn_blocking or rayon), never from an async task.
    pub fn new(
        blobs: std::sync::Arc<dyn BlobStore>,
        handle: tokio::runtime::Handle,
        id: &str,
    ) -> BlobReader {
        BlobReader {
            blobs,
            handle,
            id: id.to_string(),
            seq: 0,
            chunk: Bytes::new(),
            pos: 0,
            done: false,
            size: None,
        }
    }

    fn fetch(&mut self) -> std::io::Result<()> {
        let next = self
            .handle
            .block_on(self.blobs.read_chunk(&self.id, self.seq))
            .map_err(std::io::Error::other)?;
        match next {
            Some(c) => {
                self.seq += 1;
                self.chunk = c;
            }
            None => self.done = true,
        }
        Ok(())
    }
}

impl std::io::Read for BlobReader {
    fn read(&mut self, out: &mut [u8]) -> std::io::Result<usize> {
        while self.chunk.is_empty() {
            if self.done {
                return Ok(0);
            }
            self.fetch()?;
        }
        let n = out.len().min(self.chunk.len());
        out[..n].copy_from_slice(&self.chunk[..n]);
        let _ = self.chunk.split_to(n);
        self.pos += n as u64;
        Ok(n)
    }
}

impl std::io::Seek for BlobReader {
    fn seek(&mut self, to: std::io::SeekFrom) -> std::io::Result<u64> {
        use std::io::SeekFrom;
        let target = match to {
            SeekFrom::Start(n) => Some(n),
            SeekFrom::Current(d) => self.pos.checked_add_signed(d),
            SeekFrom::End(d) => {
                let size = match self.size {
                    Some(s) => s,
                    None => {
                        let info = self
                            .handle
                            .block_on(self.blobs.info(&self.id))
                            .map_err(std::io::Error::other)?;
                        *self.size.insert(info.size_bytes)
                    }
                };
                size.checked_add_signed(d)
            }
        };
        let target = target.ok_or_else(|| {
            std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "seek before the blob's start",
            )
        })?;
        let in_hand = target >= self.pos && target - self.pos < self.chunk.len() as u64;
        if in_hand {
            let _ = self.chunk.split_to((target - self.pos) as usize);
        } else {
            let cb = CHUNK_BYTES as u64;
            self.seq = target / cb;
            self.chunk = Bytes::new();
            self.done = false;
            self.fetch()?;
            let skip = ((target % cb) as usize).min(self.chunk.len());
            let _ = self.chunk.split_to(skip);
        }
        self.pos = target;
        Ok(target)
    }
}

/// A blocking `Write` into a blob writer, for encoders running on blocking threads.
pub struct BlobSink {
    writer: Option<Box<dyn BlobWriter>>,
    handle: tokio::runtime::Handle,
    /// A full-disk failure seen by `write`: `io::Write` can only carry it as text, and callers must
    /// still report `InsufficientStorage` rather than an encoding error.
    full: Option<String>,
}

impl BlobSink {
    pub fn new(writer: Box<dyn BlobWriter>, handle: tokio::runtime::Handle) -> BlobSink {
        BlobSink {
            writer: Some(writer),
            handle,
            full: None,
        }
    }

    /// The id of the blob being written.
    pub fn blob_id(&self) -> Option<String> {
        self.writer.as_ref().map(|w| w.id().to_string())
    }

    /// Turns an I/O error of an encoder writing into this sink back into the store's error.
    pub fn store_error(&mut self, e: &std::io::Error) -> StoreError {
        match self.full.take() {
            Some(m) => StoreError::InsufficientStorage(m),
            None => StoreError::Corrupt(format!("encoding failed: {e}")),
        }
    }

    /// Commits the blob.
    pub fn finish(mut self) -> Result<BlobInfo, StoreError> {
        match self.writer.take() {
            Some(w) => self.handle.block_on(w.finish()),
            None => Err(StoreError::Corrupt("blob sink already finished".into())),
        }
    }

    pub fn abort(mut self) {
        if let Some(w) = self.writer.take() {
            self.handle.block_on(w.abort());
        }
    }
}

impl std::io::Write for BlobSink {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let w = self
            .writer
            .as_mut()
            .ok_or_else(|| std::io::Error::other("blob sink finished"))?;
        match self.handle.block_on(w.write(buf)) {
            Ok(()) => Ok(buf.len()),
            Err(StoreError::InsufficientStorage(m)) => {
                self.full = Some(m.clone());
                Err(std::io::Error::new(std::io::ErrorKind::StorageFull, m))
            }
            Err(e) => Err(std::io::Error::other(e)),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}
