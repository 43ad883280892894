//! HTTP API tests against an in-process server: uploads, jobs, downloads, errors, limits, cancel, load.

use std::time::Duration;

use serde_json::{Value, json};

use crate::common::*;

fn assert_error_shape(body: &Value, code: &str) {
    assert_eq!(body["error"]["code"], code, "unexpected error body: {body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .is_some_and(|m| !m.is_empty()),
        "{body}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn every_fixture_uploads_with_its_metadata() {
    let srv = TestServer::start().await;
    let cases = [
        ("ply/airplane.ply", 1335),
        ("ply/ant.ply", 486),
        ("ply/apple.ply", 867),
        ("ply/cow.ply", 2903),
        ("ply/big_porsche.ply", 5247),
        ("scenes/street_a.ply", 27595),
        ("scenes/street_b.ply", 27633),
    ];
    for (file, count) in cases {
        let bytes = std::fs::read(data(file)).expect("fixture");
        let local = decode_ply(&bytes);
        let rec = upload(&srv, bytes.clone(), "x").await;
        assert_eq!(rec["pointCount"], count, "{file}: {rec}");
        assert_eq!(rec["pointCount"].as_u64(), Some(local.len() as u64));
        assert_eq!(rec["nanCount"], 0);
        assert_eq!(rec["sizeBytes"].as_u64(), Some(bytes.len() as u64));
        let (lo, hi) = local.bounds().expect("bounds");
        for k in 0..3 {
            assert_eq!(rec["bounds"]["min"][k].as_f64(), Some(lo[k]), "{file}");
            assert_eq!(rec["bounds"]["max"][k].as_f64(), Some(hi[k]), "{file}");
        }
        let names: Vec<&str> = rec["fields"]
            .as_array()
            .expect("fields")
            .iter()
            .map(|f| f["name"].as_str().unwrap_or(""))
            .collect();
        let local_names: Vec<&str> = local.fields.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(names, local_names, "{file}");
        // Every field's range is the one of its finite values, read in a streaming pass.
        for (f, lf) in rec["fields"]
            .as_array()
            .expect("fields")
            .iter()
            .zip(&local.fields)
        {
            let values: Vec<f64> = lf
                .data
                .to_f64_vec()
                .into_iter()
                .filter(|v| v.is_finite())
                .collect();
            let lo = values.iter().copied().reduce(f64::min);
            let hi = values.iter().copied().reduce(f64::max);
            assert_eq!(f["min"].as_f64(), lo, "{file} {}", lf.name);
            assert_eq!(f["max"].as_f64(), hi, "{file} {}", lf.name);
            assert_eq!(
                f["type"],
                lf.data.scalar_type().name(),
                "{file} {}",
                lf.name
            );
        }
        if file.starts_with("scenes/") {
            assert_eq!(rec["fields"][0]["name"], "intensity");
            assert_eq!(rec["fields"][0]["type"], "f32");
            assert_eq!(rec["fields"].as_array().map(Vec::len), Some(1));
            assert_eq!(rec["format"], "ply");
        } else {
            assert_eq!(rec["format"], "ply-ascii");
        }
        // The stored bytes come back exactly, with the same hash.
        let back = download(&srv, rec["id"].as_str().expect("id"), None).await;
        assert_eq!(back, bytes, "{file} download differs");
        let sha = {
            use sha2::Digest;
            hex::encode(sha2::Sha256::digest(&back))
        };
        assert_eq!(rec["sha256"].as_str(), Some(sha.as_str()));
        let got: Value = client()
            .get(srv.url(&format!("/v1/clouds/{}", rec["id"].as_str().unwrap_or(""))))
            .send()
            .await
            .expect("get")
            .json()
            .await
            .expect("json");
        assert_eq!(got, rec);
    }
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn conversions_keep_every_property_and_value() {
    let srv = TestServer::start().await;
    // cow has ascii float32 positions; street_a has binary LE x y z intensity.
    for file in ["ply/cow.ply", "scenes/street_a.ply", "ply/ant.ply"] {
        let bytes = std::fs::read(data(file)).expect("fixture");
        let original = decode_ply(&bytes);
        let rec = upload(&srv, bytes, "c").await;
        let id = rec["id"].as_str().expect("id");
        // Positions are written as `float` only when every coordinate is f32-exact: cow's ascii
        // decimals are kept as doubles, so it comes back `double`; street_a stays `float`.
        let mut expect = original.clone();
        let exact = original
            .positions
            .iter()
            .flatten()
            .all(|c| c.is_nan() || (*c as f32) as f64 == *c);
        if !exact {
            expect.position_type = pointd::cloud::ScalarType::F64;
        }
        assert_eq!(exact, file.starts_with("scenes/"), "{file}");
        for fmt in ["ply", "ply-ascii", "ply-be"] {
            let out = download(&srv, id, Some(fmt)).await;
            let again = decode_ply(&out);
            // The stored format comes back as the uploaded bytes.
            let want = if rec["format"] == fmt {
                &original
            } else {
                &expect
            };
            assert_eq!(&again, want, "{file} via {fmt}");
        }
    }
    srv.stop().await;
}

fn utm_cloud() -> pointd::cloud::PointCloud {
    use pointd::cloud::{FieldData, ScalarType};
    let mut c = synthetic_cloud(2000, [512_345.678_9, 5_403_210.123_4, 250.0]);
    c.position_type = ScalarType::F64;
    let q: Vec<f32> = (0..c.len()).map(|i| i as f32 * 0.5).collect();
    c.set_field("quality", FieldData::F32(q));
    let ch: Vec<i8> = (0..c.len())
        .map(|i| ((i % 200) as i32 - 100) as i8)
        .collect();
    c.set_field("flag", FieldData::I8(ch));
    c
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn utm_coordinates_survive_upload_voxel_download() {
    let srv = TestServer::start().await;
    let cloud = utm_cloud();
    let rec = upload(&srv, encode_ply(&cloud), "utm").await;
    // A voxel far smaller than the point spacing keeps every point as its own voxel.
    let job = run_job(
        &srv,
        json!({"type": "downsample", "inputs": {"cloud": rec["id"]}, "params": {"method": "voxel", "voxelSize": 0.001}}),
    )
    .await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["result"]["summary"]["outputPoints"], 2000);
    let out_id = job["result"]["clouds"][0].as_str().expect("result cloud");
    let meta: Value = get_json(&srv, &format!("/v1/clouds/{out_id}")).await;
    assert_eq!(meta["sourceJob"], job["id"]);
    let out = decode_ply(&download(&srv, out_id, None).await);
    assert_eq!(out.position_type, pointd::cloud::ScalarType::F64);
    let mut want: Vec<[f64; 3]> = cloud.positions.clone();
    want.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    let mut got = out.positions.clone();
    got.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    let worst = want
        .iter()
        .zip(&got)
        .flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]).abs()))
        .fold(0.0, f64::max);
    assert!(
        worst <= 1e-4,
        "worst coordinate error {worst} m exceeds 0.1 mm"
    );
    // Extra fields of every type come out of a job too.
    assert!(
        out.field("quality").is_some()
            && out.field("flag").is_some()
            && out.field("intensity").is_some()
    );
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_bodies_get_clear_errors() {
    let srv = TestServer::start().await;
    let (s, b) = post_bytes(&srv, "/v1/clouds", Vec::new()).await;
    assert_eq!(s, 422);
    assert_error_shape(&b, "malformed_cloud");
    let (s, b) = post_bytes(
        &srv,
        "/v1/clouds",
        b"\x00\x01garbage that is not a cloud".to_vec(),
    )
    .await;
    assert_eq!(s, 415);
    assert_error_shape(&b, "unsupported_format");
    // Truncated binary: the error names a byte offset.
    let mut street = std::fs::read(data("scenes/street_a.ply")).expect("fixture");
    street.truncate(street.len() / 2);
    let (s, b) = post_bytes(&srv, "/v1/clouds", street).await;
    assert_eq!(s, 422, "{b}");
    assert_error_shape(&b, "malformed_cloud");
    assert!(b["error"]["details"]["byte"].as_u64().is_some(), "{b}");
    // Truncated ascii with a Content-Length: rejected up front, naming the byte where the header ends.
    let cow = std::fs::read_to_string(data("ply/cow.ply")).expect("fixture");
    let cut: String = cow.lines().take(300).collect::<Vec<_>>().join("\n");
    let (s, b) = post_bytes(&srv, "/v1/clouds", cut.clone().into_bytes()).await;
    assert_eq!(s, 422, "{b}");
    assert!(b["error"]["details"]["byte"].as_u64().is_some(), "{b}");
    // The same, chunked (length unknown up front): the error names the line where the data ran out.
    let chunks: Vec<Result<Vec<u8>, std::io::Error>> = vec![Ok(cut.into_bytes())];
    let r = client()
        .post(srv.url("/v1/clouds"))
        .body(reqwest::Body::wrap_stream(futures_util::stream::iter(
            chunks,
        )))
        .send()
        .await
        .expect("post");
    assert_eq!(r.status(), 422);
    let b: Value = r.json().await.expect("json");
    assert!(b["error"]["details"]["line"].as_u64().is_some(), "{b}");
    // Garbled ascii value.
    let bad = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n4 five 6\n";
    let (s, b) = post_bytes(&srv, "/v1/clouds", bad.as_bytes().to_vec()).await;
    assert_eq!(s, 422, "{b}");
    assert_eq!(b["error"]["details"]["line"], 9, "{b}");
    // Nothing was stored by any of these.
    let list: Value = get_json(&srv, "/v1/clouds").await;
    assert_eq!(list["items"], json!([]));
    srv.stop().await;
}

