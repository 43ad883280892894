//! `pointd client` against a live server: every subcommand, streamed uploads and downloads,
//! `job --wait` with its progress, and the exit codes (1 job failed, 2 invalid request, 3
//! unreadable input, 4 server unreachable).

use std::process::Output;

use serde_json::Value;

use crate::common::*;

/// The JSON document a command printed on stdout.
fn stdout_json(o: &Output) -> Value {
    assert!(
        o.status.success(),
        "exit {:?}\n{}",
        o.status.code(),
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap_or_else(|e| {
        panic!(
            "stdout is not JSON ({e}): {}",
            String::from_utf8_lossy(&o.stdout)
        )
    })
}

/// Asserts the exit code and returns the error body: the last line of stderr, in the API's shape.
fn failure(o: &Output, exit: i32) -> Value {
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(exit), "{stderr}");
    let e: Value = serde_json::from_str(stderr.lines().last().unwrap_or(""))
        .unwrap_or_else(|e| panic!("last stderr line is not JSON ({e}): {stderr}"));
    assert!(e["error"]["code"].is_string(), "{e}");
    assert!(e["error"]["message"].is_string(), "{e}");
    e
}

/// Writes `text` to `dir/name` and returns the path.
fn write_file(dir: &std::path::Path, name: &str, text: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).expect("write");
    p
}

