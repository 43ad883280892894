//! Crash recovery with a real process: SIGKILL `pointd serve` mid-job, restart on the same data dir, and
//! the job completes with a verifiable result.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::json;

use crate::common::*;

pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .expect("bind")
        .local_addr()
        .expect("addr")
        .port()
}

fn spawn_server(dir: &std::path::Path, port: u16) -> Child {
    spawn_server_with(dir, port, &[])
}

/// `pointd serve` on `dir` and `port`, one worker, with extra environment variables.
pub fn spawn_server_with(dir: &std::path::Path, port: u16, env: &[(&str, &str)]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_pointd"))
        .envs(env.iter().copied())
        .args([
            "serve",
            "--bind",
            &format!("127.0.0.1:{port}"),
            "--workers",
            "1",
            "--threads",
            "2",
        ])
        .arg("--data-dir")
        .arg(dir)
        .env("POINTD_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn pointd")
}

pub async fn wait_healthy(base: &str) {
    let t = Instant::now();
    while t.elapsed() < Duration::from_secs(30) {
        if let Ok(r) = client().get(format!("{base}/v1/health")).send().await
            && r.status() == 200
        {
            return;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("server at {base} did not become healthy");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_killed_mid_run_completes_after_restart() {
    let dir = tempfile::tempdir().expect("tempdir");
    let port = free_port();
    let base = format!("http://127.0.0.1:{port}");
    let mut child = spawn_server(dir.path(), port);
    wait_healthy(&base).await;
    let bytes = encode_ply(&synthetic_cloud(4_000_000, [0.0; 3]));
    let rec = upload(&base, bytes, "big").await;
    let id = submit_job(
        &base,
        &json!({"type": "downsample", "inputs": {"cloud": rec["id"]}, "params": {"method": "voxel", "voxelSize": 0.01}}),
    )
    .await;
    loop {
        let j = get_json(&base, &format!("/v1/jobs/{id}")).await;
        match j["status"].as_str() {
            Some("queued") => tokio::time::sleep(Duration::from_millis(2)).await,
            Some("running") => break,
            other => {
                panic!("job finished before it could be killed ({other:?}); make the input bigger")
            }
        }
    }
    child.kill().expect("SIGKILL");
    let _ = child.wait();

    let mut child = spawn_server(dir.path(), port);
    wait_healthy(&base).await;
    let done = wait_job(&base, &id).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    assert_eq!(done["attempts"], 2, "{done}");
    let out = done["result"]["clouds"][0].as_str().expect("result");
    let meta = get_json(&base, &format!("/v1/clouds/{out}")).await;
    let body = download(&base, out, None).await;
    let sha = {
        use sha2::Digest;
        hex::encode(sha2::Sha256::digest(&body))
    };
    assert_eq!(
        meta["sha256"].as_str(),
        Some(sha.as_str()),
        "blob does not verify"
    );
    assert_eq!(
        decode_ply(&body).len() as u64,
        done["result"]["summary"]["outputPoints"]
            .as_u64()
            .expect("count")
    );
    // Exactly one result cloud: the killed attempt left nothing behind.
    let list = get_json(&base, "/v1/clouds?uploaded=false").await;
    assert_eq!(list["items"].as_array().map(Vec::len), Some(1), "{list}");
    let _ = child.kill();
    let _ = child.wait();
}
