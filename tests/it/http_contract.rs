//! The API keeps its OpenAPI contract at the edges: every refusal (extractors, router fallbacks,
//! body limits) has the JSON error shape, and every bound the spec declares is enforced.

use serde_json::{Value, json};

use crate::common::{TestServer, client, get_json, post_json};

/// Sends `method path` with an optional raw body; returns status, headers and the JSON body (which
/// must parse: that is the point of these tests).
async fn send(
    srv: &TestServer,
    method: &str,
    path: &str,
    body: Option<Vec<u8>>,
) -> (u16, reqwest::header::HeaderMap, Value) {
    let method = reqwest::Method::from_bytes(method.as_bytes()).expect("method");
    let mut req = client().request(method, srv.url(path));
    if let Some(b) = body {
        req = req.body(b);
    }
    let r = req.send().await.expect("request");
    let status = r.status().as_u16();
    let headers = r.headers().clone();
    let ct = headers
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    let text = r.text().await.expect("body");
    assert!(
        ct.starts_with("application/json"),
        "{path}: {status} with content-type `{ct}`: {text}"
    );
    let body: Value = serde_json::from_str(&text).expect("json");
    (status, headers, body)
}

#[tokio::test]
async fn every_rejection_has_the_json_error_shape() {
    let srv = TestServer::start().await;
    // (method, path, status, code, details.field)
    let cases: &[(&str, &str, u16, &str, Option<&str>)] = &[
        (
            "GET",
            "/v1/clouds?uploaded=null",
            400,
            "invalid_params",
            Some("uploaded"),
        ),
        (
            "GET",
            "/v1/clouds?limit=abc",
            400,
            "invalid_params",
            Some("limit"),
        ),
        (
            "GET",
            "/v1/clouds?limit=-1",
            400,
            "invalid_params",
            Some("limit"),
        ),
        (
            "GET",
            "/v1/jobs/job_x?wait=null",
            400,
            "invalid_params",
            Some("wait"),
        ),
        (
            "GET",
            "/v1/jobs/job_x?wait=-1",
            400,
            "invalid_params",
            Some("wait"),
        ),
        (
            "GET",
            "/v1/jobs?status=bogus",
            400,
            "invalid_params",
            Some("status"),
        ),
        (
            "GET",
            "/v1/jobs?type=downsampel",
            400,
            "invalid_params",
            Some("type"),
        ),
        (
            "GET",
            "/v1/images?limit=99999999999",
            400,
            "invalid_params",
            Some("limit"),
        ),
        (
            "GET",
            "/v1/images?limit=1001",
            400,
            "invalid_params",
            Some("limit"),
        ),
        (
            "GET",
            "/v1/images?limit=0",
            400,
            "invalid_params",
            Some("limit"),
        ),
        (
            "GET",
            "/v1/jobs?limit=5000",
            400,
            "invalid_params",
            Some("limit"),
        ),
        ("GET", "/v1/nothing/here", 404, "not_found", None),
        ("GET", "/v2/clouds", 404, "not_found", None),
        // Percent-encoded invalid UTF-8 in an id names no resource.
        ("GET", "/v1/clouds/%FF%FE", 404, "not_found", None),
        ("PUT", "/v1/jobs", 405, "method_not_allowed", None),
        (
            "DELETE",
            "/v1/jobs/job_x/cancel",
            405,
            "method_not_allowed",
            None,
        ),
        ("PATCH", "/v1/clouds/abc", 405, "method_not_allowed", None),
        ("POST", "/v1/health", 405, "method_not_allowed", None),
    ];
    for &(method, path, status, code, field) in cases {
        let (got, headers, body) = send(&srv, method, path, None).await;
        assert_eq!(got, status, "{method} {path}: {body}");
        assert_eq!(body["error"]["code"], code, "{method} {path}: {body}");
        assert!(body["error"]["message"].is_string(), "{body}");
        if let Some(f) = field {
            assert_eq!(
                body["error"]["details"]["field"], f,
                "{method} {path}: {body}"
            );
        }
        if status == 405 {
            let allow = headers.get("allow").expect("Allow on a 405");
            assert!(!allow.is_empty(), "{method} {path}");
        }
    }
}

