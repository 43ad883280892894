//! Runs the README's curl walkthrough verbatim (bar host and fixture path) against a live server.

use crate::common::*;

fn walkthrough_script() -> String {
    let readme =
        std::fs::read_to_string(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md"))
            .expect("README");
    let start = readme
        .find("<!-- walkthrough:begin -->")
        .expect("walkthrough begin marker");
    let end = readme
        .find("<!-- walkthrough:end -->")
        .expect("walkthrough end marker");
    let block = &readme[start..end];
    let code_start = block.find("```bash\n").expect("bash block") + "```bash\n".len();
    let code_end = block[code_start..].find("```").expect("block end") + code_start;
    block[code_start..code_end].to_string()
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
    let host = srv.base.trim_start_matches("http://").to_string();
    let script = walkthrough_script()
        .replace("localhost:8080", &host)
        .replace(
            "tests/data/",
            &format!("{}/tests/data/", env!("CARGO_MANIFEST_DIR")),
        );
    let work = tempfile::tempdir().expect("tempdir");
    let out = tokio::process::Command::new("bash")
        .arg("-c")
        .arg(format!("set -euo pipefail\n{script}"))
        .current_dir(work.path())
        .output()
        .await
        .expect("run bash");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "walkthrough failed\n--- stdout\n{stdout}\n--- stderr\n{stderr}"
    );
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
