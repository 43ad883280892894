//! tests: change — changeDetection and changeSeries over HTTP: result clouds and their fields,
//! the py4dgeo reference through the API, cloud-id core points, pairs.csv, validation and cancel.

use std::time::Duration;

use serde_json::{Value, json};

use crate::common::{
    TestServer, assert_invalid, cancel_job, client, data, decode_ply, download, encode_ply,
    get_json, post_json, reference, run_job, submit_job, synthetic_cloud, upload, upload_file,
};

fn field(cloud: &pointd::cloud::PointCloud, name: &str) -> Vec<f64> {
    cloud
        .field(name)
        .unwrap_or_else(|| panic!("no field {name}"))
        .data
        .to_f64_vec()
}

/// JSON summaries are null-free: NaN is omitted, never written as null.
fn assert_no_nulls(v: &Value, path: &str) {
    match v {
        Value::Null => panic!("null at {path}"),
        Value::Array(a) => a
            .iter()
            .enumerate()
            .for_each(|(i, x)| assert_no_nulls(x, &format!("{path}[{i}]"))),
        Value::Object(m) => m
            .iter()
            .for_each(|(k, x)| assert_no_nulls(x, &format!("{path}.{k}"))),
        _ => {}
    }
}

fn m3c2_params() -> Value {
    json!({"method": "m3c2", "normalRadius": 0.5, "cylinderRadius": 0.3, "maxDistance": 2.0,
           "registrationError": 0.01, "corePoints": {"everyN": 10}})
}

fn check_against_py4dgeo(cloud: &pointd::cloud::PointCloud) {
    let r = reference("street_a", "m3c2");
    for (ours, theirs) in [
        ("distance", "distances"),
        ("lod", "lodetection"),
        ("spread1", "spread1"),
        ("spread2", "spread2"),
    ] {
        let a = field(cloud, ours);
        let b: Vec<f64> = r[theirs]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap_or(f64::NAN))
            .collect();
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(&b).enumerate() {
            assert_eq!(x.is_nan(), y.is_nan(), "{ours}[{i}]: {x} vs {y}");
            if x.is_finite() {
                assert!((x - y).abs() <= 1e-5, "{ours}[{i}]: {x} vs {y}");
            }
        }
    }
}

#[tokio::test]
async fn change_m3c2_over_http_matches_py4dgeo_and_finds_the_box() {
    let srv = TestServer::start().await;
    let a = upload_file(&srv, "scenes/street_a.ply", "street_a").await;
    let b = upload_file(&srv, "scenes/street_b.ply", "street_b").await;
    let job = run_job(
        &srv,
        json!({"type": "changeDetection", "inputs": {"cloud": b, "reference": a}, "params": m3c2_params()}),
    )
    .await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["params"]["orientation"], "up", "defaults are filled in");
    let s = &job["result"]["summary"];
    assert_no_nulls(s, "summary");
    assert_eq!(s["significant"]["corePoints"], 2760);
    assert!(s["significant"]["count"].as_u64().unwrap() > 100, "{s}");
    let box_region = &s["regions"][0];
    let (lo, hi) = (&box_region["bbox"]["min"], &box_region["bbox"]["max"]);
    assert!(
        lo[0].as_f64().unwrap() > 5.0 && hi[0].as_f64().unwrap() < 8.0,
        "{box_region}"
    );
    let cloud_id = job["result"]["clouds"][0].as_str().unwrap();
    let cloud = decode_ply(&download(&srv, cloud_id, Some("ply")).await);
    assert_eq!(cloud.len(), 2760);
    for f in [
        "distance",
        "lod",
        "significant",
        "spread1",
        "spread2",
        "n1",
        "n2",
        "normalScale",
    ] {
        assert!(cloud.field(f).is_some(), "field {f}");
    }
    check_against_py4dgeo(&cloud);
    // significant is |distance| > lod, written as u8.
    let (d, l, sig) = (
        field(&cloud, "distance"),
        field(&cloud, "lod"),
        field(&cloud, "significant"),
    );
    for i in 0..d.len() {
        assert_eq!(sig[i] == 1.0, d[i].abs() > l[i], "point {i}");
    }
    let meta = get_json(&srv, &format!("/v1/clouds/{cloud_id}")).await;
    assert_eq!(meta["sourceJob"], job["id"]);
    srv.stop().await;
}

