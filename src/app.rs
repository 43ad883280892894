//! Wiring: opens the stores (running migrations), recovers interrupted jobs, sweeps orphaned blobs,
//! builds the rayon pool and scheduler, serves the router, and shuts down gracefully.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use tokio::sync::watch;

use crate::config::Config;
use crate::http::{AppState, Dispatch, router};
use crate::store::{SpaceConfig, Store, StoreError, jobs};
use crate::worker::{MAX_ATTEMPTS, Scheduler, WorkerConfig};

/// Startup failures.
#[derive(Debug, thiserror::Error)]
pub enum AppError {
    #[error("storage: {0}")]
    Store(#[from] StoreError),
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error("cannot build the thread pool: {0}")]
    Pool(String),
    #[error("server error: {0}")]
    Serve(std::io::Error),
    #[error("configuration: {0}")]
    Config(String),
}

/// A running service (tests hold one; `serve` waits on one).
pub struct Running {
    pub addr: SocketAddr,
    shutdown: watch::Sender<bool>,
    server: tokio::task::JoinHandle<Result<(), std::io::Error>>,
    scheduler: tokio::task::JoinHandle<()>,
    housekeeping: tokio::task::JoinHandle<()>,
    retention: tokio::task::JoinHandle<()>,
    callbacks: tokio::task::JoinHandle<()>,
    event_log: tokio::task::JoinHandle<()>,
}

impl Running {
    /// Stops accepting, lets in-flight requests finish, stops claiming jobs.
    pub async fn stop(self) -> Result<(), AppError> {
        let _ = self.shutdown.send(true);
        let _ = self.scheduler.await;
        let _ = self.housekeeping.await;
        let _ = self.retention.await;
        // An attempt cut short here is due again after the next start, with the same delivery id.
        self.callbacks.abort();
        let _ = self.callbacks.await;
        let _ = self.event_log.await;
        match self.server.await {
            Ok(r) => r.map_err(AppError::Serve),
            Err(e) => Err(AppError::Serve(std::io::Error::other(e))),
        }
    }
}

/// Opens everything and starts serving in the background.
pub async fn start(cfg: Config) -> Result<Running, AppError> {
    cfg.check_exposure().map_err(AppError::Config)?;
    let cors = crate::http::edge::cors(&cfg.cors_origins).map_err(AppError::Config)?;
    let store = Store::open_with(
        &cfg.data_dir,
        cfg.database_url.as_deref(),
        SpaceConfig {
            min_free_bytes: cfg.min_free_bytes,
            reserve_bytes: cfg.reserve_bytes,
        },
    )
    .await?;
    // The sweep frees space, so it goes first; on a full disk what it cannot delete waits for the next start.
    match store.sweep_orphans().await {
        Ok(0) => {}
        Ok(swept) => tracing::info!(swept, "removed orphaned blobs"),
        Err(e) if e.is_storage() => {
            tracing::warn!(error = %e, "no space to sweep orphaned blobs; the next start retries")
        }
        Err(e) => return Err(e.into()),
    }
    // On a full disk the interrupted jobs stay `running` in the database and the scheduler retries
    // their recovery before it claims anything (see `Scheduler::run`).
    match store
        .critical(|| jobs::recover_interrupted(&store.db, MAX_ATTEMPTS))
        .await
    {
        Ok((requeued, failed)) if requeued + failed > 0 => tracing::warn!(
            requeued,
            failed,
            "recovered jobs interrupted by a previous stop"
        ),
        Ok(_) => {}
        Err(e) if e.is_storage() => {
            tracing::warn!(error = %e, "no space to recover interrupted jobs; retrying until space returns");
            store.space.recovery_pending.store(true, Ordering::Relaxed);
        }
        Err(e) => return Err(e.into()),
    }
    let mut pool = rayon::ThreadPoolBuilder::new()
        .thread_name(|i| format!("pointd-compute-{i}"))
        .start_handler(|_| crate::worker::lower_thread_priority());
    if cfg.threads > 0 {
        pool = pool.num_threads(cfg.threads);
    }
    let pool = Arc::new(pool.build().map_err(|e| AppError::Pool(e.to_string()))?);
    let scheduler = Scheduler::new(
        store.clone(),
        pool,
        WorkerConfig {
            workers: cfg.workers,
            max_points: cfg.max_job_points,
            tile_points: cfg.tile_points(),
            scratch: cfg.data_dir.join("tiles"),
            gather_points: cfg.tile_memory / crate::config::GATHER_BYTES_PER_POINT,
            max_job_wall: Duration::from_secs(cfg.max_job_seconds),
            tenant_max_running: crate::config::unlimited(cfg.quota_running_jobs),
        },
    );
    let (shutdown, rx) = watch::channel(false);
    let sched_task = tokio::spawn(scheduler.clone().run(rx.clone()));
    let housekeeping = tokio::spawn(store.clone().housekeeping(rx.clone()));
    let retention = tokio::spawn(retention(
        store.clone(),
        cfg.result_ttl,
        Duration::from_secs(cfg.max_job_seconds).saturating_add(Duration::from_secs(3600)),
        rx.clone(),
    ));
    let callbacks = tokio::spawn(crate::callback::run(
        store.clone(),
        crate::callback::CallbackConfig {
            allow_private: cfg.callback_allow_private,
            backoff: Duration::from_millis(cfg.callback_backoff_ms.max(1)),
            retry_for: cfg.callback_retry_for,
            timeout: Duration::from_secs(cfg.callback_timeout_seconds.max(1)),
        },
        rx.clone(),
    ));
    let event_log = tokio::spawn(trim_event_log(
        store.clone(),
        cfg.event_log_size.max(1),
        rx.clone(),
    ));
    let listener = tokio::net::TcpListener::bind(cfg.bind)
        .await
        .map_err(|source| AppError::Bind {
            addr: cfg.bind,
            source,
        })?;
    let addr = listener.local_addr().map_err(AppError::Serve)?;
    let state = AppState {
        store,
        scheduler: Arc::new(scheduler),
        cfg: Arc::new(cfg),
        started: Arc::new(std::time::Instant::now()),
        shutdown: rx.clone(),
    };
    let mut srx = rx;
    let server = tokio::spawn(async move {
        axum::serve(listener, router(state, cors))
            .with_graceful_shutdown(async move {
                let _ = srx.wait_for(|stop| *stop).await;
            })
            .await
    });
    tracing::info!(%addr, "pointd listening");
    Ok(Running {
        addr,
        shutdown,
        server,
        scheduler: sched_task,
        housekeeping,
        retention,
        callbacks,
        event_log,
    })
}

