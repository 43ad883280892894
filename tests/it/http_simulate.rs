//! The `simulate` job over HTTP: no inputs, reproducible bytes, validation naming
//! the field, the ray limit, and meshes read from an earlier job's artifact.

use serde_json::{Value, json};

use crate::common::*;

pub(crate) fn street(seed: u64, car_x: f64) -> Value {
    json!({"type": "simulate", "params": {
        "method": "lidar", "seed": seed,
        "sensor": {"preset": "vlp16", "azimuthResolutionDeg": 0.4, "rangeNoiseStd": 0.02, "dropout": 0.05},
        "scene": {
            "ground": {"z": 0, "reflectivity": 0.2, "terrain": {"amplitude": 0.2, "wavelength": 25, "seed": 3}},
            "boxes": [{"center": [car_x, 4, 0.8], "size": [4.5, 1.8, 1.6], "yawDeg": 5, "reflectivity": 0.6}],
            "cylinders": [{"base": [6, -5, 0], "radius": 0.15, "height": 7}],
            "spheres": [{"center": [6, -5, 7.5], "radius": 1.5, "reflectivity": 0.3}]
        },
        "trajectory": {"start": [-10, 0, 1.8], "end": [10, 0, 1.8], "frames": 3}
    }})
}

async fn run_and_download(srv: &TestServer, job: Value) -> (Value, Vec<u8>) {
    let j = run_job(srv, job).await;
    assert_eq!(j["status"], "succeeded", "{j}");
    let id = j["result"]["clouds"][0].as_str().unwrap().to_string();
    let bytes = download(srv, &id, None).await;
    (j, bytes)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn simulate_makes_a_downloadable_reproducible_scan_without_inputs() {
    let srv = TestServer::start().await;
    let (j, a) = run_and_download(&srv, street(7, 12.0)).await;
    let s = &j["result"]["summary"];
    assert_eq!(s["rays"], 16 * 900 * 3);
    assert_eq!(
        s["returns"].as_u64().unwrap(),
        s["returnsPerFrame"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .sum::<u64>()
    );
    assert!(s["dropouts"].as_u64().unwrap() > 0);
    let cloud = decode_ply(&a);
    assert_eq!(cloud.len() as u64, s["returns"].as_u64().unwrap());
    for f in ["intensity", "ring", "frame", "range"] {
        assert!(cloud.field(f).is_some(), "field {f}");
    }
    assert_eq!(
        cloud.field("ring").unwrap().data.scalar_type().name(),
        "u16"
    );
    assert_eq!(
        cloud.field("frame").unwrap().data.scalar_type().name(),
        "u32"
    );
    // Defaults were filled in and are reported.
    assert_eq!(j["params"]["sensor"]["maxRange"], 100.0);
    let (_, b) = run_and_download(&srv, street(7, 12.0)).await;
    assert_eq!(a, b, "same request, same bytes");
    let (_, c) = run_and_download(&srv, street(8, 12.0)).await;
    assert_ne!(a, c, "another seed, other noise");
    // The seed course's cube is the default method.
    let (j, r) = run_and_download(&srv, json!({"type": "simulate", "params": {"seed": 1}})).await;
    assert_eq!(j["result"]["summary"]["points"], 1000);
    let cube = decode_ply(&r);
    assert!(
        cube.positions
            .iter()
            .flatten()
            .all(|c| (0.0..10.0).contains(c))
    );
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn simulate_validation_names_the_field() {
    let srv = TestServer::start_with(|c| c.max_job_points = 100_000).await;
    let cases = [
        (
            json!({"method": "lidar", "sensor": {"dropout": 1.5}}),
            "sensor.dropout",
        ),
        (
            json!({"method": "lidar", "sensor": {"preset": "vlp16", "elevationsDeg": [0]}}),
            "sensor.elevationsDeg",
        ),
        (
            json!({"method": "lidar", "sensor": {"minRange": 5, "maxRange": 2}}),
            "sensor.maxRange",
        ),
        (
            json!({"method": "lidar", "sensor": {"azimuthResolutionDeg": 0}}),
            "sensor.azimuthResolutionDeg",
        ),
        (
            json!({"method": "lidar", "scene": {"boxes": [{"center": [0, 0, 0], "size": [1, -1, 1]}]}}),
            "scene.boxes[0].size",
        ),
        (
            json!({"method": "lidar", "scene": {"cylinders": [{"base": [0, 0, 0], "radius": 0, "height": 1}]}}),
            "scene.cylinders[0].radius",
        ),
        (json!({"method": "lidar", "poses": []}), "poses"),
        (
            json!({"method": "lidar", "trajectory": {"start": [0, 0, 0], "end": [1, 0, 0], "frames": 0}}),
            "trajectory.frames",
        ),
        (json!({"method": "random", "size": -1}), "size"),
        (json!({"method": "random", "sensor": {}}), "sensor"),
        (json!({"method": "lidar", "count": 5}), "count"),
        (
            json!({"method": "lidar", "sensor": {"preset": "vlp17"}}),
            "sensor.preset",
        ),
        // 16 beams × 1800 steps × 4 frames = 115200 rays > 100000.
        (
            json!({"method": "lidar", "trajectory": {"start": [0, 0, 2], "end": [9, 0, 2], "frames": 4}}),
            "sensor",
        ),
        (json!({"method": "random", "count": 100_001}), "count"),
    ];
    for (params, field) in cases {
        assert_invalid(&srv, &json!({"type": "simulate", "params": params}), field).await;
    }
    // Three frames fit (86400 rays).
    submit_job(
        &srv,
        &json!({"type": "simulate", "params": {"method": "lidar",
        "trajectory": {"start": [0, 0, 2], "end": [9, 0, 2], "frames": 3}}}),
    )
    .await;
    // A simulation takes no input cloud.
    let id = upload(&srv, encode_ply(&synthetic_cloud(100, [0.0; 3])), "x").await["id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_invalid(
        &srv,
        &json!({"type": "simulate", "inputs": {"cloud": id}}),
        "inputs.cloud",
    )
    .await;
    // A mesh from a job that does not exist.
    let (status, body) = post_json(
        &srv,
        "/v1/jobs",
        &json!({"type": "simulate", "params": {"method": "lidar",
        "scene": {"meshes": [{"job": "job_missing"}]}}}),
    )
    .await;
    assert_eq!(status, 404, "{body}");
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn simulate_scans_a_mesh_made_by_an_alpha_shape_job() {
    let srv = TestServer::start().await;
    let bytes = std::fs::read(data("ply/cow.ply")).unwrap();
    let cow = upload(&srv, bytes, "cow").await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let alpha = run_job(
        &srv,
        json!({"type": "alphaShape", "inputs": {"cloud": cow}, "params": {"alpha": 0.2}}),
    )
    .await;
    assert_eq!(alpha["status"], "succeeded", "{alpha}");
    let alpha_id = alpha["id"].as_str().unwrap();
    let triangles = alpha["result"]["summary"]["triangles"].as_u64().unwrap();
    let (j, bytes) = run_and_download(&srv, json!({"type": "simulate", "params": {
        "method": "lidar", "seed": 1,
        "sensor": {"preset": "os1-64", "rangeNoiseStd": 0},
        "scene": {"ground": null, "meshes": [{"job": alpha_id, "artifact": "mesh.ply", "offset": [3, 0, 0], "reflectivity": 0.7}]},
        "poses": [{"position": [0, 0, 0]}]
    }})).await;
    let s = &j["result"]["summary"];
    assert_eq!(s["triangles"].as_u64(), Some(triangles));
    assert!(s["returns"].as_u64().unwrap() > 100, "{s}");
    // Every return lies on the cow, moved by the offset.
    let cow_cloud = load_ply("ply/cow.ply");
    let (lo, hi) = cow_cloud.bounds().unwrap();
    let scan = decode_ply(&bytes);
    for p in &scan.positions {
        for k in 0..3 {
            let o = if k == 0 { 3.0 } else { 0.0 };
            assert!(
                p[k] >= lo[k] + o - 1e-6 && p[k] <= hi[k] + o + 1e-6,
                "{p:?}"
            );
        }
    }
    srv.stop().await;
}
