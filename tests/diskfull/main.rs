//! Disk-full behaviour on a real small filesystem: each test mounts its own tmpfs (root only; CI is
//! root), runs `pointd serve` on it as a child process (so it can be killed with SIGKILL), fills it,
//! and checks 507s, health, deletes that give space back, degraded restarts and jobs. Own test binary:
//! mounts and child processes stay out of the main suite.

#![allow(clippy::unwrap_used, clippy::expect_used)]

#[path = "../it/common.rs"]
mod common;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use sha2::Digest;

use common::{client, encode_ply, synthetic_cloud};

const MIB: u64 = 1 << 20;
/// The watermark and reserve every test server runs with.
const MIN_FREE: u64 = 4 * MIB;
const RESERVE: u64 = 2 * MIB;

/// A tmpfs mounted on a fresh directory; unmounted on drop, also when a test panics.
struct Mount {
    dir: tempfile::TempDir,
}

impl Mount {
    fn new(size_mib: u64) -> Mount {
        // SAFETY: geteuid has no preconditions.
        let euid = unsafe { libc::geteuid() };
        assert!(
            euid == 0,
            "the disk-full tests mount a tmpfs and must run as root (CI does); run them with sudo \
             or skip this test binary (cargo test --test it) on a workstation"
        );
        let dir = tempfile::tempdir().expect("tempdir");
        let st = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size_mib}m"), "tmpfs"])
            .arg(dir.path())
            .status()
            .expect("run mount");
        assert!(st.success(), "mount -t tmpfs failed: {st}");
        Mount { dir }
    }

    fn path(&self) -> &Path {
        self.dir.path()
    }

    /// Free bytes plus the reserve files under `data`: what deletes give back shows here even when the
    /// service re-creates its reserve from the returned space at the same moment.
    fn free_or_reserved(&self, data: &Path) -> u64 {
        let reserved: u64 = ["pointd.db.reserve", "blobs.db.reserve"]
            .iter()
            .filter_map(|f| std::fs::metadata(data.join(f)).ok())
            .map(|m| m.len())
            .sum();
        self.free() + reserved
    }

    fn free(&self) -> u64 {
        pointd::store::space::statvfs(self.path())
            .expect("statvfs")
            .0
    }

    /// Writes a file outside the data directory until at most `leave` bytes are free: the disk
    /// filling from another source, or the last bytes the service could not use.
    fn fill(&self, name: &str, leave: u64) {
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(self.path().join(name))
            .expect("filler");
        let big = vec![0x5au8; MIB as usize];
        loop {
            let free = self.free();
            if free <= leave {
                break;
            }
            let n = (free - leave).min(MIB) as usize;
            match f.write_all(&big[..n]) {
                Ok(()) => {}
                Err(e) if e.raw_os_error() == Some(libc::ENOSPC) => break,
                Err(e) => panic!("filling: {e}"),
            }
            let _ = f.flush();
        }
    }
}

impl Drop for Mount {
    fn drop(&mut self) {
        let ok = Command::new("umount")
            .arg(self.dir.path())
            .status()
            .is_ok_and(|s| s.success());
        if !ok {
            let _ = Command::new("umount")
                .arg("-l")
                .arg(self.dir.path())
                .status();
        }
    }
}

/// `pointd serve` as a child process; killed on drop.
struct Server {
    child: Child,
    base: String,
    data: PathBuf,
}