/// `normalRadius` as a list: multi-scale normals as py4dgeo's `normal_radii`, the chosen radius
/// per core point as `normalScale` (fixture: tests/data/fixtures/m3c2/make_py4dgeo.py).
#[tokio::test]
async fn change_m3c2_multiscale_normals_over_http_match_py4dgeo() {
    let srv = TestServer::start().await;
    let a = upload_file(&srv, "scenes/street_a.ply", "street_a").await;
    let b = upload_file(&srv, "scenes/street_b.ply", "street_b").await;
    let text = std::fs::read_to_string(data("fixtures/m3c2/multiscale.json")).unwrap();
    let r: Value = serde_json::from_str(&text).unwrap();
    let p = &r["params"];
    let params = json!({"method": "m3c2", "normalRadius": p["normal_radii"],
        "cylinderRadius": p["cyl_radius"], "maxDistance": p["max_distance"],
        "registrationError": p["registration_error"], "corePoints": {"everyN": p["stride"]}});
    let job = run_job(
        &srv,
        json!({"type": "changeDetection", "inputs": {"cloud": b, "reference": a}, "params": params}),
    )
    .await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(
        job["params"]["normalRadius"], p["normal_radii"],
        "the list is kept"
    );
    let id = job["result"]["clouds"][0].as_str().unwrap();
    let cloud = decode_ply(&download(&srv, id, None).await);
    let num = |k: &str| -> Vec<f64> {
        r[k].as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap_or(f64::NAN))
            .collect()
    };
    // py4dgeo 1.2.0's multi-radius choice is not the most planar scale at 57 of the 1104 core
    // points (algo_change::m3c2_multiscale_normals_match_py4dgeo_on_street_a proves pointd's
    // choice by brute force and explains py4dgeo's); through the API the same counts hold.
    let scale = field(&cloud, "normalScale");
    let theirs = num("normal_scale");
    let same = |x: f64, y: f64| x == y || (x.is_nan() && y.is_nan());
    let same_radius: Vec<usize> = (0..scale.len())
        .filter(|&i| same(scale[i], theirs[i]))
        .collect();
    assert_eq!((scale.len(), same_radius.len()), (1104, 1047));
    let close = |ours: &str, theirs: &str| {
        let (x, y) = (field(&cloud, ours), num(theirs));
        same_radius
            .iter()
            .filter(|&&i| (x[i] - y[i]).abs() <= 1e-5 || (x[i].is_nan() && y[i].is_nan()))
            .count()
    };
    let counts = (close("distance", "distances"), close("lod", "lodetection"));
    eprintln!("distance and lod within 1e-5 of py4dgeo's where the radius agrees: {counts:?}");
    assert_eq!(counts, MULTISCALE_CLOSE, "measured 2026-12-17");
    // A list must hold 1 to 16 radii, each > 0.
    for bad in [json!([]), json!([0.5, -1.0]), json!(vec![0.1; 17])] {
        let mut params = params.clone();
        params["normalRadius"] = bad.clone();
        let r = client()
            .post(srv.url("/v1/jobs"))
            .json(&json!({"type": "changeDetection", "inputs": {"cloud": b, "reference": a}, "params": params}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 400, "{bad}");
        let body: Value = r.json().await.unwrap();
        assert_eq!(body["error"]["details"]["field"], "normalRadius", "{body}");
    }
    srv.stop().await;
}

/// Of the 1047 core points where py4dgeo's multi-scale radius agrees, those whose distance and LoD
/// are within 1e-5 of py4dgeo's (measured; py4dgeo's multi-scale normals differ from its own
/// single-radius normals at the same radius by a median 2.7e-4, so its distances drift too).
const MULTISCALE_CLOSE: (usize, usize) = (881, 783);

