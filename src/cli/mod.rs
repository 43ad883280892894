//! The command line beside `serve`: `pointd run` here (one job on local files, without a server),
//! `pointd client` and the progress display they share in submodules. `run` judges inputs with the
//! same `InputSpec::check` as `POST /v1/jobs`, and reports errors in the API's JSON shape with exit
//! codes from `Code`.

pub mod client;
pub mod keys;
pub mod progress;
pub mod tiled;

use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use serde_json::{Value, json};

use crate::algo::Progress;
use crate::cloud::PointCloud;
use crate::cloud::image::Image;
use crate::code::{Code, ErrorCode};
use crate::io::{self, DecodeLimits, Format};
use crate::jobs::tiled::Rule;
use crate::jobs::{GivenInputs, JobError, JobSpec, KINDS, LoadedInputs};
use progress::{Counted, OutputArgs, ProgressHandle, Reporter};

/// The long help of a job file argument: its shape, and where every kind's params are described.
pub fn job_file_help() -> String {
    format!(
        "Job file: {{\"type\": KIND, \"params\": {{...}}}}. Every params field of a kind, with its \
         default and range, is described in docs/jobs/<KIND>.md of the pointd repository; omitted \
         fields take their defaults. KIND is one of: {}.",
        KINDS.join(", ")
    )
}

/// The arguments of `pointd run`.
#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// Job file: {"type": ..., "params": {...}} (params: docs/jobs/<type>.md).
    #[arg(long, long_help = job_file_help())]
    pub job: PathBuf,
    /// Input cloud file.
    #[arg(long)]
    pub input: Option<PathBuf>,
    /// Reference cloud file (change detection).
    #[arg(long)]
    pub reference: Option<PathBuf>,
    /// Epoch cloud file, repeated in time order (changeSeries).
    #[arg(long = "epoch")]
    pub epochs: Vec<PathBuf>,
    /// A cloud that the params name by id (e.g. an M3C2 `corePoints` cloud id): the file to
    /// use for it, as `ID=PATH`.
    #[arg(long = "param-cloud", value_name = "ID=PATH")]
    pub param_clouds: Vec<String>,
    /// Depth image (depthToCloud): 16-bit PNG, float TIFF or PFM.
    #[arg(long)]
    pub depth: Option<PathBuf>,
    /// Colour image aligned with --depth (depthToCloud).
    #[arg(long)]
    pub color: Option<PathBuf>,
    /// Left view of a rectified stereo pair (stereo).
    #[arg(long)]
    pub left: Option<PathBuf>,
    /// Right view of a rectified stereo pair (stereo).
    #[arg(long)]
    pub right: Option<PathBuf>,
    /// Where to write the result cloud; the format follows the extension (.ply), or --output-format.
    #[arg(long)]
    pub output: Option<PathBuf>,
    /// ply (binary LE), ply-ascii or ply-be.
    #[arg(long)]
    pub output_format: Option<String>,
    /// Write the job summary JSON here (default: stdout).
    #[arg(long)]
    pub summary: Option<PathBuf>,
    /// Threads for the computation (0 = one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    #[command(flatten)]
    pub display: OutputArgs,
    #[command(flatten)]
    pub tiles: tiled::TileArgs,
}

/// Why `pointd run` stopped: the API's error body, and the process exit code.
#[derive(Debug)]
pub struct RunError {
    pub exit: u8,
    pub code: Code,
    pub message: String,
    pub details: Option<Value>,
}

impl RunError {
    /// An error that stops the run before the job runs: the exit code is the code's.
    pub(crate) fn new(code: Code, message: impl Into<String>) -> RunError {
        RunError {
            exit: code.exit_code(),
            code,
            message: message.into(),
            details: None,
        }
    }

    /// An input file that could not be read: exit 3, whatever the code.
    fn input(code: Code, message: String) -> RunError {
        RunError {
            exit: 3,
            ..RunError::new(code, message)
        }
    }

    /// A failure of the job itself, or of writing its results: exit 1.
    pub(crate) fn failed(e: impl Into<RunError>) -> RunError {
        RunError {
            exit: 1,
            ..e.into()
        }
    }

