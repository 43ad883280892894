//! Browser clients: CORS preflights and actual requests against a live server (`--cors-origin`),
//! and `X-Request-Id` on every response, in the request's log line and in 5xx bodies.

use std::process::Stdio;

use reqwest::Method;
use serde_json::{Value, json};

use crate::cli_recovery::{free_port, wait_healthy};
use crate::common::*;

const APP: &str = "http://localhost:5173";

async fn request(
    srv: &TestServer,
    method: Method,
    path: &str,
    headers: &[(&str, &str)],
) -> reqwest::Response {
    let mut req = client().request(method, srv.url(path));
    for (k, v) in headers {
        req = req.header(*k, *v);
    }
    req.send().await.expect("request")
}

fn header<'a>(r: &'a reqwest::Response, name: &str) -> &'a str {
    r.headers()
        .get(name)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
}

fn list(value: &str) -> Vec<String> {
    value
        .split(',')
        .map(|s| s.trim().to_ascii_lowercase())
        .collect()
}

#[tokio::test]
async fn preflights_from_an_allowed_origin_are_answered() {
    let srv = TestServer::start_with(|c| {
        c.cors_origins = vec![APP.into(), "https://app.example.com".into()]
    })
    .await;
    for (method, path, req_headers) in [
        ("POST", "/v1/jobs", "content-type"),
        ("POST", "/v1/clouds", "content-type,x-request-id"),
        ("DELETE", "/v1/clouds/cld_x", ""),
        ("GET", "/v1/jobs/job_x", "x-request-id"),
    ] {
        let mut h = vec![("Origin", APP), ("Access-Control-Request-Method", method)];
        if !req_headers.is_empty() {
            h.push(("Access-Control-Request-Headers", req_headers));
        }
        let r = request(&srv, Method::OPTIONS, path, &h).await;
        assert!(r.status().is_success(), "{method} {path}: {}", r.status());
        assert_eq!(header(&r, "access-control-allow-origin"), APP);
        let methods = list(header(&r, "access-control-allow-methods"));
        for m in ["get", "post", "delete"] {
            assert!(methods.contains(&m.to_string()), "{methods:?}");
        }
        let allowed = list(header(&r, "access-control-allow-headers"));
        for h in req_headers.split(',').filter(|h| !h.is_empty()) {
            assert!(allowed.contains(&h.to_string()), "{h} not in {allowed:?}");
        }
        assert!(!header(&r, "access-control-max-age").is_empty());
        assert!(header(&r, "x-request-id").starts_with("req_"));
    }
    // Another origin gets no permission.
    let r = request(
        &srv,
        Method::OPTIONS,
        "/v1/jobs",
        &[
            ("Origin", "https://evil.example.com"),
            ("Access-Control-Request-Method", "POST"),
        ],
    )
    .await;
    assert!(r.headers().get("access-control-allow-origin").is_none());
}

#[tokio::test]
async fn browsers_may_read_location_and_the_pointd_headers() {
    let srv = TestServer::start_with(|c| c.cors_origins = vec![APP.into()]).await;
    let r = client()
        .post(srv.url("/v1/jobs"))
        .header("Origin", APP)
        .json(&json!({"type": "simulate", "params": {"count": 100}}))
        .send()
        .await
        .expect("post");
    assert_eq!(r.status(), 202);
    assert_eq!(header(&r, "access-control-allow-origin"), APP);
    assert!(header(&r, "location").starts_with("/v1/jobs/"));
    let exposed = list(header(&r, "access-control-expose-headers"));
    for h in [
        "location",
        "x-request-id",
        "x-pointd-dropped-fields",
        "x-pointd-dropped-points",
        "retry-after",
    ] {
        assert!(exposed.contains(&h.to_string()), "{h} not in {exposed:?}");
    }
    // Errors carry the CORS headers too, so a page can read why it was refused.
    let r = request(&srv, Method::GET, "/v1/clouds/cld_nope", &[("Origin", APP)]).await;
    assert_eq!(r.status(), 404);
    assert_eq!(header(&r, "access-control-allow-origin"), APP);
}

#[tokio::test]
async fn any_origin_with_a_star_and_none_without_the_flag() {
    let srv = TestServer::start_with(|c| c.cors_origins = vec!["*".into()]).await;
    let r = request(
        &srv,
        Method::OPTIONS,
        "/v1/clouds",
        &[
            ("Origin", "https://anywhere.example"),
            ("Access-Control-Request-Method", "POST"),
        ],
    )
    .await;
    assert!(r.status().is_success());
    assert_eq!(header(&r, "access-control-allow-origin"), "*");

    let srv = TestServer::start().await;
    let r = request(
        &srv,
        Method::OPTIONS,
        "/v1/clouds",
        &[("Origin", APP), ("Access-Control-Request-Method", "POST")],
    )
    .await;
    assert!(r.headers().get("access-control-allow-origin").is_none());
    // Without CORS, OPTIONS is a method the route does not take.
    assert_eq!(r.status(), 405);
    let body: Value = r.json().await.expect("json");
    assert_eq!(body["error"]["code"], "method_not_allowed");
}

