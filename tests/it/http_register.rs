//! tests: register, transform, normalize over HTTP and `pointd run`: Open3D's numbers through the
//! API, the moved result cloud, undoing a normalize with a transform, and params validation.

use serde_json::{Value, json};

use crate::common::{
    TestServer, assert_invalid, data, decode_ply, pointd_run, result_cloud, run_job, upload_file,
};

fn fixture_case(pair: &str, estimation: &str) -> Value {
    let doc: Value = serde_json::from_str(
        &std::fs::read_to_string(data("fixtures/register/open3d_icp.json")).unwrap(),
    )
    .unwrap();
    doc["cases"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["pair"] == pair && c["estimation"] == estimation && c["maxIterations"] == 30)
        .unwrap()
        .clone()
}

fn matrix(v: &Value) -> [[f64; 4]; 4] {
    std::array::from_fn(|i| std::array::from_fn(|j| v[i][j].as_f64().unwrap()))
}

fn worst(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (0..3).map(|k| (x[k] - y[k]).abs()).fold(0.0, f64::max))
        .fold(0.0, f64::max)
}

#[tokio::test]
async fn register_over_http_gives_open3d_numbers_and_the_moved_cloud() {
    let srv = TestServer::start().await;
    let cloud = upload_file(&srv, "fixtures/register/room_source.ply", "room2").await;
    let reference = upload_file(&srv, "fixtures/register/room_target.ply", "room1").await;
    for estimation in ["pointToPoint", "pointToPlane", "generalized"] {
        let case = fixture_case("room", estimation);
        let job = run_job(
            &srv,
            json!({"type": "register", "inputs": {"cloud": cloud, "reference": reference},
                   "params": {"estimation": estimation, "maxCorrespondence": 0.5,
                              "initial": case["initial"]}}),
        )
        .await;
        assert_eq!(job["status"], "succeeded", "{job}");
        assert_eq!(job["params"]["maxIterations"], 30, "defaults are filled in");
        assert_eq!(job["params"]["relativeFitness"], 1e-6);
        let s = &job["result"]["summary"];
        let t = matrix(&s["transform"]);
        let expect = matrix(&case["transform"]);
        for i in 0..4 {
            for j in 0..4 {
                assert!((t[i][j] - expect[i][j]).abs() <= 1e-6, "{estimation}: {s}");
            }
        }
        assert!((s["fitness"].as_f64().unwrap() - case["fitness"].as_f64().unwrap()).abs() <= 1e-6);
        assert!(
            (s["inlierRmse"].as_f64().unwrap() - case["inlierRmse"].as_f64().unwrap()).abs()
                <= 1e-6
        );
        assert_eq!(s["correspondences"], case["correspondences"]);
        assert_eq!(s["informationMatrix"].as_array().unwrap().len(), 6);
        // The result cloud is the input moved by the transform, normals turned with it.
        let moved = result_cloud(&srv, &job).await;
        let input = crate::common::load_ply("fixtures/register/room_source.ply");
        let expect_pts = pointd::algo::register::apply(&input.positions, &t);
        assert!(worst(&moved.positions, &expect_pts) < 1e-9);
        let rot = |n: &[f64; 3]| -> [f64; 3] {
            std::array::from_fn(|i| (0..3).map(|k| t[i][k] * n[k]).sum())
        };
        let turned: Vec<[f64; 3]> = input.normals().unwrap().iter().map(rot).collect();
        // Normals are stored as float32.
        assert!(worst(&moved.normals().unwrap(), &turned) < 1e-6);
    }
    srv.stop().await;
}

#[tokio::test]
async fn register_transform_normalize_params_are_validated() {
    let srv = TestServer::start().await;
    let a = upload_file(&srv, "ply/cow.ply", "cow").await;
    let job = |params: Value| json!({"type": "register", "inputs": {"cloud": a, "reference": a}, "params": params});
    for (params, field) in [
        (json!({}), "maxCorrespondence"),
        (json!({"maxCorrespondence": -1}), "maxCorrespondence"),
        (json!({"maxCorrespondence": 1, "epsilon": 0.01}), "epsilon"),
        (
            json!({"maxCorrespondence": 1, "estimation": "generalized", "epsilon": 0}),
            "epsilon",
        ),
        (
            json!({"maxCorrespondence": 1, "estimation": "pointToPlane", "normalNeighbors": 2}),
            "normalNeighbors",
        ),
        (
            json!({"maxCorrespondence": 1, "maxIterations": 10001}),
            "maxIterations",
        ),
        (
            json!({"maxCorrespondence": 1, "relativeRmse": -1}),
            "relativeRmse",
        ),
        (
            json!({"maxCorrespondence": 1, "initial": [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}),
            "initial",
        ),
        (
            json!({"maxCorrespondence": 1, "initial": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,1,1]]}),
            "initial",
        ),
    ] {
        assert_invalid(&srv, &job(params), field).await;
    }
    assert_invalid(
        &srv,
        &json!({"type": "register", "inputs": {"cloud": a}, "params": {"maxCorrespondence": 1}}),
        "inputs.reference",
    )
    .await;
    srv.stop().await;
}

