//! Job events and webhooks (#15): the per-job SSE stream and the firehose (filters, tenants,
//! Last-Event-ID resume, reset past the bounded log, heartbeats), and callbacks delivered to a real
//! receiver on loopback (signature, retries on 500, a `pointd serve` killed mid-retry, SSRF refusal).

use std::collections::VecDeque;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use futures_util::{Stream, StreamExt};
use hmac::{KeyInit, Mac};
use serde_json::{Value, json};

use crate::cli_recovery::{free_port, spawn_server_with, wait_healthy};
use crate::common::*;
use pointd::config::AuthMode;
use pointd::store::keys::{self, Role};

/// Generous: only catches a hang, on a loaded 2-core machine.
const DEADLINE: Duration = Duration::from_secs(120);

/// One SSE frame: an event, or a comment (a heartbeat).
#[derive(Debug, Clone)]
struct Frame {
    id: Option<i64>,
    event: String,
    data: Value,
    comment: Option<String>,
}

/// A Server-Sent Events reader over a streaming response.
struct SseReader {
    body: Pin<Box<dyn Stream<Item = reqwest::Result<bytes::Bytes>> + Send>>,
    buf: String,
}

/// Opens `path` as an event stream; the status and, on 200, the reader.
async fn open(
    api: &(impl Api + ?Sized),
    path: &str,
    key: Option<&str>,
    last: Option<&str>,
) -> (u16, Option<SseReader>) {
    let mut req = reqwest::Client::new().get(api.url(path));
    if let Some(k) = key {
        req = req.bearer_auth(k);
    }
    if let Some(l) = last {
        req = req.header("last-event-id", l);
    }
    let r = req.send().await.expect("open stream");
    let status = r.status().as_u16();
    if status != 200 {
        return (status, None);
    }
    assert_eq!(r.headers()["content-type"], "text/event-stream");
    (
        status,
        Some(SseReader {
            body: Box::pin(r.bytes_stream()),
            buf: String::new(),
        }),
    )
}

impl SseReader {
    /// The next frame; `None` when the server ended the stream.
    async fn next(&mut self) -> Option<Frame> {
        let until = Instant::now() + DEADLINE;
        loop {
            if let Some(i) = self.buf.find("\n\n") {
                let raw: String = self.buf.drain(..i + 2).collect();
                let mut f = Frame {
                    id: None,
                    event: "message".into(),
                    data: Value::Null,
                    comment: None,
                };
                let mut data = String::new();
                for line in raw.lines() {
                    if let Some(c) = line.strip_prefix(':') {
                        f.comment = Some(c.trim().to_string());
                    } else if let Some((k, v)) = line.split_once(':') {
                        let v = v.strip_prefix(' ').unwrap_or(v);
                        match k {
                            "id" => f.id = Some(v.parse().expect("numeric id")),
                            "event" => f.event = v.to_string(),
                            "data" => data.push_str(v),
                            _ => {}
                        }
                    }
                }
                if !data.is_empty() {
                    f.data = serde_json::from_str(&data).expect("json data");
                }
                return Some(f);
            }
            let left = until.saturating_duration_since(Instant::now());
            match tokio::time::timeout(left, self.body.next()).await {
                Ok(Some(Ok(b))) => self.buf.push_str(std::str::from_utf8(&b).expect("utf-8")),
                Ok(Some(Err(e))) => panic!("stream failed: {e}"),
                Ok(None) => return None,
                Err(_) => panic!("no event within {DEADLINE:?}"),
            }
        }
    }

    /// The next event, skipping heartbeats.
    async fn next_event(&mut self) -> Option<Frame> {
        loop {
            let f = self.next().await?;
            if f.comment.is_none() {
                return Some(f);
            }
        }
    }

    /// Every event until the server ends the stream.
    async fn rest(&mut self) -> Vec<Frame> {
        let mut v = Vec::new();
        while let Some(f) = self.next_event().await {
            v.push(f);
        }
        v
    }

    /// Events until `stop` holds for one (included).
    async fn until(&mut self, mut stop: impl FnMut(&Frame) -> bool) -> Vec<Frame> {
        let mut v = Vec::new();
        loop {
            let f = self.next_event().await.expect("stream ended early");
            let done = stop(&f);
            v.push(f);
            if done {
                return v;
            }
        }
    }
}

fn ids(frames: &[Frame]) -> Vec<i64> {
    frames.iter().map(|f| f.id.expect("id")).collect()
}

