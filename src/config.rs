//! Configuration: `pointd serve` flags, each also settable by a `POINTD_*` environment variable.

use std::net::SocketAddr;
use std::path::PathBuf;

/// Settings of the service. Defaults suit one machine; every limit is a flag and an env variable.
#[derive(Debug, Clone, clap::Args)]
pub struct Config {
    /// Address to listen on.
    #[arg(long, env = "POINTD_BIND", default_value = "127.0.0.1:8080")]
    pub bind: SocketAddr,
    /// Directory for the embedded databases (pointd.db for metadata, blobs.db for payloads).
    #[arg(long, env = "POINTD_DATA_DIR", default_value = "./data")]
    pub data_dir: PathBuf,
    /// Metadata database URL (sqlite:...); defaults to DATA_DIR/pointd.db.
    #[arg(long, env = "POINTD_DATABASE_URL")]
    pub database_url: Option<String>,
    /// Jobs run at once.
    #[arg(long, env = "POINTD_WORKERS", default_value_t = 2)]
    pub workers: usize,
    /// Threads of the shared rayon pool (0 = one per core).
    #[arg(long, env = "POINTD_THREADS", default_value_t = 0)]
    pub threads: usize,
    /// Largest accepted upload body, in bytes (larger gets 413 while streaming). Cloud uploads are
    /// streamed to the store, so this bounds disk, not memory.
    #[arg(long, env = "POINTD_MAX_UPLOAD_BYTES", default_value_t = DEFAULT_MAX_UPLOAD_BYTES)]
    pub max_upload_bytes: u64,
    /// Most points an uploaded cloud may hold (checked against the header before anything is
    /// allocated; uploads are described in a streaming pass, so this bounds disk, not memory).
    #[arg(long, env = "POINTD_MAX_POINTS", default_value_t = DEFAULT_MAX_POINTS)]
    pub max_points: u64,
    /// Most points held in memory at once: a job's input cloud (a larger one fails with
    /// payload_too_large), a simulation's output, an image's pixels. The default, at today's
    /// ~95 B/point peak, fits a 24 GiB machine.
    #[arg(long, env = "POINTD_MAX_JOB_POINTS", default_value_t = DEFAULT_MAX_JOB_POINTS)]
    pub max_job_points: u64,
    /// Points a tile owns at most when a job runs tiled; a tileable job (voxel downsample,
    /// radius and statistical outlier filters, smooth, per-point features, dbscan, c2c and m3c2
    /// change detection) whose input
    /// has more runs tiled, with bounded memory, whatever the cloud's size (default:
    /// POINTD_TILE_MEMORY / 256 B).
    #[arg(long, env = "POINTD_TILE_POINTS")]
    pub tile_points: Option<u64>,
    /// The memory budget of one tile, in bytes: sets the default POINTD_TILE_POINTS.
    #[arg(long, env = "POINTD_TILE_MEMORY", default_value_t = DEFAULT_TILE_MEMORY)]
    pub tile_memory: u64,
    /// Most jobs waiting in the queue; more get 429 queue_full.
    #[arg(long, env = "POINTD_MAX_QUEUED_JOBS", default_value_t = 1000)]
    pub max_queued_jobs: u64,
    /// Wall-time limit of one job, in seconds; a job over it fails with `timeout`.
    #[arg(long, env = "POINTD_MAX_JOB_SECONDS", default_value_t = 3600)]
    pub max_job_seconds: u64,
    /// Longest `?wait=` a client may ask for, in seconds.
    #[arg(long, env = "POINTD_MAX_WAIT_SECONDS", default_value_t = 300)]
    pub max_wait_seconds: u64,
    /// Low-space watermark, in bytes: writes that would leave less free space on the data directory's
    /// filesystem answer 507, and jobs whose estimated output would cross it stay queued
    /// (default: 5% of the filesystem, at most 256 MiB).
    #[arg(long, env = "POINTD_MIN_FREE_BYTES")]
    pub min_free_bytes: Option<u64>,
    /// Size of the reserve file kept beside each database, released on a full disk so deletes and
    /// recovery can commit (default: 2% of the filesystem, between 1 and 8 MiB).
    #[arg(long, env = "POINTD_RESERVE_BYTES")]
    pub reserve_bytes: Option<u64>,
    /// An origin (`https://app.example.com`) whose pages may call the API from a browser
    /// (CORS); repeat the flag, or comma-separate the variable, for several. `*` allows every
    /// origin. None: no CORS headers, so browsers let no other origin read the answers.
    #[arg(
        long = "cors-origin",
        env = "POINTD_CORS_ORIGINS",
        value_delimiter = ','
    )]
    pub cors_origins: Vec<String>,
    /// Bytes each tenant may store (clouds, images, job artifacts); past it, uploads and new jobs
    /// answer 507 over_quota until it deletes. 0: no quota.
    #[arg(long, env = "POINTD_QUOTA_BYTES", default_value_t = 0)]
    pub quota_bytes: u64,
    /// Jobs each tenant may have queued; more get 429 queue_full. 0: only --max-queued-jobs.
    #[arg(long, env = "POINTD_QUOTA_QUEUED_JOBS", default_value_t = 0)]
    pub quota_queued_jobs: u64,
    /// Jobs of one tenant running at once; its others wait while other tenants' run. 0: no limit
    /// (the scheduler still takes the next job from the tenant running the fewest).
    #[arg(long, env = "POINTD_QUOTA_RUNNING_JOBS", default_value_t = 0)]
    pub quota_running_jobs: u64,
    /// How long a finished job and its results are kept, e.g. `7d`, `12h`, `90m`, `3600s`: older
    /// ones are deleted with their result clouds and artifacts (a result another job still reads
    /// stays). Uploads never expire. Unset: kept until deleted.
    #[arg(long, env = "POINTD_RESULT_TTL", value_parser = parse_duration)]
    pub result_ttl: Option<std::time::Duration>,
    /// `none`: no keys, one tenant, and `serve` listens on loopback only. `keys`: every request
    /// but /v1/health, /v1/openapi.json and /docs needs `Authorization: Bearer <key>`; make keys
    /// with `pointd keys create`.
    #[arg(long, env = "POINTD_AUTH", value_enum, default_value_t = AuthMode::None)]
    pub auth: AuthMode,
    /// Serve `--auth none` on a non-loopback address anyway: anyone who reaches the port can then
    /// read, change and delete everything.
    #[arg(long, env = "POINTD_INSECURE_NO_AUTH")]
    pub insecure_no_auth: bool,
    /// Job events kept for `Last-Event-ID` resumes; older ones are trimmed, and a stream resumed
    /// from before them gets a `reset` event.
    #[arg(long, env = "POINTD_EVENT_LOG_SIZE", default_value_t = 10_000)]
    pub event_log_size: u64,
    /// Milliseconds between SSE heartbeat comments on an idle event stream (keeps proxies from
    /// closing it).
    #[arg(long, env = "POINTD_SSE_HEARTBEAT_MS", default_value_t = 15_000)]
    pub sse_heartbeat_ms: u64,
    /// Let job callbacks reach loopback, private, link-local and other internal addresses (refused
    /// by default, against server-side request forgery).
    #[arg(long, env = "POINTD_CALLBACK_ALLOW_PRIVATE")]
    pub callback_allow_private: bool,
    /// Milliseconds before the first retry of a failed callback; each retry doubles it, up to 1 h.
    #[arg(long, env = "POINTD_CALLBACK_BACKOFF_MS", default_value_t = 10_000)]
    pub callback_backoff_ms: u64,
    /// How long a callback is retried after the job's change, e.g. `24h`.
    #[arg(long, env = "POINTD_CALLBACK_RETRY_FOR", value_parser = parse_duration, default_value = "24h")]
    pub callback_retry_for: std::time::Duration,
    /// Seconds one callback attempt may take.
    #[arg(long, env = "POINTD_CALLBACK_TIMEOUT_SECONDS", default_value_t = 10)]
    pub callback_timeout_seconds: u64,
}

