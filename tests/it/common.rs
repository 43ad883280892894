//! Shared test helpers: fixture paths, loading clouds, a live server, and the requests every API
//! test makes (post, submit, wait, assert a refusal).
#![allow(dead_code)]

use std::path::PathBuf;

/// Path of a file under `tests/data`.
pub fn data(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(rel)
}

use std::time::Duration;

use pointd::config::Config;

/// An in-process server on an ephemeral port with its own data directory.
pub struct TestServer {
    pub base: String,
    pub dir: tempfile::TempDir,
    running: Option<pointd::app::Running>,
}

impl TestServer {
    pub async fn start() -> TestServer {
        Self::start_with(|_| {}).await
    }

    pub async fn start_with(tweak: impl FnOnce(&mut Config)) -> TestServer {
        let dir = tempfile::tempdir().expect("tempdir");
        Self::start_in(dir, tweak).await
    }

    pub async fn start_in(dir: tempfile::TempDir, tweak: impl FnOnce(&mut Config)) -> TestServer {
        let mut cfg = Config::for_dir(dir.path());
        cfg.threads = 2;
        tweak(&mut cfg);
        let running = pointd::app::start(cfg).await.expect("server starts");
        TestServer {
            base: format!("http://{}", running.addr),
            dir,
            running: Some(running),
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{}", self.base, path)
    }

    /// Stops the server and hands back its data directory (for restart tests).
    pub async fn stop(mut self) -> tempfile::TempDir {
        if let Some(r) = self.running.take() {
            r.stop().await.expect("clean stop");
        }
        self.dir
    }
}

/// Anything that serves the API: an in-process [`TestServer`], or the base URL (`http://host:port`)
/// of a `pointd serve` process.
pub trait Api {
    fn url(&self, path: &str) -> String;
}

impl Api for TestServer {
    fn url(&self, path: &str) -> String {
        format!("{}{}", self.base, path)
    }
}

impl Api for str {
    fn url(&self, path: &str) -> String {
        format!("{self}{path}")
    }
}

impl Api for String {
    fn url(&self, path: &str) -> String {
        format!("{self}{path}")
    }
}

// Callers holding `&TestServer` or `Arc<TestServer>` pass them as they are.
impl<T: Api + ?Sized> Api for &T {
    fn url(&self, path: &str) -> String {
        (**self).url(path)
    }
}

impl<T: Api + ?Sized> Api for std::sync::Arc<T> {
    fn url(&self, path: &str) -> String {
        (**self).url(path)
    }
}

pub fn client() -> reqwest::Client {
    reqwest::Client::builder()
        .timeout(Duration::from_secs(120))
        .build()
        .expect("client")
}

/// The status and JSON body of an answer.
async fn answer(r: reqwest::Response) -> (u16, serde_json::Value) {
    let status = r.status().as_u16();
    (status, r.json().await.expect("json answer"))
}

/// `method path` as `key` (none: no `Authorization` header), with an optional raw body; the
/// status, the headers and the body (JSON when it parses, else null).
pub async fn send_as(
    api: &(impl Api + ?Sized),
    key: Option<&str>,
    method: &str,
    path: &str,
    body: Option<Vec<u8>>,
) -> (u16, reqwest::header::HeaderMap, serde_json::Value) {
    let m = reqwest::Method::from_bytes(method.as_bytes()).expect("method");
    let mut req = client().request(m, api.url(path));
    if let Some(k) = key {
        req = req.bearer_auth(k);
    }
    if let Some(b) = body {
        req = req.body(b);
    }
    let r = req.send().await.expect("request");
    let status = r.status().as_u16();
    let headers = r.headers().clone();
    let bytes = r.bytes().await.expect("body");
    (
        status,
        headers,
        serde_json::from_slice(&bytes).unwrap_or(serde_json::Value::Null),
    )
}

/// POSTs a JSON body to `path`; returns the status and the JSON answer.
pub async fn post_json(
    api: &(impl Api + ?Sized),
    path: &str,
    body: &serde_json::Value,
) -> (u16, serde_json::Value) {
    let r = client()
        .post(api.url(path))
        .json(body)
        .send()
        .await
        .expect("post");
    answer(r).await
}

/// POSTs raw bytes to `path` (an upload); returns the status and the JSON answer.
pub async fn post_bytes(
    api: &(impl Api + ?Sized),
    path: &str,
    body: Vec<u8>,
) -> (u16, serde_json::Value) {
    let r = client()
        .post(api.url(path))
        .body(body)
        .send()
        .await
        .expect("post");
    answer(r).await
}

/// Uploads bytes as a raw body and returns the JSON answer (asserting 201).
pub async fn upload(api: &(impl Api + ?Sized), bytes: Vec<u8>, name: &str) -> serde_json::Value {
    let (status, body) = post_bytes(api, &format!("/v1/clouds?name={name}"), bytes).await;
    assert_eq!(status, 201, "upload failed: {body}");
    body
}

/// Posts a job, asserting 202; returns its id.
/// Runs a parsed job in process on one input cloud (no server, no store).
pub fn run_on_cloud(
    spec: &pointd::jobs::JobSpec,
    cloud: pointd::cloud::PointCloud,
) -> pointd::jobs::JobOutput {
    spec.run(
        pointd::jobs::LoadedInputs {
            cloud: Some(cloud),
            ..Default::default()
        },
        &pointd::algo::NoProgress,
    )
    .expect("job runs")
}

/// Uploads a file under `tests/data`; returns the cloud id.
pub async fn upload_file(api: &(impl Api + ?Sized), rel: &str, name: &str) -> String {
    let bytes = std::fs::read(data(rel)).expect("fixture");
    upload(api, bytes, name).await["id"]
        .as_str()
        .expect("cloud id")
        .to_string()
}

pub async fn submit_job(api: &(impl Api + ?Sized), job: &serde_json::Value) -> String {
    let (status, body) = post_json(api, "/v1/jobs", job).await;
    assert_eq!(status, 202, "job rejected: {job} → {body}");
    body["id"].as_str().expect("id").to_string()
}

/// Posts a job and waits for it to finish; returns the final job JSON.
pub async fn run_job(api: &(impl Api + ?Sized), job: serde_json::Value) -> serde_json::Value {
    let id = submit_job(api, &job).await;
    wait_job(api, &id).await
}

/// Posts a job that must be refused at creation: 400 `invalid_params` whose `details.field` is
/// `field`. Returns the error body for further checks.
pub async fn assert_invalid(
    api: &(impl Api + ?Sized),
    job: &serde_json::Value,
    field: &str,
) -> serde_json::Value {
    let (status, body) = post_json(api, "/v1/jobs", job).await;
    assert_eq!(status, 400, "{job} → {body}");
    assert_eq!(body["error"]["code"], "invalid_params", "{job} → {body}");
    assert_eq!(body["error"]["details"]["field"], field, "{job} → {body}");
    body
}

/// Asks for a job to be canceled; returns the status and the JSON answer.
pub async fn cancel_job(api: &(impl Api + ?Sized), id: &str) -> (u16, serde_json::Value) {
    let r = client()
        .post(api.url(&format!("/v1/jobs/{id}/cancel")))
        .send()
        .await
        .expect("cancel");
    answer(r).await
}

/// Long-polls a job until it is terminal; returns the final job JSON.
pub async fn wait_job(api: &(impl Api + ?Sized), id: &str) -> serde_json::Value {
    for _ in 0..20 {
        let j = get_json(api, &format!("/v1/jobs/{id}?wait=30")).await;
        let s = j["status"].as_str().unwrap_or("");
        if matches!(s, "succeeded" | "failed" | "canceled") {
            return j;
        }
    }
    panic!("job {id} did not finish");
}

pub async fn download(api: &(impl Api + ?Sized), cloud: &str, format: Option<&str>) -> Vec<u8> {
    let q = format.map(|f| format!("?format={f}")).unwrap_or_default();
    let r = client()
        .get(api.url(&format!("/v1/clouds/{cloud}/data{q}")))
        .send()
        .await
        .expect("download");
    assert_eq!(r.status(), 200);
    r.bytes().await.expect("bytes").to_vec()
}

/// A deterministic LiDAR-ish test cloud: a ground grid plus a box, with intensity.
pub fn synthetic_cloud(n: usize, offset: [f64; 3]) -> pointd::cloud::PointCloud {
    use pointd::cloud::{FieldData, PointCloud, ScalarType};
    let side = (n as f64).sqrt().ceil() as usize;
    let mut positions = Vec::with_capacity(n);
    let mut intensity = Vec::with_capacity(n);
    let mut state = 0x9e3779b97f4a7c15u64;
    let mut rnd = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    for i in 0..n {
        let (gx, gy) = ((i % side) as f64 * 0.05, (i / side) as f64 * 0.05);
        let z = if gx > 5.0 && gx < 7.0 && gy > 5.0 && gy < 7.0 {
            1.5
        } else {
            0.0
        };
        positions.push([
            offset[0] + gx + rnd() * 0.01,
            offset[1] + gy + rnd() * 0.01,
            offset[2] + z + rnd() * 0.01,
        ]);
        intensity.push((rnd() * 255.0) as f32);
    }
    let mut c = PointCloud::from_positions(positions);
    c.position_type = ScalarType::F64;
    c.set_field("intensity", FieldData::F32(intensity));
    c
}

pub fn encode_ply(cloud: &pointd::cloud::PointCloud) -> Vec<u8> {
    let mut out = Vec::new();
    pointd::io::encode(pointd::io::Format::Ply, cloud, &mut out).expect("encode");
    out
}

pub fn decode_ply(bytes: &[u8]) -> pointd::cloud::PointCloud {
    pointd::io::decode(
        pointd::io::Format::Ply,
        bytes,
        pointd::io::DecodeLimits::default(),
    )
    .expect("decode")
}

/// The eight reference clouds: (name in `tests/data/reference`, path under `tests/data`).
pub const REFERENCE_CLOUDS: [(&str, &str); 8] = [
    ("airplane", "ply/airplane.ply"),
    ("cow", "ply/cow.ply"),
    ("big_porsche", "ply/big_porsche.ply"),
    ("lamppost", "fixtures/lamppost.ply"),
    (
        "min_cut_segmentation_tutorial",
        "fixtures/min_cut_segmentation_tutorial.ply",
    ),
    ("milk", "fixtures/milk.ply"),
    ("samp11-utm", "fixtures/samp11-utm.ply"),
    ("street_a", "scenes/street_a.ply"),
];

/// Reads a reference JSON from `tests/data/reference`.
pub fn reference(name: &str, op: &str) -> serde_json::Value {
    let p = data(&format!("reference/{name}.{op}.json"));
    let s = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&s).unwrap()
}

