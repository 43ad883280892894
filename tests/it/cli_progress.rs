//! Progress on stderr: `pointd run`'s bar under a pseudo-terminal, plain lines and JSON lines in a
//! log, and `--quiet`, with the summary on stdout and the exit codes as they were; and the same bar
//! for `pointd client job --wait`.

use std::path::{Path, PathBuf};
use std::time::Duration;

use expectrl::Expect;
use serde_json::Value;

use crate::common::*;

/// A features job on the street scene: it has several stages (reading, neighbourhoods, the
/// covariances, writing).
fn features_job(dir: &Path) -> PathBuf {
    let job = dir.join("job.json");
    std::fs::write(
        &job,
        r#"{"type":"features","params":{"radius":0.5,"maxNn":30}}"#,
    )
    .expect("job");
    job
}

/// Runs `pointd run` with the features job, stdout and stderr piped, and `extra` flags.
fn run_features(dir: &Path, extra: &[&str]) -> std::process::Output {
    let job = features_job(dir);
    let input = data("scenes/street_a.ply");
    let out = dir.join("out.ply");
    let mut args: Vec<&std::ffi::OsStr> = vec![
        "--job".as_ref(),
        job.as_os_str(),
        "--input".as_ref(),
        input.as_os_str(),
        "--output".as_ref(),
        out.as_os_str(),
    ];
    args.extend(extra.iter().map(|a| std::ffi::OsStr::new(*a)));
    pointd_run(&args)
}

/// The stages the features job goes through, in order, as `pointd run` reports them.
const STAGES: [&str; 4] = [
    "reading street_a.ply",
    "neighbourhoods",
    "writing out.ply",
    "finished",
];

/// Asserts that `seen` holds `STAGES` in order (other stages may come between).
fn assert_stages_in_order(seen: &[String]) {
    let mut at = 0;
    for want in STAGES {
        let i = seen[at..]
            .iter()
            .position(|s| s == want)
            .unwrap_or_else(|| panic!("stage {want} missing after {at} in {seen:?}"));
        at += i + 1;
    }
    assert_eq!(
        seen.last().map(String::as_str),
        Some("finished"),
        "{seen:?}"
    );
}

/// Runs `cmd` on a pseudo-terminal (stdout and stderr both), asserts it exits 0, and returns all
/// it wrote, escape sequences included.
fn run_in_pty(mut cmd: std::process::Command) -> String {
    cmd.env("TERM", "xterm-256color");
    let mut session = expectrl::Session::spawn(cmd).expect("spawn under a pty");
    session.set_expect_timeout(Some(Duration::from_secs(300)));
    let captured = session.expect(expectrl::Eof).expect("output until EOF");
    let text = String::from_utf8_lossy(captured.as_bytes()).into_owned();
    let status = session.get_process().wait().expect("exit status");
    assert!(
        matches!(status, expectrl::process::unix::WaitStatus::Exited(_, 0)),
        "{status:?}\n{text}"
    );
    text
}

#[test]
fn pointd_run_draws_a_bar_on_a_terminal_and_leaves_a_clean_last_line() {
    let dir = tempfile::tempdir().expect("tempdir");
    let job = features_job(dir.path());
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_pointd"));
    cmd.arg("run")
        .arg("--job")
        .arg(&job)
        .arg("--input")
        .arg(data("scenes/street_a.ply"))
        .arg("--output")
        .arg(dir.path().join("out.ply"))
        .arg("--summary")
        .arg(dir.path().join("summary.json"));
    let text = run_in_pty(cmd);
    // The bar redraws in place: carriage returns and erase-line sequences.
    assert!(text.contains("\x1b[2K"), "no bar drawn:\n{text:?}");
    // Each finished stage is printed above the bar with its duration.
    for stage in &STAGES[..3] {
        assert!(
            text.contains(&format!("  {stage} (")),
            "stage {stage} missing:\n{text:?}"
        );
    }
    // After the bar's last erase, only the closing line is left, and nothing of the bar.
    let tail = &text[text.rfind("\x1b[2K").expect("erase") + "\x1b[2K".len()..];
    let tail = tail.trim_end_matches(['\r', '\n']);
    assert!(
        tail.starts_with("finished in ") && tail.ends_with('s'),
        "last line {tail:?}"
    );
    assert!(!tail.contains(['\x1b', '\r', '\n', '[', '=']), "{tail:?}");
    let summary: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("summary.json")).expect("summary"),
    )
    .expect("summary json");
    assert!(summary["inputPoints"].as_u64().is_some(), "{summary}");
}