fn path_str(p: &std::path::Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// The M3C2 job of the README's CI example.
const M3C2: &str = r#"{"type": "changeDetection", "params": {"method": "m3c2", "normalRadius": 0.5,
  "cylinderRadius": 0.3, "maxDistance": 2.0, "corePoints": {"voxelSize": 0.3}}}"#;

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn client_uploads_runs_waits_downloads_lists_and_deletes() {
    let srv = TestServer::start().await;
    let dir = tempfile::tempdir().expect("tempdir");
    let street_a = data("scenes/street_a.ply");
    let street_b = data("scenes/street_b.ply");

    // upload: the cloud's JSON, named by --name; --id-only prints the id, named after the file.
    let before = stdout_json(
        &pointd_client(
            &srv.base,
            &["upload", path_str(&street_a), "--name", "before"],
        )
        .await,
    );
    assert_eq!(before["name"], "before", "{before}");
    let before_id = before["id"].as_str().expect("id").to_string();
    let o = pointd_client(&srv.base, &["upload", path_str(&street_b), "--id-only"]).await;
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let after_id = String::from_utf8(o.stdout)
        .expect("utf-8")
        .trim()
        .to_string();
    assert!(after_id.starts_with("cld_"), "{after_id}");
    let after = stdout_json(&pointd_client(&srv.base, &["get", &after_id]).await);
    assert_eq!(after["name"], "street_b", "{after}");
    // The upload streamed the file unchanged.
    assert_eq!(
        download(&srv, &after_id, None).await,
        std::fs::read(&street_b).expect("fixture")
    );

    // job: a FILE input is uploaded first, an id is used as it is; --wait follows it with
    // progress (JSON lines here), --download fetches the result clouds in --format.
    let job_file = write_file(dir.path(), "m3c2.json", M3C2);
    let out = dir.path().join("out");
    let o = pointd_client(
        &srv.base,
        &[
            "job",
            path_str(&job_file),
            "--input",
            path_str(&street_b),
            "--reference",
            &before_id,
            "--name",
            "street",
            "--wait",
            "--download",
            path_str(&out),
            "--format",
            "laz",
            "--progress",
            "json",
        ],
    )
    .await;
    let job = stdout_json(&o);
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["inputs"]["reference"], before_id.as_str(), "{job}");
    let uploaded = job["inputs"]["cloud"].as_str().expect("input id");
    assert!(
        uploaded != after_id && uploaded.starts_with("cld_"),
        "{job}"
    );
    let lines: Vec<Value> = String::from_utf8_lossy(&o.stderr)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l:?}: {e}")))
        .collect();
    // LAZ cannot carry M3C2's fields: the client says so, as JSON too.
    let (notes, progress): (Vec<&Value>, Vec<&Value>) =
        lines.iter().partition(|v| v.get("note").is_some());
    assert!(
        notes
            .iter()
            .any(|n| n["note"].as_str().is_some_and(|n| n.contains("distance"))),
        "{notes:?}"
    );
    let stages: Vec<String> = progress
        .iter()
        .map(|v| {
            assert!(v["fraction"].is_f64() && v["elapsedMs"].is_u64(), "{v}");
            v["stage"].as_str().expect("stage").to_string()
        })
        .collect();
    assert_eq!(
        stages.first().map(String::as_str),
        Some("uploading street_b.ply"),
        "{stages:?}"
    );
    assert_eq!(
        stages.last().map(String::as_str),
        Some("finished"),
        "{stages:?}"
    );
    let result = job["result"]["clouds"][0].as_str().expect("result cloud");
    let rec = stdout_json(&pointd_client(&srv.base, &["get", result]).await);
    let laz = std::fs::read(out.join(format!("{}.laz", rec["name"].as_str().expect("name"))))
        .expect("downloaded result");
    let cloud = pointd::io::decode(pointd::io::Format::Laz, laz.as_slice(), Default::default())
        .expect("LAZ");
    assert_eq!(Some(cloud.len() as u64), rec["pointCount"].as_u64());

    // get a job; list jobs by status, and clouds (all of them, or --limit).
    let got =
        stdout_json(&pointd_client(&srv.base, &["get", job["id"].as_str().expect("id")]).await);
    assert_eq!(got["id"], job["id"]);
    let succeeded =
        stdout_json(&pointd_client(&srv.base, &["list", "jobs", "--status", "succeeded"]).await);
    assert!(
        succeeded
            .as_array()
            .expect("array")
            .iter()
            .any(|j| j["id"] == job["id"])
    );
    let queued =
        stdout_json(&pointd_client(&srv.base, &["list", "jobs", "--status", "queued"]).await);
    assert_eq!(queued, Value::Array(vec![]));
    let clouds = stdout_json(&pointd_client(&srv.base, &["list", "clouds"]).await);
    assert_eq!(clouds.as_array().expect("array").len(), 4, "{clouds}");
    let images = stdout_json(&pointd_client(&srv.base, &["list", "images"]).await);
    assert_eq!(images, Value::Array(vec![]));
    let one = stdout_json(&pointd_client(&srv.base, &["list", "clouds", "--limit", "1"]).await);
    assert_eq!(one.as_array().expect("array").len(), 1, "{one}");

    // download: as stored, or converted.
    let stored = dir.path().join("stored.ply");
    let o = pointd_client(
        &srv.base,
        &["download", &before_id, "-o", path_str(&stored)],
    )
    .await;
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        std::fs::read(&stored).expect("stored"),
        std::fs::read(&street_a).expect("fixture")
    );
    let ascii = dir.path().join("ascii.ply");
    let o = pointd_client(
        &srv.base,
        &[
            "download",
            &before_id,
            "--format",
            "ply-ascii",
            "-o",
            path_str(&ascii),
        ],
    )
    .await;
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read(&ascii).expect("ascii");
    assert!(text.starts_with(b"ply\nformat ascii 1.0\n"));
    assert_eq!(
        pointd::io::decode(
            pointd::io::Format::PlyAscii,
            text.as_slice(),
            Default::default()
        )
        .expect("ascii ply")
        .len() as u64,
        before["pointCount"].as_u64().expect("count")
    );

    // cancel a finished job: accepted, nothing changes.
    let canceled =
        stdout_json(&pointd_client(&srv.base, &["cancel", job["id"].as_str().expect("id")]).await);
    assert_eq!(canceled["status"], "succeeded", "{canceled}");

    // job without --wait: printed as queued (or already further).
    let o = pointd_client(
        &srv.base,
        &[
            "job",
            path_str(&job_file),
            "--input",
            &after_id,
            "--reference",
            &before_id,
        ],
    )
    .await;
    let queued = stdout_json(&o);
    assert!(
        queued["id"].as_str().is_some_and(|i| i.starts_with("job_")),
        "{queued}"
    );
    wait_job(&srv, queued["id"].as_str().expect("id")).await;

    // --epoch, repeated, mixes files and ids in time order.
    let series = write_file(dir.path(), "series.json", r#"{"type": "changeSeries"}"#);
    let job = stdout_json(
        &pointd_client(
            &srv.base,
            &[
                "job",
                path_str(&series),
                "--epoch",
                path_str(&street_a),
                "--epoch",
                &after_id,
                "--wait",
                "--quiet",
            ],
        )
        .await,
    );
    assert_eq!(job["status"], "succeeded", "{job}");
    let epochs = job["inputs"]["epochs"].as_array().expect("epochs");
    assert_eq!(epochs.len(), 2, "{job}");
    assert!(
        epochs[0] != before_id.as_str() && epochs[1] == after_id.as_str(),
        "{job}"
    );

    // delete, after which the cloud is gone: exit 3.
    let o = pointd_client(&srv.base, &["delete", &after_id]).await;
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let e = failure(&pointd_client(&srv.base, &["get", &after_id]).await, 3);
    assert_eq!(e["error"]["code"], "not_found", "{e}");
    srv.stop().await;
}