#[tokio::test]
async fn change_core_points_from_a_cloud_id() {
    let srv = TestServer::start().await;
    let a = upload_file(&srv, "scenes/street_a.ply", "street_a").await;
    let b = upload_file(&srv, "scenes/street_b.ply", "street_b").await;
    let street = crate::common::load_ply("scenes/street_a.ply");
    let every10: Vec<usize> = (0..street.len()).step_by(10).collect();
    let core = upload(&srv, encode_ply(&street.select(&every10)), "core").await;
    let core = core["id"].as_str().unwrap();
    let mut params = m3c2_params();
    params["corePoints"] = json!(core);
    let job = run_job(
        &srv,
        json!({"type": "changeDetection", "inputs": {"cloud": b, "reference": a}, "params": params}),
    )
    .await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let id = job["result"]["clouds"][0].as_str().unwrap();
    check_against_py4dgeo(&decode_ply(&download(&srv, id, None).await));
    // The core-point cloud is recorded as an input of the job (so it is protected like the others).
    let listed = get_json(&srv, &format!("/v1/jobs?cloud={core}")).await;
    assert_eq!(listed["items"][0]["id"], job["id"], "{listed}");
    // An unknown core-point cloud is refused at create time.
    params["corePoints"] = json!("cld_doesnotexist");
    let (status, _) = post_json(
        &srv,
        "/v1/jobs",
        &json!({"type": "changeDetection", "inputs": {"cloud": b, "reference": a}, "params": params}),
    )
    .await;
    assert_eq!(status, 404);
    srv.stop().await;
}

#[tokio::test]
async fn change_c2c_with_icp_alignment() {
    let srv = TestServer::start().await;
    let street = crate::common::load_ply("scenes/street_a.ply");
    let (s, c) = 2.0f64.to_radians().sin_cos();
    let mut moved = street.clone();
    for p in &mut moved.positions {
        *p = [c * p[0] - s * p[1] + 0.2, s * p[0] + c * p[1], p[2] + 0.05];
    }
    let a = upload(&srv, encode_ply(&street), "a").await;
    let m = upload(&srv, encode_ply(&moved), "moved").await;
    let job = run_job(
        &srv,
        json!({"type": "changeDetection", "inputs": {"cloud": m["id"], "reference": a["id"]},
               "params": {"method": "c2c", "align": {"method": "icp", "maxCorrespondence": 2.0, "maxIterations": 60}}}),
    )
    .await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let sm = &job["result"]["summary"];
    assert_no_nulls(sm, "summary");
    assert!(sm["align"]["fitness"].as_f64().unwrap() > 0.99, "{sm}");
    assert_eq!(sm["align"]["transform"].as_array().unwrap().len(), 4);
    // After alignment the clouds coincide: every c2c distance is ~0.
    assert!(sm["distance"]["max"].as_f64().unwrap() < 1e-3, "{sm}");
    let out = decode_ply(&download(&srv, job["result"]["clouds"][0].as_str().unwrap(), None).await);
    assert_eq!(out.len(), street.len());
    assert!(field(&out, "distance").iter().all(|d| *d < 1e-3));
    let h = &sm["distance"]["histogram"];
    assert_eq!(h["counts"].as_array().unwrap().len(), 20);
    srv.stop().await;
}

#[tokio::test]
async fn change_validation_names_the_field() {
    let srv = TestServer::start().await;
    let a = upload(&srv, encode_ply(&synthetic_cloud(500, [0.0; 3])), "a").await;
    let a = a["id"].as_str().unwrap();
    let cases = [
        (
            json!({"type": "changeDetection", "inputs": {"cloud": a, "reference": a}, "params": {"method": "m3c2", "cylinderRadius": 0.3, "maxDistance": 1.0}}),
            "normalRadius",
        ),
        (
            json!({"type": "changeDetection", "inputs": {"cloud": a, "reference": a}, "params": {"method": "c2c", "corePoints": "all"}}),
            "corePoints",
        ),
        (
            json!({"type": "changeDetection", "inputs": {"cloud": a, "reference": a}, "params": {"method": "c2c", "maxDistance": -1}}),
            "maxDistance",
        ),
        (
            json!({"type": "changeDetection", "inputs": {"cloud": a}, "params": {}}),
            "inputs.reference",
        ),
        (
            json!({"type": "changeSeries", "inputs": {"epochs": [a]}, "params": {}}),
            "inputs.epochs",
        ),
        (
            json!({"type": "changeSeries", "inputs": {"epochs": [a, a]}, "params": {"mode": "sideways"}}),
            "mode",
        ),
        (
            json!({"type": "changeSeries", "inputs": {"epochs": [a, a]}, "params": {"method": "m3c2", "normalRadius": 1, "cylinderRadius": 1, "maxDistance": 1, "corePoints": {"everyN": 0}}}),
            "corePoints.everyN",
        ),
    ];
    for (job, field) in cases {
        assert_invalid(&srv, &job, field).await;
    }
    srv.stop().await;
}

