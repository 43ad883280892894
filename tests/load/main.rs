//! Load test in its own test binary: cargo runs test binaries one after another, so no other test
//! competes for the two cores while it measures `/v1/health` latency (inside the shared `it`
//! binary, a debug-build algorithm test running alongside once pushed an answer to 59 ms).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::{Duration, Instant};

use serde_json::{Value, json};

#[path = "../it/common.rs"]
mod common;

use common::*;

/// The server runs on its own runtime, as `pointd serve` does; the 50 clients run on another
/// one whose threads are niced, as clients on other machines would not take the server's cores.
/// (With the clients at the server's priority in the same process, the load generator itself
/// delayed health answers to 76 ms on a 2-core VM.)
#[test]
fn fifty_concurrent_uploads_and_jobs_while_health_stays_fast() {
    let server_rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("server runtime");
    let client_rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(4)
        .on_thread_start(pointd::worker::lower_thread_priority)
        .enable_all()
        .build()
        .expect("client runtime");
    let srv = std::sync::Arc::new(server_rt.block_on(TestServer::start()));
    client_rt.block_on(clients(srv));
}

async fn clients(srv: std::sync::Arc<TestServer>) {
    let airplane = std::fs::read(data("ply/airplane.ply")).expect("fixture");
    let street = std::fs::read(data("scenes/street_a.ply")).expect("fixture");
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    // The prober runs on its own thread and runtime, so it measures the server, not this test's
    // client tasks competing for the same runtime threads.
    let prober = {
        let (url, stop) = (srv.url("/v1/health"), stop.clone());
        std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .expect("runtime");
            rt.block_on(async move {
                let c = client();
                let mut worst = Duration::ZERO;
                let mut n = 0;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    let t = Instant::now();
                    let r = c.get(&url).send().await.expect("health");
                    assert_eq!(r.status(), 200);
                    worst = worst.max(t.elapsed());
                    n += 1;
                    tokio::time::sleep(Duration::from_millis(10)).await;
                }
                (worst, n)
            })
        })
    };
    let mut tasks = Vec::new();
    for i in 0..50 {
        let srv = srv.clone();
        let (bytes, voxel) = if i % 2 == 0 {
            (airplane.clone(), 20.0)
        } else {
            (street.clone(), 0.2)
        };
        tasks.push(tokio::spawn(async move {
            let rec = upload(&srv, bytes, &format!("c{i}")).await;
            let job = run_job(&srv, json!({"type": "downsample", "inputs": {"cloud": rec["id"]}, "params": {"method": "voxel", "voxelSize": voxel}})).await;
            assert_eq!(job["status"], "succeeded", "{job}");
        }));
    }
    for t in tasks {
        t.await.expect("task");
    }
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let (worst, n) = prober.join().expect("prober");
    eprintln!("health: {n} probes, slowest {worst:?}");
    assert!(n > 5, "health was probed only {n} times");
    assert!(
        worst < Duration::from_millis(50),
        "slowest health answer took {worst:?}"
    );
    let list: Value = get_json(&srv, "/v1/jobs?status=succeeded&limit=1000").await;
    assert_eq!(list["items"].as_array().map(Vec::len), Some(50));
}