#[tokio::test]
async fn malformed_origins_stop_the_server_at_start() {
    for origins in [
        vec!["localhost:5173"],
        vec!["http://localhost:5173/"],
        vec!["https://app.example.com/path"],
        vec!["*", APP],
    ] {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut cfg = pointd::config::Config::for_dir(dir.path());
        cfg.cors_origins = origins.iter().map(|s| s.to_string()).collect();
        let err = pointd::app::start(cfg).await.err().expect("refused");
        assert!(
            err.to_string().contains("--cors-origin"),
            "{origins:?}: {err}"
        );
    }
}

#[tokio::test]
async fn every_response_carries_a_request_id() {
    let srv = TestServer::start().await;
    // Echoed when the client sends a usable one, on success and on every kind of refusal.
    for (method, path) in [
        (Method::GET, "/v1/health"),
        (Method::GET, "/v1/clouds?limit=0"),
        (Method::GET, "/v1/nowhere"),
        (Method::PUT, "/v1/jobs"),
        (Method::GET, "/docs/"),
    ] {
        let r = request(
            &srv,
            method.clone(),
            path,
            &[("X-Request-Id", "trace-42.a")],
        )
        .await;
        assert_eq!(header(&r, "x-request-id"), "trace-42.a", "{method} {path}");
    }
    // Made when absent, and new for each request.
    let a = request(&srv, Method::GET, "/v1/health", &[]).await;
    let b = request(&srv, Method::GET, "/v1/health", &[]).await;
    let (a, b) = (header(&a, "x-request-id"), header(&b, "x-request-id"));
    assert!(a.starts_with("req_") && b.starts_with("req_"), "{a} {b}");
    assert_ne!(a, b);
    // Replaced when it would be unsafe to log or too long.
    let long = "x".repeat(200);
    for bad in [long.as_str(), "two words"] {
        let r = request(&srv, Method::GET, "/v1/health", &[("X-Request-Id", bad)]).await;
        assert!(header(&r, "x-request-id").starts_with("req_"), "{bad}");
    }
}

/// A 5xx body quotes the request id, and the server's log line for that request carries it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_5xx_quotes_the_request_id_that_the_log_line_carries() {
    use sqlx::Connection;
    let dir = tempfile::tempdir().expect("tempdir");
    let port = free_port();
    let log = dir.path().join("server.log");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_pointd"))
        .args([
            "serve",
            "--bind",
            &format!("127.0.0.1:{port}"),
            "--data-dir",
        ])
        .arg(dir.path().join("data"))
        .env("POINTD_LOG", "info")
        .env("NO_COLOR", "1")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).expect("log file"))
        .spawn()
        .expect("spawn pointd");
    let base = format!("http://127.0.0.1:{port}");
    wait_healthy(&base).await;
    // A real fault, not a mock: the image table disappears under the running server.
    let db = dir.path().join("data/pointd.db");
    let mut conn = sqlx::SqliteConnection::connect(&format!("sqlite://{}", db.display()))
        .await
        .expect("open db");
    sqlx::query("alter table image rename to image_gone")
        .execute(&mut conn)
        .await
        .expect("rename");
    let r = client()
        .get(format!("{base}/v1/images"))
        .header("X-Request-Id", "quote-me-7")
        .send()
        .await
        .expect("get");
    assert_eq!(r.status(), 500);
    assert_eq!(header(&r, "x-request-id"), "quote-me-7");
    let body: Value = r.json().await.expect("json");
    assert_eq!(body["error"]["code"], "internal");
    assert_eq!(body["error"]["requestId"], "quote-me-7", "{body}");
    assert!(
        !body.to_string().contains("image_gone"),
        "internals leaked: {body}"
    );
    let _ = child.kill();
    let _ = child.wait();
    let text = std::fs::read_to_string(&log).expect("log");
    let lines: Vec<&str> = text.lines().filter(|l| l.contains("quote-me-7")).collect();
    assert!(
        lines.iter().any(|l| l.contains("status=500")),
        "no answered line with the id: {text}"
    );
    // The cause is logged under the same id.
    assert!(lines.iter().any(|l| l.contains("ERROR")), "{text}");
}
