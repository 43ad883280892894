//! `pointd client`: a thin command-line client of a running service, for people and CI: upload,
//! run a job and wait for it, get, list, cancel, download, delete. It sends and prints the API's
//! own JSON, and maps answers to the exit codes of `pointd run`.

use std::fs::File;
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

use reqwest::Url;
use reqwest::blocking::{Body, RequestBuilder, Response};
use serde_json::{Value, json};

use super::progress::{Counted, OutputArgs, ProgressHandle, ProgressMode, Reporter};
use super::{RunError, file_stage, job_file_help};
use crate::algo::Progress;
use crate::code::Code;
use crate::io::Format;
use crate::store::JobStatus;
use crate::store::jobs::{ErrorInfo, JobInputs, JobResult};

/// `pointd serve`'s default `--bind` (src/config.rs), as a URL; a test holds the two equal.
pub const DEFAULT_SERVER: &str = "http://127.0.0.1:8080";

/// The arguments of `pointd client`.
#[derive(clap::Args, Debug)]
pub struct ClientArgs {
    /// Base URL of the service.
    #[arg(long, env = "POINTD_URL", default_value = DEFAULT_SERVER, global = true)]
    pub server: String,
    /// API key, sent as `Authorization: Bearer KEY` (needed when the service runs `--auth keys`).
    #[arg(long, env = "POINTD_KEY", hide_env_values = true, global = true)]
    pub key: Option<String>,
    #[command(flatten)]
    pub display: OutputArgs,
    #[command(subcommand)]
    pub command: ClientCommand,
}

#[derive(clap::Subcommand, Debug)]
pub enum ClientCommand {
    /// Upload a cloud file (streamed); prints the cloud's JSON.
    Upload {
        file: PathBuf,
        /// Name of the cloud (default: the file name without its extension).
        #[arg(long)]
        name: Option<String>,
        /// Overrides format sniffing (ply, pcd, las, laz, xyz, csv, ...).
        #[arg(long)]
        format: Option<String>,
        /// Print only the new cloud's id.
        #[arg(long)]
        id_only: bool,
    },
    /// Queue a job; with --wait, follow it to the end (exit 1 if it fails).
    Job(JobArgs),
    /// Print a cloud, job or image (by its id's prefix: cld_, job_, img_).
    Get { id: String },
    /// List clouds, jobs or images as one JSON array.
    List {
        #[arg(value_enum)]
        what: Listing,
        /// Only jobs in this state: queued, running, succeeded, failed or canceled.
        #[arg(long)]
        status: Option<String>,
        /// At most this many items (default: all).
        #[arg(long)]
        limit: Option<usize>,
    },
    /// Ask for a job to be canceled; prints the job.
    Cancel { id: String },
    /// Download a cloud (or an image) to a file, streamed.
    Download {
        id: String,
        /// Convert to this format (default: the stored one).
        #[arg(long)]
        format: Option<String>,
        #[arg(short, long, value_name = "FILE")]
        output: PathBuf,
    },
    /// Delete a cloud or an image.
    Delete { id: String },
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum Listing {
    Clouds,
    Jobs,
    Images,
}

/// The arguments of `pointd client job`.
#[derive(clap::Args, Debug)]
pub struct JobArgs {
    /// Job file: {"type": ..., "params": {...}} (params: docs/jobs/<type>.md).
    #[arg(long_help = job_file_help())]
    pub job: PathBuf,
    /// Input cloud: an existing file is uploaded first, anything else is a cloud id.
    #[arg(long, value_name = "ID|FILE")]
    pub input: Option<String>,
    /// Reference cloud (change detection), an id or a file as for --input.
    #[arg(long, value_name = "ID|FILE")]
    pub reference: Option<String>,
    /// Epoch cloud, repeated in time order (changeSeries), an id or a file as for --input.
    #[arg(long = "epoch", value_name = "ID|FILE")]
    pub epochs: Vec<String>,
    /// Label of the job; result clouds are named after it.
    #[arg(long)]
    pub name: Option<String>,
    /// Follow the job until it ends (long-poll), showing its progress; exit 1 if it fails.
    #[arg(long)]
    pub wait: bool,
    /// On success, download the result clouds and artifacts into DIR (implies --wait).
    #[arg(long, value_name = "DIR")]
    pub download: Option<PathBuf>,
    /// Format of the downloaded clouds (default: the stored one, PLY for job results).
    #[arg(long)]
    pub format: Option<String>,
}

/// Why `pointd client` stopped: the error body printed on stderr, and the exit code.
#[derive(Debug)]
pub struct ClientError {
    pub exit: u8,
    pub body: Value,
}

impl From<RunError> for ClientError {
    fn from(e: RunError) -> ClientError {
        ClientError {
            exit: e.exit,
            body: e.to_json(),
        }
    }
}

/// A client-side error in the API's shape.
fn local(exit: u8, code: Code, message: String) -> ClientError {
    RunError {
        exit,
        ..RunError::new(code, message)
    }
    .into()
}

/// A bad argument: exit 2, like bad params.
fn bad_arg(message: String) -> ClientError {
    local(2, Code::InvalidParams, message)
}

/// A local file that cannot be read: exit 3.
fn unreadable(path: &Path, e: impl std::fmt::Display) -> ClientError {
    local(
        3,
        Code::NotFound,
        format!("cannot read {}: {e}", path.display()),
    )
}

fn unwritable(path: &Path, e: impl std::fmt::Display) -> ClientError {
    local(
        1,
        Code::Internal,
        format!("cannot write {}: {e}", path.display()),
    )
}

/// The exit code of an error answer: 3 for a missing resource (an input id), 4 when the service
/// cannot serve now (5xx, and 429 queue_full, which is as retryable), else 2.
fn exit_for_status(status: u16) -> u8 {
    match status {
        404 => 3,
        429 | 500..=599 => 4,
        _ => 2,
    }
}

/// The collection an id belongs to, by its prefix.
fn collection(id: &str) -> &'static str {
    if id.starts_with("job_") {
        "jobs"
    } else if id.starts_with("img_") {
        "images"
    } else {
        "clouds"
    }
}