    /// The `{"error": {...}}` body printed on stderr.
    pub fn to_json(&self) -> Value {
        let mut v = json!({"code": self.code, "message": self.message});
        if let Some(d) = &self.details {
            v["details"] = d.clone();
        }
        json!({ "error": v })
    }
}

impl From<JobError> for RunError {
    fn from(e: JobError) -> RunError {
        RunError {
            details: e.details(),
            ..RunError::new(e.code(), e.to_string())
        }
    }
}

fn unreadable(path: &Path, e: std::io::Error) -> RunError {
    RunError::input(
        Code::NotFound,
        format!("cannot read {}: {e}", path.display()),
    )
}

pub(crate) fn unwritable(path: &Path, e: std::io::Error) -> RunError {
    RunError::failed(RunError::new(
        Code::Internal,
        format!("cannot write {}: {e}", path.display()),
    ))
}

/// The stage name of reading or writing a file: its name without the directory.
pub(crate) fn file_stage(verb: &str, path: &Path) -> String {
    let name = path.file_name().unwrap_or(path.as_os_str());
    format!("{verb} {}", name.to_string_lossy())
}

fn read_cloud(path: &Path, progress: &ProgressHandle) -> Result<PointCloud, RunError> {
    let (format, reader, limits) = open_cloud(path, progress)?;
    io::decode_seekable(format, reader, limits)
        .map_err(|e| RunError::input(e.code(), format!("{}: {e}", path.display())))
}

/// A cloud of at most `max` points, or its format when it has more (read no further than that).
fn read_cloud_at_most(
    path: &Path,
    max: u64,
    progress: &ProgressHandle,
) -> Result<Result<PointCloud, Format>, RunError> {
    let (format, reader, limits) = open_cloud(path, progress)?;
    io::decode_at_most(format, reader, limits, max)
        .map(|c| c.ok_or(format))
        .map_err(|e| RunError::input(e.code(), format!("{}: {e}", path.display())))
}

/// Opens a cloud file: its sniffed format, a reader that reports progress, and the limits.
fn open_cloud(
    path: &Path,
    progress: &ProgressHandle,
) -> Result<(Format, BufReader<Counted<std::fs::File>>, DecodeLimits), RunError> {
    let file = std::fs::File::open(path).map_err(|e| unreadable(path, e))?;
    let len = file.metadata().map(|m| m.len()).ok();
    let file = Counted::new(
        file,
        len.unwrap_or(0),
        file_stage("reading", path),
        progress.clone(),
    );
    let mut reader = BufReader::with_capacity(1 << 20, file);
    let mut head = [0u8; 4096];
    let n = {
        let buf = std::io::BufRead::fill_buf(&mut reader).map_err(|e| unreadable(path, e))?;
        let n = buf.len().min(head.len());
        head[..n].copy_from_slice(&buf[..n]);
        n
    };
    let format = io::sniff(&head[..n]).ok_or_else(|| {
        RunError::input(
            Code::UnsupportedFormat,
            format!(
                "{} is not a supported cloud format (ply, pcd, las, laz, xyz, csv): {}",
                path.display(),
                io::describe_head(&head[..n])
            ),
        )
    })?;
    let limits = DecodeLimits {
        max_points: u64::MAX,
        body_len: len,
    };
    Ok((format, reader, limits))
}

fn read_image(path: &Path) -> Result<Image, RunError> {
    let bytes = std::fs::read(path).map_err(|e| unreadable(path, e))?;
    io::image::decode(&bytes, u64::MAX)
        .map(|(_, img)| img)
        .map_err(|e| RunError::input(e.code(), format!("{}: {e}", path.display())))
}

/// Reads the job file and parses its params.
fn read_job(path: &Path) -> Result<(String, JobSpec), RunError> {
    let mut text = String::new();
    std::fs::File::open(path)
        .and_then(|mut f| f.read_to_string(&mut text))
        .map_err(|e| {
            RunError::new(
                Code::InvalidJson,
                format!("cannot read {}: {e}", path.display()),
            )
        })?;
    let job: Value = serde_json::from_str(&text)
        .map_err(|e| RunError::new(Code::InvalidJson, format!("{}: {e}", path.display())))?;
    let kind = job.get("type").and_then(Value::as_str).unwrap_or_default();
    let params = job.get("params").cloned().unwrap_or(Value::Null);
    let spec = JobSpec::parse(kind, &params)?;
    Ok((kind.to_string(), spec))
}