/// A job's artifacts are downloaded beside its clouds, byte for byte.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn client_job_download_fetches_artifacts() {
    let srv = TestServer::start().await;
    let dir = tempfile::tempdir().expect("tempdir");
    let job_file = write_file(
        dir.path(),
        "alpha.json",
        r#"{"type": "alphaShape", "params": {"alpha": 0.2}}"#,
    );
    let out = dir.path().join("mesh");
    let job = stdout_json(
        &pointd_client(
            &srv.base,
            &[
                "job",
                path_str(&job_file),
                "--input",
                path_str(&data("ply/cow.ply")),
                "--download",
                path_str(&out),
                "--quiet",
            ],
        )
        .await,
    );
    let arts = job["result"]["artifacts"].as_array().expect("artifacts");
    assert!(!arts.is_empty(), "{job}");
    for a in arts {
        let name = a["name"].as_str().expect("name");
        let body = std::fs::read(out.join(name)).expect("artifact downloaded");
        assert_eq!(body, fetch_artifact(&srv, a).await, "{name}");
    }
    srv.stop().await;
}

/// A job that is accepted but fails while running (its input is over POINTD_MAX_JOB_POINTS, and
/// the kind does not tile):
/// exit 1, the failed job on stdout and its error on stderr.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn client_job_that_fails_exits_1_with_its_error() {
    let srv = TestServer::start_with(|c| c.max_job_points = 1000).await;
    let dir = tempfile::tempdir().expect("tempdir");
    let big = dir.path().join("big.ply");
    std::fs::write(&big, encode_ply(&synthetic_cloud(5000, [0.0; 3]))).expect("cloud");
    // FPFH descriptors need the whole cloud (features without them run tiled).
    let job_file = write_file(
        dir.path(),
        "features.json",
        r#"{"type": "features", "params": {"features": ["normals", "fpfh"]}}"#,
    );
    let o = pointd_client(
        &srv.base,
        &[
            "job",
            path_str(&job_file),
            "--input",
            path_str(&big),
            "--wait",
        ],
    )
    .await;
    let e = failure(&o, 1);
    assert_eq!(e["error"]["code"], "payload_too_large", "{e}");
    let job: Value = serde_json::from_slice(&o.stdout).expect("job on stdout");
    assert_eq!(job["status"], "failed", "{job}");
    srv.stop().await;
}