/// The server stores an upload's bytes before decoding them, so the rejection comes once the short
/// body has arrived; that it comes as a 4xx with a code, with nothing stored and the in-process
/// server still serving, shows no allocation for the claimed 10^12 vertices (24 TB) was tried. The
/// reader's heap bound itself is `io_ply::huge_vertex_count_rejected_without_allocating`.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_header_claiming_a_trillion_points_is_rejected_without_allocating_for_it() {
    let srv = TestServer::start().await;
    let body = b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n\x00\x00\x00\x00".to_vec();
    let (s, b) = post_bytes(&srv, "/v1/clouds", body).await;
    assert!((400..500).contains(&s), "{s} {b}");
    assert!(b["error"]["code"].as_str().is_some(), "{b}");
    let list: Value = get_json(&srv, "/v1/clouds").await;
    assert_eq!(
        list["items"],
        json!([]),
        "a rejected upload must leave nothing"
    );
    let h = client()
        .get(srv.url("/v1/health"))
        .send()
        .await
        .expect("health");
    assert_eq!(h.status(), 200);
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn uploads_over_the_limit_get_413_raw_chunked_and_multipart() {
    let srv = TestServer::start_with(|c| c.max_upload_bytes = 1 << 20).await;
    let big = encode_ply(&synthetic_cloud(200_000, [0.0; 3]));
    assert!(big.len() > 2 << 20);
    // Raw with Content-Length: refused before reading the body.
    let (status, body) = raw_post(&srv, &big, false).await;
    assert_eq!(status, 413, "{body}");
    assert_error_shape(&body, "payload_too_large");
    // Chunked (no Content-Length): refused while streaming.
    let chunks: Vec<Result<Vec<u8>, std::io::Error>> =
        big.chunks(64 << 10).map(|c| Ok(c.to_vec())).collect();
    let r = client()
        .post(srv.url("/v1/clouds"))
        .body(reqwest::Body::wrap_stream(futures_util::stream::iter(
            chunks,
        )))
        .send()
        .await;
    match r {
        Ok(r) => {
            assert_eq!(r.status(), 413);
            let b: Value = r.json().await.expect("json");
            assert_error_shape(&b, "payload_too_large");
        }
        // The server may close the connection once it has answered; then the status was sent but the
        // client could not finish writing. Check through a raw socket below instead.
        Err(e) => assert!(e.is_request() || e.is_body(), "{e}"),
    }
    let (status, body) = raw_post(&srv, &big, true).await;
    assert_eq!(status, 413, "{body}");
    assert_error_shape(&body, "payload_too_large");
    // Multipart.
    let boundary = "XbOuNdArYx";
    let mut body = format!("--{boundary}\r\ncontent-disposition: form-data; name=\"file\"; filename=\"big.ply\"\r\ncontent-type: application/octet-stream\r\n\r\n").into_bytes();
    body.extend_from_slice(&big);
    body.extend_from_slice(format!("\r\n--{boundary}--\r\n").as_bytes());
    let chunks: Vec<Result<Vec<u8>, std::io::Error>> =
        body.chunks(64 << 10).map(|c| Ok(c.to_vec())).collect();
    let r = client()
        .post(srv.url("/v1/clouds"))
        .header(
            "content-type",
            format!("multipart/form-data; boundary={boundary}"),
        )
        .body(reqwest::Body::wrap_stream(futures_util::stream::iter(
            chunks,
        )))
        .send()
        .await;
    if let Ok(r) = r {
        assert_eq!(r.status(), 413);
        let b: Value = r.json().await.expect("json");
        assert_error_shape(&b, "payload_too_large");
    }
    // A multipart upload under the limit works and takes its name from the file name.
    let small = std::fs::read(data("ply/airplane.ply")).expect("fixture");
    let form = reqwest::multipart::Form::new().part(
        "file",
        reqwest::multipart::Part::bytes(small).file_name("airplane.ply"),
    );
    let r = client()
        .post(srv.url("/v1/clouds"))
        .multipart(form)
        .send()
        .await
        .expect("multipart");
    assert_eq!(r.status(), 201);
    let rec: Value = r.json().await.expect("json");
    assert_eq!(rec["name"], "airplane");
    assert_eq!(rec["pointCount"], 1335);
    let list: Value = get_json(&srv, "/v1/clouds").await;
    assert_eq!(
        list["items"].as_array().map(Vec::len),
        Some(1),
        "rejected uploads must leave nothing"
    );
    srv.stop().await;
}

