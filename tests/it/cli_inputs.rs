//! `pointd run` and `POST /v1/jobs` judge inputs by the same rule: an input the job kind does not
//! take is rejected by both (the CLI used to load a stray `--reference` or `--epoch` silently).

use serde_json::{Value, json};

use crate::common::{TestServer, client, data, upload};

fn pointd_run(args: &[&std::ffi::OsStr]) -> (Option<i32>, Value) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_pointd"))
        .arg("run")
        .args(args)
        .output()
        .expect("run");
    let stderr = String::from_utf8_lossy(&out.stderr);
    let err = serde_json::from_str(stderr.lines().last().unwrap_or("")).unwrap_or(Value::Null);
    (out.status.code(), err)
}

#[test]
fn pointd_run_rejects_inputs_the_kind_does_not_take() {
    let dir = tempfile::tempdir().expect("tempdir");
    let job = dir.path().join("job.json");
    std::fs::write(
        &job,
        r#"{"type":"downsample","params":{"method":"voxel","voxelSize":0.5}}"#,
    )
    .expect("job");
    let cloud = data("scenes/street_a.ply");
    for (flag, field) in [("--reference", "--reference"), ("--epoch", "--epoch")] {
        let (code, err) = pointd_run(&[
            "--job".as_ref(),
            job.as_os_str(),
            "--input".as_ref(),
            cloud.as_os_str(),
            flag.as_ref(),
            cloud.as_os_str(),
        ]);
        assert_eq!(code, Some(2), "{flag}: {err}");
        assert_eq!(err["error"]["code"], "invalid_params", "{err}");
        assert_eq!(err["error"]["details"]["field"], field, "{err}");
        assert!(
            err["error"]["message"]
                .as_str()
                .is_some_and(|m| m.contains("takes no")),
            "{err}"
        );
    }
    // A missing reference is named the same way.
    std::fs::write(&job, r#"{"type":"changeDetection"}"#).expect("job");
    let (code, err) = pointd_run(&[
        "--job".as_ref(),
        job.as_os_str(),
        "--input".as_ref(),
        cloud.as_os_str(),
    ]);
    assert_eq!(code, Some(2), "{err}");
    assert_eq!(err["error"]["details"]["field"], "--reference", "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_api_rejects_the_same_inputs() {
    let srv = TestServer::start().await;
    let bytes = std::fs::read(data("scenes/street_a.ply")).expect("cloud");
    let id = upload(&srv, bytes, "a").await["id"].clone();
    for (inputs, field) in [
        (json!({"cloud": id, "reference": id}), "inputs.reference"),
        (json!({"cloud": id, "epochs": [id, id]}), "inputs.epochs"),
    ] {
        let r = client()
            .post(srv.url("/v1/jobs"))
            .json(&json!({"type": "downsample", "inputs": inputs,
                "params": {"method": "voxel", "voxelSize": 0.5}}))
            .send()
            .await
            .expect("post");
        assert_eq!(r.status(), 400);
        let b: Value = r.json().await.expect("json");
        assert_eq!(b["error"]["code"], "invalid_params", "{b}");
        assert_eq!(b["error"]["details"]["field"], field, "{b}");
        assert!(
            b["error"]["message"]
                .as_str()
                .is_some_and(|m| m.contains("takes no")),
            "{b}"
        );
    }
    srv.stop().await;
}