/// A blocking HTTP client of one service.
struct Client {
    base: Url,
    server: String,
    key: Option<String>,
    http: reqwest::blocking::Client,
    /// Notes for stderr once the progress display is done (fields a download format dropped).
    notes: std::cell::RefCell<Vec<String>>,
}

impl Client {
    fn new(args: &ClientArgs) -> Result<Client, ClientError> {
        let base = Url::parse(&args.server)
            .ok()
            // Only http: TLS (reqwest's `rustls` feature) is not built in yet.
            .filter(|u| !u.cannot_be_a_base() && u.scheme() == "http")
            .ok_or_else(|| {
                bad_arg(format!(
                    "--server {} is not an http:// URL (default {DEFAULT_SERVER}; https is not \
                     supported yet)",
                    args.server
                ))
            })?;
        // No overall timeout: uploads, downloads and long-polls take as long as they take.
        let http = reqwest::blocking::Client::builder()
            .timeout(None)
            .connect_timeout(Duration::from_secs(10))
            .build()
            .map_err(|e| local(4, Code::Internal, format!("cannot start the client: {e}")))?;
        Ok(Client {
            base,
            server: args.server.clone(),
            key: args.key.clone(),
            http,
            notes: Default::default(),
        })
    }

    /// `/v1/{segments...}?{query}` on the server; segments are escaped.
    fn url(&self, segments: &[&str], query: &[(&str, &str)]) -> Url {
        let mut u = self.base.clone();
        if let Ok(mut p) = u.path_segments_mut() {
            p.pop_if_empty().push("v1").extend(segments);
        }
        if !query.is_empty() {
            u.query_pairs_mut().extend_pairs(query);
        }
        u
    }

