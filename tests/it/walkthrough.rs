//! Runs the README's walkthroughs verbatim (bar host and fixture path) against a live server: the
//! curl ones, and the `pointd client` one with the binary this test build made on PATH.

use crate::common::*;

/// The bash block of README.md between `<!-- {marker}:begin -->` and `<!-- {marker}:end -->`.
fn walkthrough_script(marker: &str) -> String {
    let readme =
        std::fs::read_to_string(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md"))
            .expect("README");
    let start = readme
        .find(&format!("<!-- {marker}:begin -->"))
        .expect("walkthrough begin marker");
    let end = readme
        .find(&format!("<!-- {marker}:end -->"))
        .expect("walkthrough end marker");
    let block = &readme[start..end];
    let code_start = block.find("```bash\n").expect("bash block") + "```bash\n".len();
    let code_end = block[code_start..].find("```").expect("block end") + code_start;
    block[code_start..code_end].to_string()
}

/// Runs a README block against `srv` in a fresh directory (fixture paths made absolute, and
/// `./data` the server's data directory); asserts it succeeds and returns the directory and stdout.
async fn run_block(srv: &TestServer, marker: &str) -> (tempfile::TempDir, String) {
    let host = srv.base.trim_start_matches("http://").to_string();
    let script = walkthrough_script(marker)
        .replace("localhost:8080", &host)
        .replace(
            "--data-dir ./data",
            &format!("--data-dir {}", srv.dir.path().display()),
        )
        .replace(
            "tests/data/",
            &format!("{}/tests/data/", env!("CARGO_MANIFEST_DIR")),
        );
    let work = tempfile::tempdir().expect("tempdir");
    let bin = std::path::Path::new(env!("CARGO_BIN_EXE_pointd"))
        .parent()
        .expect("bin dir");
    let path = format!(
        "{}:{}",
        bin.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let out = tokio::process::Command::new("bash")
        .arg("-c")
        .arg(format!("set -euo pipefail\n{script}"))
        .current_dir(work.path())
        .env("PATH", path)
        .output()
        .await
        .expect("run bash");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "README block {marker} failed\n--- stdout\n{stdout}\n--- stderr\n{stderr}"
    );
    (work, stdout)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn readme_walkthrough_runs_verbatim() {
    for tool in ["bash", "curl", "jq"] {
        let ok = std::process::Command::new("sh")
            .arg("-c")
            .arg(format!("command -v {tool}"))
            .output()
            .map(|o| o.status.success())
            .unwrap_or(false);
        assert!(
            ok,
            "the README walkthrough needs `{tool}` on PATH (apt-get install {tool})"
        );
    }
    let srv = TestServer::start().await;
    let (work, stdout) = run_block(&srv, "walkthrough").await;
    // It downloaded the voxel result; its point count is Open3D's for airplane at voxel 20.
    let result = std::fs::read(work.path().join("airplane-voxel.ply")).expect("walkthrough output");
    let cloud = pointd::io::decode(
        pointd::io::Format::PlyAscii,
        result.as_slice(),
        Default::default(),
    )
    .expect("decode");
    let reference: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(data("reference/airplane.voxel.json")).expect("ref"),
    )
    .expect("json");
    assert_eq!(
        cloud.len() as u64,
        reference["count"].as_u64().expect("count")
    );
    assert!(
        stdout.contains("\"code\":\"unsupported_format\""),
        "error example missing from output:\n{stdout}"
    );
    srv.stop().await;
}

/// Issue #5's "simulate a street, clean it, find what moved": exactly one change region, at the car
/// that moved from x = 6 to x = 7 (4.2 m long, 1.8 m wide, centred at y = 4).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn readme_street_walkthrough_finds_the_moved_car() {
    let srv = TestServer::start().await;
    let (work, _) = run_block(&srv, "walkthrough-street").await;
    let change: serde_json::Value = serde_json::from_slice(
        &std::fs::read(work.path().join("change.json")).expect("change.json"),
    )
    .expect("json");
    let regions = change["regions"].as_array().expect("regions");
    assert_eq!(regions.len(), 1, "{change:#}");
    let r = &regions[0];
    let lo = |i: usize| r["bbox"]["min"][i].as_f64().expect("bbox");
    let hi = |i: usize| r["bbox"]["max"][i].as_f64().expect("bbox");
    // The car's old and new extents along x are [3.9, 8.1] and [4.9, 9.1]; the region lies
    // within their union (plus the 0.3 m core spacing) and covers both ends.
    assert!(lo(0) > 3.3 && lo(0) < 4.5, "{r}");
    assert!(hi(0) > 8.5 && hi(0) < 9.7, "{r}");
    assert!(lo(1) > 2.5 && hi(1) < 5.5, "{r}");
    assert!(hi(2) < 2.0, "{r}");
    // Every significant core point is in that region: nothing else changed.
    assert_eq!(r["count"], change["significant"]["count"], "{change:#}");
    assert!(r["count"].as_u64().expect("count") >= 50, "{r}");
    // The change cloud downloaded is the M3C2 result on the core points.
    let cloud = decode_ply(&std::fs::read(work.path().join("change.ply")).expect("change.ply"));
    for f in ["distance", "lod", "significant"] {
        assert!(cloud.field(f).is_some(), "field {f} missing");
    }
    srv.stop().await;
}

/// Issue #18's CI use: two epochs uploaded, M3C2 waited for, the change cloud downloaded as LAZ.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn readme_client_walkthrough_downloads_the_change_cloud_as_laz() {
    let srv = TestServer::start().await;
    let (work, _) = run_block(&srv, "walkthrough-client").await;
    let job: serde_json::Value =
        serde_json::from_slice(&std::fs::read(work.path().join("job.json")).expect("job.json"))
            .expect("json");
    assert_eq!(job["status"], "succeeded", "{job}");
    for (role, name) in [("reference", "street_a"), ("cloud", "street_b")] {
        let id = job["inputs"][role].as_str().expect("input");
        assert_eq!(
            get_json(&srv, &format!("/v1/clouds/{id}")).await["name"],
            name
        );
    }
    let result = job["result"]["clouds"][0].as_str().expect("result cloud");
    let rec = get_json(&srv, &format!("/v1/clouds/{result}")).await;
    let files: Vec<_> = std::fs::read_dir(work.path().join("change"))
        .expect("download dir")
        .map(|e| e.expect("entry").path())
        .collect();
    assert_eq!(files.len(), 1, "{files:?}");
    assert_eq!(files[0].extension().and_then(|e| e.to_str()), Some("laz"));
    let bytes = std::fs::read(&files[0]).expect("laz");
    let cloud = pointd::io::decode(
        pointd::io::Format::Laz,
        bytes.as_slice(),
        Default::default(),
    )
    .expect("decode LAZ");
    assert_eq!(Some(cloud.len() as u64), rec["pointCount"].as_u64());
    srv.stop().await;
}

/// Issue #14's keys: a key made offline on the running server's database works at once, and a
/// request without one is refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn readme_keys_walkthrough_uses_a_key_made_offline() {
    let srv = TestServer::start_with(|c| c.auth = pointd::config::AuthMode::Keys).await;
    let (_, stdout) = run_block(&srv, "walkthrough-keys").await;
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines, ["unauthorized", "1335", "airplane"], "{stdout}");
    srv.stop().await;
}
