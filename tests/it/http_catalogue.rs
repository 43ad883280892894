//! Filter smooth and features edges/fpfh through `POST /v1/jobs`, and their artifacts served.

use serde_json::json;

use crate::common::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn smooth_edges_and_fpfh_run_through_the_api() {
    let srv = TestServer::start().await;
    let cloud = synthetic_cloud(2500, [512_000.0, 5_403_000.0, 300.0]);
    let rec = upload(&srv, encode_ply(&cloud), "c").await;
    let id = rec["id"].as_str().expect("id").to_string();
    // Smooth: every point kept, intensity kept, normals added.
    let job = run_job(
        &srv,
        json!({"type": "filter", "inputs": {"cloud": id},
               "params": {"method": "smooth", "radius": 0.2}}),
    )
    .await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["params"]["smoothMethod"], "mls", "{job}");
    let out = result_cloud(&srv, &job).await;
    assert_eq!(out.len(), cloud.len());
    assert!(out.field("intensity").is_some() && out.field("nx").is_some());
    // mode label is rejected, naming the field.
    assert_invalid(
        &srv,
        &json!({"type": "filter", "inputs": {"cloud": id},
                "params": {"method": "smooth", "radius": 0.2, "mode": "label"}}),
        "mode",
    )
    .await;
    // Features with edges and fpfh: the edge field and both artifacts.
    let job = run_job(
        &srv,
        json!({"type": "features", "inputs": {"cloud": id},
               "params": {"features": ["fpfh", "normals", "edges"], "radius": 0.15, "orient": "direction"}}),
    )
    .await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let s = &job["result"]["summary"];
    assert!(s["edgePoints"].as_u64().expect("edgePoints") > 0, "{s}");
    let arts = job["result"]["artifacts"].as_array().expect("artifacts");
    let names: Vec<&str> = arts
        .iter()
        .map(|a| a["name"].as_str().unwrap_or(""))
        .collect();
    assert_eq!(names, ["edges.ply", "fpfh.npy"]);
    // The descriptor uses this job's oriented normals although `fpfh` is listed first.
    let shapes = pointd::algo::features::local_shapes(
        &cloud.positions,
        pointd::algo::features::SearchParams {
            radius: Some(0.15),
            max_nn: 30,
        },
        &pointd::algo::NoProgress,
    )
    .expect("shapes");
    let mut n: Vec<[f64; 3]> = shapes.iter().map(|s| s.normal).collect();
    pointd::algo::features::orient_along(&mut n, [0.0, 0.0, 1.0]);
    let want = pointd::algo::fpfh::fpfh(
        &cloud.positions,
        &n,
        pointd::algo::features::SearchParams {
            radius: Some(0.15),
            max_nn: 30,
        },
        &pointd::algo::NoProgress,
    )
    .expect("fpfh");
    for a in arts {
        let body = fetch_artifact(&srv, a).await;
        if a["name"] == "edges.ply" {
            let head = String::from_utf8_lossy(&body[..400]).to_string();
            assert!(
                head.contains(&format!("element vertex {}", cloud.len())),
                "{head}"
            );
            assert!(
                head.contains(&format!("element edge {}", s["lineSetEdges"])),
                "{head}"
            );
        } else {
            assert_eq!(&body[..6], b"\x93NUMPY");
            let hlen = u16::from_le_bytes([body[8], body[9]]) as usize;
            assert_eq!(body.len(), 10 + hlen + cloud.len() * 33 * 4);
            for (i, c) in body[10 + hlen..].chunks(4).enumerate() {
                let v = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                assert_eq!(v, want[i / 33][i % 33] as f32, "value {i}");
            }
        }
    }
    let out = result_cloud(&srv, &job).await;
    assert!(out.field("edge").is_some());
    srv.stop().await;
}
