//! The scheduler: claims queued jobs atomically, runs them on the shared rayon pool from
//! `spawn_blocking` (the tokio runtime never computes), reports progress, honours cancel and wall-time
//! limits, isolates panics, and stores results.

use std::collections::HashMap;
use std::io::BufWriter;
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::{Notify, Semaphore, watch};

use crate::algo::Progress;
use crate::code::{Code, ErrorCode};
use crate::io::{self, Format};
use crate::jobs::tiled::{self, Rule};
use crate::jobs::{EncodedCloud, JobError, JobOutput, JobSpec, LoadedInputs};
use crate::store::blobs::{BlobSink, BlockingBlobs};
use crate::store::images::{self, ImageRecord};
use crate::store::jobs::{self as jobstore, ErrorInfo, JobRecord, JobStatus, NewArtifact};
use crate::store::{Store, StoreError, clouds};

use crate::cloud::stats::CloudStats;
pub use crate::codec::lower_thread_priority;
use crate::codec::{StoredSource, cloud_row, load_cloud};

/// The least time between two `progress` events of one job in the same stage.
pub const PROGRESS_EVENT_EVERY: Duration = Duration::from_secs(1);

/// How many times a job may be started before an interruption fails it.
pub const MAX_ATTEMPTS: u32 = 3;

/// Scheduler settings.
#[derive(Debug, Clone)]
pub struct WorkerConfig {
    pub workers: usize,
    /// Most points a job loads into memory (`POINTD_MAX_JOB_POINTS`).
    pub max_points: u64,
    /// Inputs of tileable jobs above this many points run tiled (`POINTD_TILE_POINTS`).
    pub tile_points: u64,
    /// Tiled jobs' scratch directories, one per job id (kept across a restart, for resuming).
    pub scratch: std::path::PathBuf,
    /// Points a tiled job gathers in memory per decode pass when its spill would not fit on disk.
    pub gather_points: u64,
    pub max_job_wall: Duration,
    /// Most jobs of one tenant running at once (`--quota-running-jobs`; `u64::MAX`: no limit).
    pub tenant_max_running: u64,
}

/// The live state of one running job, shared between the algorithm (as `Progress`) and the scheduler.
pub struct JobControl {
    canceled: AtomicBool,
    timed_out: AtomicBool,
    progress: Mutex<(f64, String)>,
}

impl JobControl {
    fn new() -> JobControl {
        JobControl {
            canceled: AtomicBool::new(false),
            timed_out: AtomicBool::new(false),
            progress: Mutex::new((0.0, "starting".into())),
        }
    }

    pub fn cancel(&self) {
        self.canceled.store(true, Ordering::Relaxed);
    }

    fn snapshot(&self) -> (f64, String) {
        match self.progress.lock() {
            Ok(p) => p.clone(),
            Err(p) => p.into_inner().clone(),
        }
    }
}

impl Progress for JobControl {
    fn report(&self, fraction: f64, stage: &str) {
        let f = if fraction.is_finite() {
            fraction.clamp(0.0, 1.0)
        } else {
            0.0
        };
        let mut p = match self.progress.lock() {
            Ok(p) => p,
            Err(p) => p.into_inner(),
        };
        p.0 = f;
        if p.1 != stage {
            p.1 = stage.to_string();
        }
    }

    fn is_canceled(&self) -> bool {
        self.canceled.load(Ordering::Relaxed) || self.timed_out.load(Ordering::Relaxed)
    }
}

/// Runs jobs. Cheap to clone; every clone shares state.
#[derive(Clone)]
pub struct Scheduler {
    store: Store,
    pool: Arc<rayon::ThreadPool>,
    cfg: WorkerConfig,
    wake: Arc<Notify>,
    running: Arc<Mutex<HashMap<String, Arc<JobControl>>>>,
    /// Bumped whenever a job reaches a terminal state; long-polls wait on it.
    finished: Arc<watch::Sender<u64>>,
}

impl Scheduler {
    pub fn new(store: Store, pool: Arc<rayon::ThreadPool>, cfg: WorkerConfig) -> Scheduler {
        Scheduler {
            store,
            pool,
            cfg,
            wake: Arc::new(Notify::new()),
            running: Arc::new(Mutex::new(HashMap::new())),
            finished: Arc::new(watch::channel(0).0),
        }
    }

