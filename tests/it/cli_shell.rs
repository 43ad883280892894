//! The shell side of the `pointd` binary: completion scripts, help texts that point to each job
//! kind's params page, and the client's default server matching `pointd serve`'s default bind.

fn pointd(args: &[&str]) -> String {
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_pointd"))
        .args(args)
        .env_remove("POINTD_URL")
        .env_remove("POINTD_BIND")
        .output()
        .expect("run pointd");
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).expect("utf-8")
}

#[test]
fn completions_are_generated_for_bash_zsh_and_fish() {
    let bash = pointd(&["completions", "bash"]);
    assert!(
        bash.contains("_pointd()") && bash.contains("client"),
        "{bash}"
    );
    // The script parses: bash -n reads it without running it.
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("pointd.bash");
    std::fs::write(&file, &bash).expect("write");
    let check = std::process::Command::new("bash")
        .arg("-n")
        .arg(&file)
        .output()
        .expect("bash");
    assert!(
        check.status.success(),
        "{}",
        String::from_utf8_lossy(&check.stderr)
    );
    let zsh = pointd(&["completions", "zsh"]);
    assert!(zsh.starts_with("#compdef pointd"), "{zsh}");
    let fish = pointd(&["completions", "fish"]);
    assert!(
        fish.contains("complete -c pointd") && fish.contains("upload"),
        "{fish}"
    );
    // Enumerated values complete too.
    assert!(fish.contains("json") && fish.contains("plain"), "{fish}");
}

/// `--help` of both job-file arguments names every kind and its params page, and every page exists.
#[test]
fn job_file_help_points_to_each_kinds_params_page() {
    for args in [&["run", "--help"][..], &["client", "job", "--help"][..]] {
        let help = pointd(args);
        assert!(help.contains("docs/jobs/<KIND>.md"), "{args:?}:\n{help}");
        for kind in pointd::jobs::KINDS {
            assert!(
                help.contains(kind),
                "{args:?} does not name {kind}:\n{help}"
            );
        }
    }
    for kind in pointd::jobs::KINDS {
        let page =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("docs/jobs/{kind}.md"));
        assert!(page.is_file(), "{} missing", page.display());
    }
}

#[test]
fn the_client_default_server_is_where_serve_binds_by_default() {
    let serve = pointd(&["serve", "--help"]);
    let client = pointd(&["client", "--help"]);
    let default_of = |help: &str, flag: &str| -> String {
        let at = help
            .find(flag)
            .unwrap_or_else(|| panic!("{flag} in\n{help}"));
        let rest = &help[at..];
        let d = rest.find("[default: ").expect("default") + "[default: ".len();
        rest[d..d + rest[d..].find(']').expect("]")].to_string()
    };
    let bind = default_of(&serve, "--bind");
    assert_eq!(
        default_of(&client, "--server"),
        format!("http://{bind}"),
        "client --server default vs serve --bind default"
    );
    assert_eq!(
        pointd::cli::client::DEFAULT_SERVER,
        format!("http://{bind}")
    );
}

#[test]
fn output_into_a_closed_pipe_ends_quietly() {
    // `pointd openapi | head -c 1` and `pointd run … | head`: the reader is gone before the
    // output is written. The command must end as `cat` does (SIGPIPE), not panic in `println!`.
    use std::os::unix::process::ExitStatusExt;
    let dir = tempfile::tempdir().unwrap();
    let job = dir.path().join("job.json");
    std::fs::write(
        &job,
        r#"{"type": "downsample", "params": {"voxelSize": 0.5}}"#,
    )
    .unwrap();
    let input = crate::common::data("ply/airplane.ply");
    let runs: [Vec<std::ffi::OsString>; 2] = [
        vec!["openapi".into()],
        vec![
            "run".into(),
            "--job".into(),
            job.into_os_string(),
            "--input".into(),
            input.into_os_string(),
            "--quiet".into(),
        ],
    ];
    for args in runs {
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_pointd"))
            .args(&args)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        drop(child.stdout.take());
        let o = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert_eq!(
            o.status.signal(),
            Some(libc::SIGPIPE),
            "{args:?}: {:?} {err}",
            o.status
        );
    }
}
