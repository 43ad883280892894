//! Free space of the data directory: the low-space watermark, one reserve file per database, and the
//! degraded ("full") state that write paths consult before they store anything. std, libc and tokio only.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use serde::Serialize;
use utoipa::ToSchema;

use super::StoreError;

/// Bumped whenever SQLite reports a full disk anywhere in the process, so the housekeeping loop can
/// release the reserve at once even when the failing write was not one of the critical ones.
static DISK_FULL_EVENTS: AtomicU64 = AtomicU64::new(0);

pub(super) fn note_disk_full() {
    DISK_FULL_EVENTS.fetch_add(1, Ordering::Relaxed);
}

/// Watermark and reserve sizes; `None` picks the default for the filesystem's size.
#[derive(Debug, Clone, Copy, Default)]
pub struct SpaceConfig {
    pub min_free_bytes: Option<u64>,
    pub reserve_bytes: Option<u64>,
}

/// The watermark when none is configured: 5% of the filesystem, at most 256 MiB. A fixed 256 MiB would
/// mark a small volume full from the first byte; 5% of a big one would hold back tens of gigabytes.
pub fn default_min_free(total: u64) -> u64 {
    (total / 20).min(256 << 20)
}

/// The reserve per database when none is configured: 2% of the filesystem, between 1 and 8 MiB. A
/// delete, a job-failure update and a vacuum step each need well under a megabyte of WAL.
pub fn default_reserve(total: u64) -> u64 {
    (total / 50).clamp(1 << 20, 8 << 20)
}

/// What `/v1/health` reports about storage.
#[derive(Debug, Clone, Serialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub struct StorageHealth {
    /// `ok`, or `full`: free space is under the watermark (or a write hit a full disk) and writes answer
    /// 507 until space returns; reads, downloads, lists and deletes still work.
    pub status: String,
    /// Bytes available to the service on the data directory's filesystem.
    pub free_bytes: u64,
    pub total_bytes: u64,
    /// The low-space watermark (POINTD_MIN_FREE_BYTES).
    pub min_free_bytes: u64,
    /// Bytes held in reserve files now (released on a full-disk write failure, re-created when space returns).
    pub reserve_bytes: u64,
    /// Interrupted jobs still waiting for space to be re-queued.
    pub recovery_pending: bool,
}

/// Free-space state of one data directory. Cheap to query: one `statvfs` per call.
pub struct Space {
    dir: PathBuf,
    min_free: u64,
    reserve_each: u64,
    reserves: Vec<PathBuf>,
    full: AtomicBool,
    free: AtomicU64,
    total: AtomicU64,
    seen_events: AtomicU64,
    pub(crate) recovery_pending: AtomicBool,
    /// Every tenant's stored bytes, refreshed by the housekeeping loop (`u64::MAX`: not yet read),
    /// so that health can report it from memory.
    pub used_bytes: AtomicU64,
    /// Notified after deletes, so reclaiming freed pages starts without waiting for the next tick.
    pub freed: tokio::sync::Notify,
}

impl Space {
    /// `databases` are the file names whose reserves live beside them (`NAME.reserve`).
    pub fn new(dir: &Path, databases: &[&str], cfg: SpaceConfig) -> Space {
        let (_, total) = statvfs(dir).unwrap_or((u64::MAX, u64::MAX));
        Space {
            dir: dir.to_path_buf(),
            min_free: cfg
                .min_free_bytes
                .unwrap_or_else(|| default_min_free(total)),
            reserve_each: cfg.reserve_bytes.unwrap_or_else(|| default_reserve(total)),
            reserves: databases
                .iter()
                .map(|d| dir.join(format!("{d}.reserve")))
                .collect(),
            full: AtomicBool::new(false),
            free: AtomicU64::new(0),
            total: AtomicU64::new(total),
            seen_events: AtomicU64::new(DISK_FULL_EVENTS.load(Ordering::Relaxed)),
            recovery_pending: AtomicBool::new(false),
            used_bytes: AtomicU64::new(u64::MAX),
            freed: tokio::sync::Notify::new(),
        }
    }

    pub fn min_free_bytes(&self) -> u64 {
        self.min_free
    }

    /// Measures free space; falls into the full state (never out of it: only `tick` leaves it).
    pub fn measure(&self) -> u64 {
        let free = match statvfs(&self.dir) {
            Some((free, total)) => {
                self.total.store(total, Ordering::Relaxed);
                free
            }
            // Unknown: assume plenty rather than refusing every write on a platform without statvfs.
            None => u64::MAX,
        };
        self.free.store(free, Ordering::Relaxed);
        if free < self.min_free {
            self.enter_full();
        }
        free
    }

    pub fn is_full(&self) -> bool {
        self.full.load(Ordering::Relaxed)
    }

    fn enter_full(&self) {
        if !self.full.swap(true, Ordering::Relaxed) {
            tracing::warn!(
                free = self.free.load(Ordering::Relaxed),
                min_free = self.min_free,
                "storage full: writes answer 507 until space returns"
            );
        }
    }

    /// 507 unless `need` more bytes can be stored without crossing the watermark.
    pub fn check_write(&self, need: u64) -> Result<(), StoreError> {
        let free = self.measure();
        if self.is_full() || free.saturating_sub(need) < self.min_free {
            return Err(StoreError::InsufficientStorage(format!(
                "{free} bytes free on the data directory; writing {need} more would cross the \
                 low-space watermark of {} bytes (POINTD_MIN_FREE_BYTES)",
                self.min_free
            )));
        }
        Ok(())
    }

