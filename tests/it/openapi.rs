//! The committed `openapi/openapi.json` must match what the code generates (`pointd openapi`).

#[test]
fn committed_spec_matches_the_code() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi/openapi.json");
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    let generated = pointd::http::openapi_json();
    if committed.trim() != generated.trim() {
        if std::env::var_os("POINTD_BLESS").is_some() {
            std::fs::write(&path, generated + "\n").expect("write spec");
            return;
        }
        panic!(
            "openapi/openapi.json is stale: run `cargo run -- openapi > openapi/openapi.json` (or POINTD_BLESS=1 cargo test openapi)"
        );
    }
}

#[test]
fn every_route_documents_its_errors() {
    let spec: serde_json::Value =
        serde_json::from_str(&pointd::http::openapi_json()).expect("json");
    let paths = spec["paths"].as_object().expect("paths");
    assert!(paths.len() >= 8, "{}", paths.len());
    for (path, ops) in paths {
        for (method, op) in ops.as_object().expect("ops") {
            let responses = op["responses"].as_object().expect("responses");
            if path != "/v1/health" {
                assert!(
                    responses.keys().any(|k| k.starts_with('4')),
                    "{method} {path} documents no 4xx"
                );
            }
        }
    }
}
