//! The committed `openapi/openapi.json` must match what the code generates (`pointd openapi`), and
//! the document must say what generated clients need: unique operation ids, one schema per job
//! kind, links, the bounds the server enforces.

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

fn spec() -> serde_json::Value {
    serde_json::from_str(&pointd::http::openapi_json()).expect("json")
}

#[test]
fn operation_ids_are_unique_and_every_response_is_described() {
    let spec = spec();
    let mut ids = std::collections::BTreeSet::new();
    for (path, ops) in spec["paths"].as_object().expect("paths") {
        for (method, op) in ops.as_object().expect("ops") {
            let id = op["operationId"].as_str().expect("operationId");
            assert!(
                ids.insert(id.to_string()),
                "{method} {path}: duplicate {id}"
            );
            for (status, r) in op["responses"].as_object().expect("responses") {
                assert!(
                    r["description"].as_str().is_some_and(|d| !d.is_empty()),
                    "{method} {path} {status} has no description"
                );
            }
        }
    }
}

#[test]
fn job_requests_are_one_schema_per_kind_discriminated_by_type() {
    let spec = spec();
    let schemas = &spec["components"]["schemas"];
    let kinds: Vec<&str> = schemas["JobType"]["enum"]
        .as_array()
        .expect("JobType enum")
        .iter()
        .map(|v| v.as_str().expect("str"))
        .collect();
    assert_eq!(kinds, pointd::jobs::KINDS);
    assert_eq!(
        schemas["JobRecord"]["properties"]["type"]["$ref"],
        "#/components/schemas/JobType"
    );
    assert_eq!(
        schemas["JobRecord"]["properties"]["status"]["$ref"],
        "#/components/schemas/JobStatus"
    );
    let create = &schemas["CreateJob"];
    assert_eq!(create["discriminator"]["propertyName"], "type");
    let mapping = create["discriminator"]["mapping"]
        .as_object()
        .expect("mapping");
    assert_eq!(mapping.len(), kinds.len());
    for info in pointd::jobs::REGISTRY {
        let reference = mapping[info.kind].as_str().expect("mapped");
        let name = reference.rsplit('/').next().expect("name");
        let variant = &schemas[name];
        assert_eq!(variant["properties"]["type"]["enum"][0], info.kind);
        let params = variant["properties"]["params"].to_string();
        assert!(params.contains(&(info.schema)()), "{name}: {params}");
        // Exactly the inputs the kind takes are allowed, the ones it needs required.
        let inputs = &variant["properties"]["inputs"];
        assert_eq!(
            inputs["properties"].get("cloud").is_some(),
            info.inputs.cloud,
            "{name}"
        );
        assert_eq!(
            inputs["properties"].get("reference").is_some(),
            info.inputs.reference,
            "{name}"
        );
        for (role, needed) in info.inputs.images {
            let required = inputs["required"].as_array().cloned().unwrap_or_default();
            assert_eq!(
                required.contains(&serde_json::json!(role)),
                *needed,
                "{name} {role}"
            );
        }
        assert_eq!(variant["additionalProperties"], false);
    }
}

#[test]
fn creates_link_to_the_operations_that_take_their_ids() {
    let spec = spec();
    let ids: std::collections::BTreeSet<String> = spec["paths"]
        .as_object()
        .expect("paths")
        .values()
        .flat_map(|ops| ops.as_object().expect("ops").values())
        .map(|op| op["operationId"].as_str().expect("id").to_string())
        .collect();
    for (path, status, wanted) in [
        (
            "/v1/clouds",
            "201",
            &["getCloud", "downloadCloud", "deleteCloud"][..],
        ),
        (
            "/v1/images",
            "201",
            &["getImage", "downloadImage", "deleteImage"][..],
        ),
        (
            "/v1/jobs",
            "202",
            &["getJob", "cancelJob", "getJobArtifact"][..],
        ),
    ] {
        let links = &spec["paths"][path]["post"]["responses"][status]["links"];
        for op in wanted {
            assert_eq!(links[op]["operationId"], *op, "POST {path}: {links}");
            assert_eq!(links[op]["parameters"]["id"], "$response.body#/id");
        }
        for link in links.as_object().expect("links").values() {
            let target = link["operationId"].as_str().expect("target");
            assert!(
                ids.contains(target),
                "POST {path} links to unknown {target}"
            );
        }
    }
}

#[test]
fn every_list_limit_declares_the_bounds_the_server_enforces() {
    let spec = spec();
    for path in ["/v1/clouds", "/v1/images", "/v1/jobs"] {
        let params = spec["paths"][path]["get"]["parameters"]
            .as_array()
            .expect("params");
        let limit = params.iter().find(|p| p["name"] == "limit").expect("limit");
        assert_eq!(limit["schema"]["minimum"], 1, "{path}");
        assert_eq!(limit["schema"]["maximum"], 1000, "{path}");
    }
}

#[test]
fn the_typescript_fixture_posts_every_kind() {
    let fixture =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/contract/ts/good.ts");
    let text = std::fs::read_to_string(fixture).expect("good.ts");
    for kind in pointd::jobs::KINDS {
        assert!(
            text.contains(&format!("type: \"{kind}\"")),
            "tests/contract/ts/good.ts has no {kind} job"
        );
    }
}

#[test]
fn format_names_in_the_spec_are_the_ones_the_server_parses() {
    use pointd::http::clouds::FORMAT_PARAM_NAMES;
    for name in FORMAT_PARAM_NAMES {
        assert!(pointd::io::Format::parse(name).is_some(), "{name}");
    }
    for name in pointd::io::FORMAT_NAMES.split(", ") {
        assert!(FORMAT_PARAM_NAMES.contains(&name), "{name} is missing");
    }
}