    /// Wakes the claim loop (call after an enqueue).
    pub fn wake(&self) {
        self.wake.notify_one();
    }

    /// A receiver that changes whenever any job finishes.
    pub fn subscribe(&self) -> watch::Receiver<u64> {
        self.finished.subscribe()
    }

    fn notify_finished(&self) {
        self.finished.send_modify(|n| *n = n.wrapping_add(1));
    }

    /// Flips the cancel flag of a running job, if this process runs it.
    pub fn cancel_running(&self, id: &str) {
        if let Some(c) = self.lock_running().get(id) {
            c.cancel();
        }
    }

    /// Jobs running in this process now.
    pub fn running_count(&self) -> usize {
        self.lock_running().len()
    }

    /// Called after a queued job was canceled in the database, so waiters see it at once.
    pub fn job_changed(&self) {
        self.notify_finished();
    }

    fn lock_running(&self) -> std::sync::MutexGuard<'_, HashMap<String, Arc<JobControl>>> {
        match self.running.lock() {
            Ok(g) => g,
            Err(g) => g.into_inner(),
        }
    }

    /// The claim loop. Runs until `shutdown` flips; in-flight jobs finish or are re-run after restart.
    pub async fn run(self, mut shutdown: watch::Receiver<bool>) {
        let slots = Arc::new(Semaphore::new(self.cfg.workers.max(1)));
        // Recovery that found no space at startup runs here first: claiming before it would let it
        // re-queue a job this process is running.
        while self.store.space.recovery_pending.load(Ordering::Relaxed) {
            if self.try_recover().await {
                break;
            }
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_secs(1)) => {}
                _ = shutdown.changed() => return,
            }
        }
        self.sweep_scratch().await;
        loop {
            if *shutdown.borrow() {
                return;
            }
            let permit = tokio::select! {
                p = slots.clone().acquire_owned() => match p { Ok(p) => p, Err(_) => return },
                _ = shutdown.changed() => return,
            };
            // On a full disk nothing is claimed; a job whose estimated output would cross the
            // watermark stays queued while smaller ones run.
            let budget = self.store.space.budget();
            let claimed = if self.store.space.is_full() {
                Ok(None)
            } else {
                jobstore::claim_next_within(&self.store.db, budget, self.cfg.tenant_max_running)
                    .await
            };
            match claimed {
                Ok(Some(job)) => {
                    self.store.events_changed();
                    let me = self.clone();
                    tokio::spawn(async move {
                        me.execute(job).await;
                        drop(permit);
                    });
                }
                Ok(None) => {
                    drop(permit);
                    tokio::select! {
                        _ = self.wake.notified() => {}
                        // A periodic look also picks up jobs enqueued by another process on the same database.
                        _ = tokio::time::sleep(Duration::from_secs(2)) => {}
                        _ = shutdown.changed() => return,
                    }
                }
                Err(e) => {
                    drop(permit);
                    tracing::error!(error = %e, "claiming a job failed; retrying");
                    tokio::time::sleep(Duration::from_millis(500)).await;
                }
            }
        }
    }

    /// Re-queues jobs a previous stop interrupted; on a full disk marks recovery pending (the jobs stay
    /// `running` in the database, so none is lost) and returns false.
    pub async fn try_recover(&self) -> bool {
        let store = &self.store;
        match store
            .critical(|| jobstore::recover_interrupted(&store.db, MAX_ATTEMPTS))
            .await
        {
            Ok((requeued, failed)) => {
                store.space.recovery_pending.store(false, Ordering::Relaxed);
                if requeued + failed > 0 {
                    tracing::warn!(
                        requeued,
                        failed,
                        "recovered jobs interrupted by a previous stop"
                    );
                }
                true
            }
            Err(e) => {
                let first = !store.space.recovery_pending.swap(true, Ordering::Relaxed);
                if first {
                    tracing::warn!(error = %e, "recovering interrupted jobs failed; retrying until it commits");
                }
                false
            }
        }
    }

    /// Removes tiled jobs' scratch directories left by a crash whose job will not resume (finished,
    /// deleted, or failed for good); those of queued jobs stay, so their tiles are reused.
    async fn sweep_scratch(&self) {
        let Ok(mut dirs) = tokio::fs::read_dir(&self.cfg.scratch).await else {
            return;
        };
        while let Ok(Some(d)) = dirs.next_entry().await {
            let id = d.file_name().to_string_lossy().into_owned();
            let live = matches!(
                jobstore::get_any(&self.store.db, &id).await,
                Ok(j) if matches!(j.status, JobStatus::Queued | JobStatus::Running)
            );
            if !live {
                let _ = tokio::fs::remove_dir_all(d.path()).await;
            }
        }
    }

    /// Records a job's failure or cancel. On a full disk it releases the reserve and, failing that,
    /// waits for space: the row stays `running` meanwhile, and a restart re-queues it.
    async fn record_outcome(&self, id: &str, status: JobStatus, info: &ErrorInfo) {
        let store = &self.store;
        for attempt in 0u32.. {
            match store
                .critical(|| jobstore::finish_unsuccessfully(&store.db, id, status, info))
                .await
            {
                Ok(()) => {
                    store.events_changed();
                    return;
                }
                Err(e) if e.is_storage() && attempt < 600 => {
                    if attempt == 0 {
                        tracing::warn!(job = %id, "no space to record the job's outcome; waiting");
                    }
                    tokio::time::sleep(Duration::from_secs(1)).await;
                }
                Err(e) => {
                    tracing::error!(job = %id, error = %e, "recording the job's outcome failed");
                    return;
                }
            }
        }
    }

    async fn execute(&self, job: JobRecord) {
        let id = job.id.clone();
        let control = Arc::new(JobControl::new());
        if job.cancel_requested {
            control.cancel();
        }
        self.lock_running().insert(id.clone(), control.clone());
        let flusher = self.spawn_progress_flusher(&id, control.clone());
        let outcome = self.execute_inner(&job, control.clone()).await;
        flusher.abort();
        self.lock_running().remove(&id);
        let res = match outcome {
            Ok(()) => None,
            Err(JobError::Canceled) if control.timed_out.load(Ordering::Relaxed) => {
                let e = ErrorInfo {
                    code: Code::Timeout.name().into(),
                    message: format!(
                        "the job ran longer than the limit of {} s",
                        self.cfg.max_job_wall.as_secs()
                    ),
                    details: None,
                };
                Some((JobStatus::Failed, e))
            }
            Err(JobError::Canceled) => {
                let e = ErrorInfo {
                    code: Code::Canceled.name().into(),
                    message: "canceled by request while running".into(),
                    details: None,
                };
                Some((JobStatus::Canceled, e))
            }
            Err(e) => {
                let info = ErrorInfo {
                    code: e.code().name().into(),
                    message: e.to_string(),
                    details: e.details(),
                };
                Some((JobStatus::Failed, info))
            }
        };
        if let Some((status, info)) = res {
            self.record_outcome(&id, status, &info).await;
        }
        self.notify_finished();
    }

    fn spawn_progress_flusher(
        &self,
        id: &str,
        control: Arc<JobControl>,
    ) -> tokio::task::JoinHandle<()> {
        let store = self.store.clone();
        let db = self.store.db.clone();
        let id = id.to_string();
        let wall = self.cfg.max_job_wall;
        tokio::spawn(async move {
            let started = tokio::time::Instant::now();
            let mut last = (f64::NAN, String::new());
            let mut last_event: Option<(tokio::time::Instant, (f64, String))> = None;
            let mut tick = tokio::time::interval(Duration::from_millis(250));
            loop {
                tick.tick().await;
                if started.elapsed() > wall {
                    control.timed_out.store(true, Ordering::Relaxed);
                }
                let now = control.snapshot();
                // Events are coalesced to one per PROGRESS_EVENT_EVERY within a stage, so a fast
                // loop cannot flood the streams or push other events out of the log; the last
                // value of a burst still goes out once that interval has passed.
                let event = last_event.as_ref().is_none_or(|(at, seen)| {
                    *seen != now && (seen.1 != now.1 || at.elapsed() >= PROGRESS_EVENT_EVERY)
                });
                if now != last || event {
                    if jobstore::set_progress(&db, &id, now.0, &now.1, event)
                        .await
                        .is_ok()
                        && event
                    {
                        last_event = Some((tokio::time::Instant::now(), now.clone()));
                        store.events_changed();
                    }
                    last = now;
                }
                // Cancels requested through another process show up only in the database.
                if let Ok(j) = jobstore::get_any(&db, &id).await
                    && j.cancel_requested
                {
                    control.cancel();
                }
            }
        })
    }

    async fn execute_inner(
        &self,
        job: &JobRecord,
        control: Arc<JobControl>,
    ) -> Result<(), JobError> {
        let spec = JobSpec::parse(&job.kind, &job.params)?;
        spec.check_limits(self.cfg.max_points)?;
        let mut artifacts = Vec::new();
        for r in spec.artifact_inputs() {
            let bytes = self.read_artifact(&job.tenant, &r.job, &r.name).await?;
            artifacts.push((r, bytes));
        }
        let mut sources = Vec::new();
        for (cloud_id, role) in job.inputs.roles().into_iter().chain(spec.extra_inputs()) {
            let rec = clouds::get(&self.store.db, &job.tenant, &cloud_id)
                .await
                .map_err(|e| store_failure("loading the inputs", e))?;
            sources.push((role, rec));
        }
        let mut image_sources = Vec::new();
        for (role, image_id) in job.inputs.image_roles() {
            let rec = images::get(&self.store.db, &job.tenant, &image_id)
                .await
                .map_err(|e| store_failure("loading the inputs", e))?;
            image_sources.push((role, rec));
        }
        let blobs = BlockingBlobs::current(self.store.blobs.clone());
        let pool = self.pool.clone();
        let max_points = self.cfg.max_points;
        let ctl = control.clone();
        let rule = Rule::of(&spec);
        let tile = rule.clone().and_then(|rule| {
            // The tiled input first, then those each tile also gets.
            let recs: Vec<_> = rule.pick(&sources)?.into_iter().cloned().collect();
            // Above the tile size, or above what a job may hold: a kind that tiles never needs
            // the whole cloud in memory.
            let limit = self.cfg.tile_points.min(max_points);
            let large = recs.iter().any(|r| r.point_count > limit);
            (large && recs[0].bounds.is_some()).then_some((rule, recs))
        });
        if let Some((rule, recs)) = tile {
            let settings = tiled::Settings {
                tile_points: self.cfg.tile_points.min(max_points),
                dir: self.cfg.scratch.join(&job.id),
                free_bytes: crate::store::space::statvfs(
                    self.cfg.scratch.parent().unwrap_or(&self.cfg.scratch),
                )
                .map(|(free, _)| free),
                gather_points: self.cfg.gather_points,
                strategy: tiled::Strategy::Auto,
            };
            let dir = settings.dir.clone();
            let done = tokio::task::spawn_blocking(move || {
                lower_thread_priority();
                run_guarded(&pool, || {
                    let stored: Vec<StoredSource> = recs
                        .iter()
                        .map(|rec| StoredSource { blobs: &blobs, rec })
                        .collect();
                    let others: Vec<&dyn tiled::Source> = stored[1..]
                        .iter()
                        .map(|s| s as &dyn tiled::Source)
                        .collect();
                    tiled::run(&rule, &stored[0], &others, &settings, &*ctl)
                })
            })
            .await
            .map_err(|_| JobError::internal("the job failed with an internal error"));
            let res = match done {
                Ok(Ok(t)) => {
                    control.report(1.0, "storing results");
                    let out = JobOutput {
                        summary: t.summary,
                        artifacts: t.artifacts,
                        ..Default::default()
                    };
                    let encoded = EncodedCloud {
                        suffix: t.suffix.into(),
                        path: t.path,
                        format: Format::Ply,
                        stats: t.stats,
                    };
                    match control.check() {
                        Ok(()) => self.store_output(job, out, vec![encoded]).await,
                        Err(e) => Err(e.into()),
                    }
                }
                Ok(Err(e)) | Err(e) => Err(e),
            };
            // Kept only while the job may resume: a crash leaves it, an outcome removes it.
            let _ = tokio::fs::remove_dir_all(&dir).await;
            return res;
        }
        let computed = tokio::task::spawn_blocking(move || {
            lower_thread_priority();
            let mut inputs = LoadedInputs {
                artifacts,
                ..Default::default()
            };
            for (role, rec) in &sources {
                ctl.report(0.0, "loading inputs");
                if rec.point_count > max_points {
                    return Err(JobError::Failed {
                        code: Code::PayloadTooLarge,
                        message: format!(
                            "input {role} (cloud {}) has {} points, over the {max_points} a job holds in memory (POINTD_MAX_JOB_POINTS); this job kind does not run tiled (see docs/large-clouds.md)",
                            rec.id, rec.point_count
                        ),
                    });
                }
                let cloud = load_cloud(&blobs, rec, max_points)?;
                match role.as_str() {
                    "cloud" => inputs.cloud = Some(cloud),
                    "reference" => inputs.reference = Some(cloud),
                    r if r.starts_with("epoch") => inputs.epochs.push(cloud),
                    _ => inputs.extra.push((role.clone(), cloud)),
                }
            }
            for (role, rec) in &image_sources {
                ctl.report(0.0, "loading inputs");
                let image = load_image(&blobs, rec, max_points)?;
                inputs.images.insert(role.to_string(), image);
            }
            ctl.check()?;
            run_guarded(&pool, || spec.run(inputs, &*ctl))
        })
        .await
        .map_err(|_| JobError::Failed {
            code: Code::Internal,
            message: "the job failed with an internal error".into(),
        })??;
        control.check()?;
        control.report(1.0, "storing results");
        let mut computed = computed;
        if rule.is_some() {
            computed.summary["tiles"] = serde_json::json!(1);
        }
        self.store_output(job, computed, Vec::new()).await
    }

    /// The whole bytes of an artifact of an earlier job.
    async fn read_artifact(
        &self,
        tenant: &str,
        job: &str,
        name: &str,
    ) -> Result<Vec<u8>, JobError> {
        let a = jobstore::artifact(&self.store.db, tenant, job, name)
            .await
            .map_err(|e| store_failure("loading an artifact input", e))?;
        let mut bytes = Vec::with_capacity(usize::try_from(a.size_bytes).unwrap_or(0));
        let mut seq = 0;
        while let Some(chunk) = self
            .store
            .blobs
            .read_chunk(&a.blob_id, seq)
            .await
            .map_err(|e| store_failure("reading an artifact input", e))?
        {
            bytes.extend_from_slice(&chunk);
            seq += 1;
        }
        Ok(bytes)
    }

    async fn store_output(
        &self,
        job: &JobRecord,
        mut out: JobOutput,
        encoded: Vec<EncodedCloud>,
    ) -> Result<(), JobError> {
        let summary = std::mem::take(&mut out.summary);
        let base = job.name.clone().unwrap_or_else(|| job.kind.clone());
        let blobs = BlockingBlobs::current(self.store.blobs.clone());
        let job_id = job.id.clone();
        let tenant = job.tenant.clone();
        // Every blob this job creates, finished or not, so a failure leaves none of its output behind.
        let created = Arc::new(Mutex::new(Vec::<String>::new()));
        let track = created.clone();
        let written = tokio::task::spawn_blocking(move || -> Result<_, StoreError> {
            lower_thread_priority();
            let mut new_clouds = Vec::new();
            let mut ids = Vec::new();
            let res = (|| -> Result<Vec<NewArtifact>, StoreError> {
                for oc in &out.clouds {
                    let info =
                        write_blob(&blobs, &mut ids, |w| io::encode(Format::Ply, &oc.cloud, w))?;
                    new_clouds.push(cloud_row(
                        &CloudStats::of(&oc.cloud),
                        &info,
                        format!("{base}-{}", oc.suffix),
                        Format::Ply,
                        Some(job_id.clone()),
                        &tenant,
                    ));
                }
                for ec in &encoded {
                    let info = write_blob(&blobs, &mut ids, |w| {
                        let mut f = std::fs::File::open(&ec.path)?;
                        std::io::copy(&mut f, w).map(|_| ())
                    })?;
                    new_clouds.push(cloud_row(
                        &ec.stats,
                        &info,
                        format!("{base}-{}", ec.suffix),
                        ec.format,
                        Some(job_id.clone()),
                        &tenant,
                    ));
                }
                let mut arts = Vec::new();
                for a in &out.artifacts {
                    let info =
                        write_blob(&blobs, &mut ids, |w| std::io::Write::write_all(w, &a.bytes))?;
                    arts.push(NewArtifact {
                        name: a.name.clone(),
                        media_type: a.media_type.clone(),
                        size_bytes: info.size_bytes,
                        sha256: info.sha256,
                        blob_id: info.id,
                    });
                }
                Ok(arts)
            })();
            track.lock().unwrap_or_else(|p| p.into_inner()).extend(ids);
            res.map(|arts| (new_clouds, arts))
        })
        .await;
        let committed = match written {
            Err(_) => Err(JobError::Failed {
                code: Code::Internal,
                message: "storing the results failed".into(),
            }),
            Ok(Err(e)) => Err(store_failure("storing the results", e)),
            Ok(Ok((new_clouds, artifacts))) => {
                jobstore::succeed(&self.store.db, &job.id, summary, &new_clouds, &artifacts)
                    .await
                    .map(|_| self.store.events_changed())
                    .map_err(|e| store_failure("committing the results", e))
            }
        };
        if committed.is_err() {
            let ids = std::mem::take(&mut *created.lock().unwrap_or_else(|p| p.into_inner()));
            for id in ids {
                if let Err(e) = self.store.delete_blob(&id).await {
                    // Unreferenced, so the sweep at the next start removes it.
                    tracing::warn!(job = %job.id, blob = %id, error = %e, "removing a partial result failed");
                }
            }
        }
        committed
    }
}

