//! Every job kind in the registry is complete: a params schema in the spec, defaults that parse
//! and echo, a docs page, and reference or property tests; and the error-code tables of the spec
//! and the docs equal `Code::ALL`.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use pointd::code::Code;
use pointd::jobs::{JobSpec, KINDS, REGISTRY};
use serde_json::Value;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn spec() -> Value {
    serde_json::from_str(&pointd::http::openapi_json()).expect("spec json")
}

#[test]
fn registry_lists_every_kind_once() {
    let kinds: Vec<&str> = REGISTRY.iter().map(|k| k.kind).collect();
    assert_eq!(kinds, KINDS);
    assert_eq!(
        kinds.iter().collect::<BTreeSet<_>>().len(),
        kinds.len(),
        "{kinds:?}"
    );
}

#[test]
fn every_kind_is_complete() {
    let spec = spec();
    let schemas = spec["components"]["schemas"].as_object().expect("schemas");
    let main_rs = std::fs::read_to_string(root().join("tests/it/main.rs")).expect("main.rs");
    for k in REGISTRY {
        let schema = (k.schema)();
        assert!(
            schemas.contains_key(&schema),
            "{}: params schema {schema} is not in the spec",
            k.kind
        );
        // Defaults parse, and the normalised params echo: they parse back to the same job.
        let example: Value = serde_json::from_str(k.example).expect("example json");
        let job = JobSpec::parse(k.kind, &example)
            .unwrap_or_else(|e| panic!("{}: example {example} does not parse: {e}", k.kind));
        assert_eq!(job.kind(), k.kind);
        assert_eq!(job.inputs(), k.inputs, "{}", k.kind);
        let echoed = job.params_json();
        let again = JobSpec::parse(k.kind, &echoed)
            .unwrap_or_else(|e| panic!("{}: echoed params {echoed} do not parse: {e}", k.kind));
        assert_eq!(again, job, "{}", k.kind);
        assert_eq!(again.params_json(), echoed, "{}", k.kind);
        let page = root().join(format!("docs/jobs/{}.md", k.kind));
        assert!(
            page.is_file(),
            "{}: no docs page {}",
            k.kind,
            page.display()
        );
        // Its tests: listed modules that exist, that run, and among them an oracle (reference
        // fixtures or proptest) and the job type itself.
        let mut oracle = false;
        let mut named = false;
        for t in k.tests {
            let text = std::fs::read_to_string(root().join(format!("tests/it/{t}.rs")))
                .unwrap_or_else(|e| panic!("{}: test module {t}: {e}", k.kind));
            assert!(
                main_rs.lines().any(|l| l.trim() == format!("mod {t};")),
                "{}: tests/it/{t}.rs is not a module of tests/it/main.rs",
                k.kind
            );
            oracle |= text.contains("proptest!") || text.contains("reference(");
            named |= text.contains(&format!("\"{}\"", k.kind));
        }
        assert!(
            oracle,
            "{}: no reference or property test in {:?}",
            k.kind, k.tests
        );
        assert!(
            named,
            "{}: no test in {:?} runs the job type",
            k.kind, k.tests
        );
    }
}

#[test]
fn an_unknown_kind_names_the_known_ones() {
    let e = JobSpec::parse("nope", &Value::Null).expect_err("unknown kind");
    for k in KINDS {
        assert!(e.to_string().contains(k), "{e}");
    }
}

#[test]
fn the_spec_lists_exactly_the_codes() {
    let spec = spec();
    let listed: Vec<&str> = spec["components"]["schemas"]["Code"]["enum"]
        .as_array()
        .expect("Code enum in the spec")
        .iter()
        .map(|v| v.as_str().expect("code name"))
        .collect();
    let all: Vec<&str> = Code::ALL.iter().map(|c| c.name()).collect();
    assert_eq!(listed, all);
    assert_eq!(
        spec["components"]["schemas"]["ErrorDetail"]["properties"]["code"]["$ref"],
        "#/components/schemas/Code"
    );
}

/// The docs' error-code table (`| status | `code` | when |`) and the codes named in the paragraph
/// on failed jobs that follows it.
fn documented_codes(text: &str) -> (BTreeMap<String, u16>, BTreeSet<String>) {
    let mut table = BTreeMap::new();
    let mut job = BTreeSet::new();
    let mut in_job_paragraph = false;
    for line in text.lines() {
        let cells: Vec<&str> = line.split('|').map(str::trim).collect();
        if cells.len() >= 4
            && let Ok(status) = cells[1].parse::<u16>()
            && let Some(code) = cells[2].strip_prefix('`').and_then(|c| c.strip_suffix('`'))
        {
            let before = table.insert(code.to_string(), status);
            assert!(before.is_none(), "{code} is in the table twice");
            continue;
        }
        if line.starts_with("Failed jobs carry") {
            in_job_paragraph = true;
        } else if line.trim().is_empty() {
            in_job_paragraph = false;
        }
        if in_job_paragraph {
            for (i, part) in line.split('`').enumerate() {
                if i % 2 == 1 {
                    job.insert(part.to_string());
                }
            }
        }
    }
    (table, job)
}

#[test]
fn the_docs_table_lists_exactly_the_codes() {
    let api = root().join("docs/api.md");
    let path = if api.is_file() {
        api
    } else {
        root().join("README.md")
    };
    let text = std::fs::read_to_string(&path).expect("docs");
    let (table, job) = documented_codes(&text);
    let responses: BTreeMap<String, u16> = Code::ALL
        .iter()
        .filter_map(|c| c.http_status().map(|s| (c.name().to_string(), s)))
        .collect();
    assert_eq!(table, responses, "the table in {}", path.display());
    let job_only: BTreeSet<String> = Code::ALL
        .iter()
        .filter(|c| c.http_status().is_none())
        .map(|c| c.name().to_string())
        .collect();
    assert!(
        job_only.is_subset(&job),
        "{}: codes only failed jobs carry {job_only:?}, documented {job:?}",
        path.display()
    );
}
