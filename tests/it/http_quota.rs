//! Quotas and retention: a tenant's stored bytes (507 over_quota), queued jobs (429 with
//! Retry-After) and running jobs (fair share in the claim), `DELETE /v1/jobs/{id}` with and
//! without its results, `--result-ttl`, and deleted space going back to the filesystem.

use std::time::Duration;

use serde_json::{Value, json};

use crate::common::*;
use pointd::config::AuthMode;
use pointd::store::Store;
use pointd::store::jobs::{self as jobstore, JobInputs, NewJob};
use pointd::store::keys::{self, Role};

async fn send(
    srv: &TestServer,
    key: Option<&str>,
    method: &str,
    path: &str,
    body: Option<Vec<u8>>,
) -> (u16, reqwest::header::HeaderMap, Value) {
    send_as(srv, key, method, path, body).await
}

fn id(v: &Value) -> String {
    v["id"]
        .as_str()
        .unwrap_or_else(|| panic!("no id: {v}"))
        .to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn stored_bytes_quota_refuses_uploads_and_jobs_until_deletes_make_room() {
    let cow = std::fs::read(data("ply/cow.ply")).unwrap();
    let quota = cow.len() as u64 + 20_000;
    let srv = TestServer::start_with(|c| c.quota_bytes = quota).await;
    let up = upload(&srv, cow.clone(), "cow").await;
    let usage = get_json(&srv, "/v1/usage").await;
    assert_eq!(usage["storage"]["usedBytes"], cow.len() as u64, "{usage}");
    assert_eq!(usage["storage"]["quotaBytes"], quota, "{usage}");
    // Declared length: refused before a byte is stored.
    let (s, _, body) = send(&srv, None, "POST", "/v1/clouds", Some(cow.clone())).await;
    assert_eq!(
        (s, body["error"]["code"].as_str()),
        (507, Some("over_quota")),
        "{body}"
    );
    assert_eq!(body["error"]["details"]["quotaBytes"], quota);
    // No declared length (a stream): stored, found over, and undone.
    let stream = futures_util::stream::iter(vec![Ok::<_, std::io::Error>(cow.clone())]);
    let r = client()
        .post(srv.url("/v1/clouds"))
        .body(reqwest::Body::wrap_stream(stream))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 507);
    let list = get_json(&srv, "/v1/clouds").await;
    assert_eq!(list["items"].as_array().unwrap().len(), 1, "{list}");
    // A job's result may take the tenant over; then new jobs wait for a delete.
    let job = run_job(
        &srv,
        json!({"type": "downsample", "inputs": {"cloud": id(&up)}, "params": {"voxelSize": 0.01}}),
    )
    .await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let used = get_json(&srv, "/v1/usage").await["storage"]["usedBytes"]
        .as_u64()
        .unwrap();
    assert!(
        used > quota,
        "the result should take the tenant over: {used} <= {quota}"
    );
    let again =
        json!({"type": "downsample", "inputs": {"cloud": id(&up)}, "params": {"voxelSize": 0.5}});
    let (s, body) = post_json(&srv, "/v1/jobs", &again).await;
    assert_eq!(
        (s, body["error"]["code"].as_str()),
        (507, Some("over_quota")),
        "{body}"
    );
    // Deleting the job with its results makes room again.
    let (s, _, _) = send(
        &srv,
        None,
        "DELETE",
        &format!("/v1/jobs/{}?results=true", id(&job)),
        None,
    )
    .await;
    assert_eq!(s, 204);
    let usage = get_json(&srv, "/v1/usage").await;
    assert_eq!(usage["storage"]["usedBytes"], cow.len() as u64, "{usage}");
    let (s, body) = post_json(&srv, "/v1/jobs", &again).await;
    assert_eq!(s, 202, "{body}");
    // Health shows every tenant's stored bytes to admins (here everyone: --auth none), from
    // memory, as of its last refresh (every 5 s).
    wait_job(&srv, &id(&body)).await;
    let want = get_json(&srv, "/v1/usage").await["storage"]["usedBytes"].clone();
    let mut h = Value::Null;
    for _ in 0..100 {
        h = get_json(&srv, "/v1/health").await;
        if h["usage"]["usedBytes"] == want {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(h["usage"]["usedBytes"], want, "{h}");
    assert_eq!(h["usage"]["quotaBytes"].as_u64(), Some(quota), "{h}");
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_tenants_queue_share_is_capped_and_other_tenants_still_get_in() {
    let dir = tempfile::tempdir().unwrap();
    let db = pointd::store::open_meta(dir.path(), None).await.unwrap();
    let (_, a) = keys::create(&db, "a", Role::Write, None).await.unwrap();
    let (_, b) = keys::create(&db, "b", Role::Write, None).await.unwrap();
    db.close().await;
    let srv = TestServer::start_in(dir, |c| {
        c.auth = AuthMode::Keys;
        c.quota_queued_jobs = 2;
        c.quota_running_jobs = 1;
        c.workers = 2;
    })
    .await;
    // A long scan keeps tenant a's one running slot busy, so its next jobs stay queued.
    let long = json!({"type": "simulate", "params": {"method": "lidar", "sensor": {"preset": "os1-128"},
        "trajectory": {"start": [-10, 0, 1.8], "end": [10, 0, 1.8], "frames": 400}}});
    let post = |key: &str, job: &Value| {
        let key = key.to_string();
        let body = job.to_string().into_bytes();
        let srv = &srv;
        async move { send(srv, Some(&key), "POST", "/v1/jobs", Some(body)).await }
    };
    let (s, _, first) = post(&a, &long).await;
    assert_eq!(s, 202, "{first}");
    let mut ids = vec![id(&first)];
    // Wait until it runs, so that the two below are the queued ones.
    for _ in 0..100 {
        let (_, _, j) = send(&srv, Some(&a), "GET", &format!("/v1/jobs/{}", ids[0]), None).await;
        if j["status"] != "queued" {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    for _ in 0..2 {
        let (s, _, j) = post(&a, &long).await;
        assert_eq!(s, 202, "{j}");
        ids.push(id(&j));
    }
    let (_, _, usage) = send(&srv, Some(&a), "GET", "/v1/usage", None).await;
    assert_eq!(
        (
            usage["jobs"]["running"].as_u64(),
            usage["jobs"]["queued"].as_u64()
        ),
        (Some(1), Some(2)),
        "{usage}"
    );
    let (s, headers, body) = post(&a, &long).await;
    assert_eq!(
        (s, body["error"]["code"].as_str()),
        (429, Some("queue_full")),
        "{body}"
    );
    assert_eq!(body["error"]["details"]["scope"], "tenant", "{body}");
    assert!(headers.contains_key("retry-after"));
    // Tenant b is not held up by a's queue: its job is accepted and runs on the free worker.
    let quick = json!({"type": "simulate", "params": {"method": "random", "count": 100}});
    let (s, _, j) = post(&b, &quick).await;
    assert_eq!(s, 202, "{j}");
    let (_, _, done) = send(
        &srv,
        Some(&b),
        "GET",
        &format!("/v1/jobs/{}?wait=60", id(&j)),
        None,
    )
    .await;
    assert_eq!(done["status"], "succeeded", "{done}");
    // A queued or running job cannot be deleted.
    let (s, _, body) = send(
        &srv,
        Some(&a),
        "DELETE",
        &format!("/v1/jobs/{}", ids[1]),
        None,
    )
    .await;
    assert_eq!(
        (s, body["error"]["code"].as_str()),
        (409, Some("conflict")),
        "{body}"
    );
    for j in &ids {
        send(
            &srv,
            Some(&a),
            "POST",
            &format!("/v1/jobs/{j}/cancel"),
            None,
        )
        .await;
    }
    srv.stop().await;
}

#[tokio::test]
async fn the_scheduler_takes_the_next_job_from_the_tenant_running_fewest() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path(), None).await.unwrap();
    let enqueue = |tenant: &'static str, n: usize| {
        let db = store.db.clone();
        async move {
            let id = format!("job_{tenant}{n}");
            jobstore::enqueue(
                &db,
                &NewJob {
                    id: id.clone(),
                    tenant: tenant.into(),
                    kind: "simulate".into(),
                    name: None,
                    params: json!({}),
                    inputs: JobInputs::default(),
                    extra_inputs: vec![],
                    callback: None,
                },
                100,
                100,
            )
            .await
            .unwrap();
            // Distinct creation times, so "oldest first" is well defined.
            tokio::time::sleep(Duration::from_millis(3)).await;
            id
        }
    };
    // a posts a burst of four, then b one, then c one.
    for n in 0..4 {
        enqueue("a", n).await;
    }
    enqueue("b", 0).await;
    enqueue("c", 0).await;
    let mut order = Vec::new();
    while let Some(j) = jobstore::claim_next_within(&store.db, u64::MAX, 2)
        .await
        .unwrap()
    {
        order.push(j.id);
    }
    // a's first, then b and c (none running) before a's second; a stops at its limit of 2.
    assert_eq!(order, ["job_a0", "job_b0", "job_c0", "job_a1"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn deleting_a_job_keeps_or_removes_its_results_and_ttl_expires_old_ones() {
    let srv = TestServer::start().await;
    let cow = upload(&srv, std::fs::read(data("ply/cow.ply")).unwrap(), "cow").await;
    let down = |v: f64| json!({"type": "downsample", "inputs": {"cloud": id(&cow)}, "params": {"voxelSize": v}});
    // Without ?results the result cloud stays, no longer linked to a job.
    let j1 = run_job(&srv, down(0.05)).await;
    let r1 = j1["result"]["clouds"][0].as_str().unwrap().to_string();
    let (s, _, _) = send(&srv, None, "DELETE", &format!("/v1/jobs/{}", id(&j1)), None).await;
    assert_eq!(s, 204);
    let (s, _, _) = send(&srv, None, "GET", &format!("/v1/jobs/{}", id(&j1)), None).await;
    assert_eq!(s, 404);
    let c = get_json(&srv, &format!("/v1/clouds/{r1}")).await;
    assert_eq!(c["sourceJob"], Value::Null, "{c}");
    // With ?results=true the result clouds and the artifacts go too.
    let alpha = run_job(
        &srv,
        json!({"type": "alphaShape", "inputs": {"cloud": id(&cow)}, "params": {"alpha": 0.2}}),
    )
    .await;
    let art = alpha["result"]["artifacts"][0]["href"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(send(&srv, None, "GET", &art, None).await.0, 200);
    let j2 = run_job(&srv, down(0.1)).await;
    let r2 = j2["result"]["clouds"][0].as_str().unwrap().to_string();
    for j in [&alpha, &j2] {
        let (s, _, _) = send(
            &srv,
            None,
            "DELETE",
            &format!("/v1/jobs/{}?results=true", id(j)),
            None,
        )
        .await;
        assert_eq!(s, 204);
    }
    assert_eq!(send(&srv, None, "GET", &art, None).await.0, 404);
    assert_eq!(
        send(&srv, None, "GET", &format!("/v1/clouds/{r2}"), None)
            .await
            .0,
        404
    );
    let (s, _, body) = send(&srv, None, "DELETE", "/v1/jobs/job_nope", None).await;
    assert_eq!(
        (s, body["error"]["code"].as_str()),
        (404, Some("not_found"))
    );
    let (s, _, body) = send(
        &srv,
        None,
        "DELETE",
        "/v1/jobs/job_nope?results=maybe",
        None,
    )
    .await;
    assert_eq!(
        (s, body["error"]["details"]["field"].as_str()),
        (400, Some("results")),
        "{body}"
    );

    // TTL: a finished job past it goes with its results, except a result an unfinished job reads.
    let j3 = run_job(&srv, down(0.2)).await;
    let r3 = j3["result"]["clouds"][0].as_str().unwrap().to_string();
    let j4 = run_job(&srv, down(0.3)).await;
    let r4 = j4["result"]["clouds"][0].as_str().unwrap().to_string();
    let dir = srv.stop().await;
    let store = Store::open(dir.path(), None).await.unwrap();
    jobstore::enqueue(
        &store.db,
        &NewJob {
            id: "job_reader".into(),
            tenant: "default".into(),
            kind: "downsample".into(),
            name: None,
            params: json!({"method": "voxel", "voxelSize": 1.0}),
            inputs: JobInputs {
                cloud: Some(r4.clone()),
                ..Default::default()
            },
            extra_inputs: vec![],
            callback: None,
        },
        100,
        100,
    )
    .await
    .unwrap();
    tokio::time::sleep(Duration::from_millis(20)).await;
    let expired = store
        .expire_results(Duration::from_millis(10))
        .await
        .unwrap();
    assert_eq!(expired, 2, "j3 and j4 are past the ttl");
    let tenant = "default";
    assert!(jobstore::get(&store.db, tenant, &id(&j3)).await.is_err());
    assert!(
        pointd::store::clouds::get(&store.db, tenant, &r3)
            .await
            .is_err(),
        "r3 expired"
    );
    let kept = pointd::store::clouds::get(&store.db, tenant, &r4)
        .await
        .expect("r4 is read by a queued job");
    assert_eq!(kept.source_job, None);
    assert!(
        pointd::store::clouds::get(&store.db, tenant, &id(&cow))
            .await
            .is_ok(),
        "uploads never expire"
    );
    assert!(jobstore::get(&store.db, tenant, "job_reader").await.is_ok());
}

/// Issue #14: upload, process and delete 5 GB in a loop; the blob file never grows past the live
/// data + 10 % (plus a fixed page slack), because deleted pages are reused and given back. It
/// moves 5 GB through the store twice (~3 min here), so a plain `cargo test` skips it; `.ci/run`
/// runs it by name.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
#[ignore = "5 GB of I/O (~3 min); .ci/run runs it"]
async fn five_gb_through_upload_process_delete_keeps_the_blob_file_at_live_size() {
    let srv = TestServer::start().await;
    // ~200 MB per round: 1.6M points with 30 float fields (PLY binary, 132 B/point), cheap to
    // decode and downsample, so the loop spends its time on bytes.
    let n = 1_600_000usize;
    let mut cloud = synthetic_cloud(n, [0.0; 3]);
    for k in 0..30 {
        let v: Vec<f32> = (0..n).map(|i| (i % (k + 7)) as f32).collect();
        cloud.set_field(&format!("f{k}"), pointd::cloud::FieldData::F32(v));
    }
    let bytes = encode_ply(&cloud);
    drop(cloud);
    let round = bytes.len() as u64;
    let rounds = (5u64 << 30).div_ceil(round);
    let blob_file = srv.dir.path().join("blobs.db");
    let size = || std::fs::metadata(&blob_file).map(|m| m.len()).unwrap_or(0);
    let mut peak_file = 0;
    let mut peak_live = 0;
    for _ in 0..rounds {
        let up = upload(&srv, bytes.clone(), "big").await;
        let job = run_job(&srv, json!({"type": "downsample", "inputs": {"cloud": id(&up)}, "params": {"voxelSize": 1.0}})).await;
        assert_eq!(job["status"], "succeeded", "{job}");
        let live = get_json(&srv, "/v1/usage").await["storage"]["usedBytes"]
            .as_u64()
            .unwrap();
        peak_live = peak_live.max(live);
        peak_file = peak_file.max(size());
        assert_eq!(
            send(
                &srv,
                None,
                "DELETE",
                &format!("/v1/jobs/{}?results=true", id(&job)),
                None
            )
            .await
            .0,
            204
        );
        assert_eq!(
            send(
                &srv,
                None,
                "DELETE",
                &format!("/v1/clouds/{}", id(&up)),
                None
            )
            .await
            .0,
            204
        );
    }
    let slack = 16 << 20;
    assert!(
        peak_file <= peak_live + peak_live / 10 + slack,
        "blobs.db peaked at {peak_file} bytes over {rounds} rounds of {round}; live data peaked at {peak_live}"
    );
    // Everything deleted: the reclaimer gives the pages back.
    let mut last = size();
    for _ in 0..600 {
        if last <= slack {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
        last = size();
    }
    assert!(
        last <= slack,
        "blobs.db still {last} bytes with nothing live"
    );
    srv.stop().await;
}