#[tokio::test]
async fn job_bodies_are_refused_in_the_json_shape() {
    let srv = TestServer::start().await;
    let (status, _, body) = send(&srv, "POST", "/v1/jobs", Some(b"{".to_vec())).await;
    assert_eq!(status, 400, "{body}");
    assert_eq!(body["error"]["code"], "invalid_json");
    assert_eq!(body["error"]["details"]["line"], 1);
    // Over the JSON body limit: 413 in the same shape, before the body is parsed.
    let big = vec![b' '; 3 << 20];
    let (status, _, body) = send(&srv, "POST", "/v1/jobs", Some(big)).await;
    assert_eq!(status, 413, "{body}");
    assert_eq!(body["error"]["code"], "payload_too_large");
    // Inputs are an object of ids: serde alone would read the struct from an array too.
    let (status, body) = post_json(
        &srv,
        "/v1/jobs",
        &json!({"type": "simulate", "inputs": [null, null]}),
    )
    .await;
    assert_eq!(status, 400, "{body}");
    assert_eq!(body["error"]["code"], "invalid_json");
    // An unknown top-level field is not a job request.
    let (status, body) = post_json(&srv, "/v1/jobs", &json!({"type": "filter", "typo": 1})).await;
    assert_eq!(status, 400, "{body}");
    assert_eq!(body["error"]["code"], "invalid_json");
}

#[tokio::test]
async fn empty_filters_are_absent_and_limits_are_the_declared_range() {
    let srv = TestServer::start().await;
    for path in [
        "/v1/jobs?status=",
        "/v1/jobs?type=",
        "/v1/jobs?status=&type=&limit=1000",
        "/v1/jobs?status=queued&type=downsample&limit=1",
        "/v1/clouds?limit=1",
        "/v1/clouds?limit=1000&uploaded=true",
        "/v1/images?limit=1000",
    ] {
        let page = get_json(&srv, path).await;
        assert!(page["items"].is_array(), "{path}: {page}");
    }
}

/// Every numeric bound a params schema declares is enforced: for each kind and each bounded
/// field, the registry's example params with that field just outside its range are refused with
/// 400 naming the field (schemathesis's negative phase checks the same at random in CI). A field
/// of another method than the example's may be refused as misplaced instead, which also names it.
#[tokio::test]
async fn the_server_enforces_every_params_bound_the_spec_declares() {
    let srv = TestServer::start().await;
    let spec: Value = serde_json::from_str(&pointd::http::openapi_json()).expect("spec");
    let schemas = &spec["components"]["schemas"];
    let mut checked = 0;
    for info in pointd::jobs::REGISTRY {
        let props = &schemas[(info.schema)()]["properties"];
        let Some(props) = props.as_object() else {
            continue;
        };
        for (field, s) in props {
            let outside = [
                s["minimum"].as_f64().map(|m| m - 1.0),
                s["exclusiveMinimum"].as_f64(),
                s["maximum"].as_f64().map(|m| m + 1.0),
            ];
            for bad in outside.into_iter().flatten() {
                let integer = s["type"] == "integer" || s["type"][0] == "integer";
                if integer && bad < 0.0 {
                    continue; // the type alone refuses it
                }
                let mut params: Value = serde_json::from_str(info.example).expect("example");
                params[field] = if integer {
                    json!(bad as i64)
                } else {
                    json!(bad)
                };
                let job = json!({"type": info.kind, "params": params});
                let (status, body) = post_json(&srv, "/v1/jobs", &job).await;
                assert_eq!(status, 400, "{job} → {body}");
                let named = body["error"]["details"]["field"] == field.as_str()
                    || body["error"]["message"]
                        .as_str()
                        .unwrap_or("")
                        .contains(field.as_str());
                assert!(named, "{job} → {body}");
                checked += 1;
            }
        }
    }
    assert!(checked >= 20, "only {checked} bounds checked");
}