fn job_id(f: &Frame) -> &str {
    f.data["id"].as_str().unwrap_or("")
}

fn downsample(cloud: &str) -> Value {
    json!({"type": "downsample", "inputs": {"cloud": cloud}, "params": {"voxelSize": 0.05}})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_stream_sends_state_progress_status_and_result_then_ends() {
    let srv = TestServer::start_with(|c| c.workers = 1).await;
    // Big enough that the job runs for a while and reports progress on the way.
    let bytes = encode_ply(&synthetic_cloud(1_000_000, [0.0; 3]));
    let cloud = upload(&srv, bytes, "big").await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let id = submit_job(
        &srv,
        &json!({"type": "filter", "inputs": {"cloud": cloud},
                "params": {"method": "statisticalOutlier", "nbNeighbors": 24, "stdRatio": 2.0}}),
    )
    .await;
    let (s, r) = open(&srv, &format!("/v1/jobs/{id}/events"), None, None).await;
    assert_eq!(s, 200);
    let frames = r.unwrap().rest().await;
    let kinds: Vec<&str> = frames.iter().map(|f| f.event.as_str()).collect();
    // The opening state is the whole job.
    assert_eq!(kinds[0], "status", "{kinds:?}");
    assert_eq!(frames[0].data["id"], id.as_str());
    assert!(frames[0].data["params"].is_object(), "{:?}", frames[0]);
    // Then the transitions in order, progress while running, and the result last.
    let statuses: Vec<&str> = frames
        .iter()
        .filter(|f| f.event == "status")
        .map(|f| f.data["status"].as_str().unwrap())
        .collect();
    assert!(statuses.contains(&"running"), "{statuses:?}");
    assert_eq!(statuses.last(), Some(&"succeeded"), "{statuses:?}");
    let progress: Vec<&Frame> = frames.iter().filter(|f| f.event == "progress").collect();
    assert!(!progress.is_empty(), "no progress among {kinds:?}");
    for p in &progress {
        assert_eq!(p.data["id"], id.as_str());
        assert_eq!(p.data["status"], "running");
        let fr = p.data["progress"]["fraction"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&fr), "{:?}", p.data);
        assert!(p.data["progress"]["stage"].is_string());
    }
    let last = frames.last().unwrap();
    assert_eq!(last.event, "result");
    assert_eq!(last.data["status"], "succeeded");
    assert!(
        last.data["result"]["clouds"][0].is_string(),
        "{:?}",
        last.data
    );
    // Ids only rise after the opening state.
    let after: Vec<i64> = ids(&frames[1..]);
    assert!(after.windows(2).all(|w| w[0] < w[1]), "{after:?}");
    assert!(after[0] > ids(&frames[..1])[0]);

    // A finished job's stream is its state and result, then the end.
    let (_, r) = open(&srv, &format!("/v1/jobs/{id}/events"), None, None).await;
    let again = r.unwrap().rest().await;
    let kinds: Vec<&str> = again.iter().map(|f| f.event.as_str()).collect();
    assert_eq!(kinds, ["status", "result"]);
    assert_eq!(again[1].data["status"], "succeeded");
    // Resuming after the last event: nothing more will come (204 stops EventSource retrying).
    let (s, _) = open(
        &srv,
        &format!("/v1/jobs/{id}/events"),
        None,
        Some(&last.id.unwrap().to_string()),
    )
    .await;
    assert_eq!(s, 204);
    // Unknown ids and bad resume ids use the one error shape.
    let (s, _, b) = send_as(&srv, None, "GET", "/v1/jobs/job_nope/events", None).await;
    assert_eq!((s, b["error"]["code"].as_str()), (404, Some("not_found")));
    let r = client()
        .get(srv.url(&format!("/v1/jobs/{id}/events")))
        .header("last-event-id", "yesterday")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    let b: Value = r.json().await.unwrap();
    assert_eq!(b["error"]["details"]["field"], "Last-Event-ID", "{b}");
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn last_event_id_resumes_without_loss_and_says_when_the_log_moved_on() {
    let srv = TestServer::start().await;
    let cloud = upload_file(&srv, "ply/cow.ply", "cow").await;
    let (_, fire) = open(&srv, "/v1/events", None, None).await;
    let mut fire = fire.unwrap();
    let id = submit_job(&srv, &downsample(&cloud)).await;
    let (_, r) = open(&srv, &format!("/v1/jobs/{id}/events"), None, Some("0")).await;
    // From 0 the whole history of the job replays: queued, running, ..., result.
    let all = r.unwrap().rest().await;
    assert_eq!(all[0].event, "status");
    assert_eq!(all[0].data["status"], "queued");
    assert_eq!(all.last().unwrap().event, "result");
    // Resuming after any event gives exactly the events after it.
    for cut in 0..all.len() - 1 {
        let last = all[cut].id.unwrap().to_string();
        let (s, r) = open(&srv, &format!("/v1/jobs/{id}/events"), None, Some(&last)).await;
        assert_eq!(s, 200);
        let rest = r.unwrap().rest().await;
        assert_eq!(ids(&rest), ids(&all[cut + 1..]), "resumed after {last}");
    }
    // The firehose, opened before the job, saw the same events of it.
    let seen = fire.until(|f| f.event == "result" && job_id(f) == id).await;
    let of_job: Vec<Frame> = seen.into_iter().filter(|f| job_id(f) == id).collect();
    assert_eq!(ids(&of_job), ids(&all));
    // A firehose resumed in the middle continues from there.
    let mid = all[1].id.unwrap().to_string();
    let (_, r) = open(&srv, "/v1/events", None, Some(&mid)).await;
    let resumed = r
        .unwrap()
        .until(|f| f.event == "result" && job_id(f) == id)
        .await;
    assert_eq!(ids(&resumed), ids(&all[2..]));
    srv.stop().await;

    // A log of 3 events: resuming from before what it holds is a `reset`, then the state.
    let srv = TestServer::start_with(|c| c.event_log_size = 3).await;
    let cloud = upload_file(&srv, "ply/cow.ply", "cow").await;
    let first = run_job(&srv, downsample(&cloud)).await;
    let first = first["id"].as_str().unwrap().to_string();
    for _ in 0..2 {
        run_job(&srv, downsample(&cloud)).await;
    }
    // The trim runs once a second; tries are counted, not timed, so a slow machine gets as many.
    let mut tries = 0;
    let frames = loop {
        let (_, r) = open(&srv, &format!("/v1/jobs/{first}/events"), None, Some("1")).await;
        let frames = r.unwrap().rest().await;
        if frames[0].event == "reset" {
            break frames;
        }
        tries += 1;
        assert!(tries < 600, "the log was never trimmed: {frames:?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    assert_eq!(frames[0].data["lastEventId"], 1);
    assert!(frames[0].data["oldestEventId"].as_i64().unwrap() > 2);
    let kinds: Vec<&str> = frames.iter().map(|f| f.event.as_str()).collect();
    assert_eq!(kinds, ["reset", "status", "result"]);
    assert_eq!(frames[1].data["id"], first.as_str());
    assert_eq!(frames[1].data["status"], "succeeded");
    // The firehose says so too, then carries on.
    let (_, r) = open(&srv, "/v1/events", None, Some("1")).await;
    let f = r.unwrap().next_event().await.unwrap();
    assert_eq!(f.event, "reset", "{f:?}");
    // An id from the future (another database) cannot be resumed either.
    let (_, r) = open(&srv, "/v1/events", None, Some("999999")).await;
    assert_eq!(r.unwrap().next_event().await.unwrap().event, "reset");
    // The largest id the spec allows (int64) is a reset too, without overflowing; one past it is
    // not an event id.
    let (_, r) = open(&srv, "/v1/events", None, Some("9223372036854775807")).await;
    let f = r.unwrap().next_event().await.unwrap();
    assert_eq!(f.event, "reset", "{f:?}");
    assert_eq!(f.data["lastEventId"], i64::MAX, "{f:?}");
    let (status, _) = open(&srv, "/v1/events", None, Some("9223372036854775808")).await;
    assert_eq!(status, 400);
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_streams_get_heartbeats() {
    let srv = TestServer::start_with(|c| c.sse_heartbeat_ms = 200).await;
    let (_, r) = open(&srv, "/v1/events", None, None).await;
    let mut r = r.unwrap();
    for _ in 0..3 {
        let f = r.next().await.unwrap();
        assert_eq!(f.comment.as_deref(), Some("heartbeat"), "{f:?}");
    }
    srv.stop().await;
}

/// A server with keys on, and one write key per tenant made before it starts.
async fn keyed(tenants: &[&str]) -> (TestServer, Vec<String>) {
    let dir = tempfile::tempdir().unwrap();
    let db = pointd::store::open_meta(dir.path(), None).await.unwrap();
    let mut tokens = Vec::new();
    for t in tenants {
        tokens.push(keys::create(&db, t, Role::Write, None).await.unwrap().1);
    }
    db.close().await;
    let srv = TestServer::start_in(dir, |c| c.auth = AuthMode::Keys).await;
    (srv, tokens)
}

async fn post_as(srv: &TestServer, key: &str, path: &str, body: Vec<u8>) -> Value {
    let (s, _, b) = send_as(srv, Some(key), "POST", path, Some(body)).await;
    assert!(s == 201 || s == 202, "{path}: {s} {b}");
    b
}

async fn wait_as(srv: &TestServer, key: &str, id: &str) -> Value {
    for _ in 0..20 {
        let (_, _, j) = send_as(
            srv,
            Some(key),
            "GET",
            &format!("/v1/jobs/{id}?wait=30"),
            None,
        )
        .await;
        if matches!(
            j["status"].as_str(),
            Some("succeeded" | "failed" | "canceled")
        ) {
            return j;
        }
    }
    panic!("job {id} did not finish");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_firehose_filters_by_type_and_status_and_keeps_to_the_tenant() {
    let (srv, k) = keyed(&["acme", "rival"]).await;
    let (a, b) = (k[0].as_str(), k[1].as_str());
    let cow = std::fs::read(data("ply/cow.ply")).unwrap();
    let (_, fa) = open(&srv, "/v1/events", Some(a), None).await;
    let (_, fa_done) = open(
        &srv,
        "/v1/events?type=downsample&status=succeeded",
        Some(a),
        None,
    )
    .await;
    let (_, fb) = open(&srv, "/v1/events", Some(b), None).await;
    let (mut fa, mut fa_done, mut fb) = (fa.unwrap(), fa_done.unwrap(), fb.unwrap());
    let ca = post_as(&srv, a, "/v1/clouds", cow.clone()).await;
    let cb = post_as(&srv, b, "/v1/clouds", cow).await;
    let body = |c: &Value, kind: &str| {
        let params = if kind == "downsample" {
            json!({"voxelSize": 0.05})
        } else {
            json!({"method": "radiusOutlier", "nbPoints": 2, "radius": 0.1})
        };
        json!({"type": kind, "inputs": {"cloud": c["id"]}, "params": params})
            .to_string()
            .into_bytes()
    };
    let a_down = post_as(&srv, a, "/v1/jobs", body(&ca, "downsample")).await;
    let a_filter = post_as(&srv, a, "/v1/jobs", body(&ca, "filter")).await;
    let b_down = post_as(&srv, b, "/v1/jobs", body(&cb, "downsample")).await;
    let (a_down, a_filter, b_down) = (
        a_down["id"].as_str().unwrap().to_string(),
        a_filter["id"].as_str().unwrap().to_string(),
        b_down["id"].as_str().unwrap().to_string(),
    );
    // Every job is over (and logged) before the streams are read to their ends.
    wait_as(&srv, a, &a_down).await;
    wait_as(&srv, a, &a_filter).await;
    wait_as(&srv, b, &b_down).await;

    let mut results = 0;
    let seen = fa
        .until(|f| {
            results += usize::from(f.event == "result");
            results == 2
        })
        .await;
    assert!(seen.iter().all(|f| job_id(f) != b_down), "A saw B's job");
    let jobs: std::collections::BTreeSet<&str> = seen.iter().map(job_id).collect();
    assert_eq!(jobs, [a_down.as_str(), a_filter.as_str()].into());

    let seen = fb.until(|f| f.event == "result").await;
    assert!(
        seen.iter().all(|f| job_id(f) == b_down),
        "B saw A's jobs: {seen:?}"
    );

    // Only A's downsample, and only where it is succeeded: its last status and its result.
    let seen = fa_done.until(|f| f.event == "result").await;
    let kinds: Vec<(&str, &str, &str)> = seen
        .iter()
        .map(|f| {
            (
                job_id(f),
                f.event.as_str(),
                f.data["status"].as_str().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        kinds,
        [
            (a_down.as_str(), "status", "succeeded"),
            (a_down.as_str(), "result", "succeeded")
        ]
    );
    // A filter that names no kind is refused in the one error shape.
    let (s, _, e) = send_as(&srv, Some(a), "GET", "/v1/events?type=teleport", None).await;
    assert_eq!(
        (s, e["error"]["code"].as_str()),
        (400, Some("invalid_params")),
        "{e}"
    );
    let (s, _, e) = send_as(&srv, Some(a), "GET", "/v1/events?status=sleeping", None).await;
    assert_eq!(
        (s, e["error"]["code"].as_str()),
        (400, Some("invalid_params")),
        "{e}"
    );
    srv.stop().await;
}

/// A webhook receiver on loopback: records every request and answers with the next queued status
/// (200 once the queue is empty).
#[derive(Clone)]
struct Receiver {
    url: String,
    hits: Arc<Mutex<Vec<Hit>>>,
    answers: Arc<Mutex<VecDeque<u16>>>,
    /// Answered instead of 200 when the queue is empty (set to 500 to fail until told otherwise).
    fallback: Arc<Mutex<u16>>,
}

#[derive(Debug, Clone)]
struct Hit {
    headers: axum::http::HeaderMap,
    body: Vec<u8>,
    answered: u16,
}

impl Receiver {
    async fn start() -> Receiver {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let url = format!("http://{}/hook", listener.local_addr().unwrap());
        let r = Receiver {
            url,
            hits: Arc::default(),
            answers: Arc::default(),
            fallback: Arc::new(Mutex::new(200)),
        };
        let me = r.clone();
        let app = axum::Router::new().route(
            "/hook",
            axum::routing::post(
                move |headers: axum::http::HeaderMap, body: axum::body::Bytes| {
                    let me = me.clone();
                    async move {
                        let code = me
                            .answers
                            .lock()
                            .unwrap()
                            .pop_front()
                            .unwrap_or(*me.fallback.lock().unwrap());
                        me.hits.lock().unwrap().push(Hit {
                            headers,
                            body: body.to_vec(),
                            answered: code,
                        });
                        axum::http::StatusCode::from_u16(code).unwrap()
                    }
                },
            ),
        );
        tokio::spawn(async move { axum::serve(listener, app).await });
        r
    }

    /// Waits until `n` requests have arrived; returns them all.
    async fn wait_hits(&self, n: usize) -> Vec<Hit> {
        for _ in 0..6000 {
            let hits = self.hits.lock().unwrap().clone();
            if hits.len() >= n {
                return hits;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        panic!(
            "{} of {n} deliveries arrived",
            self.hits.lock().unwrap().len()
        );
    }
}

fn hmac_hex(secret: &str, body: &[u8]) -> String {
    let mut m = hmac::Hmac::<sha2_011::Sha256>::new_from_slice(secret.as_bytes()).unwrap();
    m.update(body);
    hex::encode(m.finalize().into_bytes())
}

fn header<'a>(h: &'a Hit, name: &str) -> &'a str {
    h.headers
        .get(name)
        .unwrap_or_else(|| panic!("no {name}"))
        .to_str()
        .unwrap()
}

/// Polls the job until `cond` holds for it.
async fn wait_job_until(
    api: &(impl Api + ?Sized),
    id: &str,
    what: &str,
    cond: impl Fn(&Value) -> bool,
) -> Value {
    for _ in 0..2400 {
        let j = get_json(api, &format!("/v1/jobs/{id}")).await;
        if cond(&j) {
            return j;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!(
        "never {what}: {}",
        get_json(api, &format!("/v1/jobs/{id}")).await
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_callback_is_signed_and_sent_only_on_the_chosen_statuses() {
    let rx = Receiver::start().await;
    let srv = TestServer::start_with(|c| c.callback_allow_private = true).await;
    let cloud = upload_file(&srv, "ply/cow.ply", "cow").await;
    let mut quiet = downsample(&cloud);
    quiet["callback"] = json!({"url": rx.url, "events": ["failed", "canceled"]});
    let quiet = run_job(&srv, quiet).await;
    assert_eq!(quiet["callback"]["attempts"], 0, "{quiet}");
    let mut job = downsample(&cloud);
    job["callback"] = json!({"url": rx.url, "secret": "s3cret"});
    let done = run_job(&srv, job).await;
    let id = done["id"].as_str().unwrap();
    assert!(
        !done.to_string().contains("s3cret"),
        "the secret shows: {done}"
    );
    let hits = rx.wait_hits(1).await;
    let h = &hits[0];
    let sig = header(h, "x-pointd-signature");
    assert_eq!(sig, format!("sha256={}", hmac_hex("s3cret", &h.body)));
    assert_ne!(sig, format!("sha256={}", hmac_hex("guess", &h.body)));
    assert!(header(h, "x-pointd-delivery").starts_with("dlv_"));
    assert_eq!(header(h, "x-pointd-event"), "succeeded");
    assert_eq!(header(h, "content-type"), "application/json");
    let body: Value = serde_json::from_slice(&h.body).unwrap();
    assert_eq!(body["id"], id);
    assert_eq!(body["status"], "succeeded");
    assert_eq!(body["result"], done["result"]);
    let j = wait_job_until(&srv, id, "delivered", |j| {
        j["callback"]["deliveredAt"].is_string()
    })
    .await;
    assert_eq!(j["callback"]["attempts"], 1, "{j}");
    assert_eq!(j["callback"]["lastStatus"], 200, "{j}");
    assert_eq!(j["callback"]["url"], rx.url.as_str(), "{j}");
    // The first job chose other statuses: it was never delivered, though it was queued earlier.
    assert_eq!(rx.hits.lock().unwrap().len(), 1);
    let q = get_json(&srv, &format!("/v1/jobs/{}", quiet["id"].as_str().unwrap())).await;
    assert_eq!(q["callback"]["attempts"], 0, "{q}");
    srv.stop().await;
}

/// The signature against RFC 4231's test case 2 (an oracle independent of the hmac crate both the
/// service and the receiver above use); docs/events.md's openssl recipe gives the same digest.
#[test]
fn the_signature_is_rfc_4231_hmac_sha256() {
    assert_eq!(
        pointd::callback::signature("Jefe", b"what do ya want for nothing?"),
        "sha256=5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_callback_answered_500_is_retried_with_the_same_delivery() {
    let rx = Receiver::start().await;
    rx.answers.lock().unwrap().extend([500, 503]);
    let srv = TestServer::start_with(|c| {
        c.callback_allow_private = true;
        c.callback_backoff_ms = 100;
    })
    .await;
    let cloud = upload_file(&srv, "ply/cow.ply", "cow").await;
    let mut job = downsample(&cloud);
    job["callback"] = json!({"url": rx.url, "secret": "k"});
    let id = submit_job(&srv, &job).await;
    let hits = rx.wait_hits(3).await;
    let answered: Vec<u16> = hits.iter().map(|h| h.answered).collect();
    assert_eq!(answered, [500, 503, 200]);
    for h in &hits {
        assert_eq!(
            header(h, "x-pointd-delivery"),
            header(&hits[0], "x-pointd-delivery")
        );
        assert_eq!(h.body, hits[0].body);
        assert_eq!(
            header(h, "x-pointd-signature"),
            format!("sha256={}", hmac_hex("k", &h.body))
        );
    }
    let j = wait_job_until(&srv, &id, "delivered", |j| {
        j["callback"]["deliveredAt"].is_string()
    })
    .await;
    assert_eq!(j["callback"]["attempts"], 3, "{j}");
    assert_eq!(j["callback"]["lastStatus"], 200, "{j}");
    assert!(j["callback"]["lastError"].is_null(), "{j}");
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pending_callback_survives_kill_9_and_arrives_after_restart() {
    let rx = Receiver::start().await;
    *rx.fallback.lock().unwrap() = 500;
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let base = format!("http://127.0.0.1:{port}");
    let env = [
        ("POINTD_CALLBACK_ALLOW_PRIVATE", "true"),
        ("POINTD_CALLBACK_BACKOFF_MS", "500"),
    ];
    let mut child = spawn_server_with(dir.path(), port, &env);
    wait_healthy(&base).await;
    let cloud = upload_file(&base, "ply/cow.ply", "cow").await;
    let mut job = downsample(&cloud);
    job["callback"] = json!({"url": rx.url, "secret": "k"});
    let id = submit_job(&base, &job).await;
    // A failed attempt is on record, so the delivery is mid-retry when the server dies.
    wait_job_until(&base, &id, "attempted", |j| {
        j["callback"]["attempts"].as_u64() >= Some(1)
    })
    .await;
    child.kill().expect("SIGKILL");
    let _ = child.wait();
    let before = rx.hits.lock().unwrap().len();
    *rx.fallback.lock().unwrap() = 200;

    let mut child = spawn_server_with(dir.path(), port, &env);
    wait_healthy(&base).await;
    let j = wait_job_until(&base, &id, "delivered after the restart", |j| {
        j["callback"]["deliveredAt"].is_string()
    })
    .await;
    let hits = rx.hits.lock().unwrap().clone();
    assert!(hits.len() > before, "{j}");
    let ok: Vec<&Hit> = hits.iter().filter(|h| h.answered == 200).collect();
    assert_eq!(ok.len(), 1, "delivered twice: {hits:?}");
    for h in &hits {
        assert_eq!(
            header(h, "x-pointd-delivery"),
            header(&hits[0], "x-pointd-delivery")
        );
        assert_eq!(h.body, hits[0].body);
    }
    assert_eq!(j["callback"]["lastStatus"], 200, "{j}");
    assert_eq!(
        j["callback"]["attempts"].as_u64(),
        Some(hits.len() as u64),
        "{j}"
    );
    let _ = child.kill();
    let _ = child.wait();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn callbacks_to_internal_addresses_are_refused_unless_allowed() {
    let srv = TestServer::start().await;
    let cloud = upload_file(&srv, "ply/cow.ply", "cow").await;
    let rx = Receiver::start().await;
    for url in [
        rx.url.as_str(),
        "http://localhost:9/hook",
        "http://[::1]/",
        "http://[::ffff:127.0.0.1]/",
        "http://10.1.2.3/",
        "http://192.168.0.1/",
        "http://169.254.169.254/latest/meta-data/",
        "http://[fd00::1]/",
        "http://[fe80::1]/",
        "http://0.0.0.0/",
        "http://100.64.0.1/",
        "ftp://example.com/",
        "file:///etc/passwd",
        "not a url",
    ] {
        let mut job = downsample(&cloud);
        job["callback"] = json!({"url": url});
        let e = assert_invalid(&srv, &job, "callback.url").await;
        assert!(
            !e["error"]["message"].as_str().unwrap().is_empty(),
            "{url}: {e}"
        );
    }
    let mut job = downsample(&cloud);
    job["callback"] = json!({"url": rx.url, "events": []});
    assert_invalid(&srv, &job, "callback.events").await;
    job["callback"] = json!({"url": rx.url, "secret": ""});
    assert_invalid(&srv, &job, "callback.secret").await;
    for ip in [
        "127.0.0.1",
        "10.0.0.1",
        "172.16.0.1",
        "::1",
        "::",
        "fc00::1",
        "fe80::1",
        "ff02::1",
        "::ffff:10.0.0.1",
        "64:ff9b::7f00:1",
        "224.0.0.1",
        "255.255.255.255",
    ] {
        assert!(
            pointd::callback::refused_ip(ip.parse().unwrap()).is_some(),
            "{ip} allowed"
        );
    }
    for ip in [
        "93.184.216.34",
        "2606:2800:220:1::1",
        "::ffff:93.184.216.34",
    ] {
        assert!(
            pointd::callback::refused_ip(ip.parse().unwrap()).is_none(),
            "{ip} refused"
        );
    }
    let dir = srv.stop().await;

    // Allowed by the admin, a loopback receiver is accepted and called; when the flag is dropped
    // while the delivery is pending, the sender refuses it at delivery time too.
    *rx.fallback.lock().unwrap() = 500;
    let srv = TestServer::start_in(dir, |c| {
        c.callback_allow_private = true;
        c.callback_backoff_ms = 300;
    })
    .await;
    let mut job = downsample(&cloud);
    job["callback"] = json!({"url": rx.url});
    let id = submit_job(&srv, &job).await;
    rx.wait_hits(1).await;
    let dir = srv.stop().await;
    let seen = rx.hits.lock().unwrap().len();
    *rx.fallback.lock().unwrap() = 200;
    let srv = TestServer::start_in(dir, |c| c.callback_backoff_ms = 300).await;
    let j = wait_job_until(&srv, &id, "refused at delivery", |j| {
        j["callback"]["lastError"]
            .as_str()
            .is_some_and(|e| e.contains("loopback"))
    })
    .await;
    assert!(j["callback"]["deliveredAt"].is_null(), "{j}");
    assert!(j["callback"]["lastStatus"].is_null(), "{j}");
    assert_eq!(
        rx.hits.lock().unwrap().len(),
        seen,
        "the receiver was called: {j}"
    );
    srv.stop().await;
}