    /// Sends a request; an error answer becomes the server's error body with its exit code.
    fn send(&self, req: RequestBuilder) -> Result<Response, ClientError> {
        let req = match &self.key {
            Some(k) => req.bearer_auth(k),
            None => req,
        };
        let r = req.send().map_err(|e| self.unreachable(&e))?;
        let status = r.status().as_u16();
        if r.status().is_success() {
            return Ok(r);
        }
        let text = r.text().unwrap_or_default();
        let body = serde_json::from_str::<Value>(&text)
            .ok()
            .filter(|v| v.get("error").is_some())
            .unwrap_or_else(|| {
                json!({"error": {"code": Code::Internal, "message": format!("HTTP {status}: {text}")}})
            });
        Err(ClientError {
            exit: exit_for_status(status),
            body,
        })
    }

    fn unreachable(&self, e: &reqwest::Error) -> ClientError {
        // reqwest's Display stops at "error sending request"; the cause says why.
        let mut why = e.to_string();
        let mut source = std::error::Error::source(e);
        while let Some(s) = source {
            why = format!("{why}: {s}");
            source = s.source();
        }
        let mut e = local(
            4,
            Code::Internal,
            format!("cannot reach {}: {why}", self.server),
        );
        e.body["error"]["details"] = json!({"server": self.server});
        e
    }

    fn json(&self, req: RequestBuilder) -> Result<Value, ClientError> {
        let r = self.send(req)?;
        let text = r.text().map_err(|e| self.unreachable(&e))?;
        serde_json::from_str(&text).map_err(|e| {
            local(
                4,
                Code::Internal,
                format!("the server's answer is not JSON: {e}"),
            )
        })
    }

    fn get(&self, segments: &[&str], query: &[(&str, &str)]) -> Result<Value, ClientError> {
        self.json(self.http.get(self.url(segments, query)))
    }

    /// Uploads a cloud file as a raw body, streamed from the file.
    fn upload(
        &self,
        path: &Path,
        name: Option<&str>,
        format: Option<&str>,
        progress: &ProgressHandle,
    ) -> Result<Value, ClientError> {
        let file = File::open(path).map_err(|e| unreadable(path, e))?;
        let meta = file.metadata().map_err(|e| unreadable(path, e))?;
        if !meta.is_file() {
            return Err(unreadable(path, "not a file"));
        }
        let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned());
        let mut query = Vec::new();
        if let Some(n) = name.map(str::to_string).or(stem) {
            query.push(("name", n));
        }
        if let Some(f) = format {
            query.push(("format", f.to_string()));
        }
        let query: Vec<(&str, &str)> = query.iter().map(|(k, v)| (*k, v.as_str())).collect();
        let len = meta.len();
        let body = Counted::new(file, len, file_stage("uploading", path), progress.clone());
        self.json(
            self.http
                .post(self.url(&["clouds"], &query))
                .header("content-type", "application/octet-stream")
                .body(Body::sized(body, len)),
        )
    }

    /// Streams a download to `out` (through `out.part`, renamed when complete).
    fn download(
        &self,
        segments: &[&str],
        format: Option<&str>,
        out: &Path,
        progress: &ProgressHandle,
    ) -> Result<(), ClientError> {
        let query: Vec<(&str, &str)> = format.map(|f| ("format", f)).into_iter().collect();
        let mut r = self.send(self.http.get(self.url(segments, &query)))?;
        if let Some(dropped) = r.headers().get("x-pointd-dropped-fields") {
            self.notes.borrow_mut().push(format!(
                "{}: the format cannot carry {} (dropped)",
                out.display(),
                String::from_utf8_lossy(dropped.as_bytes())
            ));
        }
        let mut part = out.as_os_str().to_owned();
        part.push(".part");
        let part = PathBuf::from(part);
        let file = File::create(&part).map_err(|e| unwritable(&part, e))?;
        let total = r.content_length().unwrap_or(0);
        let mut w = Counted::new(
            BufWriter::with_capacity(1 << 20, file),
            total,
            file_stage("downloading", out),
            progress.clone(),
        );
        let copied = copy(&mut r, &mut w, &part).and_then(|()| {
            w.flush().map_err(|e| Copy::Other(unwritable(&part, e)))?;
            drop(w);
            std::fs::rename(&part, out).map_err(|e| Copy::Other(unwritable(out, e)))
        });
        if let Err(e) = copied {
            let _ = std::fs::remove_file(&part);
            return Err(match e {
                Copy::Read(e) => local(
                    4,
                    Code::Internal,
                    format!("the download from {} broke off: {e}", self.server),
                ),
                Copy::Other(e) => e,
            });
        }
        Ok(())
    }
}