#[test]
fn pointd_run_registers_a_file_onto_a_reference() {
    let dir = tempfile::tempdir().unwrap();
    let job = dir.path().join("job.json");
    std::fs::write(
        &job,
        r#"{"type":"register","params":{"estimation":"pointToPlane","maxCorrespondence":0.2}}"#,
    )
    .unwrap();
    let (out, summary) = (dir.path().join("out.ply"), dir.path().join("summary.json"));
    let r = pointd_run(&[
        "--job".as_ref(),
        job.as_os_str(),
        "--input".as_ref(),
        data("fixtures/register/cow_source.ply").as_os_str(),
        "--reference".as_ref(),
        data("fixtures/register/cow_target.ply").as_os_str(),
        "--output".as_ref(),
        out.as_os_str(),
        "--summary".as_ref(),
        summary.as_os_str(),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let s: Value = serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    let case = fixture_case("cow", "pointToPlane");
    let (t, expect) = (matrix(&s["transform"]), matrix(&case["transform"]));
    for i in 0..4 {
        for j in 0..4 {
            assert!((t[i][j] - expect[i][j]).abs() <= 1e-6, "{s}");
        }
    }
    assert_eq!(decode_ply(&std::fs::read(&out).unwrap()).len(), 2903);
}

/// normalize reports the 4×4 it applied and its inverse; a transform job with the inverse gives
/// the input back, here a UTM cloud (samp11) to well under 0.1 mm.
#[tokio::test]
async fn normalize_then_transform_with_the_inverse_restores_the_input() {
    let srv = TestServer::start().await;
    let input = crate::common::load_ply("fixtures/samp11-utm.ply");
    let cloud = upload_file(&srv, "fixtures/samp11-utm.ply", "samp11").await;
    for params in [
        json!({"mode": "centre", "centre": "bboxCentre"}),
        json!({"mode": "unitScale", "fit": "cube"}),
        json!({"mode": "pca"}),
    ] {
        let job = run_job(
            &srv,
            json!({"type": "normalize", "inputs": {"cloud": cloud}, "params": params}),
        )
        .await;
        assert_eq!(job["status"], "succeeded", "{job}");
        let s = &job["result"]["summary"];
        let normalized = result_cloud(&srv, &job).await;
        let t = matrix(&s["transform"]);
        let expect = pointd::algo::register::apply(&input.positions, &t);
        assert!(worst(&normalized.positions, &expect) < 1e-6, "{params}");
        let undo = run_job(
            &srv,
            json!({"type": "transform", "inputs": {"cloud": job["result"]["clouds"][0]},
                   "params": {"matrix": s["inverse"]}}),
        )
        .await;
        assert_eq!(undo["status"], "succeeded", "{undo}");
        let restored = result_cloud(&srv, &undo).await;
        assert!(
            worst(&restored.positions, &input.positions) < 1e-4,
            "{params}"
        );
    }
    // Bad matrices and fields of another mode are refused by name.
    for (params, field) in [
        (
            json!({"matrix": [[1,0,0,0],[0,1,0,0],[0,0,0,0],[0,0,0,1]]}),
            "matrix",
        ),
        (json!({"matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,0]]}), "matrix"),
        (json!({}), "matrix"),
    ] {
        assert_invalid(
            &srv,
            &json!({"type": "transform", "inputs": {"cloud": cloud}, "params": params}),
            field,
        )
        .await;
    }
    assert_invalid(
        &srv,
        &json!({"type": "normalize", "inputs": {"cloud": cloud}, "params": {"mode": "pca", "fit": "cube"}}),
        "fit",
    )
    .await;
    srv.stop().await;
}
