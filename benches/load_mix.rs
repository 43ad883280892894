//! Load tool for issue #14 (`cargo bench --bench load_mix`): against a running `pointd serve` in
//! another process, CLIENTS clients (default 200, each with its own connection) run a mix of
//! uploads, job posts, status polls, `?wait` long polls, downloads and lists for SECONDS (default
//! 60) with a think time between requests, while a feeder keeps the workers busy with jobs on a
//! 10⁶-point cloud. It then waits for every job it posted to end, and prints per-request-kind
//! latency percentiles, status classes and connection errors as JSON. It asserts nothing: the
//! figures depend on the machine, and docs/benchmarks.md records them with the command.
//!
//! Environment: POINTD_URL (default http://127.0.0.1:8080), POINTD_KEY (bearer key, if the server
//! runs --auth keys), CLIENTS, SECONDS, THINK_MS (mean think time, default 200).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use tokio::sync::Mutex;

#[path = "../tests/it/common.rs"]
mod common;

fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

#[derive(Default)]
struct Tally {
    /// Latencies in microseconds, per request kind.
    times: BTreeMap<&'static str, Vec<u64>>,
    /// Answers per status class ("2xx", "4xx", "5xx", ...), per kind.
    statuses: BTreeMap<String, u64>,
    /// Requests that got no answer at all (connect or read errors).
    dropped: u64,
    jobs: Vec<String>,
}

struct Load {
    base: String,
    key: Option<String>,
    small: Vec<u8>,
    small_id: String,
    big_id: String,
    tally: Mutex<Tally>,
    stop: AtomicBool,
}

impl Load {
    fn req(&self, c: &reqwest::Client, m: reqwest::Method, path: &str) -> reqwest::RequestBuilder {
        let r = c.request(m, format!("{}{path}", self.base));
        match &self.key {
            Some(k) => r.bearer_auth(k),
            None => r,
        }
    }

    /// Sends, times and tallies one request; the JSON answer when it had one.
    async fn run(&self, kind: &'static str, r: reqwest::RequestBuilder) -> Option<Value> {
        let t = Instant::now();
        let answer = match r.send().await {
            Ok(resp) => {
                let status = resp.status().as_u16();
                let body = resp.bytes().await;
                Some((status, body))
            }
            Err(_) => None,
        };
        let us = t.elapsed().as_micros() as u64;
        let mut tally = self.tally.lock().await;
        match answer {
            Some((status, Ok(body))) => {
                tally.times.entry(kind).or_default().push(us);
                let v: Option<Value> = serde_json::from_slice(&body).ok();
                // Refusals are counted by their code, so a 429 queue_full is told from a bug.
                let class = match v.as_ref().and_then(|v| v["error"]["code"].as_str()) {
                    Some(code) if status >= 400 => format!("{kind} {status} {code}"),
                    _ => format!("{kind} {}xx", status / 100),
                };
                *tally.statuses.entry(class).or_default() += 1;
                v
            }
            _ => {
                tally.dropped += 1;
                None
            }
        }
    }

    async fn post_job(&self, c: &reqwest::Client, job: Value) -> Option<String> {
        let body = self
            .run(
                "postJob",
                self.req(c, reqwest::Method::POST, "/v1/jobs").json(&job),
            )
            .await?;
        let id = body["id"].as_str()?.to_string();
        self.tally.lock().await.jobs.push(id.clone());
        Some(id)
    }
}

/// One client: a loop over the mix with a random think time (exponential, mean THINK_MS).
async fn client_loop(load: Arc<Load>, seed: u64, think_ms: f64) {
    let c = reqwest::Client::builder()
        .timeout(Duration::from_secs(60))
        .pool_max_idle_per_host(1)
        .build()
        .unwrap();
    let mut state = seed.wrapping_mul(0x9e3779b97f4a7c15) | 1;
    let mut rnd = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut last_job: Option<String> = None;
    while !load.stop.load(Ordering::Relaxed) {
        let pick = rnd();
        use reqwest::Method as M;
        if pick < 0.40 {
            let path = match &last_job {
                Some(j) => format!("/v1/jobs/{j}"),
                None => format!("/v1/clouds/{}", load.small_id),
            };
            load.run("poll", load.req(&c, M::GET, &path)).await;
        } else if pick < 0.50 {
            if let Some(j) = &last_job {
                load.run(
                    "waitPoll",
                    load.req(&c, M::GET, &format!("/v1/jobs/{j}?wait=1")),
                )
                .await;
            }
        } else if pick < 0.65 {
            let path = if rnd() < 0.5 {
                "/v1/clouds?limit=50"
            } else {
                "/v1/jobs?limit=50"
            };
            load.run("list", load.req(&c, M::GET, path)).await;
        } else if pick < 0.80 {
            load.run(
                "download",
                load.req(&c, M::GET, &format!("/v1/clouds/{}/data", load.small_id)),
            )
            .await;
        } else if pick < 0.90 {
            load.run(
                "upload",
                load.req(&c, M::POST, "/v1/clouds?name=load")
                    .body(load.small.clone()),
            )
            .await;
        } else {
            let job = json!({"type": "downsample", "inputs": {"cloud": load.small_id}, "params": {"voxelSize": 20.0}});
            if let Some(id) = load.post_job(&c, job).await {
                last_job = Some(id);
            }
        }
        let think = -think_ms * (1.0 - rnd()).ln();
        tokio::time::sleep(Duration::from_secs_f64(think.min(5.0 * think_ms) / 1e3)).await;
    }
}