/// How a streamed copy failed: reading the answer (the service) or writing the file.
enum Copy {
    Read(std::io::Error),
    Other(ClientError),
}

impl From<ClientError> for Copy {
    fn from(e: ClientError) -> Copy {
        Copy::Other(e)
    }
}

fn copy(from: &mut impl Read, to: &mut impl Write, path: &Path) -> Result<(), Copy> {
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = match from.read(&mut buf) {
            Ok(0) => return Ok(()),
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(Copy::Read(e)),
        };
        to.write_all(&buf[..n])
            .map_err(|e| Copy::Other(unwritable(path, e)))?;
    }
}

fn print_json(v: &Value) {
    println!("{}", serde_json::to_string_pretty(v).unwrap_or_default());
}

/// Runs one `pointd client` command.
pub fn run(args: &ClientArgs) -> Result<(), ClientError> {
    let client = Client::new(args)?;
    let mode = args.display.mode();
    let done = command(&client, &args.command, mode);
    for n in client.notes.take() {
        match mode {
            ProgressMode::None => {}
            // Every stderr line stays one JSON object for tools.
            ProgressMode::Json => eprintln!("{}", json!({ "note": n })),
            _ => eprintln!("note: {n}"),
        }
    }
    done
}

fn command(
    client: &Client,
    command: &ClientCommand,
    mode: ProgressMode,
) -> Result<(), ClientError> {
    match command {
        ClientCommand::Upload {
            file,
            name,
            format,
            id_only,
        } => {
            let reporter = Reporter::new(mode);
            let rec =
                client.upload(file, name.as_deref(), format.as_deref(), &reporter.handle())?;
            reporter.finish();
            if *id_only {
                println!("{}", rec["id"].as_str().unwrap_or_default());
            } else {
                print_json(&rec);
            }
        }
        ClientCommand::Job(job) => run_job(client, job, mode)?,
        ClientCommand::Get { id } => print_json(&client.get(&[collection(id), id], &[])?),
        ClientCommand::List {
            what,
            status,
            limit,
        } => print_json(&list(client, *what, status.as_deref(), *limit)?),
        ClientCommand::Cancel { id } => {
            print_json(&client.json(client.http.post(client.url(&["jobs", id, "cancel"], &[])))?)
        }
        ClientCommand::Download { id, format, output } => {
            let reporter = Reporter::new(mode);
            client.download(
                &[collection(id), id, "data"],
                format.as_deref(),
                output,
                &reporter.handle(),
            )?;
            reporter.finish();
        }
        ClientCommand::Delete { id } => {
            if collection(id) == "jobs" {
                return Err(bad_arg(format!(
                    "{id} is a job; jobs are not deleted (cancel it with `pointd client cancel {id}`)"
                )));
            }
            client.send(client.http.delete(client.url(&[collection(id), id], &[])))?;
        }
    }
    Ok(())
}

