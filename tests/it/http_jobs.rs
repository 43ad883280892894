//! Every job kind through `POST /v1/jobs` (`pointd run` is in `cli_jobs`): params normalised,
//! outputs and summaries as documented, and results identical to the algorithms' reference-tested output.

use serde_json::json;

use crate::common::*;

async fn cloud_id(srv: &TestServer, file: &str) -> String {
    let rec = upload(srv, std::fs::read(data(file)).expect("fixture"), "c").await;
    rec["id"].as_str().expect("id").to_string()
}

fn kept_from_reference(name: &str, op: &str) -> Vec<usize> {
    reference(name, op)["kept"]
        .as_array()
        .expect("kept")
        .iter()
        .map(|v| v.as_u64().expect("index") as usize)
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn filter_label_mode_matches_open3d_and_remove_mode_keeps_them() {
    let srv = TestServer::start().await;
    let id = cloud_id(&srv, "scenes/street_a.ply").await;
    let job = run_job(&srv, json!({"type": "filter", "inputs": {"cloud": id}, "params": {"method": "statisticalOutlier", "mode": "label"}})).await;
    assert_eq!(
        job["params"],
        json!({"method": "statisticalOutlier", "mode": "label", "nbNeighbors": 20, "stdRatio": 2.0, "dropZeroDistance": false})
    );
    let labelled = result_cloud(&srv, &job).await;
    assert_eq!(labelled.len(), 27595);
    let outlier = labelled.field("outlier").expect("outlier field");
    assert_eq!(outlier.data.scalar_type(), pointd::cloud::ScalarType::U8);
    let kept: Vec<usize> = (0..labelled.len())
        .filter(|&i| outlier.data.get_f64(i) == 0.0)
        .collect();
    assert_eq!(kept, kept_from_reference("street_a", "sor"));
    let job = run_job(&srv, json!({"type": "filter", "inputs": {"cloud": id}, "params": {"method": "radiusOutlier", "nbPoints": 8, "radius": 0.3}})).await;
    let removed = result_cloud(&srv, &job).await;
    assert_eq!(removed.len(), kept_from_reference("street_a", "ror").len());
    assert_eq!(
        job["result"]["summary"]["outputPoints"].as_u64(),
        Some(removed.len() as u64)
    );
    assert!(
        removed.field("intensity").is_some(),
        "fields survive filtering"
    );
    // Pass-through on a field, and crop box.
    let job = run_job(&srv, json!({"type": "filter", "inputs": {"cloud": id}, "params": {"method": "passThrough", "axis": "z", "min": -0.5, "max": 0.5}})).await;
    let low = result_cloud(&srv, &job).await;
    assert!(low.positions.iter().all(|p| p[2] >= -0.5 && p[2] <= 0.5) && !low.is_empty());
    let job = run_job(&srv, json!({"type": "filter", "inputs": {"cloud": id}, "params": {"method": "cropBox", "minBound": [-5, -5, -1], "maxBound": [5, 5, 3]}})).await;
    let boxed = result_cloud(&srv, &job).await;
    assert!(
        boxed
            .positions
            .iter()
            .all(|p| p[0].abs() <= 5.0 && p[1].abs() <= 5.0)
    );
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn segment_dbscan_and_plane_report_labels_and_summaries() {
    let srv = TestServer::start().await;
    let id = cloud_id(&srv, "scenes/street_a.ply").await;
    let job = run_job(&srv, json!({"type": "segment", "inputs": {"cloud": id}, "params": {"method": "dbscan", "eps": 0.4, "minPoints": 10}})).await;
    let out = result_cloud(&srv, &job).await;
    let labels = out.field("label").expect("label").data.to_f64_vec();
    let reference: Vec<i64> = reference("street_a", "dbscan")["labels"]
        .as_array()
        .expect("labels")
        .iter()
        .map(|v| v.as_i64().expect("label"))
        .collect();
    assert_eq!(labels.len(), reference.len());
    let noise = labels.iter().filter(|&&l| l < 0.0).count();
    assert_eq!(noise, reference.iter().filter(|&&l| l < 0).count());
    assert_eq!(
        job["result"]["summary"]["noise"].as_u64(),
        Some(noise as u64)
    );
    let clusters = reference.iter().copied().max().unwrap_or(-1) + 1;
    assert_eq!(
        job["result"]["summary"]["clusters"].as_i64(),
        Some(clusters)
    );
    let plane = run_job(&srv, json!({"type": "segment", "inputs": {"cloud": id}, "params": {"method": "plane", "distanceThreshold": 0.05, "seed": 7}})).await;
    assert_eq!(plane["status"], "succeeded", "{plane}");
    let p = &plane["result"]["summary"]["planes"][0];
    let model: Vec<f64> = p["model"]
        .as_array()
        .expect("model")
        .iter()
        .map(|v| v.as_f64().expect("f"))
        .collect();
    assert!(
        model[2].abs() > 0.99,
        "street ground plane should be horizontal: {model:?}"
    );
    let again = run_job(&srv, json!({"type": "segment", "inputs": {"cloud": id}, "params": {"method": "plane", "distanceThreshold": 0.05, "seed": 7}})).await;
    assert_eq!(
        again["result"]["summary"]["planes"], plane["result"]["summary"]["planes"],
        "same seed, same plane"
    );
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn features_ground_and_pipeline_run_through_the_api() {
    let srv = TestServer::start().await;
    let id = cloud_id(&srv, "scenes/street_a.ply").await;
    let job = run_job(&srv, json!({"type": "features", "inputs": {"cloud": id}, "params": {"features": ["normals", "curvature", "eigen"], "radius": 0.3, "orient": "direction"}})).await;
    let out = result_cloud(&srv, &job).await;
    for f in [
        "nx",
        "ny",
        "nz",
        "curvature",
        "linearity",
        "planarity",
        "sphericity",
        "omnivariance",
        "anisotropy",
        "eigenentropy",
        "verticality",
    ] {
        assert!(out.field(f).is_some(), "missing {f}");
    }
    let nz = out.field("nz").expect("nz").data.to_f64_vec();
    assert!(
        nz.iter().all(|&z| z >= 0.0),
        "orient: direction (+z) leaves no normal pointing down"
    );
    let job = run_job(&srv, json!({"type": "ground", "inputs": {"cloud": id}})).await;
    let out = result_cloud(&srv, &job).await;
    let class = out
        .field("classification")
        .expect("classification")
        .data
        .to_f64_vec();
    let ground = class.iter().filter(|&&c| c == 2.0).count();
    assert_eq!(
        job["result"]["summary"]["groundPoints"].as_u64(),
        Some(ground as u64)
    );
    assert!(
        ground > out.len() / 2,
        "a street scan is mostly ground: {ground} of {}",
        out.len()
    );
    let job = run_job(
        &srv,
        json!({"type": "pipeline", "inputs": {"cloud": id}, "params": {"steps": [
            {"type": "filter", "params": {"method": "statisticalOutlier"}, "keep": true},
            {"type": "downsample", "params": {"method": "voxel", "voxelSize": 0.2}},
            {"type": "segment", "params": {"method": "dbscan", "eps": 0.5, "minPoints": 5}}
        ]}}),
    )
    .await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(
        job["result"]["clouds"].as_array().map(Vec::len),
        Some(2),
        "final + kept step"
    );
    assert_eq!(
        job["params"]["steps"][0]["params"]["nbNeighbors"], 20,
        "step params are normalised"
    );
    let fin = result_cloud(&srv, &job).await;
    assert!(fin.field("label").is_some() && fin.len() < 27595);
    let steps = job["result"]["summary"]["steps"].as_array().expect("steps");
    assert_eq!(steps.len(), 3);
    // Invalid steps are named.
    assert_invalid(
        &srv,
        &json!({"type": "pipeline", "inputs": {"cloud": id}, "params": {"steps": [{"type": "downsample", "params": {"method": "voxel", "voxelSize": 0}}]}}),
        "steps[0].voxelSize",
    )
    .await;
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn method_specific_params_are_checked() {
    let srv = TestServer::start().await;
    let id = cloud_id(&srv, "ply/airplane.ply").await;
    let cases = [
        (
            json!({"type": "filter", "params": {"method": "radiusOutlier", "radius": 1}}),
            "nbPoints",
        ),
        (
            json!({"type": "filter", "params": {"method": "statisticalOutlier", "radius": 1}}),
            "radius",
        ),
        (
            json!({"type": "segment", "params": {"method": "dbscan"}}),
            "eps",
        ),
        (
            json!({"type": "segment", "params": {"method": "plane", "distanceThreshold": 0.1, "eps": 1}}),
            "eps",
        ),
        (
            json!({"type": "features", "params": {"features": ["normals"], "maxNn": 0}}),
            "maxNn",
        ),
        (
            json!({"type": "features", "params": {"features": ["wings"]}}),
            "features[0]",
        ),
        (json!({"type": "ground", "params": {"slope": -1}}), "slope"),
    ];
    for (mut job, field) in cases {
        job["inputs"] = json!({"cloud": id});
        assert_invalid(&srv, &job, field).await;
    }
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn alpha_shape_job_serves_its_mesh_as_ply_obj_and_glb() {
    let srv = TestServer::start().await;
    let id = cloud_id(&srv, "ply/cow.ply").await;
    let job = run_job(
        &srv,
        json!({"type": "alphaShape", "inputs": {"cloud": id}, "params": {"alpha": 0.2}}),
    )
    .await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let want = reference("cow", "alpha");
    let s = &job["result"]["summary"];
    assert_eq!(s["vertices"], want["vertices"], "{s}");
    assert_eq!(s["triangles"], want["triangles"], "{s}");
    let area = s["surfaceArea"].as_f64().expect("area");
    let ref_area = want["surface_area"].as_f64().expect("ref area");
    assert!(
        ((area - ref_area) / ref_area).abs() < 1e-6,
        "{area} vs {ref_area}"
    );
    assert_eq!(job["result"]["clouds"], json!([]));
    let arts = job["result"]["artifacts"].as_array().expect("artifacts");
    let names: Vec<&str> = arts
        .iter()
        .map(|a| a["name"].as_str().unwrap_or(""))
        .collect();
    assert_eq!(names, ["mesh.ply", "mesh.obj", "mesh.glb"]);
    for a in arts {
        let body = fetch_artifact(&srv, a).await;
        match a["name"].as_str() {
            Some("mesh.ply") => {
                let text = String::from_utf8_lossy(&body[..600.min(body.len())]).to_string();
                assert!(
                    text.contains(&format!("element face {}", want["triangles"])),
                    "{text}"
                );
            }
            Some("mesh.obj") => {
                let t = String::from_utf8_lossy(&body);
                assert_eq!(
                    t.lines().filter(|l| l.starts_with("f ")).count() as u64,
                    want["triangles"].as_u64().expect("n")
                );
            }
            _ => {
                assert_eq!(&body[..4], b"glTF");
                assert_eq!(
                    u32::from_le_bytes([body[8], body[9], body[10], body[11]]) as usize,
                    body.len()
                );
            }
        }
    }
    let r = client()
        .get(srv.url(&format!(
            "/v1/jobs/{}/artifacts/nope.ply",
            job["id"].as_str().unwrap_or("")
        )))
        .send()
        .await
        .expect("get");
    assert_eq!(r.status(), 404);
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn voxel_job_results_equal_open3d_through_the_api() {
    let srv = TestServer::start().await;
    for (name, file) in [
        ("airplane", "ply/airplane.ply"),
        ("cow", "ply/cow.ply"),
        ("big_porsche", "ply/big_porsche.ply"),
        ("street_a", "scenes/street_a.ply"),
        ("samp11-utm", "fixtures/samp11-utm.ply"),
    ] {
        let want = reference(name, "voxel");
        let voxel = want["params"]["voxel_size"]
            .as_f64()
            .or_else(|| want["voxel_size"].as_f64())
            .expect("voxel size in reference");
        let id = cloud_id(&srv, file).await;
        let job = run_job(&srv, json!({"type": "downsample", "inputs": {"cloud": id}, "params": {"method": "voxel", "voxelSize": voxel}})).await;
        let out = result_cloud(&srv, &job).await;
        assert_eq!(
            out.len() as u64,
            want["count"].as_u64().expect("count"),
            "{name}"
        );
        // One-to-one matching: each reference centroid's nearest output point, within 1e-6 relative.
        let index = pointd::algo::spatial::KdIndex::new(&out.positions).expect("index");
        let mut used = vec![false; out.len()];
        for w in want["points"].as_array().expect("points") {
            let q = [0, 1, 2].map(|k| w[k].as_f64().expect("coord"));
            let hit = index.nearest(&q).expect("nearest");
            let g = out.positions[hit.index];
            for k in 0..3 {
                assert!(
                    (g[k] - q[k]).abs() <= 1e-6 * q[k].abs().max(1.0),
                    "{name}: {g:?} vs {q:?}"
                );
            }
            assert!(
                !std::mem::replace(&mut used[hit.index], true),
                "{name}: two centroids matched one point"
            );
        }
    }
    srv.stop().await;
}