/// Positions of a PLY under `tests/data`, read with the service's reader.
/// Note: it stores ASCII `float` properties as f32, whereas Open3D (rply) keeps the parsed doubles;
/// the reference tests pass either way.
pub fn load_positions(rel: &str) -> Vec<[f64; 3]> {
    load_ply(rel).positions
}

/// Reads a PLY under `tests/data` with the service's reader.
pub fn load_ply(rel: &str) -> pointd::cloud::PointCloud {
    let f = std::fs::File::open(data(rel)).unwrap();
    pointd::io::ply::read(
        std::io::BufReader::new(f),
        pointd::io::DecodeLimits::default(),
    )
    .unwrap()
}

/// GETs a path and decodes the JSON body.
pub async fn get_json(api: &(impl Api + ?Sized), path: &str) -> serde_json::Value {
    client()
        .get(api.url(path))
        .send()
        .await
        .expect("get")
        .json()
        .await
        .expect("json")
}

/// Downloads a job artifact from its listing entry, checking the status, media type and size
/// against that entry.
pub async fn fetch_artifact(api: &(impl Api + ?Sized), a: &serde_json::Value) -> Vec<u8> {
    let r = client()
        .get(api.url(a["href"].as_str().expect("href")))
        .send()
        .await
        .expect("artifact");
    assert_eq!(r.status(), 200);
    assert_eq!(
        r.headers()["content-type"],
        a["mediaType"].as_str().expect("media")
    );
    let body = r.bytes().await.expect("bytes").to_vec();
    assert_eq!(body.len() as u64, a["sizeBytes"].as_u64().expect("size"));
    body
}

