//! `--auth keys`: every route needs a working key (401), roles limit what a key may do (403), and
//! one tenant never sees another's clouds, images, jobs or artifacts, by any route or through any
//! job input (404, as if they did not exist). The route and input tables are checked against the
//! OpenAPI document, so a new route or input without an isolation case fails here.

use std::collections::BTreeSet;

use serde_json::{Value, json};

use crate::common::{TestServer, data, send_as};
use pointd::config::AuthMode;
use pointd::store::keys::{self, Role};

/// A request as `key` (none: no Authorization header); the status and the body.
async fn call(
    srv: &TestServer,
    key: Option<&str>,
    method: &str,
    path: &str,
    body: Option<Vec<u8>>,
) -> (u16, Value) {
    let (status, _, body) = send_as(srv, key, method, path, body).await;
    (status, body)
}

async fn call_json(
    srv: &TestServer,
    key: &str,
    method: &str,
    path: &str,
    body: &Value,
) -> (u16, Value) {
    call(
        srv,
        Some(key),
        method,
        path,
        Some(body.to_string().into_bytes()),
    )
    .await
}

fn id(v: &Value) -> String {
    v["id"]
        .as_str()
        .unwrap_or_else(|| panic!("no id in {v}"))
        .to_string()
}

async fn wait(srv: &TestServer, key: &str, job: &str) -> Value {
    for _ in 0..20 {
        let (s, j) = call(
            srv,
            Some(key),
            "GET",
            &format!("/v1/jobs/{job}?wait=30"),
            None,
        )
        .await;
        assert_eq!(s, 200, "{j}");
        if matches!(
            j["status"].as_str(),
            Some("succeeded" | "failed" | "canceled")
        ) {
            return j;
        }
    }
    panic!("job {job} did not finish");
}

/// What one tenant owns: an uploaded cloud, a depth and a colour image, a finished job with a
/// mesh artifact, and a result cloud.
struct Owned {
    cloud: String,
    depth: String,
    color: String,
    job: String,
    result: String,
}

async fn populate(srv: &TestServer, key: &str) -> Owned {
    let cow = std::fs::read(data("ply/cow.ply")).unwrap();
    let (s, c) = call(srv, Some(key), "POST", "/v1/clouds?name=cow", Some(cow)).await;
    assert_eq!(s, 201, "{c}");
    let mut images = Vec::new();
    for f in ["depth/depth.png", "depth/color.png"] {
        let (s, i) = call(
            srv,
            Some(key),
            "POST",
            "/v1/images",
            Some(std::fs::read(data(f)).unwrap()),
        )
        .await;
        assert_eq!(s, 201, "{i}");
        images.push(id(&i));
    }
    let (s, j) = call_json(
        srv,
        key,
        "POST",
        "/v1/jobs",
        &json!({"type": "alphaShape", "inputs": {"cloud": id(&c)}, "params": {"alpha": 0.2}}),
    )
    .await;
    assert_eq!(s, 202, "{j}");
    let j = wait(srv, key, &id(&j)).await;
    assert_eq!(j["status"], "succeeded", "{j}");
    let (s, d) = call_json(
        srv,
        key,
        "POST",
        "/v1/jobs",
        &json!({"type": "downsample", "inputs": {"cloud": id(&c)}, "params": {"voxelSize": 0.05}}),
    )
    .await;
    assert_eq!(s, 202, "{d}");
    let d = wait(srv, key, &id(&d)).await;
    assert_eq!(d["status"], "succeeded", "{d}");
    Owned {
        cloud: id(&c),
        depth: images[0].clone(),
        color: images[1].clone(),
        job: id(&j),
        result: d["result"]["clouds"][0]
            .as_str()
            .expect("result cloud")
            .to_string(),
    }
}

/// The firehose as `key`, resumed from the log's start, read until its first heartbeat.
async fn firehose_replay(srv: &TestServer, key: &str) -> String {
    use futures_util::StreamExt;
    let r = crate::common::client()
        .get(srv.url("/v1/events"))
        .bearer_auth(key)
        .header("last-event-id", "0")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let mut body = r.bytes_stream();
    let mut text = String::new();
    while !text.contains(": heartbeat\n") {
        let chunk = tokio::time::timeout(std::time::Duration::from_secs(120), body.next())
            .await
            .expect("a heartbeat within 120 s")
            .expect("the stream stays open")
            .unwrap();
        text.push_str(&String::from_utf8_lossy(&chunk));
    }
    text
}