/// Refusals: bad params and bad arguments exit 2, a missing file or id 3, with the server's
/// error body (or the same shape from the client).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn client_refusals_exit_2_and_unreadable_inputs_exit_3() {
    let srv = TestServer::start().await;
    let dir = tempfile::tempdir().expect("tempdir");
    let street = data("scenes/street_a.ply");
    let id = upload(&srv, std::fs::read(&street).expect("fixture"), "street").await["id"]
        .as_str()
        .expect("id")
        .to_string();
    let bad = write_file(
        dir.path(),
        "bad.json",
        r#"{"type": "downsample", "params": {"voxelSize": -3}}"#,
    );
    let e = failure(
        &pointd_client(
            &srv.base,
            &["job", path_str(&bad), "--input", &id, "--wait"],
        )
        .await,
        2,
    );
    assert_eq!(e["error"]["code"], "invalid_params", "{e}");
    assert_eq!(e["error"]["details"]["field"], "voxelSize", "{e}");
    // A job file that is not JSON: 2, as for `pointd run`.
    let junk = write_file(dir.path(), "junk.json", "{not json");
    let e = failure(
        &pointd_client(&srv.base, &["job", path_str(&junk), "--input", &id]).await,
        2,
    );
    assert_eq!(e["error"]["code"], "invalid_json", "{e}");
    // Not a cloud: the server's 415.
    let text = write_file(dir.path(), "notes.txt", "not a cloud");
    let e = failure(
        &pointd_client(&srv.base, &["upload", path_str(&text)]).await,
        2,
    );
    assert_eq!(e["error"]["code"], "unsupported_format", "{e}");
    // https needs TLS, which is not built in: refused before any request.
    let e = failure(
        &pointd_client("https://127.0.0.1:1", &["list", "clouds"]).await,
        2,
    );
    assert_eq!(e["error"]["code"], "invalid_params", "{e}");
    // --status is for jobs only; a bad status is the server's 400.
    failure(
        &pointd_client(&srv.base, &["list", "clouds", "--status", "failed"]).await,
        2,
    );
    failure(
        &pointd_client(&srv.base, &["list", "jobs", "--status", "sleeping"]).await,
        2,
    );

    let good = write_file(
        dir.path(),
        "good.json",
        r#"{"type": "downsample", "params": {"voxelSize": 1}}"#,
    );
    let missing = dir.path().join("missing.ply");
    for args in [
        vec!["upload", path_str(&missing)],
        vec!["job", path_str(&good), "--input", path_str(&missing)],
        vec![
            "job",
            path_str(&good),
            "--input",
            "cld_000000000000deadbeef",
        ],
        vec![
            "download",
            "cld_000000000000deadbeef",
            "-o",
            path_str(&dir.path().join("x.ply")),
        ],
    ] {
        let e = failure(&pointd_client(&srv.base, &args).await, 3);
        assert_eq!(e["error"]["code"], "not_found", "{args:?}: {e}");
    }
    assert!(!dir.path().join("x.ply").exists() && !dir.path().join("x.ply.part").exists());
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn client_exits_4_when_the_server_is_unreachable() {
    // A port that was just free: nothing listens there.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("port")
        .port();
    let base = format!("http://127.0.0.1:{port}");
    for args in [
        vec!["list", "clouds"],
        vec!["upload", path_str(&data("ply/cow.ply"))],
    ] {
        let e = failure(&pointd_client(&base, &args).await, 4);
        assert_eq!(e["error"]["code"], "internal", "{e}");
        assert_eq!(e["error"]["details"]["server"], base.as_str(), "{e}");
    }
}

/// `--key` and `POINTD_KEY` go out as `Authorization: Bearer KEY`. The service does not check keys
/// yet, so a bare listener reads what the client sends (and hangs up: exit 4).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn client_sends_the_key_as_a_bearer_token() {
    use std::io::{BufRead, BufReader};
    for (flag, env) in [(Some("flag-key"), None), (None, Some("env-key"))] {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("listen");
        let base = format!("http://{}", listener.local_addr().expect("addr"));
        let reader = std::thread::spawn(move || {
            let (conn, _) = listener.accept().expect("accept");
            let mut head = Vec::new();
            for line in BufReader::new(conn).lines() {
                let line = line.expect("line");
                if line.is_empty() {
                    break;
                }
                head.push(line.to_ascii_lowercase());
            }
            head
        });
        let mut cmd = tokio::process::Command::new(env!("CARGO_BIN_EXE_pointd"));
        cmd.args(["client", "--server", &base, "list", "clouds"])
            .env_remove("POINTD_KEY");
        if let Some(k) = flag {
            cmd.args(["--key", k]);
        }
        if let Some(k) = env {
            cmd.env("POINTD_KEY", k);
        }
        let o = cmd.output().await.expect("run pointd client");
        failure(&o, 4);
        let head = reader.join().expect("reader");
        let want = format!("authorization: bearer {}", flag.or(env).expect("key"));
        assert!(head.contains(&want), "{head:?}");
    }
}
