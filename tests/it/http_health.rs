//! `/v1/health` is answered from memory: it answers while every worker is busy and both
//! databases are locked by another writer. The proof is that it answers at all (each probe has a
//! generous timeout that only turns a hang into a failure); latency figures live in
//! `cargo bench --bench load`, not here.

use std::time::Duration;

use serde_json::{Value, json};
use sqlx::Connection;

use crate::common::*;

/// Takes the write lock of one SQLite file and keeps it until dropped (the connection is closed
/// with its transaction still open, which rolls it back). In WAL mode readers still get through,
/// so this shows health waits on no write; the server's open connections keep a test from
/// locking readers out too (`locking_mode=exclusive` is refused while they are open).
async fn lock(path: &std::path::Path) -> sqlx::SqliteConnection {
    let mut conn = sqlx::SqliteConnection::connect(&format!("sqlite://{}", path.display()))
        .await
        .expect("open db");
    sqlx::query("BEGIN EXCLUSIVE")
        .execute(&mut conn)
        .await
        .expect("take the write lock");
    conn
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_answers_while_the_worker_is_busy_and_the_databases_are_locked() {
    let srv = TestServer::start_with(|c| c.workers = 1).await;
    let rec = upload(&srv, encode_ply(&synthetic_cloud(40_000, [0.0; 3])), "busy").await;
    // ~11 000 neighbours per point: seconds of work, so the job is still computing when the
    // locks are taken; once they are held it cannot store a result before they are released.
    let id = submit_job(
        &srv,
        &json!({"type": "filter", "inputs": {"cloud": rec["id"]},
            "params": {"method": "radiusOutlier", "nbPoints": 8, "radius": 3.0}}),
    )
    .await;
    let mut running = false;
    for _ in 0..2000 {
        let j = get_json(&srv, &format!("/v1/jobs/{id}")).await;
        if j["status"] == "running" {
            running = true;
            break;
        }
        assert_eq!(j["status"], "queued", "{j}");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert!(running, "the job never started");
    let locks = [
        lock(&srv.dir.path().join("pointd.db")).await,
        lock(&srv.dir.path().join("blobs.db")).await,
    ];
    let c = client();
    for probe in 0..20 {
        let answer =
            tokio::time::timeout(Duration::from_secs(5), c.get(srv.url("/v1/health")).send())
                .await
                .unwrap_or_else(|_| {
                    panic!("health probe {probe} hung behind the busy worker or the locks")
                })
                .expect("health");
        assert_eq!(answer.status(), 200);
        let h: Value = answer.json().await.expect("json");
        assert_eq!(h["status"], "ok", "{h}");
        assert_eq!(
            h["runningJobs"], 1,
            "the worker should still hold the job: {h}"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    drop(locks);
    let (status, body) = cancel_job(&srv, &id).await;
    assert!((200..300).contains(&status), "{status} {body}");
    let done = get_json(&srv, &format!("/v1/jobs/{id}?wait=120")).await;
    assert!(
        matches!(
            done["status"].as_str(),
            Some("canceled" | "succeeded" | "failed")
        ),
        "{done}"
    );
    srv.stop().await;
}
