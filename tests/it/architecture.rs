//! Layering rules: `src/algo/**` stays pure (no tokio, sqlx, axum, store, http or io), SQL only in `store/`.

use std::path::{Path, PathBuf};

fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).expect("dir").flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(rust_files(&p));
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
    out
}

fn src(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src").join(rel)
}

#[test]
fn algo_imports_only_math() {
    let banned = [
        "tokio",
        "sqlx",
        "axum",
        "crate::store",
        "crate::http",
        "crate::io",
        "crate::worker",
        "crate::jobs",
        "std::fs",
        "std::net",
    ];
    let files = rust_files(&src("algo"));
    assert!(files.len() >= 2);
    for f in files {
        let text = std::fs::read_to_string(&f).expect("read");
        for line in text.lines() {
            let code = line.split("//").next().unwrap_or("");
            for b in banned {
                let used = code.contains(&format!("{b}::"))
                    || code.contains(&format!("use {b}"))
                    || code.contains(&format!("{b} ")) && code.contains("use ");
                assert!(!used, "{} uses `{b}`: {line}", f.display());
            }
        }
    }
}

#[test]
fn sql_lives_only_in_store() {
    for f in rust_files(&src("")) {
        if f.starts_with(src("store")) {
            continue;
        }
        let text = std::fs::read_to_string(&f).expect("read");
        for needle in ["sqlx::query", "query_as(", "query_scalar("] {
            assert!(
                !text.contains(needle),
                "{} runs SQL ({needle}); move it to store/",
                f.display()
            );
        }
    }
}

#[test]
fn every_module_starts_with_a_doc_line() {
    for f in rust_files(&src("")) {
        let text = std::fs::read_to_string(&f).expect("read");
        assert!(
            text.trim_start().starts_with("//!"),
            "{} lacks a leading //! line",
            f.display()
        );
    }
}

#[test]
fn http_does_not_import_worker() {
    // Handlers reach the scheduler only through `http::Dispatch`, and decode or encode clouds
    // through `codec`, which the worker shares.
    let files = rust_files(&src("http"));
    assert!(files.len() >= 2);
    for f in files {
        let text = std::fs::read_to_string(&f).expect("read");
        for line in text.lines() {
            let code = line.split("//").next().unwrap_or("");
            assert!(
                !code.contains("crate::worker") && !code.contains("worker::"),
                "{} imports the worker: {line}",
                f.display()
            );
        }
    }
}

#[test]
fn error_codes_are_spelled_only_in_the_code_table() {
    for f in rust_files(&src("")) {
        if f == src("code.rs") {
            continue;
        }
        let text = std::fs::read_to_string(&f).expect("read");
        for c in pointd::code::Code::ALL {
            // `canceled` is also a job status, spelled as such in the store.
            if *c == pointd::code::Code::Canceled {
                continue;
            }
            let literal = format!("\"{}\"", c.name());
            assert!(
                !text.contains(&literal),
                "{} spells the error code {literal}; use `Code::{c:?}`",
                f.display()
            );
        }
    }
}

/// `[lib] test = false` in Cargo.toml keeps `cargo test` from compiling the library a second time
/// for unit tests; a `#[cfg(test)]` module in `src/` would then silently never run.
#[test]
fn unit_tests_live_in_tests_it_not_in_src() {
    let files = rust_files(&src(""));
    assert!(files.len() > 10);
    for f in files {
        let text = std::fs::read_to_string(&f).expect("read");
        assert!(
            !text.contains("#[cfg(test)]") && !text.contains("#[test]"),
            "{} holds a unit test; put it in tests/it (the library is built without its tests)",
            f.display()
        );
    }
    let manifest =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("Cargo.toml"))
            .expect("Cargo.toml");
    assert!(
        manifest.contains("[lib]\ntest = false"),
        "Cargo.toml must keep [lib] test = false"
    );
}