/// Every item of a listing, following `nextCursor`, up to `limit`.
fn list(
    client: &Client,
    what: Listing,
    status: Option<&str>,
    limit: Option<usize>,
) -> Result<Value, ClientError> {
    let name = match what {
        Listing::Clouds => "clouds",
        Listing::Jobs => "jobs",
        Listing::Images => "images",
    };
    if status.is_some() && !matches!(what, Listing::Jobs) {
        return Err(bad_arg(format!("--status filters jobs, not {name}")));
    }
    let mut items = Vec::new();
    let mut cursor: Option<String> = None;
    loop {
        let page_size = limit.map_or(1000, |l| (l - items.len()).clamp(1, 1000));
        let page_size = page_size.to_string();
        let mut query = vec![("limit", page_size.as_str())];
        if let Some(s) = status {
            query.push(("status", s));
        }
        if let Some(c) = &cursor {
            query.push(("cursor", c.as_str()));
        }
        let page = client.get(&[name], &query)?;
        if let Some(a) = page["items"].as_array() {
            items.extend(a.iter().cloned());
        }
        cursor = page["nextCursor"].as_str().map(str::to_string);
        let full = limit.is_some_and(|l| items.len() >= l);
        if cursor.is_none() || full {
            break;
        }
    }
    if let Some(l) = limit {
        items.truncate(l);
    }
    Ok(Value::Array(items))
}

/// A `--input`-style argument as a cloud id: an existing file is uploaded first; a missing path
/// (one with a `/` or a `.`, which ids never have) is an unreadable input; anything else is an id.
fn cloud_id(client: &Client, arg: &str, progress: &ProgressHandle) -> Result<String, ClientError> {
    let path = Path::new(arg);
    if path.is_file() {
        let rec = client.upload(path, None, None, progress)?;
        return Ok(rec["id"].as_str().unwrap_or_default().to_string());
    }
    if arg.contains(['/', '\\', '.']) {
        return Err(unreadable(path, "no such file"));
    }
    Ok(arg.to_string())
}

/// Reads the job file: the request body of `POST /v1/jobs`, less the inputs the flags give.
fn read_job_file(path: &Path) -> Result<Value, ClientError> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        local(
            2,
            Code::InvalidJson,
            format!("cannot read {}: {e}", path.display()),
        )
    })?;
    let job: Value = serde_json::from_str(&text)
        .map_err(|e| local(2, Code::InvalidJson, format!("{}: {e}", path.display())))?;
    if !job.is_object() {
        return Err(local(
            2,
            Code::InvalidJson,
            format!("{}: a job file is a JSON object", path.display()),
        ));
    }
    Ok(job)
}

fn run_job(client: &Client, args: &JobArgs, mode: ProgressMode) -> Result<(), ClientError> {
    let mut job = read_job_file(&args.job)?;
    let mut inputs = match job["inputs"].take() {
        Value::Null => JobInputs::default(),
        v => serde_json::from_value(v).map_err(|e| {
            local(
                2,
                Code::InvalidJson,
                format!("{}: inputs: {e}", args.job.display()),
            )
        })?,
    };
    let reporter = Reporter::new(mode);
    let progress = reporter.handle();
    if let Some(a) = &args.input {
        inputs.cloud = Some(cloud_id(client, a, &progress)?);
    }
    if let Some(a) = &args.reference {
        inputs.reference = Some(cloud_id(client, a, &progress)?);
    }
    if !args.epochs.is_empty() {
        inputs.epochs = args
            .epochs
            .iter()
            .map(|a| cloud_id(client, a, &progress))
            .collect::<Result<_, _>>()?;
    }
    job["inputs"] = serde_json::to_value(&inputs).unwrap_or_default();
    if let Some(n) = &args.name {
        job["name"] = json!(n);
    }
    let rec = client.json(
        client
            .http
            .post(client.url(&["jobs"], &[]))
            .header("content-type", "application/json")
            .body(job.to_string()),
    )?;
    if !(args.wait || args.download.is_some()) {
        drop(reporter);
        print_json(&rec);
        return Ok(());
    }
    let id = rec["id"].as_str().unwrap_or_default().to_string();
    let rec = follow(client, &id, &progress, mode)?;
    let status: Option<JobStatus> = serde_json::from_value(rec["status"].clone()).ok();
    if status != Some(JobStatus::Succeeded) {
        drop(reporter);
        print_json(&rec);
        let error: Option<ErrorInfo> = serde_json::from_value(rec["error"].clone()).ok();
        let error = error.map_or_else(
            || json!({"code": Code::Canceled, "message": format!("job {id} was canceled")}),
            |e| serde_json::to_value(e).unwrap_or_default(),
        );
        return Err(ClientError {
            exit: 1,
            body: json!({ "error": error }),
        });
    }
    if let Some(dir) = &args.download {
        download_results(client, &rec, dir, args.format.as_deref(), &progress)?;
    }
    reporter.finish();
    print_json(&rec);
    Ok(())
}

