//! Scheduler and store internals: panic isolation, crash-recovery bookkeeping, blob commit rules.

use pointd::jobs::JobError;
use pointd::store::jobs::{self as jobstore, JobInputs, JobStatus, NewJob};
use pointd::store::{Store, new_id};
use pointd::worker::{MAX_ATTEMPTS, run_guarded};

#[test]
fn a_panicking_job_fails_alone_and_the_pool_lives_on() {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .expect("pool");
    let r: Result<u32, JobError> = run_guarded(&pool, || panic!("boom in an algorithm"));
    match r {
        Err(JobError::Failed { code, message }) => {
            assert_eq!(code, pointd::code::Code::Internal);
            assert!(!message.contains("boom"), "internals leaked: {message}");
        }
        other => panic!("expected internal failure, got {other:?}"),
    }
    // A panic deep inside a parallel loop is caught the same way.
    let r: Result<u32, JobError> = run_guarded(&pool, || {
        use rayon::prelude::*;
        Ok((0..1000u32)
            .into_par_iter()
            .map(|i| if i == 777 { panic!("inner") } else { i })
            .sum())
    });
    assert!(matches!(
        r,
        Err(JobError::Failed {
            code: pointd::code::Code::Internal,
            ..
        })
    ));
    let ok = run_guarded(&pool, || Ok(21 * 2));
    assert_eq!(ok, Ok(42));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn interrupted_jobs_requeue_then_fail_after_three_attempts() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = Store::open(dir.path(), None).await.expect("store");
    let id = new_id("job");
    jobstore::enqueue(
        &store.db,
        &NewJob {
            id: id.clone(),
            tenant: "default".into(),
            kind: "downsample".into(),
            name: None,
            params: serde_json::json!({"method": "voxel", "voxelSize": 1.0}),
            inputs: JobInputs::default(),
            extra_inputs: vec![],
            callback: None,
        },
        10,
        10,
    )
    .await
    .expect("enqueue");
    for attempt in 1..=MAX_ATTEMPTS {
        let claimed = jobstore::claim_next(&store.db)
            .await
            .expect("claim")
            .expect("a job");
        assert_eq!(claimed.id, id);
        assert_eq!(claimed.attempts, attempt);
        assert_eq!(claimed.status, JobStatus::Running);
        assert!(
            jobstore::claim_next(&store.db)
                .await
                .expect("claim")
                .is_none(),
            "claimed twice"
        );
        // Simulated crash: the process dies with the job running; the next start recovers it.
        jobstore::recover_interrupted(&store.db, MAX_ATTEMPTS)
            .await
            .expect("recover");
        let j = jobstore::get(&store.db, "default", &id).await.expect("get");
        if attempt < MAX_ATTEMPTS {
            assert_eq!(j.status, JobStatus::Queued, "attempt {attempt}");
        } else {
            assert_eq!(j.status, JobStatus::Failed);
            assert_eq!(j.error.expect("error").code, "interrupted");
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn blobs_are_invisible_until_committed_and_partial_ones_are_swept() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = Store::open(dir.path(), None).await.expect("store");
    let mut w = store.blobs.create().await.expect("create");
    let id = w.id().to_string();
    let payload: Vec<u8> = (0..(9u32 << 20)).map(|i| (i % 251) as u8).collect();
    w.write(&payload[..5 << 20]).await.expect("write");
    assert!(
        store
            .blobs
            .read_chunk(&id, 0)
            .await
            .expect("read")
            .is_none(),
        "partial blob visible"
    );
    w.write(&payload[5 << 20..]).await.expect("write");
    let info = w.finish().await.expect("finish");
    assert_eq!(info.size_bytes, payload.len() as u64);
    let want = {
        use sha2::Digest;
        hex::encode(sha2::Sha256::digest(&payload))
    };
    assert_eq!(info.sha256, want);
    let mut back = Vec::new();
    let mut seq = 0;
    while let Some(c) = store.blobs.read_chunk(&id, seq).await.expect("read") {
        assert!(c.len() <= pointd::store::blobs::CHUNK_BYTES);
        back.extend_from_slice(&c);
        seq += 1;
    }
    assert_eq!(seq, 3);
    assert_eq!(back, payload);
    // A writer abandoned mid-way (a crash) leaves a partial blob; the startup sweep removes it, and the
    // committed blob, referenced by nothing, is an orphan and goes too.
    let mut w2 = store.blobs.create().await.expect("create");
    w2.write(&payload[..1 << 20]).await.expect("write");
    drop(w2);
    let removed = store.sweep_orphans().await.expect("sweep");
    assert_eq!(removed, 2);
    assert!(store.blobs.list_complete().await.expect("list").is_empty());
}