/// Posts an upload over a plain socket (chunked or with Content-Length) and returns the status and JSON
/// body, reading the answer even when the server answers before the body is complete.
async fn raw_post(srv: &TestServer, body: &[u8], chunked: bool) -> (u16, Value) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let addr = srv.base.trim_start_matches("http://").to_string();
    let mut sock = tokio::net::TcpStream::connect(addr).await.expect("connect");
    let head = if chunked {
        "POST /v1/clouds HTTP/1.1\r\nhost: x\r\ntransfer-encoding: chunked\r\n\r\n".to_string()
    } else {
        format!(
            "POST /v1/clouds HTTP/1.1\r\nhost: x\r\ncontent-length: {}\r\n\r\n",
            body.len()
        )
    };
    sock.write_all(head.as_bytes()).await.expect("head");
    for c in body.chunks(64 << 10) {
        let frame = if chunked {
            [
                format!("{:x}\r\n", c.len()).into_bytes(),
                c.to_vec(),
                b"\r\n".to_vec(),
            ]
            .concat()
        } else {
            c.to_vec()
        };
        if sock.write_all(&frame).await.is_err() {
            break;
        }
    }
    if chunked {
        let _ = sock.write_all(b"0\r\n\r\n").await;
    }
    let mut buf = Vec::new();
    let _ = tokio::time::timeout(Duration::from_secs(10), sock.read_to_end(&mut buf)).await;
    let text = String::from_utf8_lossy(&buf).to_string();
    let status = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let json = text.find("{\"error\"").and_then(|i| {
        let rest = &text[i..];
        serde_json::Deserializer::from_str(rest)
            .into_iter::<Value>()
            .next()
            .and_then(Result::ok)
    });
    (status, json.unwrap_or(Value::Null))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_jobs_get_400_naming_the_field() {
    let srv = TestServer::start().await;
    let rec = upload(
        &srv,
        std::fs::read(data("ply/airplane.ply")).expect("fixture"),
        "a",
    )
    .await;
    let id = rec["id"].as_str().expect("id");
    let cases = [
        (json!({"type": "teleport", "inputs": {"cloud": id}}), "type"),
        (
            json!({"type": "downsample", "inputs": {"cloud": id}, "params": {"method": "voxel", "voxelSize": -1}}),
            "voxelSize",
        ),
        (
            json!({"type": "downsample", "inputs": {"cloud": id}, "params": {"method": "voxel", "voxelSize": "big"}}),
            "voxelSize",
        ),
        (
            json!({"type": "downsample", "inputs": {"cloud": id}, "params": {"method": "voxel", "voxelSize": 1, "colour": 2}}),
            "colour",
        ),
        (
            json!({"type": "downsample", "inputs": {"cloud": id}, "params": {"method": "cubes"}}),
            "method",
        ),
        (
            json!({"type": "downsample", "inputs": {}, "params": {"method": "voxel", "voxelSize": 1}}),
            "inputs.cloud",
        ),
    ];
    for (job, field) in cases {
        let (status, b) = post_json(&srv, "/v1/jobs", &job).await;
        assert_eq!(status, 400, "{job}");
        assert_error_shape(&b, "invalid_params");
        let text = b.to_string();
        assert!(
            text.contains(field),
            "error for {job} does not name {field}: {b}"
        );
    }
    let r = client()
        .post(srv.url("/v1/jobs"))
        .body("{not json")
        .header("content-type", "application/json")
        .send()
        .await
        .expect("post");
    assert_eq!(r.status(), 400);
    assert_error_shape(&r.json().await.expect("json"), "invalid_json");
    let (status, b) = post_json(
        &srv,
        "/v1/jobs",
        &json!({"type": "downsample", "inputs": {"cloud": "cld_nope"}, "params": {"method": "voxel", "voxelSize": 1}}),
    )
    .await;
    assert_eq!(status, 404);
    assert_error_shape(&b, "not_found");
    for path in [
        "/v1/clouds/cld_nope",
        "/v1/jobs/job_nope",
        "/v1/clouds/cld_nope/data",
        "/v1/nothing",
    ] {
        let r = client().get(srv.url(path)).send().await.expect("get");
        assert_eq!(r.status(), 404, "{path}");
        assert_error_shape(&r.json().await.expect("json"), "not_found");
    }
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn queue_full_answers_429_and_delete_in_use_409() {
    // One worker busy with a big job, and room for two queued jobs: the rest are refused.
    let srv = TestServer::start_with(|c| {
        c.max_queued_jobs = 2;
        c.workers = 1;
    })
    .await;
    let big = encode_ply(&synthetic_cloud(1_500_000, [0.0; 3]));
    let rec = upload(&srv, big, "big").await;
    let id = rec["id"].as_str().expect("id");
    let job = json!({"type": "downsample", "inputs": {"cloud": id}, "params": {"method": "voxel", "voxelSize": 0.02}});
    let mut statuses = Vec::new();
    let mut ids = Vec::new();
    for _ in 0..6 {
        let (status, b) = post_json(&srv, "/v1/jobs", &job).await;
        statuses.push(status);
        if r_is_429(&b) {
            assert_error_shape(&b, "queue_full");
        } else {
            ids.push(b["id"].as_str().unwrap_or("").to_string());
        }
    }
    assert!(statuses.contains(&429), "{statuses:?}");
    let r = client()
        .delete(srv.url(&format!("/v1/clouds/{id}")))
        .send()
        .await
        .expect("delete");
    assert_eq!(r.status(), 409);
    assert_error_shape(&r.json().await.expect("json"), "conflict");
    for j in &ids {
        cancel_job(&srv, j).await;
    }
    for j in &ids {
        let done = wait_job(&srv, j).await;
        assert!(
            matches!(done["status"].as_str(), Some("canceled" | "succeeded")),
            "{done}"
        );
    }
    let r = client()
        .delete(srv.url(&format!("/v1/clouds/{id}")))
        .send()
        .await
        .expect("delete");
    assert_eq!(r.status(), 204);
    srv.stop().await;
}

fn r_is_429(b: &Value) -> bool {
    b["error"]["code"] == "queue_full"
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn cancel_stops_queued_and_running_jobs_and_wait_returns_at_once() {
    let srv = TestServer::start_with(|c| c.workers = 1).await;
    let rec = upload(
        &srv,
        encode_ply(&synthetic_cloud(3_000_000, [0.0; 3])),
        "big",
    )
    .await;
    let id = rec["id"].as_str().expect("id");
    let job = json!({"type": "downsample", "inputs": {"cloud": id}, "params": {"method": "voxel", "voxelSize": 0.01}});
    let c = client();
    let a = submit_job(&srv, &job).await;
    let b = submit_job(&srv, &job).await;
    // The second waits behind the first (one worker): cancel it while queued.
    let (_, r) = cancel_job(&srv, &b).await;
    assert_eq!(r["status"], "canceled", "{r}");
    // Wait for the first to be running, then cancel it.
    for _ in 0..500 {
        let j: Value = get_json(&srv, &format!("/v1/jobs/{a}")).await;
        if j["status"] != "queued" {
            break;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    // A running job stops at its next cancel check: `?wait=60` answering `canceled` (not
    // `succeeded`, not still `running`) is the proof; no clock is read.
    assert_eq!(cancel_job(&srv, &a).await.0, 202);
    let done: Value = get_json(&srv, &format!("/v1/jobs/{a}?wait=60")).await;
    assert_eq!(done["status"], "canceled", "{done}");
    assert_eq!(done["error"]["code"], "canceled");
    // ?wait returns as soon as a job finishes, not at the end of the wait.
    let small = upload(
        &srv,
        std::fs::read(data("ply/airplane.ply")).expect("fixture"),
        "a",
    )
    .await;
    let j = submit_job(
        &srv,
        &json!({"type": "downsample", "inputs": {"cloud": small["id"]}, "params": {"method": "voxel", "voxelSize": 20}}),
    )
    .await;
    // Asked to wait the server's whole maximum (300 s), the long-poll must answer when the job
    // ends; the 100 s guard is far above any run of this job and only turns a long-poll that sat
    // out its wait into a failure instead of a pass.
    let long_poll = c.get(srv.url(&format!("/v1/jobs/{j}?wait=300"))).send();
    let done: Value = tokio::time::timeout(Duration::from_secs(100), long_poll)
        .await
        .expect("?wait=300 did not return when the job finished")
        .expect("get")
        .json()
        .await
        .expect("json");
    assert_eq!(done["status"], "succeeded", "{done}");
    assert!(done["durationMs"].as_i64().is_some());
    assert_eq!(done["attempts"], 1);
    assert_eq!(
        done["params"],
        json!({"method": "voxel", "voxelSize": 20.0})
    );
    // Listing by status and cloud.
    let list: Value = get_json(&srv, "/v1/jobs?status=canceled").await;
    assert_eq!(list["items"].as_array().map(Vec::len), Some(2), "{list}");
    let list: Value = get_json(&srv, &format!("/v1/jobs?cloud={id}&limit=1")).await;
    assert_eq!(list["items"].as_array().map(Vec::len), Some(1));
    let next = list["nextCursor"].as_str().expect("cursor");
    let list2: Value = get_json(&srv, &format!("/v1/jobs?cloud={id}&limit=1&cursor={next}")).await;
    assert_eq!(list2["items"].as_array().map(Vec::len), Some(1));
    assert_ne!(list2["items"][0]["id"], list["items"][0]["id"]);
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn health_openapi_and_docs_are_served() {
    let srv = TestServer::start().await;
    let h: Value = get_json(&srv, "/v1/health").await;
    assert_eq!(h["status"], "ok");
    let spec: Value = get_json(&srv, "/v1/openapi.json").await;
    assert!(spec["paths"]["/v1/jobs/{id}"].is_object());
    let docs = client().get(srv.url("/docs/")).send().await.expect("docs");
    assert_eq!(docs.status(), 200);
    assert!(docs.text().await.expect("html").contains("swagger"));
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bytes_after_the_last_element_are_stored_too() {
    // Some writers pad files; a same-format download must still return exactly what was uploaded.
    let srv = TestServer::start().await;
    let mut bytes = std::fs::read(data("scenes/street_a.ply")).expect("fixture");
    bytes.extend(std::iter::repeat_n(0u8, 3 << 20));
    let rec = upload(&srv, bytes.clone(), "padded").await;
    assert_eq!(rec["pointCount"], 27595);
    assert_eq!(rec["sizeBytes"].as_u64(), Some(bytes.len() as u64));
    assert_eq!(
        download(&srv, rec["id"].as_str().expect("id"), None).await,
        bytes
    );
    srv.stop().await;
}

/// Uploads are limited by POINTD_MAX_POINTS and streamed; what needs the cloud in memory (a job, a
/// format conversion) is limited by POINTD_MAX_JOB_POINTS and says so, while the stored bytes still
/// download.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn clouds_over_the_memory_limit_upload_and_download_but_do_not_load() {
    let srv = TestServer::start_with(|c| c.max_job_points = 1000).await;
    let bytes = encode_ply(&synthetic_cloud(5000, [0.0; 3]));
    let rec = upload(&srv, bytes.clone(), "big").await;
    assert_eq!(rec["pointCount"], 5000);
    let id = rec["id"].as_str().expect("id");
    assert_eq!(download(&srv, id, None).await, bytes);
    let r = client()
        .get(srv.url(&format!("/v1/clouds/{id}/data?format=laz")))
        .send()
        .await
        .expect("get");
    assert_eq!(r.status(), 413);
    let b: Value = r.json().await.expect("json");
    assert_error_shape(&b, "payload_too_large");
    assert!(
        b["error"]["message"]
            .as_str()
            .unwrap_or("")
            .contains("POINTD_MAX_JOB_POINTS"),
        "{b}"
    );
    // Kinds that tile run tiled instead, never holding the cloud.
    for (kind, params) in [
        ("downsample", json!({"voxelSize": 0.1})),
        ("features", json!({})),
    ] {
        let job = run_job(
            &srv,
            json!({"type": kind, "params": params, "inputs": {"cloud": id}}),
        )
        .await;
        assert_eq!(job["status"], "succeeded", "{job}");
        assert!(
            job["result"]["summary"]["tiles"].as_u64().unwrap_or(0) > 1,
            "{job}"
        );
    }
    // FPFH descriptors need the whole cloud: that kind of job fails instead.
    let job = run_job(
        &srv,
        json!({"type": "features", "params": {"features": ["normals", "fpfh"]}, "inputs": {"cloud": id}}),
    )
    .await;
    assert_eq!(job["status"], "failed", "{job}");
    assert_eq!(job["error"]["code"], "payload_too_large", "{job}");
    assert!(
        job["error"]["message"]
            .as_str()
            .unwrap_or("")
            .contains("5000 points"),
        "{job}"
    );
    srv.stop().await;
}