/// The first result cloud of a job, which must have succeeded, downloaded and decoded.
pub async fn result_cloud(
    api: &(impl Api + ?Sized),
    job: &serde_json::Value,
) -> pointd::cloud::PointCloud {
    assert_eq!(job["status"], "succeeded", "{job}");
    let id = job["result"]["clouds"][0].as_str().expect("result cloud");
    decode_ply(&download(api, id, None).await)
}

/// Writes a PLY whose header promises 5 vertices and whose body has 1 (malformed_cloud), in `dir`.
pub fn truncated_ply(dir: &std::path::Path) -> PathBuf {
    let p = dir.join("junk.ply");
    std::fs::write(
        &p,
        "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nend_header\n1\n",
    )
    .expect("junk");
    p
}

/// Runs `pointd run ARGS` (the binary this test build made) and returns its output.
pub fn pointd_run(args: &[&std::ffi::OsStr]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_pointd"))
        .arg("run")
        .args(args)
        .output()
        .expect("run pointd")
}

/// Runs `pointd client --server BASE ARGS` (the binary this test build made) without blocking the
/// runtime that serves BASE; `POINTD_URL` and `POINTD_KEY` are cleared so the flags decide.
pub async fn pointd_client(base: &str, args: &[&str]) -> std::process::Output {
    tokio::process::Command::new(env!("CARGO_BIN_EXE_pointd"))
        .arg("client")
        .arg("--server")
        .arg(base)
        .args(args)
        .env_remove("POINTD_URL")
        .env_remove("POINTD_KEY")
        .output()
        .await
        .expect("run pointd client")
}