#[tokio::test]
async fn change_series_consecutive_m3c2_with_csv() {
    let srv = TestServer::start().await;
    let a = upload_file(&srv, "scenes/street_a.ply", "street_a").await;
    let b = upload_file(&srv, "scenes/street_b.ply", "street_b").await;
    let mut params = m3c2_params();
    params["mode"] = json!("consecutive");
    let job = run_job(
        &srv,
        json!({"type": "changeSeries", "inputs": {"epochs": [a, b, a]}, "params": params}),
    )
    .await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let s = &job["result"]["summary"];
    assert_no_nulls(s, "summary");
    assert_eq!(s["pairs"].as_array().unwrap().len(), 2);
    assert_eq!(s["timeSeries"].as_array().unwrap().len(), 3);
    let id = job["result"]["clouds"][0].as_str().unwrap();
    let cloud = decode_ply(&download(&srv, id, None).await);
    assert_eq!(cloud.len(), 2760);
    for f in [
        "distance_1_2",
        "lod_1_2",
        "significant_1_2",
        "distance_2_3",
        "n2_2_3",
        "cumulative",
    ] {
        assert!(cloud.field(f).is_some(), "field {f}");
    }
    // Pair 1-2 is exactly the single changeDetection; cumulative is the sum of the pairs.
    let mut renamed = cloud.clone();
    for f in ["distance", "lod", "spread1", "spread2"] {
        let d = renamed.remove_field(&format!("{f}_1_2")).unwrap();
        renamed.set_field(f, d.data);
    }
    check_against_py4dgeo(&renamed);
    let (d12, d23, cum) = (
        field(&cloud, "distance_1_2"),
        field(&cloud, "distance_2_3"),
        field(&cloud, "cumulative"),
    );
    for i in 0..cum.len() {
        let want = d12[i] + d23[i];
        assert!(want.is_nan() && cum[i].is_nan() || (cum[i] - want).abs() < 1e-12);
    }
    let arts = job["result"]["artifacts"].as_array().unwrap();
    let csv_art = arts
        .iter()
        .find(|a| a["name"] == "pairs.csv")
        .expect("pairs.csv");
    assert_eq!(csv_art["mediaType"], "text/csv");
    let csv = client()
        .get(srv.url(csv_art["href"].as_str().unwrap()))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 3, "{csv}");
    assert!(lines[0].starts_with("from,to,method,count"));
    assert!(lines[1].starts_with("1,2,m3c2,"), "{csv}");
    assert!(lines[2].starts_with("2,3,m3c2,"), "{csv}");
    let cols = lines[0].split(',').count();
    assert!(lines.iter().all(|l| l.split(',').count() == cols));
    srv.stop().await;
}