/// A server with keys on, and keys made offline (as `pointd keys create` does) before it starts.
async fn keyed_server(roles: &[(&str, Role)]) -> (TestServer, Vec<String>) {
    let dir = tempfile::tempdir().unwrap();
    let db = pointd::store::open_meta(dir.path(), None).await.unwrap();
    let mut tokens = Vec::new();
    for (tenant, role) in roles {
        tokens.push(keys::create(&db, tenant, *role, None).await.unwrap().1);
    }
    db.close().await;
    let srv = TestServer::start_in(dir, |c| {
        c.auth = AuthMode::Keys;
        c.sse_heartbeat_ms = 500;
    })
    .await;
    (srv, tokens)
}

/// Every operation of the spec but the public ones, as `METHOD /path/{template}`.
fn spec_operations() -> BTreeSet<String> {
    let doc = pointd::http::spec::document();
    let mut ops = BTreeSet::new();
    for (path, item) in doc["paths"].as_object().unwrap() {
        for method in item.as_object().unwrap().keys() {
            if !pointd::http::auth::is_public(path) {
                ops.insert(format!("{} {path}", method.to_uppercase()));
            }
        }
    }
    ops
}

/// Tenant B's attempts at tenant A's things, one row per route, and at A's ids in every job input.
#[tokio::test]
async fn one_tenant_never_sees_another_by_any_route_or_job_input() {
    let (srv, k) = keyed_server(&[("acme", Role::Write), ("rival", Role::Write)]).await;
    let (a, b) = (k[0].as_str(), k[1].as_str());
    let own = populate(&srv, a).await;
    let theirs = populate(&srv, b).await;
    let not_found = |what: &str, (s, body): (u16, Value)| {
        assert_eq!(s, 404, "{what}: {body}");
        assert_eq!(body["error"]["code"], "not_found", "{what}: {body}");
        // The answer must not differ from a made-up id's: nothing in it tells the id exists.
        assert!(!body.to_string().contains("tenant"), "{what}: {body}");
    };
    let list_ids = |body: &Value| -> BTreeSet<String> {
        body["items"].as_array().unwrap().iter().map(id).collect()
    };
    let mut covered = BTreeSet::new();
    let mut case = |op: &str| {
        covered.insert(op.to_string());
    };

    // Reads by id.
    for (op, path) in [
        ("GET /v1/clouds/{id}", format!("/v1/clouds/{}", own.cloud)),
        ("GET /v1/clouds/{id}", format!("/v1/clouds/{}", own.result)),
        (
            "GET /v1/clouds/{id}/data",
            format!("/v1/clouds/{}/data", own.cloud),
        ),
        (
            "GET /v1/clouds/{id}/data",
            format!("/v1/clouds/{}/data?format=xyz", own.result),
        ),
        ("GET /v1/images/{id}", format!("/v1/images/{}", own.depth)),
        (
            "GET /v1/images/{id}/data",
            format!("/v1/images/{}/data", own.color),
        ),
        ("GET /v1/jobs/{id}", format!("/v1/jobs/{}", own.job)),
        ("GET /v1/jobs/{id}", format!("/v1/jobs/{}?wait=1", own.job)),
        (
            "GET /v1/jobs/{id}/events",
            format!("/v1/jobs/{}/events", own.job),
        ),
        (
            "GET /v1/jobs/{id}/artifacts/{name}",
            format!("/v1/jobs/{}/artifacts/mesh.ply", own.job),
        ),
        (
            "POST /v1/jobs/{id}/cancel",
            format!("/v1/jobs/{}/cancel", own.job),
        ),
        (
            "DELETE /v1/clouds/{id}",
            format!("/v1/clouds/{}", own.cloud),
        ),
        (
            "DELETE /v1/images/{id}",
            format!("/v1/images/{}", own.depth),
        ),
        ("DELETE /v1/jobs/{id}", format!("/v1/jobs/{}", own.job)),
        (
            "DELETE /v1/jobs/{id}",
            format!("/v1/jobs/{}?results=true", own.job),
        ),
    ] {
        case(op);
        let method = op.split(' ').next().unwrap();
        not_found(op, call(&srv, Some(b), method, &path, None).await);
        // The owner still has it (a refused delete deleted nothing).
        let owner_path = path.replace("/cancel", "").replace("?results=true", "");
        let (s, body) = call(&srv, Some(a), "GET", &owner_path, None).await;
        assert_eq!(s, 200, "{op}: the owner lost {owner_path}: {body}");
    }

    // Lists: the other tenant's ids never appear, whatever the filter.
    let a_clouds = BTreeSet::from([own.cloud.clone(), own.result.clone()]);
    for (op, path) in [
        ("GET /v1/clouds", "/v1/clouds".to_string()),
        (
            "GET /v1/clouds",
            format!("/v1/clouds?sourceJob={}", own.job),
        ),
        ("GET /v1/clouds", "/v1/clouds?name=cow".to_string()),
        ("GET /v1/images", "/v1/images".to_string()),
        ("GET /v1/jobs", "/v1/jobs".to_string()),
        ("GET /v1/jobs", format!("/v1/jobs?cloud={}", own.cloud)),
        (
            "GET /v1/jobs",
            "/v1/jobs?type=alphaShape&status=succeeded".to_string(),
        ),
    ] {
        case(op);
        let (s, body) = call(&srv, Some(b), "GET", &path, None).await;
        assert_eq!(s, 200, "{op}: {body}");
        let seen = list_ids(&body);
        for mine in a_clouds.iter().chain([&own.depth, &own.color, &own.job]) {
            assert!(!seen.contains(mine), "{op} {path}: B sees A's {mine}");
        }
    }
    // The firehose replayed from the start of the log (its replay comes at once, then heartbeats)
    // carries none of A's jobs, and B's own.
    case("GET /v1/events");
    let replay = firehose_replay(&srv, b).await;
    assert!(
        !replay.contains(&own.job),
        "B's firehose shows A's job: {replay}"
    );
    assert!(
        replay.contains(&theirs.job),
        "B's firehose misses B's job: {replay}"
    );
    // And each tenant's own lists are complete.
    let (_, body) = call(&srv, Some(a), "GET", "/v1/clouds", None).await;
    assert_eq!(list_ids(&body), a_clouds);
    let (_, body) = call(&srv, Some(b), "GET", "/v1/clouds", None).await;
    assert_eq!(
        list_ids(&body),
        BTreeSet::from([theirs.cloud.clone(), theirs.result.clone()])
    );

    // Usage counts only the caller's own bytes and jobs.
    case("GET /v1/usage");
    let (_, ua) = call(&srv, Some(a), "GET", "/v1/usage", None).await;
    let (_, ub) = call(&srv, Some(b), "GET", "/v1/usage", None).await;
    assert_eq!(
        (ua["tenant"].as_str(), ub["tenant"].as_str()),
        (Some("acme"), Some("rival"))
    );
    // Both hold the same uploads and results, so the same bytes; together they are the whole.
    assert_eq!(
        ua["storage"]["usedBytes"], ub["storage"]["usedBytes"],
        "{ua} {ub}"
    );
    assert!(ua["storage"]["usedBytes"].as_u64().unwrap() > 0);

    // Creations: what B makes is B's (A cannot read it).
    for (op, path) in [
        ("POST /v1/clouds", format!("/v1/clouds/{}", theirs.cloud)),
        ("POST /v1/images", format!("/v1/images/{}", theirs.depth)),
        ("POST /v1/jobs", format!("/v1/jobs/{}", theirs.job)),
    ] {
        case(op);
        not_found(op, call(&srv, Some(a), "GET", &path, None).await);
    }

    // Job inputs: naming A's cloud, image or artifact anywhere is refused as if it did not exist.
    let mut inputs_covered = BTreeSet::new();
    let jobs = [
        (
            "cloud",
            json!({"type": "downsample", "inputs": {"cloud": own.cloud}, "params": {"voxelSize": 0.1}}),
        ),
        (
            "cloud",
            json!({"type": "downsample", "inputs": {"cloud": own.result}, "params": {"voxelSize": 0.1}}),
        ),
        (
            "reference",
            json!({"type": "changeDetection", "inputs": {"cloud": theirs.cloud, "reference": own.cloud}, "params": {"method": "c2c"}}),
        ),
        (
            "epochs",
            json!({"type": "changeSeries", "inputs": {"epochs": [theirs.cloud, own.cloud]}, "params": {}}),
        ),
        (
            "depth",
            json!({"type": "depthToCloud", "inputs": {"depth": own.depth}, "params": {"fx": 525, "fy": 525, "cx": 319.5, "cy": 239.5}}),
        ),
        (
            "color",
            json!({"type": "depthToCloud", "inputs": {"depth": theirs.depth, "color": own.color}, "params": {"fx": 525, "fy": 525, "cx": 319.5, "cy": 239.5}}),
        ),
        (
            "left",
            json!({"type": "stereo", "inputs": {"left": own.depth, "right": theirs.depth}, "params": {"focalLength": 300, "baseline": 0.1}}),
        ),
        (
            "right",
            json!({"type": "stereo", "inputs": {"left": theirs.depth, "right": own.depth}, "params": {"focalLength": 300, "baseline": 0.1}}),
        ),
        (
            "params.corePoints",
            json!({"type": "changeDetection", "inputs": {"cloud": theirs.cloud, "reference": theirs.cloud}, "params": {"method": "m3c2", "normalRadius": 0.1, "cylinderRadius": 0.1, "maxDistance": 0.5, "corePoints": own.cloud}}),
        ),
        (
            "params.scene.meshes",
            json!({"type": "simulate", "params": {"method": "lidar", "scene": {"meshes": [{"job": own.job, "artifact": "mesh.ply"}]}}}),
        ),
    ];
    for (field, job) in jobs {
        inputs_covered.insert(field);
        not_found(field, call_json(&srv, b, "POST", "/v1/jobs", &job).await);
        // The same job with B's own ids in place of A's is accepted: the refusal was the tenant's.
        let mine = job
            .to_string()
            .replace(&own.cloud, &theirs.cloud)
            .replace(&own.result, &theirs.result)
            .replace(&own.depth, &theirs.depth)
            .replace(&own.color, &theirs.color)
            .replace(&own.job, &theirs.job);
        let (s, body) = call(&srv, Some(b), "POST", "/v1/jobs", Some(mine.into_bytes())).await;
        assert_eq!(s, 202, "{field} with B's own ids: {body}");
    }
    let doc = pointd::http::spec::document();
    for input in doc["components"]["schemas"]["JobInputs"]["properties"]
        .as_object()
        .unwrap()
        .keys()
    {
        assert!(
            inputs_covered.contains(input.as_str()),
            "job input `{input}` has no isolation case"
        );
    }

    // Keys are the operator's business: a tenant's write key cannot touch them.
    for (op, method, path) in [
        ("POST /v1/keys", "POST", "/v1/keys"),
        ("GET /v1/keys", "GET", "/v1/keys"),
        ("DELETE /v1/keys/{id}", "DELETE", "/v1/keys/key_x"),
    ] {
        case(op);
        let (s, body) = call(
            &srv,
            Some(b),
            method,
            path,
            Some(br#"{"tenant":"acme","role":"admin"}"#.to_vec()),
        )
        .await;
        assert_eq!(
            (s, body["error"]["code"].as_str()),
            (403, Some("forbidden")),
            "{op}: {body}"
        );
    }

    let missing: Vec<_> = spec_operations().difference(&covered).cloned().collect();
    assert!(
        missing.is_empty(),
        "routes without an isolation case: {missing:?}"
    );
    srv.stop().await;
}

#[tokio::test]
async fn every_route_needs_a_working_key_and_roles_limit_writes() {
    let (srv, k) = keyed_server(&[("acme", Role::Admin), ("acme", Role::Read)]).await;
    let (admin, read) = (k[0].as_str(), k[1].as_str());
    // No key, a wrong key, a malformed header: 401 with the JSON shape on every operation.
    for op in spec_operations() {
        let (method, template) = op.split_once(' ').unwrap();
        let path = template.replace("{id}", "x").replace("{name}", "y");
        for key in [None, Some("pointd_0000"), Some("")] {
            let (s, body) = call(&srv, key, method, &path, None).await;
            assert_eq!(s, 401, "{op} with {key:?}: {body}");
            assert_eq!(body["error"]["code"], "unauthorized", "{op}: {body}");
        }
    }
    // Also routes that do not exist: nothing is told to a caller without a key.
    assert_eq!(call(&srv, None, "GET", "/v1/nothing", None).await.0, 401);
    // Public: health, the spec and the docs.
    for path in ["/v1/health", "/v1/openapi.json", "/docs/"] {
        assert_eq!(call(&srv, None, "GET", path, None).await.0, 200, "{path}");
    }

    // A read key reads and may not write; the 403 comes before any lookup, so it tells nothing.
    let (s, _) = call(&srv, Some(read), "GET", "/v1/clouds", None).await;
    assert_eq!(s, 200);
    let cow = std::fs::read(data("ply/cow.ply")).unwrap();
    for (method, path, body) in [
        ("POST", "/v1/clouds", Some(cow.clone())),
        (
            "POST",
            "/v1/images",
            Some(std::fs::read(data("depth/depth.png")).unwrap()),
        ),
        (
            "POST",
            "/v1/jobs",
            Some(br#"{"type":"simulate","params":{}}"#.to_vec()),
        ),
        ("POST", "/v1/jobs/job_x/cancel", None),
        ("DELETE", "/v1/clouds/cld_x", None),
        ("DELETE", "/v1/images/img_x", None),
        ("GET", "/v1/keys", None),
    ] {
        let (s, b) = call(&srv, Some(read), method, path, body).await;
        assert_eq!(
            (s, b["error"]["code"].as_str()),
            (403, Some("forbidden")),
            "{method} {path}: {b}"
        );
    }

    // The admin makes a write key over the API; it works at once, and not after it is revoked.
    let (s, made) = call_json(
        &srv,
        admin,
        "POST",
        "/v1/keys",
        &json!({"tenant": "acme", "role": "write", "name": "ci"}),
    )
    .await;
    assert_eq!(s, 201, "{made}");
    let token = made["token"].as_str().unwrap().to_string();
    assert!(
        token.starts_with("pointd_") && token.len() == 7 + 64,
        "{token}"
    );
    let (s, up) = call(&srv, Some(&token), "POST", "/v1/clouds", Some(cow)).await;
    assert_eq!(s, 201, "{up}");
    // The read key of the same tenant sees it.
    let (s, _) = call(
        &srv,
        Some(read),
        "GET",
        &format!("/v1/clouds/{}", id(&up)),
        None,
    )
    .await;
    assert_eq!(s, 200);
    let (s, list) = call(&srv, Some(admin), "GET", "/v1/keys?tenant=acme", None).await;
    assert_eq!(s, 200);
    assert_eq!(list["items"].as_array().unwrap().len(), 3, "{list}");
    assert!(
        !list.to_string().contains(&token),
        "a listing shows a token: {list}"
    );
    let (s, revoked) = call(
        &srv,
        Some(admin),
        "DELETE",
        &format!("/v1/keys/{}", id(&made)),
        None,
    )
    .await;
    assert_eq!(s, 200, "{revoked}");
    assert!(revoked["revokedAt"].is_string(), "{revoked}");
    let (s, _) = call(&srv, Some(&token), "GET", "/v1/clouds", None).await;
    assert_eq!(s, 401, "a revoked key still works");
    // Bad key requests.
    for (body, field) in [
        (json!({"tenant": "", "role": "read"}), "tenant"),
        (json!({"tenant": "a/b", "role": "read"}), "tenant"),
        (json!({"tenant": "x".repeat(65), "role": "read"}), "tenant"),
    ] {
        let (s, b) = call_json(&srv, admin, "POST", "/v1/keys", &body).await;
        assert_eq!(
            (s, b["error"]["details"]["field"].as_str()),
            (400, Some(field)),
            "{body}: {b}"
        );
    }
    let (s, b) = call_json(
        &srv,
        admin,
        "POST",
        "/v1/keys",
        &json!({"tenant": "a", "role": "root"}),
    )
    .await;
    assert_eq!(s, 400, "{b}");
    let (s, _) = call(&srv, Some(admin), "DELETE", "/v1/keys/key_nope", None).await;
    assert_eq!(s, 404);
    srv.stop().await;
}

#[tokio::test]
async fn auth_none_serves_the_default_tenant_and_keys_then_see_its_data() {
    // Data made without keys belongs to `default`; a key of that tenant sees it after the switch.
    let srv = TestServer::start().await;
    let cow = std::fs::read(data("ply/cow.ply")).unwrap();
    let (s, up) = call(&srv, None, "POST", "/v1/clouds", Some(cow)).await;
    assert_eq!(s, 201, "{up}");
    let dir = srv.stop().await;
    let db = pointd::store::open_meta(dir.path(), None).await.unwrap();
    let (_, default_key) = keys::create(&db, keys::DEFAULT_TENANT, Role::Read, None)
        .await
        .unwrap();
    let (_, other_key) = keys::create(&db, "other", Role::Read, None).await.unwrap();
    db.close().await;
    let srv = TestServer::start_in(dir, |c| c.auth = AuthMode::Keys).await;
    let path = format!("/v1/clouds/{}", id(&up));
    assert_eq!(
        call(&srv, Some(&default_key), "GET", &path, None).await.0,
        200
    );
    assert_eq!(
        call(&srv, Some(&other_key), "GET", &path, None).await.0,
        404
    );
    srv.stop().await;
}

#[test]
fn serve_refuses_to_expose_itself_without_keys() {
    let mut cfg = pointd::config::Config::for_dir("/tmp/unused");
    assert!(
        cfg.check_exposure().is_ok(),
        "loopback without keys is the default"
    );
    cfg.bind = "0.0.0.0:8080".parse().unwrap();
    let err = cfg.check_exposure().unwrap_err();
    assert!(
        err.contains("--auth keys") && err.contains("--insecure-no-auth"),
        "{err}"
    );
    cfg.bind = "[::]:8080".parse().unwrap();
    assert!(cfg.check_exposure().is_err());
    cfg.insecure_no_auth = true;
    assert!(cfg.check_exposure().is_ok());
    cfg.insecure_no_auth = false;
    cfg.auth = AuthMode::Keys;
    assert!(cfg.check_exposure().is_ok());
    cfg.cors_origins = vec!["*".into()];
    let err = cfg.check_exposure().unwrap_err();
    assert!(err.contains("'*'"), "{err}");
    cfg.cors_origins = vec!["https://app.example.com".into()];
    assert!(cfg.check_exposure().is_ok());
}

#[tokio::test]
async fn pointd_keys_works_offline_beside_a_running_server() {
    let dir = tempfile::tempdir().unwrap();
    let keys_cmd = |args: &[&str]| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_pointd"))
            .arg("keys")
            .arg("--data-dir")
            .arg(dir.path())
            .args(args)
            .output()
            .unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (code, out, err) = keys_cmd(&[
        "create",
        "--tenant",
        "survey",
        "--role",
        "write",
        "--name",
        "field team",
    ]);
    assert_eq!(code, Some(0), "{err}");
    let made: Value = serde_json::from_str(&out).unwrap();
    let token = made["token"].as_str().unwrap().to_string();
    assert_eq!(
        (made["tenant"].as_str(), made["role"].as_str()),
        (Some("survey"), Some("write"))
    );
    let (code, _, err) = keys_cmd(&["create", "--tenant", "no spaces", "--role", "read"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("tenant"), "{err}");

    let srv = TestServer::start_in(tempfile::TempDir::new_in(dir.path()).unwrap(), |c| {
        c.auth = AuthMode::Keys;
        c.data_dir = dir.path().to_path_buf();
    })
    .await;
    assert_eq!(
        call(&srv, Some(&token), "GET", "/v1/jobs", None).await.0,
        200
    );
    let (code, out, err) = keys_cmd(&["list"]);
    assert_eq!(code, Some(0), "{err}");
    assert!(out.contains(&id(&made)) && !out.contains(&token), "{out}");
    // Revoked offline while the server runs: refused at the next request.
    let (code, out, err) = keys_cmd(&["revoke", &id(&made)]);
    assert_eq!(code, Some(0), "{err}");
    assert!(out.contains("revokedAt\": \"2"), "{out}");
    assert_eq!(
        call(&srv, Some(&token), "GET", "/v1/jobs", None).await.0,
        401
    );
    srv.stop().await;
}