impl Server {
    async fn start(data: &Path) -> Server {
        // The port is picked by binding :0 and released before the child binds it, so another test
        // can take it in between; a child that exits at once is started again on a new port.
        for _ in 0..5 {
            let port = std::net::TcpListener::bind("127.0.0.1:0")
                .expect("bind")
                .local_addr()
                .expect("addr")
                .port();
            let child = Command::new(env!("CARGO_BIN_EXE_pointd"))
                .args(["serve", "--workers", "1", "--threads", "2"])
                .args(["--bind", &format!("127.0.0.1:{port}")])
                .args(["--min-free-bytes", &MIN_FREE.to_string()])
                .args(["--reserve-bytes", &RESERVE.to_string()])
                .arg("--data-dir")
                .arg(data)
                .env("POINTD_LOG", "warn")
                .stdout(Stdio::null())
                .stderr(Stdio::inherit())
                .spawn()
                .expect("spawn pointd");
            let mut srv = Server {
                child,
                base: format!("http://127.0.0.1:{port}"),
                data: data.to_path_buf(),
            };
            let t = Instant::now();
            loop {
                if let Ok(r) = client().get(srv.url("/v1/health")).send().await
                    && r.status() == 200
                {
                    return srv;
                }
                if let Some(status) = srv.child.try_wait().expect("try_wait") {
                    eprintln!("pointd exited at start ({status}); retrying on another port");
                    break;
                }
                hang_guard(t, || format!("pointd did not come up on {}", srv.base));
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
        panic!("pointd exited at start five times");
    }

    fn url(&self, p: &str) -> String {
        format!("{}{p}", self.base)
    }

    fn kill9(mut self) -> PathBuf {
        self.child.kill().expect("SIGKILL");
        let _ = self.child.wait();
        self.data.clone()
    }

    async fn health(&self) -> Value {
        get(&self.url("/v1/health")).await.1
    }

    /// Polls health until `storage.status` is `want`; a generous timeout only catches a hang.
    async fn wait_storage(&self, want: &str) -> Value {
        let t = Instant::now();
        loop {
            let h = self.health().await;
            if h["storage"]["status"] == want {
                return h;
            }
            hang_guard(t, || format!("storage never became {want}: {h}"));
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    async fn upload(&self, bytes: Vec<u8>, name: &str) -> (u16, Value) {
        let r = client()
            .post(self.url(&format!("/v1/clouds?name={name}")))
            .body(bytes)
            .send()
            .await
            .expect("upload");
        let s = r.status().as_u16();
        (s, r.json().await.expect("json"))
    }

    async fn post_job(&self, job: Value) -> (u16, Value) {
        let r = client()
            .post(self.url("/v1/jobs"))
            .json(&job)
            .send()
            .await
            .expect("post job");
        let s = r.status().as_u16();
        (s, r.json().await.expect("json"))
    }

    async fn job(&self, id: &str) -> Value {
        get(&self.url(&format!("/v1/jobs/{id}"))).await.1
    }

    async fn wait_job(&self, id: &str) -> Value {
        for _ in 0..20 {
            let j = get(&self.url(&format!("/v1/jobs/{id}?wait=30"))).await.1;
            if matches!(
                j["status"].as_str(),
                Some("succeeded" | "failed" | "canceled")
            ) {
                return j;
            }
        }
        panic!("job {id} did not finish");
    }

    async fn delete(&self, cloud: &str) -> u16 {
        client()
            .delete(self.url(&format!("/v1/clouds/{cloud}")))
            .send()
            .await
            .expect("delete")
            .status()
            .as_u16()
    }

    /// Downloads a cloud and checks its bytes against the sha256 recorded at upload.
    async fn verify(&self, cloud: &str, sha: &str) {
        let r = client()
            .get(self.url(&format!("/v1/clouds/{cloud}/data")))
            .send()
            .await
            .expect("download");
        let status = r.status();
        let body = r.bytes().await.expect("bytes");
        assert_eq!(
            status,
            200,
            "download of {cloud}: {}",
            String::from_utf8_lossy(&body[..body.len().min(500)])
        );
        assert_eq!(
            hex::encode(sha2::Sha256::digest(&body)),
            sha,
            "cloud {cloud} changed"
        );
    }

    /// Blobs in the blob database (complete or partial), read beside the running server.
    async fn blob_count(&self) -> i64 {
        let opts = sqlx::sqlite::SqliteConnectOptions::new()
            .filename(self.data.join("blobs.db"))
            .read_only(true);
        let pool = sqlx::SqlitePool::connect_with(opts)
            .await
            .expect("open blobs.db");
        let n: i64 = sqlx::query_scalar("select count(*) from blob")
            .fetch_one(&pool)
            .await
            .expect("count");
        pool.close().await;
        n
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Catches a hang, never a slow machine: the limit is minutes above any normal run.
fn hang_guard(start: Instant, what: impl FnOnce() -> String) {
    if start.elapsed() > Duration::from_secs(120) {
        panic!("hung: {}", what());
    }
}

async fn get(url: &str) -> (u16, Value) {
    let r = client().get(url).send().await.expect("get");
    let s = r.status().as_u16();
    (s, r.json().await.unwrap_or(Value::Null))
}

/// A distinct ~2 MB binary PLY (70k points of f64 xyz + f32 intensity).
fn cloud_bytes(i: usize) -> Vec<u8> {
    encode_ply(&synthetic_cloud(70_000, [i as f64 * 100.0, 0.0, 0.0]))
}

fn sha(bytes: &[u8]) -> String {
    hex::encode(sha2::Sha256::digest(bytes))
}

fn assert_507(status: u16, body: &Value, what: &str) {
    assert_eq!(status, 507, "{what}: {body}");
    assert_eq!(
        body["error"]["code"], "insufficient_storage",
        "{what}: {body}"
    );
    assert!(body["error"]["message"].is_string(), "{what}: {body}");
}

/// Uploads distinct clouds until the service refuses one with 507; returns (id, sha256) of the stored ones.
async fn upload_until_507(srv: &Server) -> Vec<(String, String)> {
    let mut stored = Vec::new();
    for i in 0..200 {
        let bytes = cloud_bytes(i);
        let r = client()
            .post(srv.url(&format!("/v1/clouds?name=c{i}")))
            .body(bytes.clone())
            .send()
            .await;
        let Ok(r) = r else {
            // Refused up front by its declared length: the server answered and closed while the
            // client was still sending the body, so reqwest saw a broken pipe, not the status. The
            // same declared length over a raw socket shows what was answered.
            let line = declared_upload_status(srv, bytes.len() as u64).await;
            assert!(
                line.contains(" 507 "),
                "the upload that meets the watermark: {line}"
            );
            return stored;
        };
        let s = r.status().as_u16();
        let body: Value = r.json().await.expect("json");
        if s == 507 {
            assert_507(s, &body, "the upload that meets the watermark");
            return stored;
        }
        assert_eq!(s, 201, "{body}");
        assert_eq!(body["sha256"], sha(&bytes));
        stored.push((body["id"].as_str().expect("id").to_string(), sha(&bytes)));
    }
    panic!("the disk never filled");
}

/// A small distinct PLY (~14 KB): a refused upload's whole body fits in the socket buffers, so the
/// client finishes sending before it reads the 507. A large body would have the server answer and
/// close while the client is still writing, which reqwest reports as a broken pipe, not a status;
/// the refusal of a large declared body is checked over a raw socket instead.
fn small_cloud_bytes(i: usize) -> Vec<u8> {
    encode_ply(&synthetic_cloud(500, [i as f64 * 100.0, 0.0, 0.0]))
}

/// Every write path of the API, each expected to answer 507 with the error shape.
async fn assert_writes_refused(srv: &Server, some_cloud: &str) {
    let (s, b) = srv.upload(small_cloud_bytes(999), "late").await;
    assert_507(s, &b, "raw upload");
    let part = reqwest::multipart::Part::bytes(small_cloud_bytes(998)).file_name("late.ply");
    let r = client()
        .post(srv.url("/v1/clouds"))
        .multipart(reqwest::multipart::Form::new().part("file", part))
        .send()
        .await
        .expect("multipart");
    let s = r.status().as_u16();
    assert_507(s, &r.json().await.expect("json"), "multipart upload");
    let r = client()
        .post(srv.url("/v1/images?name=depth"))
        .body(vec![0u8; 4096])
        .send()
        .await
        .expect("image");
    let s = r.status().as_u16();
    assert_507(s, &r.json().await.expect("json"), "image upload");
    let (s, b) = srv
        .post_job(
            json!({"type": "downsample", "inputs": {"cloud": some_cloud},
            "params": {"method": "voxel", "voxelSize": 0.5}}),
        )
        .await;
    assert_507(s, &b, "job creation");
}

/// Sends only the headers of an upload declaring `len` bytes and returns the status line the server
/// answers with before a single body byte was sent.
async fn declared_upload_status(srv: &Server, len: u64) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let addr = srv.base.trim_start_matches("http://").to_string();
    let mut s = tokio::net::TcpStream::connect(&addr)
        .await
        .expect("connect");
    let head = format!(
        "POST /v1/clouds HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/octet-stream\r\n\
         Content-Length: {len}\r\nConnection: close\r\n\r\n"
    );
    s.write_all(head.as_bytes()).await.expect("send headers");
    let mut buf = vec![0u8; 1024];
    let n = tokio::time::timeout(Duration::from_secs(60), s.read(&mut buf))
        .await
        .expect("the server waited for the body instead of refusing up front")
        .expect("read");
    String::from_utf8_lossy(&buf[..n])
        .lines()
        .next()
        .unwrap_or("")
        .to_string()
}

/// Scenarios 1 and 2: fill the disk through the API and from outside, every write path answers 507 and
/// health says full; reads keep working; deletes succeed, the space really returns to the filesystem,
/// the reserve is re-created and uploads work again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fill_then_delete_until_uploads_work_again() {
    let mnt = Mount::new(48);
    let srv = Server::start(&mnt.path().join("data")).await;
    let h = srv.wait_storage("ok").await;
    assert_eq!(h["storage"]["minFreeBytes"], MIN_FREE, "{h}");
    // The reserve files are written by the housekeeping loop just after start.
    let t = Instant::now();
    while srv.health().await["storage"]["reserveBytes"] != 2 * RESERVE {
        hang_guard(t, || "no reserve".to_string());
        tokio::time::sleep(Duration::from_millis(50)).await;
    }

    let stored = upload_until_507(&srv).await;
    assert!(stored.len() >= 5, "only {} uploads fitted", stored.len());
    // The watermark refuses a declared length up front, before any byte of the body is sent.
    let line = declared_upload_status(&srv, 64 * MIB).await;
    assert!(line.contains(" 507 "), "{line}");

    // Another process takes the rest: the disk is now really full.
    mnt.fill("filler", 0);
    let h = srv.wait_storage("full").await;
    assert!(
        h["storage"]["freeBytes"].as_u64().expect("free") < MIN_FREE,
        "{h}"
    );
    assert_writes_refused(&srv, &stored[0].0).await;

    // Reads, lists and downloads still work.
    let (s, list) = get(&srv.url("/v1/clouds?limit=1000")).await;
    assert_eq!(s, 200);
    assert_eq!(list["items"].as_array().expect("items").len(), stored.len());
    for (id, sha) in &stored {
        srv.verify(id, sha).await;
    }

    // Dig out through the API: each delete succeeds and its space comes back to the filesystem.
    let mut deleted = 0;
    for (id, _) in &stored {
        let before = mnt.free_or_reserved(&srv.data);
        let h_before = srv.health().await;
        assert_eq!(srv.delete(id).await, 204, "delete {id} on a full disk");
        deleted += 1;
        let t = Instant::now();
        while mnt.free_or_reserved(&srv.data) < before + MIB {
            hang_guard(t, || {
                format!(
                    "deleting {id} (delete {deleted}) gave no space back ({} -> {} bytes free); \
                     health before {h_before}",
                    before,
                    mnt.free_or_reserved(&srv.data)
                )
            });
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        // Enough once storage is back to ok (reserve re-created) with room for one more upload.
        let h = srv.health().await;
        if h["storage"]["status"] == "ok" && mnt.free() > MIN_FREE + 3 * MIB {
            break;
        }
    }
    let h = srv.wait_storage("ok").await;
    assert_eq!(
        h["storage"]["reserveBytes"],
        2 * RESERVE,
        "reserve re-created: {h}"
    );
    assert!(deleted < stored.len(), "had to delete everything: {h}");
    let (s, b) = srv.upload(cloud_bytes(500), "again").await;
    assert_eq!(s, 201, "upload after digging out: {b}");
    for (id, sha) in &stored[deleted..] {
        srv.verify(id, sha).await;
    }
}

/// A job whose sensor looks at the sky: many rays, no returns, so it computes for a while and writes
/// an (almost) empty cloud.
fn slow_job() -> Value {
    json!({"type": "simulate", "params": {
        "method": "lidar", "seed": 1,
        "sensor": {"elevationsDeg": [20, 30, 40, 50, 60, 70, 80, 85], "azimuthResolutionDeg": 0.01},
        "scene": {"ground": {"z": 0}},
        "trajectory": {"start": [0, 0, 1.8], "end": [10, 0, 1.8], "frames": 200}
    }})
}

/// A job that writes a result cloud of several MB from no input (its estimated output is 0, so the
/// watermark does not hold it back).
fn big_output_job() -> Value {
    json!({"type": "simulate", "params": {
        "method": "lidar", "seed": 2,
        "sensor": {"preset": "vlp16", "azimuthResolutionDeg": 0.05},
        "scene": {"ground": {"z": 0}},
        "trajectory": {"start": [0, 0, 1.8], "end": [10, 0, 1.8], "frames": 8}
    }})
}

/// Scenario 4 (without a restart): a job running when its own output fills the disk fails with
/// `insufficient_storage` and leaves no blob behind; a job whose estimated output would cross the
/// watermark stays queued, then runs once deletes make room.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn jobs_as_the_disk_fills_fail_cleanly_or_wait() {
    let mnt = Mount::new(48);
    let srv = Server::start(&mnt.path().join("data")).await;
    srv.wait_storage("ok").await;
    // ~7 MB each: the held job's estimate (its input's size) must stay over the budget even when a
    // checkpoint gives the WAL's few MB back after the fill.
    let mut clouds = Vec::new();
    for i in 0..3 {
        let bytes = encode_ply(&synthetic_cloud(250_000, [i as f64 * 100.0, 0.0, 0.0]));
        let (s, b) = srv.upload(bytes, &format!("c{i}")).await;
        assert_eq!(s, 201, "{b}");
        clouds.push(b["id"].as_str().expect("id").to_string());
    }
    // Leave 1 MiB above the watermark: too little for a ~7 MB filter result or the big output.
    let t = Instant::now();
    while srv.health().await["storage"]["reserveBytes"] != 2 * RESERVE {
        hang_guard(t, || "no reserve".to_string());
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    mnt.fill("filler", MIN_FREE + MIB);
    srv.wait_storage("ok").await;

    let (s, held) = srv
        .post_job(json!({"type": "filter", "inputs": {"cloud": clouds[0]},
            "params": {"method": "radiusOutlier", "nbPoints": 0, "radius": 0.001}}))
        .await;
    assert_eq!(s, 202, "{held}");
    let held = held["id"].as_str().expect("id").to_string();
    let (s, big) = srv.post_job(big_output_job()).await;
    assert_eq!(s, 202, "{big}");
    let big = big["id"].as_str().expect("id").to_string();

    let done = srv.wait_job(&big).await;
    assert_eq!(done["status"], "failed", "{done}");
    assert_eq!(done["error"]["code"], "insufficient_storage", "{done}");
    let (_, results) = get(&srv.url(&format!("/v1/clouds?sourceJob={big}"))).await;
    assert_eq!(results["items"], json!([]), "{results}");
    // Its partial result is gone: the blob database holds exactly the three uploads.
    assert_eq!(srv.blob_count().await, 3);
    // The older job was skipped by the claim, not lost.
    let j = srv.job(&held).await;
    assert_eq!(j["status"], "queued", "{j}");
    assert_eq!(j["attempts"], 0, "{j}");

    // Make room through the API; the held job then runs and succeeds.
    assert_eq!(srv.delete(&clouds[1]).await, 204);
    assert_eq!(srv.delete(&clouds[2]).await, 204);
    let done = srv.wait_job(&held).await;
    assert_eq!(done["status"], "succeeded", "{done}");
}

/// Scenarios 3 and 4 with a restart: SIGKILL while the disk is full and a job is running; the restart
/// comes up degraded, every blob verifies, writes answer 507, the interrupted job is kept and, once
/// deletes make room, it runs again and succeeds.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_while_full_restarts_degraded_without_losing_jobs() {
    let mnt = Mount::new(48);
    let data = mnt.path().join("data");
    let srv = Server::start(&data).await;
    srv.wait_storage("ok").await;
    let mut stored = Vec::new();
    for i in 0..6 {
        let bytes = cloud_bytes(i);
        let (s, b) = srv.upload(bytes.clone(), &format!("c{i}")).await;
        assert_eq!(s, 201, "{b}");
        stored.push((b["id"].as_str().expect("id").to_string(), sha(&bytes)));
    }
    let (s, job) = srv.post_job(slow_job()).await;
    assert_eq!(s, 202, "{job}");
    let job = job["id"].as_str().expect("id").to_string();
    let t = Instant::now();
    while srv.job(&job).await["status"] != "running" {
        hang_guard(t, || "job never started".to_string());
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    mnt.fill("filler", 0);
    srv.wait_storage("full").await;
    let j = srv.job(&job).await;
    assert_eq!(
        j["status"], "running",
        "the job must still run at the kill: {j}"
    );
    srv.kill9();

    let srv = Server::start(&data).await;
    let h = srv.health().await;
    assert_eq!(h["storage"]["status"], "full", "{h}");
    for (id, sha) in &stored {
        srv.verify(id, sha).await;
    }
    let (s, b) = srv.upload(small_cloud_bytes(77), "late").await;
    assert_507(s, &b, "upload after the restart");
    // Not lost: re-queued (recovery used the reserve), or still waiting to be re-queued.
    let j = srv.job(&job).await;
    let waiting = j["status"] == "running" && h["storage"]["recoveryPending"] == true;
    assert!(j["status"] == "queued" || waiting, "{j} {h}");

    for (id, _) in &stored[..3] {
        assert_eq!(srv.delete(id).await, 204, "delete {id} after the restart");
    }
    srv.wait_storage("ok").await;
    let done = srv.wait_job(&job).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    assert_eq!(done["attempts"], 2, "{done}");
    for (id, sha) in &stored[3..] {
        srv.verify(id, sha).await;
    }
}
