//! The `pointd` binary: `serve` (the service), `run` (one job on files, for CI scripts), `openapi`.

use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use serde_json::{Value, json};

use pointd::algo::NoProgress;
use pointd::config::Config;
use pointd::io::{self, DecodeLimits, Format};
use pointd::jobs::{JobError, JobSpec, LoadedInputs};

#[derive(Parser)]
#[command(
    name = "pointd",
    version,
    about = "Point-cloud processing service (Open3D-compatible jobs over HTTP)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the HTTP service (SQLite in --data-dir).
    Serve(Config),
    /// Run one job on local files, without a server. Exit codes: 0 ok, 1 the job failed,
    /// 2 the job file or params are invalid, 3 an input could not be read.
    Run(RunArgs),
    /// Print the OpenAPI document.
    Openapi,
    /// Time every operation on generated LiDAR-like clouds and print points/s (and MB/s for I/O).
    Bench(pointd::bench::BenchArgs),
}

#[derive(clap::Args)]
struct RunArgs {
    /// Job file: {"type": ..., "params": {...}}.
    #[arg(long)]
    job: PathBuf,
    /// Input cloud file.
    #[arg(long)]
    input: Option<PathBuf>,
    /// Reference cloud file (change detection).
    #[arg(long)]
    reference: Option<PathBuf>,
    /// Epoch cloud file, repeated in time order (changeSeries).
    #[arg(long = "epoch")]
    epochs: Vec<PathBuf>,
    /// A cloud that the params name by id (e.g. an M3C2 `corePoints` cloud id): the file to
    /// use for it, as `ID=PATH`.
    #[arg(long = "param-cloud", value_name = "ID=PATH")]
    param_clouds: Vec<String>,
    /// Depth image (depthToCloud): 16-bit PNG, float TIFF or PFM.
    #[arg(long)]
    depth: Option<PathBuf>,
    /// Colour image aligned with --depth (depthToCloud).
    #[arg(long)]
    color: Option<PathBuf>,
    /// Left view of a rectified stereo pair (stereo).
    #[arg(long)]
    left: Option<PathBuf>,
    /// Right view of a rectified stereo pair (stereo).
    #[arg(long)]
    right: Option<PathBuf>,
    /// Where to write the result cloud; the format follows the extension (.ply), or --output-format.
    #[arg(long)]
    output: Option<PathBuf>,
    /// ply (binary LE), ply-ascii or ply-be.
    #[arg(long)]
    output_format: Option<String>,
    /// Write the job summary JSON here (default: stdout).
    #[arg(long)]
    summary: Option<PathBuf>,
    /// Threads for the computation (0 = one per core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("POINTD_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Command::Serve(cfg) => {
            let rt = match tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()
            {
                Ok(rt) => rt,
                Err(e) => {
                    eprintln!("pointd: cannot start the runtime: {e}");
                    return ExitCode::FAILURE;
                }
            };
            match rt.block_on(pointd::app::serve(cfg)) {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("pointd: {e}");
                    ExitCode::FAILURE
                }
            }
        }
        Command::Openapi => {
            println!("{}", pointd::http::openapi_json());
            ExitCode::SUCCESS
        }
        Command::Bench(args) => match pointd::bench::run(args) {
            Ok(_) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("pointd bench: {e}");
                ExitCode::FAILURE
            }
        },
        Command::Run(args) => match run_job(&args) {
            Ok(()) => ExitCode::SUCCESS,
            Err((code, err)) => {
                eprintln!("{}", json!({ "error": err }));
                ExitCode::from(code)
            }
        },
    }
}

type RunError = (u8, Value);

fn error(code: &str, message: impl Into<String>) -> Value {
    json!({"code": code, "message": message.into()})
}