    /// Bytes a job's output may take without crossing the watermark (0 when full). Space a released
    /// reserve must get back is not available: right after a failed job's partial output is removed,
    /// free space briefly includes the released reserve, and a held job must not be claimed on it.
    pub fn budget(&self) -> u64 {
        let free = self.measure();
        if self.is_full() {
            0
        } else {
            free.saturating_sub(self.min_free.saturating_add(self.missing_reserve()))
        }
    }

    /// Deletes the reserve files so that deletes, failure updates and recovery can commit on a full
    /// disk. Returns whether anything was released (a caller retries its write only then).
    pub fn release_reserve(&self) -> bool {
        self.enter_full();
        let mut released = false;
        for r in &self.reserves {
            match std::fs::remove_file(r) {
                Ok(()) => released = true,
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => {
                    tracing::warn!(error = %e, path = %r.display(), "releasing a reserve failed")
                }
            }
        }
        if released {
            tracing::warn!("disk full: released the storage reserve");
        }
        released
    }

    fn reserve_held(&self) -> u64 {
        self.reserves
            .iter()
            .filter_map(|r| std::fs::metadata(r).ok())
            .map(|m| m.len().min(self.reserve_each))
            .sum()
    }

    /// One housekeeping step (blocking file I/O: run it off the async threads). Releases the reserve
    /// after a full-disk failure elsewhere; when free space covers the watermark plus the missing
    /// reserves, re-creates them and leaves the full state.
    pub fn tick(&self) {
        let free = self.measure();
        let events = DISK_FULL_EVENTS.load(Ordering::Relaxed);
        if self.seen_events.swap(events, Ordering::Relaxed) != events && free < self.min_free {
            self.release_reserve();
            return;
        }
        let missing = self.missing_reserve();
        if free < self.min_free.saturating_add(missing) {
            if missing > 0 {
                self.enter_full();
            }
            return;
        }
        for r in &self.reserves {
            if !reserve_complete(r, self.reserve_each)
                && let Err(e) = write_reserve(r, self.reserve_each)
            {
                tracing::warn!(error = %e, path = %r.display(), "creating a reserve failed");
                let _ = std::fs::remove_file(r);
                self.enter_full();
                return;
            }
        }
        if self.full.swap(false, Ordering::Relaxed) {
            tracing::info!(free, "storage space returned: writes accepted again");
        }
    }

    /// Releases the reserve before the databases open when space is short, so opening, WAL recovery,
    /// the orphan sweep and job recovery have room.
    pub fn prepare_start(&self) {
        let free = self.measure();
        if free < self.min_free {
            self.release_reserve();
        } else if free < self.min_free.saturating_add(self.missing_reserve()) {
            // Starts as full, as `tick` would judge it, rather than `ok` until the first tick.
            self.enter_full();
        }
    }

    fn missing_reserve(&self) -> u64 {
        self.reserves
            .iter()
            .filter(|r| !reserve_complete(r, self.reserve_each))
            .count() as u64
            * self.reserve_each
    }

    pub fn health(&self) -> StorageHealth {
        // One statvfs, so `freeBytes` is current rather than the last write path's reading.
        self.measure();
        StorageHealth {
            status: if self.is_full() { "full" } else { "ok" }.into(),
            free_bytes: self.free.load(Ordering::Relaxed),
            total_bytes: self.total.load(Ordering::Relaxed),
            min_free_bytes: self.min_free,
            reserve_bytes: self.reserve_held(),
            recovery_pending: self.recovery_pending.load(Ordering::Relaxed),
        }
    }
}

fn reserve_complete(path: &Path, size: u64) -> bool {
    std::fs::metadata(path).is_ok_and(|m| m.len() >= size)
}

/// Writes real bytes (not a sparse `set_len`, which reserves nothing), in a pattern that does not
/// compress, so a compressing filesystem holds the full size too.
fn write_reserve(path: &Path, size: u64) -> std::io::Result<()> {
    use std::io::Write;
    let mut f = std::fs::File::create(path)?;
    let mut block = vec![0u8; 1 << 20];
    let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
    for b in block.iter_mut() {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        *b = x as u8;
    }
    let mut left = size;
    while left > 0 {
        let n = left.min(block.len() as u64) as usize;
        f.write_all(&block[..n])?;
        left -= n as u64;
    }
    f.sync_all()
}

/// (bytes available to unprivileged users, total bytes) of the filesystem holding `dir`.
#[cfg(unix)]
#[allow(clippy::unnecessary_cast)] // the field types differ between platforms
pub fn statvfs(dir: &Path) -> Option<(u64, u64)> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
    let mut st = std::mem::MaybeUninit::<libc::statvfs>::uninit();
    // SAFETY: `c` is a valid NUL-terminated path and `st` a writable statvfs; it is read only on success.
    let rc = unsafe { libc::statvfs(c.as_ptr(), st.as_mut_ptr()) };
    if rc != 0 {
        return None;
    }
    // SAFETY: statvfs returned 0, so it filled `st`.
    let st = unsafe { st.assume_init() };
    let frsize = st.f_frsize as u64;
    Some((
        (st.f_bavail as u64).saturating_mul(frsize),
        (st.f_blocks as u64).saturating_mul(frsize),
    ))
}

#[cfg(not(unix))]
pub fn statvfs(_dir: &Path) -> Option<(u64, u64)> {
    None
}
