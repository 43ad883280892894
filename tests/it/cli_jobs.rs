//! `pointd run`, the CLI that runs one job on local files without a server: outputs, summaries,
//! image and no-input kinds, and the exit codes (0 ok, 2 invalid job or params, 3 unreadable input).

use serde_json::{Value, json};

use crate::algo_stereo::{BASELINE, CAM};
use crate::common::*;
use crate::http_images::stereo_pair;
use crate::http_simulate::street;

#[test]
fn pointd_run_executes_a_job_on_files_with_exit_codes() {
    let dir = tempfile::tempdir().expect("tempdir");
    let job = dir.path().join("job.json");
    std::fs::write(
        &job,
        r#"{"type":"downsample","params":{"method":"voxel","voxelSize":0.2}}"#,
    )
    .expect("job");
    let out = dir.path().join("out.ply");
    let summary = dir.path().join("summary.json");
    let r = pointd_run(&[
        "--job".as_ref(),
        job.as_os_str(),
        "--input".as_ref(),
        data("scenes/street_a.ply").as_os_str(),
        "--output".as_ref(),
        out.as_os_str(),
        "--summary".as_ref(),
        summary.as_os_str(),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let s: Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).expect("summary")).expect("json");
    let written = decode_ply(&std::fs::read(&out).expect("output"));
    assert_eq!(s["outputPoints"].as_u64(), Some(written.len() as u64));
    assert_eq!(
        written.len() as u64,
        reference("street_a", "voxel")["count"]
            .as_u64()
            .expect("count")
    );
    // Bad params: exit 2 with the error JSON on stderr.
    std::fs::write(
        &job,
        r#"{"type":"downsample","params":{"method":"voxel","voxelSize":-3}}"#,
    )
    .expect("job");
    let r = pointd_run(&[
        "--job".as_ref(),
        job.as_os_str(),
        "--input".as_ref(),
        data("scenes/street_a.ply").as_os_str(),
    ]);
    assert_eq!(r.status.code(), Some(2));
    let e: Value = serde_json::from_str(
        String::from_utf8_lossy(&r.stderr)
            .lines()
            .last()
            .unwrap_or(""),
    )
    .expect("error json");
    assert_eq!(e["error"]["code"], "invalid_params");
    // Unreadable input: exit 3.
    std::fs::write(
        &job,
        r#"{"type":"downsample","params":{"method":"voxel","voxelSize":1}}"#,
    )
    .expect("job");
    let junk = truncated_ply(dir.path());
    let r = pointd_run(&[
        "--job".as_ref(),
        job.as_os_str(),
        "--input".as_ref(),
        junk.as_os_str(),
    ]);
    assert_eq!(
        r.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&r.stderr)
    );
}

#[test]
fn pointd_run_takes_image_files() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r, _) = stereo_pair();
    let (lp, rp) = (dir.path().join("l.png"), dir.path().join("r.png"));
    std::fs::write(&lp, l).unwrap();
    std::fs::write(&rp, r).unwrap();
    let job = dir.path().join("job.json");
    std::fs::write(
        &job,
        json!({"type": "stereo", "params": {"focalLength": CAM.f, "baseline": BASELINE, "numDisparities": 32}})
            .to_string(),
    )
    .unwrap();
    let out = dir.path().join("out.ply");
    let res = pointd_run(&[
        "--job".as_ref(),
        job.as_os_str(),
        "--left".as_ref(),
        lp.as_os_str(),
        "--right".as_ref(),
        rp.as_os_str(),
        "--output".as_ref(),
        out.as_os_str(),
    ]);
    assert!(
        res.status.success(),
        "{}",
        String::from_utf8_lossy(&res.stderr)
    );
    let summary: Value = serde_json::from_slice(&res.stdout).unwrap();
    let cloud = decode_ply(&std::fs::read(&out).unwrap());
    assert_eq!(
        cloud.len() as u64,
        summary["outputPoints"].as_u64().unwrap()
    );
    assert!(dir.path().join("disparity.png").exists());
    // A missing required image is a usage error (exit 2).
    let res = pointd_run(&[
        "--job".as_ref(),
        job.as_os_str(),
        "--left".as_ref(),
        lp.as_os_str(),
    ]);
    assert_eq!(res.status.code(), Some(2));
    // depthToCloud from a depth PNG.
    let djob = dir.path().join("djob.json");
    std::fs::write(
        &djob,
        json!({"type": "depthToCloud", "params": {"fx": 52.0, "fy": 50.0, "cx": 31.5, "cy": 23.25}})
            .to_string(),
    )
    .unwrap();
    let dout = dir.path().join("d.ply");
    let res = pointd_run(&[
        "--job".as_ref(),
        djob.as_os_str(),
        "--depth".as_ref(),
        data("depth/depth.png").as_os_str(),
        "--output".as_ref(),
        dout.as_os_str(),
    ]);
    assert!(
        res.status.success(),
        "{}",
        String::from_utf8_lossy(&res.stderr)
    );
    let refj: Value = serde_json::from_str(
        &std::fs::read_to_string(data("depth/open3d_reference.json")).unwrap(),
    )
    .unwrap();
    let cloud = decode_ply(&std::fs::read(&dout).unwrap());
    assert_eq!(cloud.len(), refj["plain"].as_array().unwrap().len());
}

#[test]
fn pointd_run_simulates_without_an_input() {
    let dir = tempfile::tempdir().unwrap();
    let job = dir.path().join("job.json");
    let out = dir.path().join("scan.ply");
    std::fs::write(&job, street(1, 10.0).to_string()).unwrap();
    let (j, o) = (job.as_os_str(), out.as_os_str());
    let r = pointd_run(&["--job".as_ref(), j, "--output".as_ref(), o]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let s: Value = serde_json::from_slice(&r.stdout).unwrap();
    let cloud = decode_ply(&std::fs::read(&out).unwrap());
    assert_eq!(s["returns"].as_u64(), Some(cloud.len() as u64));
    // A simulation reads no input file.
    let r = pointd_run(&["--job".as_ref(), j, "--input".as_ref(), o]);
    assert_eq!(r.status.code(), Some(2));
    // Meshes from job artifacts need the service.
    let mesh_job = json!({"type": "simulate", "params": {"method": "lidar",
        "scene": {"meshes": [{"job": "job_x"}]}}});
    std::fs::write(&job, mesh_job.to_string()).unwrap();
    let r = pointd_run(&["--job".as_ref(), j]);
    assert_eq!(r.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&r.stderr).contains("artifact"));
}