/// Keeps two 10⁶-point jobs queued or running at all times, so the workers stay busy.
async fn feeder(load: Arc<Load>) {
    let c = reqwest::Client::new();
    let mut live: Vec<String> = Vec::new();
    while !load.stop.load(Ordering::Relaxed) {
        let mut still = Vec::new();
        for j in live.drain(..) {
            let r = load
                .req(&c, reqwest::Method::GET, &format!("/v1/jobs/{j}"))
                .send()
                .await;
            let done = match r {
                Ok(r) => r
                    .json::<Value>()
                    .await
                    .map(|v| {
                        matches!(
                            v["status"].as_str(),
                            Some("succeeded" | "failed" | "canceled")
                        )
                    })
                    .unwrap_or(false),
                Err(_) => false,
            };
            if !done {
                still.push(j);
            }
        }
        live = still;
        while live.len() < 2 {
            let job = json!({"type": "filter", "inputs": {"cloud": load.big_id},
                "params": {"method": "statisticalOutlier", "nbNeighbors": 20, "stdRatio": 2.0}});
            match load.post_job(&c, job).await {
                Some(id) => live.push(id),
                None => break,
            }
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
}

fn percentile(sorted: &[u64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i] as f64 / 1e3
}

fn main() {
    let base = std::env::var("POINTD_URL").unwrap_or_else(|_| "http://127.0.0.1:8080".into());
    let key = std::env::var("POINTD_KEY").ok();
    let clients: u64 = env_or("CLIENTS", 200);
    let seconds: u64 = env_or("SECONDS", 60);
    let think_ms: f64 = env_or("THINK_MS", 200.0);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async move {
        let c = reqwest::Client::new();
        let auth = |r: reqwest::RequestBuilder| match &key {
            Some(k) => r.bearer_auth(k),
            None => r,
        };
        let upload = |bytes: Vec<u8>, name: &str| {
            let r = auth(c.post(format!("{base}/v1/clouds?name={name}")).body(bytes));
            async move {
                let v: Value = r.send().await.expect("upload").json().await.expect("json");
                v["id"].as_str().expect("uploaded").to_string()
            }
        };
        let small = std::fs::read(common::data("ply/airplane.ply")).expect("fixture");
        let small_id = upload(small.clone(), "airplane").await;
        let big = common::encode_ply(&common::synthetic_cloud(1_000_000, [5.0e5, 5.4e6, 100.0]));
        let big_id = upload(big, "million").await;
        let load = Arc::new(Load {
            base: base.clone(),
            key: key.clone(),
            small,
            small_id,
            big_id,
            tally: Mutex::new(Tally::default()),
            stop: AtomicBool::new(false),
        });
        let feeder = tokio::spawn(feeder(load.clone()));
        let started = Instant::now();
        let tasks: Vec<_> = (0..clients)
            .map(|i| tokio::spawn(client_loop(load.clone(), i + 1, think_ms)))
            .collect();
        tokio::time::sleep(Duration::from_secs(seconds)).await;
        load.stop.store(true, Ordering::Relaxed);
        for t in tasks {
            let _ = t.await;
        }
        let _ = feeder.await;
        let elapsed = started.elapsed().as_secs_f64();
        // Every job posted must end.
        let jobs = load.tally.lock().await.jobs.clone();
        let drain = Instant::now();
        let mut not_terminal = 0;
        for j in &jobs {
            let mut terminal = false;
            for _ in 0..20 {
                let r = auth(c.get(format!("{base}/v1/jobs/{j}?wait=60"))).send().await;
                if let Ok(r) = r
                    && let Ok(v) = r.json::<Value>().await
                    && matches!(v["status"].as_str(), Some("succeeded" | "failed" | "canceled"))
                {
                    terminal = true;
                    break;
                }
            }
            if !terminal {
                not_terminal += 1;
            }
        }
        let mut tally = load.tally.lock().await;
        let mut kinds = serde_json::Map::new();
        let mut total = 0;
        for (kind, times) in tally.times.iter_mut() {
            times.sort_unstable();
            total += times.len();
            kinds.insert(
                kind.to_string(),
                json!({"count": times.len(), "p50Ms": percentile(times, 0.5), "p90Ms": percentile(times, 0.9),
                       "p99Ms": percentile(times, 0.99), "maxMs": percentile(times, 1.0)}),
            );
        }
        let five_xx: u64 = tally
            .statuses
            .iter()
            .filter(|(k, _)| k.split(' ').nth(1).is_some_and(|s| s.starts_with('5')))
            .map(|(_, v)| v)
            .sum();
        let report = json!({
            "clients": clients, "seconds": seconds, "thinkMsMean": think_ms,
            "requests": total, "requestsPerSecond": total as f64 / elapsed,
            "status5xx": five_xx, "dropped": tally.dropped,
            "jobsPosted": jobs.len(), "jobsNotTerminal": not_terminal,
            "drainSeconds": drain.elapsed().as_secs_f64(),
            "statuses": tally.statuses, "latency": kinds,
        });
        println!("{}", serde_json::to_string_pretty(&report).unwrap());
    });
}