fn read_cloud(path: &Path) -> Result<pointd::cloud::PointCloud, RunError> {
    let file = std::fs::File::open(path).map_err(|e| {
        (
            3,
            error("not_found", format!("cannot open {}: {e}", path.display())),
        )
    })?;
    let len = file.metadata().map(|m| m.len()).ok();
    let mut reader = BufReader::with_capacity(1 << 20, file);
    let mut head = [0u8; 4096];
    let n = {
        let buf = std::io::BufRead::fill_buf(&mut reader).map_err(|e| {
            (
                3,
                error("not_found", format!("cannot read {}: {e}", path.display())),
            )
        })?;
        let n = buf.len().min(head.len());
        head[..n].copy_from_slice(&buf[..n]);
        n
    };
    let format = io::sniff(&head[..n]).ok_or_else(|| {
        (
            3,
            error(
                "unsupported_format",
                format!(
                    "{} is not a supported cloud format (ply, pcd, las, laz, xyz, csv): {}",
                    path.display(),
                    io::describe_head(&head[..n])
                ),
            ),
        )
    })?;
    io::decode(
        format,
        reader,
        DecodeLimits {
            max_points: u64::MAX,
            body_len: len,
        },
    )
    .map_err(|e| {
        let code = match e {
            io::FormatError::Unsupported(_) => "unsupported_format",
            io::FormatError::TooLarge(_) => "payload_too_large",
            _ => "malformed_cloud",
        };
        (3, error(code, format!("{}: {e}", path.display())))
    })
}

fn read_image(path: &Path) -> Result<pointd::cloud::image::Image, RunError> {
    let bytes = std::fs::read(path).map_err(|e| {
        (
            3,
            error("not_found", format!("cannot read {}: {e}", path.display())),
        )
    })?;
    io::image::decode(&bytes, u64::MAX)
        .map(|(_, img)| img)
        .map_err(|e| {
            let code = match e {
                io::image::ImageError::Unsupported(_) => "unsupported_format",
                io::image::ImageError::TooLarge(_) => "payload_too_large",
                io::image::ImageError::Malformed(_) => "malformed_image",
            };
            (3, error(code, format!("{}: {e}", path.display())))
        })
}

