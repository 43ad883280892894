//! The OpenAPI document as served and committed: utoipa's derive (`ApiDoc`), refined where its
//! macros cannot say it: one job-request schema per kind (from the kind registry), the links
//! between operations, the headers and media types responses carry, and the query parameters
//! whose empty value means absent.

use serde_json::{Map, Value, json};
use utoipa::OpenApi;

use super::ApiDoc;
use crate::jobs::{InputSpec, KindInfo, REGISTRY};

/// The media types job kinds give their artifacts (meshes, reports, images). A kind that adds
/// another must list it here; schemathesis's content-type check in CI fails until it does.
const ARTIFACT_MEDIA_TYPES: &[&str] = &[
    "application/x-ply",
    "model/obj",
    "model/gltf-binary",
    "application/octet-stream",
    "image/png",
    "text/csv",
];

/// The whole document.
pub fn document() -> Value {
    let mut doc = serde_json::to_value(ApiDoc::openapi()).unwrap_or_else(|_| json!({}));
    job_requests(&mut doc);
    if let Some(schemas) = doc.pointer_mut("/components/schemas") {
        drop_null_defaults(schemas);
    }
    links(&mut doc);
    response_headers(&mut doc);
    let cloud_types: Vec<&str> = super::clouds::FORMAT_PARAM_NAMES
        .iter()
        .filter_map(|n| crate::io::Format::parse(n))
        .map(|f| f.media_type())
        .collect();
    media_types(&mut doc, "/v1/clouds/{id}/data", &cloud_types);
    let image_types = [
        crate::io::image::ImageFormat::Png,
        crate::io::image::ImageFormat::Tiff,
        crate::io::image::ImageFormat::Pfm,
    ]
    .map(|f| f.media_type());
    media_types(&mut doc, "/v1/images/{id}/data", &image_types);
    media_types(
        &mut doc,
        "/v1/jobs/{id}/artifacts/{name}",
        ARTIFACT_MEDIA_TYPES,
    );
    empty_means_absent(&mut doc, "/v1/jobs", "get", &["status", "type"]);
    empty_means_absent(&mut doc, "/v1/clouds", "post", &["format"]);
    empty_means_absent(&mut doc, "/v1/clouds/{id}/data", "get", &["format"]);
    headers_not_null(&mut doc);
    security(&mut doc);
    doc
}

/// An optional request header is absent or has a value: it is never `null`, which utoipa makes
/// every `Option` header (schemathesis would then send the text `null` as a valid value).
fn headers_not_null(doc: &mut Value) {
    let Some(paths) = doc.get_mut("paths").and_then(Value::as_object_mut) else {
        return;
    };
    for op in paths.values_mut().filter_map(Value::as_object_mut) {
        for params in op
            .values_mut()
            .filter_map(|o| o.get_mut("parameters"))
            .filter_map(Value::as_array_mut)
        {
            for p in params.iter_mut().filter(|p| p["in"] == "header") {
                if let Some(types) = p["schema"]["type"].as_array() {
                    let kept: Vec<Value> = types.iter().filter(|t| *t != "null").cloned().collect();
                    if let [one] = kept.as_slice() {
                        p["schema"]["type"] = one.clone();
                    }
                }
            }
        }
    }
}