/// Writes one blob through `fill` on a blocking thread, recording its id in `ids` before the first
/// byte so the caller can remove it if anything later fails.
fn write_blob(
    blobs: &BlockingBlobs,
    ids: &mut Vec<String>,
    fill: impl FnOnce(&mut dyn std::io::Write) -> std::io::Result<()>,
) -> Result<crate::store::BlobInfo, StoreError> {
    let w = blobs.handle.block_on(blobs.store.create())?;
    ids.push(w.id().to_string());
    let mut out = BufWriter::with_capacity(1 << 20, BlobSink::new(w, blobs.handle.clone()));
    let res = fill(&mut out).and_then(|_| std::io::Write::flush(&mut out));
    let (mut sink, res) = match out.into_inner() {
        Ok(sink) => (sink, res),
        Err(e) => {
            let (err, writer) = e.into_parts();
            (writer.into_parts().0, Err(err))
        }
    };
    match res {
        Ok(()) => sink.finish(),
        Err(e) => Err(sink.store_error(&e)),
    }
}

fn store_failure(what: &str, e: StoreError) -> JobError {
    match e {
        StoreError::NotFound { what: w, id } => {
            JobError::InvalidInput(format!("{w} {id} no longer exists"))
        }
        StoreError::InsufficientStorage(m) => JobError::Failed {
            code: Code::InsufficientStorage,
            message: format!("{what}: {m}"),
        },
        other => {
            tracing::error!(error = %other, "{what} failed");
            JobError::Failed {
                code: Code::Internal,
                message: format!("{what} failed with an internal error"),
            }
        }
    }
}