/// A limit flag's value, with 0 meaning none.
pub fn unlimited(v: u64) -> u64 {
    if v == 0 { u64::MAX } else { v }
}

/// A duration: a whole number with an `s`, `m`, `h` or `d` suffix (seconds without one).
pub fn parse_duration(s: &str) -> Result<std::time::Duration, String> {
    let s = s.trim();
    let (num, unit) = match s.find(|c: char| !c.is_ascii_digit()) {
        Some(i) => s.split_at(i),
        None => (s, "s"),
    };
    let n: u64 = num
        .parse()
        .map_err(|_| format!("`{s}` is not a duration like 7d, 12h, 90m or 3600s"))?;
    let secs = match unit {
        "s" => 1,
        "m" => 60,
        "h" => 3600,
        "d" => 86_400,
        _ => return Err(format!("`{s}`: the unit must be s, m, h or d")),
    };
    if n == 0 {
        return Err("a duration must be more than 0".into());
    }
    n.checked_mul(secs)
        .map(std::time::Duration::from_secs)
        .ok_or_else(|| format!("`{s}` is too long"))
}

/// How callers are identified.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum AuthMode {
    /// No keys: every caller is the `default` tenant's admin.
    None,
    /// Bearer API keys, each of a tenant and a role.
    Keys,
}