#[tokio::test]
async fn change_series_reference_c2c() {
    let srv = TestServer::start().await;
    let a = upload_file(&srv, "scenes/street_a.ply", "street_a").await;
    let b = upload_file(&srv, "scenes/street_b.ply", "street_b").await;
    let job = run_job(
        &srv,
        json!({"type": "changeSeries", "inputs": {"epochs": [a, b, b]}, "params": {"mode": "reference", "method": "c2c"}}),
    )
    .await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let cloud =
        decode_ply(&download(&srv, job["result"]["clouds"][0].as_str().unwrap(), None).await);
    let want: Vec<f64> = reference("street_a", "c2c")["distances"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    for f in ["distance_1_2", "distance_1_3", "cumulative"] {
        let d = field(&cloud, f);
        assert!(
            d.iter().zip(&want).all(|(x, y)| (x - y).abs() <= 1e-6),
            "{f}"
        );
    }
    // Consecutive c2c: pair 2-3 starts from each core point's nearest point of epoch 2 (here the
    // point itself), so it is plain c2c again; pair 1-2 of identical epochs is zero.
    let job = run_job(
        &srv,
        json!({"type": "changeSeries", "inputs": {"epochs": [a, a, b]}, "params": {"method": "c2c"}}),
    )
    .await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let cloud =
        decode_ply(&download(&srv, job["result"]["clouds"][0].as_str().unwrap(), None).await);
    assert!(field(&cloud, "distance_1_2").iter().all(|&d| d == 0.0));
    for f in ["distance_2_3", "cumulative"] {
        let d = field(&cloud, f);
        assert!(
            d.iter().zip(&want).all(|(x, y)| (x - y).abs() <= 1e-6),
            "{f}"
        );
    }
    let ts = job["result"]["summary"]["timeSeries"]
        .as_array()
        .unwrap()
        .clone();
    assert_eq!(ts.len(), 3);
    assert_eq!(ts[1]["meanChange"], 0.0);
    srv.stop().await;
}

#[tokio::test]
async fn change_series_cancel_stops_a_running_series() {
    let srv = TestServer::start_with(|c| c.workers = 1).await;
    let mut ids = Vec::new();
    for k in 0..4 {
        let c = synthetic_cloud(400_000, [0.0, 0.0, 0.01 * k as f64]);
        ids.push(upload(&srv, encode_ply(&c), &format!("e{k}")).await["id"].clone());
    }
    let id = submit_job(
        &srv,
        &json!({"type": "changeSeries", "inputs": {"epochs": ids},
            "params": {"method": "m3c2", "normalRadius": 1.0, "cylinderRadius": 1.0, "maxDistance": 3.0}}),
    )
    .await;
    // Cancel once it is inside a pair.
    let mut stage = String::new();
    for _ in 0..2000 {
        let j = get_json(&srv, &format!("/v1/jobs/{id}")).await;
        stage = j["progress"]["stage"].as_str().unwrap_or("").to_string();
        if stage.starts_with("pair ")
            || j["status"].as_str() != Some("queued") && j["status"].as_str() != Some("running")
        {
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert!(stage.starts_with("pair 1-2"), "stage {stage}");
    assert_eq!(cancel_job(&srv, &id).await.0, 202);
    let done = get_json(&srv, &format!("/v1/jobs/{id}?wait=60")).await;
    assert_eq!(done["status"], "canceled", "{done}");
    srv.stop().await;
}

#[test]
fn change_series_through_pointd_run_with_epochs_and_a_param_cloud() {
    let dir = tempfile::tempdir().unwrap();
    let job = dir.path().join("job.json");
    std::fs::write(
        &job,
        r#"{"type":"changeSeries","params":{"mode":"reference","method":"m3c2","normalRadius":0.5,
            "cylinderRadius":0.3,"maxDistance":2.0,"registrationError":0.01,"corePoints":"cld_core"}}"#,
    )
    .unwrap();
    let street = crate::common::load_ply("scenes/street_a.ply");
    let every10: Vec<usize> = (0..street.len()).step_by(10).collect();
    let core = dir.path().join("core.ply");
    std::fs::write(&core, encode_ply(&street.select(&every10))).unwrap();
    let out = dir.path().join("series.ply");
    let (a, b) = (data("scenes/street_a.ply"), data("scenes/street_b.ply"));
    let run = |extra: &[&str]| {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_pointd"));
        c.arg("run").arg("--job").arg(&job);
        c.arg("--epoch").arg(&a).arg("--epoch").arg(&b);
        c.arg("--output").arg(&out).args(extra);
        c.output().unwrap()
    };
    // The params name a cloud: without a file for it, exit 2.
    let r = run(&[]);
    assert_eq!(
        r.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&r.stderr)
    );
    let arg = format!("cld_core={}", core.display());
    let r = run(&["--param-cloud", &arg]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let cloud = decode_ply(&std::fs::read(&out).unwrap());
    let mut renamed = cloud.clone();
    for f in ["distance", "lod", "spread1", "spread2"] {
        let d = renamed.remove_field(&format!("{f}_1_2")).unwrap();
        renamed.set_field(f, d.data);
    }
    check_against_py4dgeo(&renamed);
    let csv = std::fs::read_to_string(dir.path().join("pairs.csv")).unwrap();
    assert_eq!(csv.lines().count(), 2, "{csv}");
}