/// Every second, cuts the event log back to its newest `keep` events (a no-op read while it is
/// under), so the bound holds within a second's worth of events.
async fn trim_event_log(store: Store, keep: u64, mut shutdown: watch::Receiver<bool>) {
    let mut tick = tokio::time::interval(Duration::from_secs(1));
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = shutdown.changed() => return,
        }
        if let Err(e) = crate::store::events::trim(&store.db, keep).await {
            tracing::warn!(error = %e, "trimming the event log failed; retrying");
        }
    }
}

/// Every minute: expires results past `--result-ttl`, and every ten minutes removes blobs that
/// nothing references and that are older than `grace` (a crash's leftovers are swept at start).
async fn retention(
    store: Store,
    ttl: Option<Duration>,
    grace: Duration,
    mut shutdown: watch::Receiver<bool>,
) {
    let mut tick = tokio::time::interval(Duration::from_secs(60));
    let mut n: u64 = 0;
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = shutdown.changed() => return,
        }
        if let Some(ttl) = ttl {
            match store.expire_results(ttl).await {
                Ok(0) => {}
                Ok(k) => tracing::info!(jobs = k, "expired finished jobs past --result-ttl"),
                Err(e) => tracing::warn!(error = %e, "expiring results failed; retrying later"),
            }
        }
        if n % 10 == 9 {
            match store.sweep_old_orphans(grace).await {
                Ok(0) => {}
                Ok(k) => tracing::warn!(blobs = k, "removed unreferenced blobs"),
                Err(e) => tracing::warn!(error = %e, "sweeping unreferenced blobs failed"),
            }
        }
        n += 1;
    }
}

/// Serves until SIGINT or SIGTERM.
pub async fn serve(cfg: Config) -> Result<(), AppError> {
    let running = start(cfg).await?;
    shutdown_signal().await;
    tracing::info!("shutting down");
    running.stop().await
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}

impl Dispatch for Scheduler {
    fn wake(&self) {
        Scheduler::wake(self)
    }
    fn subscribe(&self) -> watch::Receiver<u64> {
        Scheduler::subscribe(self)
    }
    fn cancel_running(&self, id: &str) {
        Scheduler::cancel_running(self, id)
    }
    fn running_count(&self) -> usize {
        Scheduler::running_count(self)
    }
    fn job_changed(&self) {
        Scheduler::job_changed(self)
    }
}