/// The bearer scheme of `--auth keys`, on every operation but the public ones, with the 401 each
/// can answer and the 403 of those a `read` key (or, for keys, a non-admin) may not use. An empty
/// requirement sits beside it, since `--auth none` (the embedded default) asks for no key.
fn security(doc: &mut Value) {
    if let Some(c) = doc
        .pointer_mut("/components")
        .and_then(Value::as_object_mut)
    {
        c.insert(
            "securitySchemes".into(),
            json!({"bearerKey": {
                "type": "http",
                "scheme": "bearer",
                "description": "An API key from `pointd keys create` or POST /v1/keys (with `--auth keys`).",
            }}),
        );
    }
    let Some(paths) = doc.get_mut("paths").and_then(Value::as_object_mut) else {
        return;
    };
    for (path, item) in paths.iter_mut() {
        if super::auth::is_public(path) {
            continue;
        }
        let Some(item) = item.as_object_mut() else {
            continue;
        };
        for (method, op) in item.iter_mut() {
            let Ok(m) = method.to_ascii_uppercase().parse::<axum::http::Method>() else {
                continue;
            };
            let Some(op) = op.as_object_mut() else {
                continue;
            };
            op.insert("security".into(), json!([{"bearerKey": []}, {}]));
            let Some(responses) = op.get_mut("responses").and_then(Value::as_object_mut) else {
                continue;
            };
            let error =
                json!({"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}});
            responses.entry("401").or_insert(json!({
                "description": "With --auth keys: no `Authorization: Bearer` key, or one that is not valid (unauthorized)",
                "content": error,
            }));
            if super::auth::required_role(&m, path) > crate::store::keys::Role::Read {
                responses.entry("403").or_insert(json!({
                    "description": "The key's role may not do this (forbidden)",
                    "content": error,
                }));
            }
        }
    }
}

/// The schema name of a kind's variant: `downsample`, `Job` → `DownsampleJob`.
fn variant_name(kind: &str, suffix: &str) -> String {
    let mut c = kind.chars();
    match c.next() {
        Some(first) => format!("{}{}{suffix}", first.to_ascii_uppercase(), c.as_str()),
        None => suffix.into(),
    }
}

/// `CreateJob` becomes a `oneOf` discriminated by `type`, one `<Kind>Job` per registry row: the
/// kind's `type` constant, its params schema and exactly the inputs it takes (required ones
/// required), so that a generated client checks a job of each kind at compile time. Pipeline
/// steps (`StepRequest`) get the same treatment over the kinds a step can be.
fn job_requests(doc: &mut Value) {
    let Some(schemas) = doc
        .pointer_mut("/components/schemas")
        .and_then(Value::as_object_mut)
    else {
        return;
    };
    let jobs = REGISTRY.iter().map(|k| {
        let (inputs, inputs_required) = inputs_schema(&k.inputs);
        let mut props = Map::new();
        props.insert("inputs".into(), inputs);
        props.insert(
            "name".into(),
            json!({
                "type": ["string", "null"],
                "description": "Optional label; result clouds are named after it.",
            }),
        );
        props.insert(
            "callback".into(),
            json!({
                "description": "A webhook: the job is POSTed to it on the chosen terminal states (docs/events.md).",
                "oneOf": [{"$ref": "#/components/schemas/CallbackRequest"}, {"type": "null"}],
            }),
        );
        (k, props, inputs_required.then_some("inputs"))
    });
    discriminated(
        schemas,
        "CreateJob",
        "Job",
        "A job request: `type` picks the kind, which fixes the inputs it takes and its params schema.",
        jobs,
    );
    let steps = REGISTRY
        .iter()
        .filter(|k| k.kind != "pipeline" && k.inputs == crate::jobs::ONE_CLOUD)
        .map(|k| {
            let mut props = Map::new();
            props.insert(
                "keep".into(),
                json!({
                    "type": "boolean",
                    "description": "Also store this step's output cloud (default false: only the last is stored).",
                }),
            );
            (k, props, None)
        });
    discriminated(
        schemas,
        "StepRequest",
        "Step",
        "One pipeline step: a kind that takes one cloud and makes one, with its params.",
        steps,
    );
    if let Some(steps) = schemas
        .get_mut("PipelineRequest")
        .and_then(|p| p.pointer_mut("/properties/steps"))
    {
        steps["minItems"] = json!(1);
        steps["maxItems"] = json!(crate::jobs::pipeline::MAX_STEPS);
    }
}

/// Adds `<Kind><suffix>` for each row (its `type` constant, its params, and `props`, with the
/// named property required) and makes `union` the `oneOf` of them, discriminated by `type`.
fn discriminated<'a>(
    schemas: &mut Map<String, Value>,
    union: &str,
    suffix: &str,
    description: &str,
    rows: impl Iterator<Item = (&'a KindInfo, Map<String, Value>, Option<&'static str>)>,
) {
    let mut variants = Vec::new();
    let mut mapping = Map::new();
    for (k, mut props, required_prop) in rows {
        let name = variant_name(k.kind, suffix);
        let reference = format!("#/components/schemas/{name}");
        props.insert("type".into(), json!({"type": "string", "enum": [k.kind]}));
        let params = (k.schema)();
        let mut required = vec![json!("type")];
        required.extend(required_prop.map(|p| json!(p)));
        let params_ref = json!({"$ref": format!("#/components/schemas/{params}")});
        // Params with a field of their own that has no default cannot be left out (or null).
        let params_schema = if schemas
            .get(&params)
            .and_then(|s| s.get("required"))
            .and_then(Value::as_array)
            .is_some_and(|r| !r.is_empty())
        {
            required.push(json!("params"));
            json!({
                "description": "Omitted fields take their defaults; the job echoes them filled in.",
                "allOf": [params_ref],
            })
        } else {
            json!({
                "description": "Omitted fields take their defaults; the job echoes them filled in. Null is the same as omitted.",
                "oneOf": [params_ref, {"type": "null"}],
            })
        };
        props.insert("params".into(), params_schema);
        schemas.insert(
            name,
            json!({
                "type": "object",
                "description": format!("`{}` (docs/jobs/{}.md).", k.kind, k.kind),
                "required": required,
                "properties": props,
                "additionalProperties": false,
            }),
        );
        mapping.insert(k.kind.to_string(), json!(reference));
        variants.push(json!({"$ref": reference}));
    }
    schemas.insert(
        union.into(),
        json!({
            "description": description,
            "oneOf": variants,
            "discriminator": {"propertyName": "type", "mapping": mapping},
        }),
    );
}

/// The inputs object a kind takes, and whether any of it is required.
fn inputs_schema(spec: &InputSpec) -> (Value, bool) {
    let id = |what: &str| json!({"type": "string", "description": format!("The id of {what}.")});
    let mut props = Map::new();
    let mut required = Vec::new();
    if spec.cloud {
        props.insert("cloud".into(), id("the cloud to process"));
        required.push(json!("cloud"));
    }
    if spec.reference {
        props.insert("reference".into(), id("the reference cloud"));
        required.push(json!("reference"));
    }
    if spec.min_epochs > 0 {
        props.insert(
            "epochs".into(),
            json!({
                "type": "array",
                "items": {"type": "string"},
                "minItems": spec.min_epochs,
                "description": "Cloud ids of the survey epochs, in time order.",
            }),
        );
        required.push(json!("epochs"));
    }
    for (role, needed) in spec.images {
        props.insert((*role).into(), id(&format!("the {role} image")));
        if *needed {
            required.push(json!(role));
        }
    }
    let any = !required.is_empty();
    let mut schema = json!({"type": "object", "properties": props});
    if any {
        schema["required"] = Value::Array(required);
    }
    (schema, any)
}

/// OpenAPI links from each create operation to the operations that take the id it answers, so
/// that stateful clients (and schemathesis) can chain them.
fn links(doc: &mut Value) {
    let id = json!({"id": "$response.body#/id"});
    // (path, method, status, [(target operation, its parameter that takes the id)])
    type Targets = &'static [(&'static str, &'static str)];
    let table: &[(&str, &str, &str, Targets)] = &[
        (
            "/v1/clouds",
            "post",
            "201",
            &[
                ("getCloud", "id"),
                ("downloadCloud", "id"),
                ("deleteCloud", "id"),
                ("listJobs", "cloud"),
            ],
        ),
        (
            "/v1/images",
            "post",
            "201",
            &[
                ("getImage", "id"),
                ("downloadImage", "id"),
                ("deleteImage", "id"),
            ],
        ),
        (
            "/v1/jobs",
            "post",
            "202",
            &[
                ("getJob", "id"),
                ("cancelJob", "id"),
                ("deleteJob", "id"),
                ("getJobArtifact", "id"),
                ("listClouds", "sourceJob"),
            ],
        ),
    ];
    for (path, method, status, targets) in table {
        let pointer = format!(
            "/paths/{}/{method}/responses/{status}",
            path.replace('/', "~1")
        );
        let Some(response) = doc.pointer_mut(&pointer).and_then(Value::as_object_mut) else {
            continue;
        };
        let mut links = Map::new();
        for (operation, param) in *targets {
            let parameters = if *param == "id" {
                id.clone()
            } else {
                json!({ *param: "$response.body#/id" })
            };
            links.insert(
                (*operation).into(),
                json!({"operationId": operation, "parameters": parameters}),
            );
        }
        response.insert("links".into(), Value::Object(links));
    }
}

/// Marks query parameters whose empty value (`?status=`, as an HTML form sends an unset field) the
/// server takes as absent (`extract::empty_as_none`).
fn empty_means_absent(doc: &mut Value, path: &str, method: &str, names: &[&str]) {
    let pointer = format!("/paths/{}/{method}/parameters", path.replace('/', "~1"));
    let Some(params) = doc.pointer_mut(&pointer).and_then(Value::as_array_mut) else {
        return;
    };
    for p in params {
        if p["in"] == "query" && names.iter().any(|n| p["name"] == *n) {
            p["allowEmptyValue"] = json!(true);
        }
    }
}

/// Removes `"default": null` (utoipa writes it for every `Option` field): absent already means
/// null, and generators such as openapi-typescript read a default as "always present", which
/// would make every optional param required.
fn drop_null_defaults(v: &mut Value) {
    match v {
        Value::Object(m) => {
            if m.get("default") == Some(&Value::Null) {
                m.remove("default");
            }
            m.values_mut().for_each(drop_null_defaults);
        }
        Value::Array(a) => a.iter_mut().for_each(drop_null_defaults),
        _ => {}
    }
}

/// Declares the media types a download answers with (one per format), each with the schema the
/// derive gave its single `application/octet-stream` entry.
fn media_types(doc: &mut Value, path: &str, types: &[&str]) {
    let pointer = format!(
        "/paths/{}/get/responses/200/content",
        path.replace('/', "~1")
    );
    let Some(content) = doc.pointer_mut(&pointer).and_then(Value::as_object_mut) else {
        return;
    };
    let Some(entry) = content.values().next().cloned() else {
        return;
    };
    content.clear();
    for t in types {
        content.insert((*t).to_string(), entry.clone());
    }
}

/// Declares the headers every response carries (`X-Request-Id`, see `edge`) and the `Location`
/// of the creates, so generated clients can read them and schemathesis checks they are there.
fn response_headers(doc: &mut Value) {
    let Some(paths) = doc.get_mut("paths").and_then(Value::as_object_mut) else {
        return;
    };
    for (path, ops) in paths.iter_mut() {
        let Some(ops) = ops.as_object_mut() else {
            continue;
        };
        let creates = ["/v1/clouds", "/v1/images", "/v1/jobs"].contains(&path.as_str());
        for (method, op) in ops.iter_mut() {
            let Some(responses) = op.get_mut("responses").and_then(Value::as_object_mut) else {
                continue;
            };
            for (status, r) in responses.iter_mut() {
                let headers = r
                    .as_object_mut()
                    .map(|r| r.entry("headers").or_insert_with(|| json!({})));
                let Some(headers) = headers.and_then(Value::as_object_mut) else {
                    continue;
                };
                headers.insert(
                    "X-Request-Id".into(),
                    json!({
                        "description": "The client's X-Request-Id, or one the server made; its log line and a 5xx body quote it.",
                        "required": true,
                        "schema": {"type": "string"},
                    }),
                );
                if creates && method == "post" && (status == "201" || status == "202") {
                    headers.insert(
                        "Location".into(),
                        json!({
                            "description": "The path of the created resource.",
                            "required": true,
                            "schema": {"type": "string"},
                        }),
                    );
                }
            }
        }
    }
}