#[test]
fn pointd_run_prints_plain_lines_when_stderr_is_not_a_terminal() {
    let dir = tempfile::tempdir().expect("tempdir");
    let r = run_features(dir.path(), &[]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let stderr = String::from_utf8(r.stderr).expect("utf-8");
    // `[  0.3s] neighbourhoods 0%`: the elapsed time, the stage and the percentage.
    let stages: Vec<String> = stderr
        .lines()
        .map(|l| {
            let (time, rest) = l
                .strip_prefix('[')
                .and_then(|l| l.split_once("] "))
                .unwrap_or_else(|| panic!("not a progress line: {l:?}"));
            let secs = time.trim().strip_suffix('s').expect("seconds");
            assert!(secs.parse::<f64>().is_ok(), "{l:?}");
            let (stage, pct) = rest.rsplit_once(' ').expect("percentage");
            let pct: f64 = pct.strip_suffix('%').expect("%").parse().expect("number");
            assert!((0.0..=100.0).contains(&pct), "{l:?}");
            stage.to_string()
        })
        .collect();
    assert_stages_in_order(&stages);
    // The summary on stdout is unchanged: one JSON document.
    let summary: Value = serde_json::from_slice(&r.stdout).expect("summary json");
    assert!(summary["inputPoints"].as_u64().is_some(), "{summary}");
}

#[test]
fn pointd_run_progress_json_prints_one_object_per_line() {
    let dir = tempfile::tempdir().expect("tempdir");
    let r = run_features(dir.path(), &["--progress", "json"]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let mut last_ms = 0;
    let mut stages = Vec::new();
    for line in String::from_utf8(r.stderr).expect("utf-8").lines() {
        let v: Value =
            serde_json::from_str(line).unwrap_or_else(|e| panic!("{line:?} is not JSON: {e}"));
        let f = v["fraction"].as_f64().expect("fraction");
        assert!((0.0..=1.0).contains(&f), "{line}");
        let ms = v["elapsedMs"].as_u64().expect("elapsedMs");
        assert!(ms >= last_ms, "elapsedMs went back: {line}");
        last_ms = ms;
        stages.push(v["stage"].as_str().expect("stage").to_string());
        assert_eq!(v.as_object().map(|o| o.len()), Some(3), "{line}");
    }
    assert_stages_in_order(&stages);
    serde_json::from_slice::<Value>(&r.stdout).expect("summary json");
}

#[test]
fn pointd_run_quiet_prints_only_errors() {
    let dir = tempfile::tempdir().expect("tempdir");
    let r = run_features(dir.path(), &["--quiet", "--progress", "bar"]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(
        r.stderr.is_empty(),
        "{}",
        String::from_utf8_lossy(&r.stderr)
    );
    serde_json::from_slice::<Value>(&r.stdout).expect("summary json");
    // An error still shows, alone, with its exit code.
    let r = pointd_run(&[
        "--quiet".as_ref(),
        "--job".as_ref(),
        features_job(dir.path()).as_os_str(),
        "--input".as_ref(),
        dir.path().join("missing.ply").as_os_str(),
    ]);
    assert_eq!(r.status.code(), Some(3));
    let stderr = String::from_utf8(r.stderr).expect("utf-8");
    assert_eq!(stderr.lines().count(), 1, "{stderr}");
    let e: Value = serde_json::from_str(&stderr).expect("error json");
    assert_eq!(e["error"]["code"], "not_found", "{e}");
}

/// A run that stops after progress began keeps its exit code, and its error is the last stderr
/// line, after the progress lines.
#[test]
fn pointd_run_progress_lines_end_with_the_error_of_a_failed_run() {
    let dir = tempfile::tempdir().expect("tempdir");
    let junk = truncated_ply(dir.path());
    let r = pointd_run(&[
        "--job".as_ref(),
        features_job(dir.path()).as_os_str(),
        "--input".as_ref(),
        junk.as_os_str(),
        "--progress".as_ref(),
        "plain".as_ref(),
    ]);
    assert_eq!(r.status.code(), Some(3));
    let stderr = String::from_utf8(r.stderr).expect("utf-8");
    let lines: Vec<&str> = stderr.lines().collect();
    assert!(lines[0].contains("reading junk.ply"), "{stderr}");
    let e: Value = serde_json::from_str(lines.last().unwrap_or(&"")).expect("error json");
    assert_eq!(e["error"]["code"], "malformed_cloud", "{stderr}");
}

/// `pointd client job --wait` on a terminal draws the same bar, from the long-polled job.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn client_job_wait_draws_the_bar_on_a_terminal() {
    let srv = TestServer::start().await;
    let dir = tempfile::tempdir().expect("tempdir");
    let job = features_job(dir.path());
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_pointd"));
    cmd.args(["client", "--server", &srv.base, "job"])
        .arg(&job)
        .arg("--input")
        .arg(data("scenes/street_a.ply"))
        .arg("--wait");
    let text = tokio::task::spawn_blocking(move || run_in_pty(cmd))
        .await
        .expect("pty session");
    assert!(text.contains("\x1b[2K"), "no bar drawn:\n{text:?}");
    assert!(text.contains("  uploading street_a.ply ("), "{text:?}");
    assert!(text.contains("finished in "), "{text:?}");
    // The job record follows the bar, on the terminal's stdout.
    let record = &text[text.rfind("finished in ").expect("finished")..];
    assert!(record.contains("\"status\": \"succeeded\""), "{record:?}");
    srv.stop().await;
}