/// Runs `f` on the pool, turning a panic into an `internal` failure of this job alone.
pub fn run_guarded<T: Send>(
    pool: &rayon::ThreadPool,
    f: impl FnOnce() -> Result<T, JobError> + Send,
) -> Result<T, JobError> {
    match pool.install(|| std::panic::catch_unwind(AssertUnwindSafe(f))) {
        Ok(r) => r,
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            tracing::error!(panic = %what, "a job panicked");
            Err(JobError::Failed {
                code: Code::Internal,
                message: "the job failed with an internal error".into(),
            })
        }
    }
}

/// Decodes a stored image from its blob (read whole: images are decoded from memory). Runs on a
/// blocking thread.
pub fn load_image(
    blobs: &BlockingBlobs,
    rec: &ImageRecord,
    max_pixels: u64,
) -> Result<crate::cloud::image::Image, JobError> {
    let mut bytes = Vec::with_capacity(usize::try_from(rec.size_bytes).unwrap_or(0));
    std::io::Read::read_to_end(&mut blobs.reader(&rec.blob_id), &mut bytes).map_err(|e| {
        JobError::Failed {
            code: Code::Internal,
            message: format!("reading image {} failed: {e}", rec.id),
        }
    })?;
    io::image::decode(&bytes, max_pixels)
        .map(|(_, img)| img)
        .map_err(|e| JobError::InvalidInput(format!("image {} could not be decoded: {e}", rec.id)))
}