impl RunArgs {
    /// The image files given, by role.
    fn images(&self) -> [(&'static str, &Option<PathBuf>); 4] {
        [
            ("depth", &self.depth),
            ("color", &self.color),
            ("left", &self.left),
            ("right", &self.right),
        ]
    }

    /// The output format: --output-format, else the extension of --output, else PLY.
    fn output_format(&self, path: &Path) -> Result<Format, RunError> {
        match self.output_format.as_deref() {
            // An unknown name is a bad argument, like bad params: exit 2.
            Some(f) => Format::parse(f).ok_or_else(|| RunError {
                exit: Code::InvalidParams.exit_code(),
                ..RunError::new(
                    Code::UnsupportedFormat,
                    format!("unknown output format {f}"),
                )
            }),
            None => Ok(path
                .extension()
                .and_then(|e| Format::from_extension(&e.to_string_lossy()))
                .unwrap_or(Format::Ply)),
        }
    }

    /// The cloud files given, by the role the service names them (`epoch0`, `epoch1`, ... in
    /// order).
    fn cloud_roles(&self) -> Vec<(String, &Path)> {
        let mut v: Vec<(String, &Path)> = Vec::new();
        if let Some(p) = &self.input {
            v.push(("cloud".into(), p));
        }
        if let Some(p) = &self.reference {
            v.push(("reference".into(), p));
        }
        for (k, p) in self.epochs.iter().enumerate() {
            v.push((format!("epoch{k}"), p));
        }
        v
    }

    /// Checks the files given against what the job takes (the rule `POST /v1/jobs` applies to
    /// ids), then loads them.
    fn load_inputs(
        &self,
        kind: &str,
        spec: &JobSpec,
        progress: &ProgressHandle,
        mut read: Vec<(String, PointCloud)>,
    ) -> Result<LoadedInputs, RunError> {
        if let Some(r) = spec.artifact_inputs().first() {
            return Err(RunError::new(
                Code::InvalidParams,
                format!(
                    "job type {kind} reads artifact {} of job {}; artifact inputs need the service (pointd serve)",
                    r.name, r.job
                ),
            ));
        }
        let given = GivenInputs {
            cloud: self.input.is_some(),
            reference: self.reference.is_some(),
            epochs: self.epochs.len(),
            images: self
                .images()
                .into_iter()
                .filter_map(|(role, p)| p.as_ref().map(|_| role))
                .collect(),
        };
        spec.inputs().check(kind, &given, |role| match role {
            "cloud" => "--input".to_string(),
            "epochs" => "--epoch".to_string(),
            r => format!("--{r}"),
        })?;
        let mut inputs = LoadedInputs::default();
        // Files already read (when deciding whether to tile) are not read again.
        let mut load = |role: &str, path: &Path| match read.iter().position(|r| r.0 == role) {
            Some(i) => Ok(read.swap_remove(i).1),
            None => read_cloud(path, progress),
        };
        for (role, path) in self.cloud_roles() {
            let cloud = load(&role, path)?;
            match role.as_str() {
                "cloud" => inputs.cloud = Some(cloud),
                "reference" => inputs.reference = Some(cloud),
                _ => inputs.epochs.push(cloud),
            }
        }
        for (id, role) in spec.extra_inputs() {
            let path = self
                .param_clouds
                .iter()
                .find_map(|a| a.strip_prefix(&format!("{id}=")))
                .ok_or_else(|| {
                    RunError::new(
                        Code::InvalidParams,
                        format!("the params name cloud {id}: pass --param-cloud {id}=PATH"),
                    )
                })?;
            inputs
                .extra
                .push((role, read_cloud(Path::new(path), progress)?));
        }
        for (role, path) in self.images() {
            if let Some(p) = path {
                progress.report(0.0, &file_stage("reading", p));
                inputs.images.insert(role.to_string(), read_image(p)?);
            }
        }
        Ok(inputs)
    }
}

/// Runs one job as `pointd run` does: reads the job file and the inputs, runs on a pool of
/// `args.threads`, writes the result clouds and artifacts next to `--output`, and the summary.
/// Progress goes to stderr as `--progress` says.
pub fn run(args: &RunArgs) -> Result<(), RunError> {
    let (kind, spec) = read_job(&args.job)?;
    let reporter = Reporter::new(args.display.mode());
    let progress = reporter.handle();
    let mut pool = rayon::ThreadPoolBuilder::new();
    if args.threads > 0 {
        pool = pool.num_threads(args.threads);
    }
    let pool = pool
        .build()
        .map_err(|e| RunError::failed(RunError::new(Code::Internal, e.to_string())))?;
    // A kind that tiles reads its input only up to the tile size: past it, the job runs tiled.
    let rule = Rule::of(&spec);
    let mut small = Vec::new();
    let roles = args.cloud_roles();
    // The files by role in the rule's order: the tiled one first. (Other inputs given:
    // `load_inputs` below refuses them, as for any job.)
    let picked = rule
        .as_ref()
        .and_then(|r| r.pick(&roles))
        .filter(|p| p.len() == roles.len() && args.images().iter().all(|(_, p)| p.is_none()));
    if let (Some(rule), Some(picked)) = (&rule, picked) {
        let tile = args.tiles.tile_points();
        let paths: Vec<&Path> = picked.into_iter().copied().collect();
        let mut read = Vec::with_capacity(paths.len());
        for p in &paths {
            read.push(read_cloud_at_most(p, tile, &progress)?);
        }
        if read.iter().any(Result::is_err) {
            let output = match &args.output {
                Some(p) => Some((p.as_path(), args.output_format(p)?)),
                None => None,
            };
            let mut files = Vec::with_capacity(paths.len());
            for (path, r) in paths.iter().zip(&read) {
                let format = match r {
                    Err(format) => *format,
                    Ok(_) => open_cloud(path, &progress)?.0,
                };
                files.push((path.to_path_buf(), format));
            }
            // A small input read whole is read again, run by run, by the tiled passes.
            drop(read);
            let summary = tiled::run(rule, &files, output, &args.tiles, &pool, &progress)?;
            reporter.finish();
            return print_summary(args, &summary);
        }
        for (path, r) in paths.iter().zip(read) {
            if let (Some((role, _)), Ok(cloud)) = (roles.iter().find(|(_, p)| p == path), r) {
                small.push((role.clone(), cloud));
            }
        }
    }
    let inputs = args.load_inputs(&kind, &spec, &progress, small)?;
    let mut out = pool
        .install(|| spec.run(inputs, &progress))
        .map_err(RunError::failed)?;
    if rule.is_some() {
        out.summary["tiles"] = json!(1);
    }
    if let Some(path) = &args.output {
        let format = args.output_format(path)?;
        for (i, oc) in out.clouds.iter().enumerate() {
            let target = if i == 0 {
                path.clone()
            } else {
                suffixed(path, &oc.suffix)
            };
            progress.report(0.0, &file_stage("writing", &target));
            write_file(&target, |w| io::encode(format, &oc.cloud, w))?;
        }
        for a in &out.artifacts {
            progress.report(0.0, &format!("writing {}", a.name));
            write_file(&path.with_file_name(&a.name), |w| w.write_all(&a.bytes))?;
        }
    }
    reporter.finish();
    print_summary(args, &out.summary)
}

/// Writes the summary JSON to `--summary`, or stdout.
fn print_summary(args: &RunArgs, summary: &Value) -> Result<(), RunError> {
    let summary = serde_json::to_string_pretty(summary).unwrap_or_default();
    match &args.summary {
        Some(p) => std::fs::write(p, summary + "\n").map_err(|e| unwritable(p, e))?,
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
    let file = std::fs::File::create(path).map_err(|e| unwritable(path, e))?;
    let mut w = BufWriter::with_capacity(1 << 20, file);
    f(&mut w).map_err(|e| unwritable(path, e))?;
    w.flush().map_err(|e| unwritable(path, e))
}