fn run_job(args: &RunArgs) -> Result<(), RunError> {
    let mut text = String::new();
    std::fs::File::open(&args.job)
        .and_then(|mut f| f.read_to_string(&mut text))
        .map_err(|e| {
            (
                2,
                error(
                    "invalid_json",
                    format!("cannot read {}: {e}", args.job.display()),
                ),
            )
        })?;
    let job: Value = serde_json::from_str(&text).map_err(|e| {
        (
            2,
            error("invalid_json", format!("{}: {e}", args.job.display())),
        )
    })?;
    let kind = job.get("type").and_then(Value::as_str).unwrap_or_default();
    let params = job.get("params").cloned().unwrap_or(Value::Null);
    let spec = JobSpec::parse(kind, &params).map_err(|e| (2, job_error(&e)))?;
    if let Some(r) = spec.artifact_inputs().first() {
        return Err((
            2,
            error(
                "invalid_params",
                format!(
                    "job type {kind} reads artifact {} of job {}; artifact inputs need the service (pointd serve)",
                    r.name, r.job
                ),
            ),
        ));
    }
    let need = spec.inputs();
    if !need.cloud && args.input.is_some() {
        return Err((
            2,
            error(
                "invalid_params",
                format!("job type {kind} takes no --input"),
            ),
        ));
    }
    let mut inputs = LoadedInputs::default();
    match (&args.input, need.cloud) {
        (Some(p), _) => inputs.cloud = Some(read_cloud(p)?),
        (None, true) => {
            return Err((
                2,
                error("invalid_params", format!("job type {kind} needs --input")),
            ));
        }
        (None, false) => {}
    }
    match (&args.reference, need.reference) {
        (Some(p), _) => inputs.reference = Some(read_cloud(p)?),
        (None, true) => {
            return Err((
                2,
                error(
                    "invalid_params",
                    format!("job type {kind} needs --reference"),
                ),
            ));
        }
        (None, false) => {}
    }
    if args.epochs.len() < need.min_epochs {
        return Err((
            2,
            error(
                "invalid_params",
                format!(
                    "job type {kind} needs at least {} --epoch files",
                    need.min_epochs
                ),
            ),
        ));
    }
    for p in &args.epochs {
        inputs.epochs.push(read_cloud(p)?);
    }
    for (id, role) in spec.extra_inputs() {
        let path = args
            .param_clouds
            .iter()
            .find_map(|a| a.strip_prefix(&format!("{id}=")))
            .ok_or_else(|| {
                (
                    2,
                    error(
                        "invalid_params",
                        format!("the params name cloud {id}: pass --param-cloud {id}=PATH"),
                    ),
                )
            })?;
        inputs
            .extra
            .push((role, read_cloud(std::path::Path::new(path))?));
    }
    let given = [
        ("depth", &args.depth),
        ("color", &args.color),
        ("left", &args.left),
        ("right", &args.right),
    ];
    for (role, path) in given {
        let wanted = need.images.iter().find(|(r, _)| *r == role);
        match (path, wanted) {
            (Some(p), Some(_)) => {
                inputs.images.insert(role.to_string(), read_image(p)?);
            }
            (Some(_), None) => {
                return Err((
                    2,
                    error(
                        "invalid_params",
                        format!("job type {kind} takes no --{role}"),
                    ),
                ));
            }
            (None, Some((_, true))) => {
                return Err((
                    2,
                    error("invalid_params", format!("job type {kind} needs --{role}")),
                ));
            }
            (None, _) => {}
        }
    }
    let mut pool = rayon::ThreadPoolBuilder::new();
    if args.threads > 0 {
        pool = pool.num_threads(args.threads);
    }
    let pool = pool
        .build()
        .map_err(|e| (1, error("internal", e.to_string())))?;
    let out = pool
        .install(|| spec.run(inputs, &NoProgress))
        .map_err(|e| (1, job_error(&e)))?;
    if let Some(path) = &args.output {
        let format = match args.output_format.as_deref() {
            Some(f) => Format::parse(f).ok_or_else(|| {
                (
                    2,
                    error("unsupported_format", format!("unknown output format {f}")),
                )
            })?,
            None => path
                .extension()
                .and_then(|e| Format::from_extension(&e.to_string_lossy()))
                .unwrap_or(Format::Ply),
        };
        for (i, oc) in out.clouds.iter().enumerate() {
            let target = if i == 0 {
                path.clone()
            } else {
                suffixed(path, &oc.suffix)
            };
            write_file(&target, |w| io::encode(format, &oc.cloud, w))?;
        }
        for a in &out.artifacts {
            let target = path.with_file_name(&a.name);
            write_file(&target, |w| w.write_all(&a.bytes))?;
        }
    }
    let summary = serde_json::to_string_pretty(&out.summary).unwrap_or_default();
    match &args.summary {
        Some(p) => std::fs::write(p, summary + "\n").map_err(|e| {
            (
                1,
                error("internal", format!("cannot write {}: {e}", p.display())),
            )
        })?,
        None => println!("{summary}"),
    }
    Ok(())
}

fn suffixed(path: &Path, suffix: &str) -> PathBuf {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let ext = path
        .extension()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "ply".into());
    path.with_file_name(format!("{stem}-{suffix}.{ext}"))
}

fn write_file(
    path: &Path,
    f: impl FnOnce(&mut dyn Write) -> std::io::Result<()>,
) -> Result<(), RunError> {
    let fail = |e: std::io::Error| {
        (
            1,
            error("internal", format!("cannot write {}: {e}", path.display())),
        )
    };
    let file = std::fs::File::create(path).map_err(fail)?;
    let mut w = BufWriter::with_capacity(1 << 20, file);
    f(&mut w).map_err(fail)?;
    w.flush().map_err(fail)
}

fn job_error(e: &JobError) -> Value {
    let mut v = error(e.code(), e.to_string());
    if let JobError::InvalidParams { field: Some(f), .. } = e {
        v["details"] = json!({ "field": f });
    }
    v
}