/// Long-polls the job until it ends, reporting its stage and fraction. There is no event stream
/// yet, so progress comes from short long-polls (1 s) that answer at once when the job ends.
fn follow(
    client: &Client,
    id: &str,
    progress: &ProgressHandle,
    mode: ProgressMode,
) -> Result<Value, ClientError> {
    let wait = if mode == ProgressMode::None {
        "60"
    } else {
        "1"
    };
    loop {
        let rec = client.get(&["jobs", id], &[("wait", wait)])?;
        let status: Option<JobStatus> = serde_json::from_value(rec["status"].clone()).ok();
        let fraction = rec["progress"]["fraction"].as_f64().unwrap_or(0.0);
        let stage = match rec["progress"]["stage"].as_str() {
            _ if status == Some(JobStatus::Queued) => "queued",
            Some(s) if !s.is_empty() => s,
            _ => "running",
        };
        progress.report(fraction, stage);
        if status.is_none_or(JobStatus::is_terminal) {
            return Ok(rec);
        }
    }
}

/// Downloads every result cloud (as `NAME.EXT`, the cloud's name) and artifact of a finished job
/// into `dir`.
fn download_results(
    client: &Client,
    rec: &Value,
    dir: &Path,
    format: Option<&str>,
    progress: &ProgressHandle,
) -> Result<(), ClientError> {
    std::fs::create_dir_all(dir).map_err(|e| unwritable(dir, e))?;
    let result: JobResult = serde_json::from_value(rec["result"].clone()).map_err(|e| {
        local(
            4,
            Code::Internal,
            format!("the job has no readable result: {e}"),
        )
    })?;
    let ext = match format {
        Some(f) => Some(
            Format::parse(f)
                .ok_or_else(|| bad_arg(format!("unknown --format {f}")))?
                .extension(),
        ),
        None => None,
    };
    let mut taken = std::collections::HashSet::new();
    for id in &result.clouds {
        let cloud = client.get(&["clouds", id], &[])?;
        let name = safe_file_name(cloud["name"].as_str().unwrap_or(id));
        let ext = ext.unwrap_or_else(|| {
            cloud["format"]
                .as_str()
                .and_then(Format::parse)
                .map_or("ply", Format::extension)
        });
        let mut file = format!("{name}.{ext}");
        if !taken.insert(file.clone()) {
            file = format!("{name}-{id}.{ext}");
        }
        client.download(&["clouds", id, "data"], format, &dir.join(file), progress)?;
    }
    let job = rec["id"].as_str().unwrap_or_default();
    for a in &result.artifacts {
        let file = dir.join(safe_file_name(&a.name));
        client.download(&["jobs", job, "artifacts", &a.name], None, &file, progress)?;
    }
    Ok(())
}

/// A server-given name as a file name in the download directory: no separators, not hidden.
fn safe_file_name(name: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| {
            if c == '/' || c == '\\' || c.is_control() {
                '_'
            } else {
                c
            }
        })
        .collect();
    let s = s.trim_start_matches('.');
    if s.is_empty() {
        "result".into()
    } else {
        s.to_string()
    }
}
