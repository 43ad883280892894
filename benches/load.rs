//! Load report (`cargo bench --bench load`): 50 clients upload and run voxel jobs at once while
//! a prober measures `/v1/health`; prints latency percentiles and throughput. It reports numbers
//! and asserts only correctness: latency depends on the machine, so it is a benchmark, not a test
//! (`tests/it/health.rs` proves the property, that health never waits on workers or the database).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::{Duration, Instant};

use serde_json::{Value, json};

#[path = "../tests/it/common.rs"]
mod common;

use common::*;

/// The server runs on its own runtime, as `pointd serve` does; the 50 clients run on another
/// one whose threads are niced, as clients on other machines would not take the server's cores.
/// (With the clients at the server's priority in the same process, the load generator itself
/// delayed health answers to 76 ms on a 2-core VM.)
fn main() {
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
                let mut times = Vec::new();
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    let t = Instant::now();
                    let r = c.get(&url).send().await.expect("health");
                    assert_eq!(r.status(), 200);
                    times.push(t.elapsed());
                    tokio::time::sleep(Duration::from_millis(10)).await;
                }
                times
            })
        })
    };
    let started = Instant::now();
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
    let wall = started.elapsed();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let mut times = prober.join().expect("prober");
    assert!(!times.is_empty(), "health was never probed");
    times.sort();
    let pct = |q: f64| times[((times.len() - 1) as f64 * q).round() as usize];
    println!(
        "load: 50 uploads + voxel jobs in {:.2} s ({:.1} jobs/s); health: {} probes, p50 {:?}, p99 {:?}, max {:?}; threads {}",
        wall.as_secs_f64(),
        50.0 / wall.as_secs_f64(),
        times.len(),
        pct(0.5),
        pct(0.99),
        times[times.len() - 1],
        std::thread::available_parallelism().map_or(0, |n| n.get()),
    );
    let list: Value = get_json(&srv, "/v1/jobs?status=succeeded&limit=1000").await;
    assert_eq!(list["items"].as_array().map(Vec::len), Some(50));
}
