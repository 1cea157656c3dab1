//! The command line: bad input ends in one clear error and a non-zero exit; the main job runs.

use crate::common;

use std::path::PathBuf;
use std::process::Output;

use common::fbm;

fn temp(name: &str, body: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("fbm-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(name);
    std::fs::write(&p, body).unwrap();
    p
}

fn assert_fails_with(out: &Output, needles: &[&str]) {
    assert!(
        !out.status.success(),
        "expected failure, got success: {}",
        String::from_utf8_lossy(&out.stdout)
    );
    let err = String::from_utf8_lossy(&out.stderr);
    for n in needles {
        assert!(err.contains(n), "stderr lacks '{n}': {err}");
    }
    assert!(
        out.stdout.is_empty(),
        "nothing may be printed on stdout on error"
    );
}

#[test]
fn replay_and_relabel_reject_bad_input() {
    let cases = [
        (
            "malformed.json",
            "{\"domain\": \"walker\", \"physics\": [1, 2",
            vec!["malformed.json", "not a valid input file"],
        ),
        (
            "unknown.json",
            "{\"domain\": \"hopper\", \"physics\": [], \"actions\": []}",
            vec!["unknown domain 'hopper'"],
        ),
        (
            "short.json",
            "{\"domain\": \"walker\", \"physics\": [0, 0, 0], \"actions\": [[0,0,0,0,0,0]]}",
            vec!["short.json", "must have 18 entries", "got 3"],
        ),
        (
            "badaction.json",
            &format!(
                "{{\"domain\": \"cheetah\", \"physics\": {:?}, \"actions\": [[0,0]]}}",
                vec![0.0; 18]
            ),
            vec!["badaction.json", "action 0", "6 entries"],
        ),
        (
            "extra.json",
            "{\"domain\": \"walker\", \"physics\": [], \"actions\": [], \"seed\": 1}",
            vec!["unknown field `seed`"],
        ),
    ];
    for (name, body, needles) in cases {
        let p = temp(name, body);
        assert_fails_with(
            &fbm(&["env", "replay", "--input", p.to_str().unwrap()]),
            &needles,
        );
    }
    let p = temp(
        "relabel_short.json",
        "{\"domain\": \"quadruped\", \"states\": [[0, 1]]}",
    );
    assert_fails_with(
        &fbm(&["env", "relabel", "--input", p.to_str().unwrap()]),
        &["state 0", "57 entries"],
    );
    let nan = format!(
        "{{\"domain\": \"walker\", \"states\": [[{}]]}}",
        ["0"; 18].join(",").replacen('0', "1e999", 1)
    );
    let p = temp("relabel_inf.json", &nan);
    assert_fails_with(
        &fbm(&["env", "relabel", "--input", p.to_str().unwrap()]),
        &["relabel_inf.json", "number out of range"],
    );
    assert_fails_with(
        &fbm(&["env", "relabel", "--input", "/nonexistent/x.json"]),
        &["cannot read /nonexistent/x.json"],
    );
}

/// Unix convention: a program whose reader has gone (`fbm ... | head`) is ended by SIGPIPE, silently; it
/// must not panic with "failed printing to stdout" (Rust's default ignores SIGPIPE).
#[cfg(unix)]
#[test]
fn a_closed_stdout_pipe_ends_the_process_quietly() {
    use std::os::fd::{FromRawFd, OwnedFd};
    use std::os::unix::process::ExitStatusExt;
    let mut fds = [0; 2];
    // SAFETY: pipe writes two new descriptors into fds; each is owned by exactly one OwnedFd below.
    assert_eq!(unsafe { libc::pipe(fds.as_mut_ptr()) }, 0);
    let (read_end, write_end) =
        unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) };
    drop(read_end);
    let out = common::fbm_command(&["env", "tasks"])
        .stdout(std::process::Stdio::from(write_end))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !stderr.contains("panicked"),
        "fbm panicked on a closed pipe: {stderr}"
    );
    assert_eq!(
        out.status.signal(),
        Some(libc::SIGPIPE),
        "{:?}, stderr: {stderr}",
        out.status
    );
    assert!(stderr.is_empty(), "stderr: {stderr}");
}

#[test]
fn bad_arguments_are_rejected() {
    let out = fbm(&["rollout", "--occlusion", "foggy"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown occlusion 'foggy'"));
    let out = fbm(&["rollout", "--dynamics", "mass=-1,damping=1"]);
    assert!(!out.status.success());
    let out = fbm(&["rollout", "--domain", "hopper"]);
    assert!(!out.status.success());
}

#[test]
fn help_documents_every_subcommand() {
    let out = fbm(&["--help"]);
    let help = String::from_utf8_lossy(&out.stdout);
    for s in ["rollout", "env", "bench"] {
        assert!(help.contains(s), "{help}");
    }
    let out = fbm(&["rollout", "--help"]);
    let help = String::from_utf8_lossy(&out.stdout);
    for a in [
        "--domain",
        "--episodes",
        "--seed",
        "--occlusion",
        "--dynamics",
        "--json",
    ] {
        assert!(help.contains(a), "{help}");
    }
}

#[test]
fn rollout_prints_a_return_table() {
    let out = fbm(&["rollout", "--domain", "walker", "--episodes", "2", "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rows = v["returns"].as_array().unwrap();
    assert_eq!(rows.len(), 4);
    for r in rows {
        let m = r["mean"].as_f64().unwrap();
        assert!((0.0..=1000.0).contains(&m));
    }
    assert_eq!(rows[0]["task"], "walker_stand");
}

/// `fbm bench fb --serve` speaks `benches/paired.py`'s protocol: `ready` after the warm-up, then one time
/// in milliseconds per `step` line, until its input ends; it serves exactly one step kind.
#[test]
fn bench_fb_serves_single_timed_steps() {
    use std::io::Write;
    let mut child = common::fbm_command(&[
        "bench",
        "fb",
        "--serve",
        "--methods",
        "hilp",
        "--backends",
        "fused",
        "--sizes",
        "small",
    ])
    .stdin(std::process::Stdio::piped())
    .stdout(std::process::Stdio::piped())
    .spawn()
    .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(b"step\nstep\nstep\n")
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 4, "{text}");
    assert_eq!(lines[0], "ready");
    for l in &lines[1..] {
        let ms: f64 = l.parse().unwrap_or_else(|_| panic!("not a time: {l}"));
        assert!(ms > 0.0 && ms < 60_000.0, "{ms}");
    }
    let out = fbm(&[
        "bench",
        "fb",
        "--serve",
        "--methods",
        "fb,hilp",
        "--backends",
        "fused",
        "--sizes",
        "small",
    ]);
    assert_fails_with(&out, &["--serve times one step"]);
}