/// 20 GiB: a survey capture of 10⁹ points as LAZ is about 8–15 GB.
pub const DEFAULT_MAX_UPLOAD_BYTES: u64 = 20 << 30;
/// 10⁹ points, with room for a header that rounds up.
pub const DEFAULT_MAX_POINTS: u64 = 1_000_000_000;
/// 2·10⁸ points.
pub const DEFAULT_MAX_JOB_POINTS: u64 = 200_000_000;

/// 4 GiB per tile.
pub const DEFAULT_TILE_MEMORY: u64 = 4 << 30;
/// Bytes of peak memory per tile point that the default tile size assumes (the heaviest tileable
/// kind, statistical outlier, with its halo; see docs/benchmarks.md "Tiled jobs").
pub const TILE_BYTES_PER_POINT: u64 = 256;
/// Bytes per point of tile inputs gathered in memory (positions, index, fields, growth slack),
/// when a tiled job's spill would not fit on the disk.
pub const GATHER_BYTES_PER_POINT: u64 = 64;

impl Config {
    /// Refuses settings that would expose the service: `--auth none` on a non-loopback address
    /// (unless `--insecure-no-auth`), and CORS for every origin (`*`) with keys, since any page
    /// could then use a key its visitor's browser holds.
    pub fn check_exposure(&self) -> Result<(), String> {
        if self.auth == AuthMode::None && !self.bind.ip().is_loopback() && !self.insecure_no_auth {
            return Err(format!(
                "--auth none serves everyone who reaches {}: use --auth keys (and `pointd keys create`), \
                 bind a loopback address, or pass --insecure-no-auth",
                self.bind
            ));
        }
        if self.auth == AuthMode::Keys && self.cors_origins.iter().any(|o| o.trim() == "*") {
            return Err(
                "--cors-origin '*' is refused with --auth keys: name the origins that may call the API"
                    .into(),
            );
        }
        Ok(())
    }

    /// The tile size in points: POINTD_TILE_POINTS, or the memory budget's share.
    pub fn tile_points(&self) -> u64 {
        self.tile_points
            .unwrap_or(self.tile_memory / TILE_BYTES_PER_POINT)
            .max(1)
    }

    /// A config for tests and embedding: everything default, data in `dir`, an ephemeral port.
    pub fn for_dir(dir: impl Into<PathBuf>) -> Config {
        Config {
            bind: SocketAddr::from(([127, 0, 0, 1], 0)),
            data_dir: dir.into(),
            database_url: None,
            workers: 2,
            threads: 0,
            max_upload_bytes: DEFAULT_MAX_UPLOAD_BYTES,
            max_points: DEFAULT_MAX_POINTS,
            max_job_points: DEFAULT_MAX_JOB_POINTS,
            tile_points: None,
            tile_memory: DEFAULT_TILE_MEMORY,
            max_queued_jobs: 1000,
            max_job_seconds: 3600,
            max_wait_seconds: 300,
            min_free_bytes: None,
            reserve_bytes: None,
            cors_origins: Vec::new(),
            auth: AuthMode::None,
            insecure_no_auth: false,
            quota_bytes: 0,
            quota_queued_jobs: 0,
            quota_running_jobs: 0,
            result_ttl: None,
            event_log_size: 10_000,
            sse_heartbeat_ms: 15_000,
            callback_allow_private: false,
            callback_backoff_ms: 10_000,
            callback_retry_for: std::time::Duration::from_secs(86_400),
            callback_timeout_seconds: 10,
        }
    }
}
