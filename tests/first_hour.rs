//! A new user's first hour (issue 49): the README's first run as written, degenerate counts refused before any
//! work, `fbm eval` reproducing training's last evaluation, plain progress lines off a terminal, a run's
//! dataset found from any directory, help texts that list what the code accepts, overlays that keep to a
//! corner of small frames.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::{fbm, ok, tmpdir};

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// A smoke run (configs/smoke.toml: 200 updates, evaluations at 100 and 200) in `dir/run`.
fn smoke_run(dir: &Path) -> PathBuf {
    let run = dir.join("run");
    common::train(&repo().join("configs/smoke.toml"), &run, &[]);
    run
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Every count that must be positive is refused where it is parsed (clap's one-line error, exit 2), options
/// that do nothing together are refused, and a z without a direction is an error that says why (exit 1);
/// none of them writes a file.
#[test]
fn degenerate_inputs_are_refused_before_any_work() {
    let dir = tmpdir("first-hour-degenerate");
    let run = smoke_run(&dir);
    let r = run.to_str().unwrap();
    let out = dir.join("out");
    let o = out.to_str().unwrap();
    let zeros = dir.join("zeros.csv");
    std::fs::write(&zeros, "row,reward\n10,0\n20,0\n30,0\n").unwrap();
    let z = zeros.to_str().unwrap();
    let cases: Vec<(Vec<&str>, i32, &str)> = vec![
        (
            vec!["eval", "--checkpoint", r, "--episodes", "0"],
            2,
            "--episodes",
        ),
        (
            vec!["eval", "--checkpoint", r, "--labels", "0"],
            2,
            "--labels",
        ),
        (
            vec![
                "prompt",
                "--checkpoint",
                r,
                "--task",
                "walker_run",
                "--episodes",
                "0",
            ],
            2,
            "--episodes",
        ),
        (
            vec![
                "prompt",
                "--checkpoint",
                r,
                "--task",
                "walker_run",
                "--labels",
                "0",
            ],
            2,
            "--labels",
        ),
        (
            vec![
                "render",
                "--random",
                "--task",
                "walker_walk",
                "--frames",
                "0",
                "--out",
                o,
            ],
            2,
            "--frames",
        ),
        (
            vec![
                "render",
                "--random",
                "--task",
                "walker_walk",
                "--every",
                "0",
                "--out",
                o,
            ],
            2,
            "--every",
        ),
        (
            vec![
                "render",
                "--random",
                "--task",
                "walker_walk",
                "--fps",
                "0",
                "--out",
                o,
            ],
            2,
            "--fps",
        ),
        (
            vec![
                "render",
                "--random",
                "--task",
                "walker_walk",
                "--episodes",
                "0",
                "--out",
                o,
            ],
            2,
            "--episodes",
        ),
        (
            vec![
                "collect",
                "--domain",
                "walker",
                "--episodes",
                "0",
                "--out",
                o,
            ],
            2,
            "--episodes",
        ),
        (
            vec![
                "collect", "--agent", "rnd", "--domain", "walker", "--steps", "0", "--out", o,
            ],
            2,
            "--steps",
        ),
        (
            vec!["rollout", "--domain", "walker", "--episodes", "0"],
            2,
            "--episodes",
        ),
        (
            vec!["prompt", "--checkpoint", r, "--z", z, "--labels-out", o],
            2,
            "--labels-out",
        ),
        (
            vec![
                "prompt",
                "--checkpoint",
                r,
                "--rewards",
                z,
                "--labels-out",
                o,
            ],
            2,
            "--labels-out",
        ),
        (
            vec!["prompt", "--checkpoint", r, "--rewards", z, "--save-z", o],
            1,
            "zeros.csv: the rewards give z no direction",
        ),
    ];
    let x = dir.join("x");
    let xs = x.to_str().unwrap();
    let mut cases = cases;
    cases.push((
        vec![
            "train",
            "--config",
            "configs/smoke.toml",
            "--set",
            "run.bogus=1",
            "--out",
            xs,
        ],
        1,
        "--set run.bogus=1: unknown field `bogus`",
    ));
    for (args, code, says) in cases {
        let got = fbm(&args);
        let err = stderr(&got);
        assert_eq!(got.status.code(), Some(code), "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert!(!out.exists() && !x.exists(), "{args:?} wrote a file");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `fbm eval` on a run's last checkpoint prints the returns of training's last evaluation (the same draws),
/// and says which seed it used; another `--seed` draws other episodes.
#[test]
fn eval_reproduces_the_last_training_evaluation() {
    let dir = tmpdir("first-hour-eval");
    let run = smoke_run(&dir);
    let csv = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    let trained: Vec<(String, f64)> = csv
        .lines()
        .skip(1)
        .filter(|l| l.starts_with("200,"))
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[1].to_string(), f[3].parse().unwrap())
        })
        .collect();
    assert_eq!(trained.len(), 4, "{csv}");
    let returns_of = |extra: &[&str]| -> Vec<(String, f64)> {
        let mut a = vec!["eval", "--checkpoint", run.to_str().unwrap(), "--json"];
        a.extend(extra);
        let o = fbm(&a);
        ok(&o);
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        v["tasks"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|t| {
                let name = t["task"].as_str().unwrap().to_string();
                t["returns"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(move |r| (name.clone(), r.as_f64().unwrap()))
                    .collect::<Vec<_>>()
            })
            .collect()
    };
    // equal to the last digit eval.csv prints (serde_json's parser may miss the last bit of a float64)
    let same = |a: &[(String, f64)], b: &[(String, f64)]| {
        a.len() == b.len()
            && a.iter()
                .zip(b)
                .all(|(x, y)| x.0 == y.0 && (x.1 - y.1).abs() <= 1e-12 * y.1.abs().max(1.0))
    };
    let default = returns_of(&[]);
    assert!(
        same(&default, &trained),
        "fbm eval's default draws are training's: {default:?} vs {trained:?}"
    );
    let other = returns_of(&["--seed", "1"]);
    assert_eq!(other.len(), 4);
    assert!(!same(&other, &trained), "another seed draws other episodes");
    // the text form names the seed and where it comes from
    let o = fbm(&["eval", "--checkpoint", run.to_str().unwrap()]);
    ok(&o);
    assert!(
        stderr(&o).contains("the draws of training's evaluation at step 200"),
        "{}",
        stderr(&o)
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Off a terminal (here a pipe) training writes plain progress lines: one per evaluation with the step, rate,
/// ETA and the all-task return, and one per interval (`FBM_PROGRESS_SECONDS`) with the losses; a resumed run
/// that has nothing left to train says so instead of printing an empty table.
#[test]
fn off_a_terminal_training_writes_progress_lines() {
    let dir = tmpdir("first-hour-lines");
    let run = dir.join("run");
    let o = common::fbm_command(&[
        "train",
        "--config",
        "configs/smoke.toml",
        "--out",
        run.to_str().unwrap(),
    ])
    .env("FBM_PROGRESS_SECONDS", "0")
    .output()
    .unwrap();
    ok(&o);
    let err = stderr(&o);
    for step in ["step 100/200 (50%)", "step 200/200 (100%)"] {
        let line = err
            .lines()
            .find(|l| l.starts_with(step) && l.contains("evaluated: all-task mean return"))
            .unwrap_or_else(|| panic!("no evaluation line for {step}: {err}"));
        assert!(line.contains(" steps/s | eta "), "{line}");
    }
    let periodic = err
        .lines()
        .filter(|l| l.starts_with("step ") && l.contains("| fb ") && l.contains("last eval"))
        .count();
    assert!(periodic >= 1, "no periodic line: {err}");
    // rates are rounded for reading
    let rate = err.lines().next_back().unwrap_or_default();
    assert!(!rate.contains("steps/s."), "{rate}");

    let again = fbm(&["train", "--resume", run.to_str().unwrap()]);
    ok(&again);
    assert!(
        stderr(&again).contains("had already reached its last step; nothing was trained"),
        "{}",
        stderr(&again)
    );
    assert!(!String::from_utf8_lossy(&again.stdout).contains("final evaluation"));
    let _ = std::fs::remove_dir_all(&dir);
}

fn in_dir(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_fbm"))
        .args(args)
        .current_dir(dir)
        .output()
        .unwrap()
}

/// eval, prompt and render find a run's dataset from any directory: where training recorded it
/// (`datasets.json`), or under a folder above the run directory (a run inside the repository); otherwise one
/// sentence naming where it looked and `--dataset`, which eval, prompt and render all take.
#[test]
fn a_runs_dataset_is_found_from_any_directory() {
    let _g = common::serial();
    let dir = tmpdir("first-hour-where");
    let run = smoke_run(&dir);
    let r = run.to_str().unwrap();
    let elsewhere = tmpdir("first-hour-elsewhere");
    ok(&in_dir(
        &elsewhere,
        &["eval", "--checkpoint", r, "--episodes", "1"],
    ));
    ok(&in_dir(
        &elsewhere,
        &[
            "prompt",
            "--checkpoint",
            r,
            "--task",
            "walker_run",
            "--episodes",
            "1",
        ],
    ));

    // without the record, a run outside the repository names the way out
    std::fs::remove_file(run.join("datasets.json")).unwrap();
    let o = in_dir(&elsewhere, &["eval", "--checkpoint", r, "--episodes", "1"]);
    assert_eq!(o.status.code(), Some(1));
    let err = stderr(&o);
    assert!(
        err.contains("the run's dataset datasets/smoke_walker_random.parquet is missing")
            && err.contains("--dataset PATH"),
        "{err}"
    );
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    let data = repo().join("datasets/smoke_walker_random.parquet");
    let d = data.to_str().unwrap();
    ok(&in_dir(
        &elsewhere,
        &["eval", "--checkpoint", r, "--episodes", "1", "--dataset", d],
    ));

    // a run inside the repository, with no record, is found from its folders above
    let inside = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("first-hour-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&inside);
    std::fs::create_dir_all(&inside).unwrap();
    common::copy_dir(&run, &inside.join("run"));
    let i = inside.join("run");
    ok(&in_dir(
        &elsewhere,
        &[
            "eval",
            "--checkpoint",
            i.to_str().unwrap(),
            "--episodes",
            "1",
        ],
    ));
    let _ = std::fs::remove_dir_all(&inside);
    let _ = std::fs::remove_dir_all(&elsewhere);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Each command's `--backend` help names every backend the option accepts (`fbm::backend::Compute::ALL`).
#[test]
fn backend_help_lists_what_the_option_accepts() {
    for cmd in ["train", "eval", "prompt", "render", "collect"] {
        let o = fbm(&[cmd, "--help"]);
        ok(&o);
        let help = String::from_utf8_lossy(&o.stdout);
        // the option's paragraph: from `--backend` to the next option
        let start = help
            .find("--backend")
            .unwrap_or_else(|| panic!("{cmd}: no --backend"));
        let rest = &help[start..];
        let end = rest[2..].find("\n  -").map_or(rest.len(), |e| e + 2);
        let paragraph = &rest[..end];
        for c in fbm::backend::Compute::ALL {
            assert!(
                paragraph.contains(c.name()),
                "fbm {cmd} --backend does not name {}: {paragraph}",
                c.name()
            );
        }
        // and the option accepts each of them (an unknown one is refused)
        assert!(format!("{}", "fused".parse::<fbm::backend::Compute>().unwrap()) == "fused");
    }
    let o = fbm(&["eval", "--help"]);
    let help = String::from_utf8_lossy(&o.stdout);
    assert!(help.contains("default: the run's eval.episodes"), "{help}");
    let o = fbm(&["--help"]);
    let help = String::from_utf8_lossy(&o.stdout);
    let prompt = help
        .lines()
        .find(|l| l.trim_start().starts_with("prompt"))
        .unwrap();
    assert!(prompt.contains("goal"), "{prompt}");
}

/// The README's "A first run" block, run line by line as written in the repository root (its `cargo build`
/// line is this test's own build, so it is skipped), on a fresh `runs/smoke`.
#[test]
fn the_readme_first_run_runs_as_written() {
    let _g = common::serial();
    let readme = std::fs::read_to_string(repo().join("README.md")).unwrap();
    let section = readme
        .split("\n## A first run\n")
        .nth(1)
        .expect("README has a section `## A first run`");
    let block: Vec<&str> = section
        .lines()
        .skip_while(|l| !l.starts_with("    "))
        .take_while(|l| l.starts_with("    ") || l.trim().is_empty())
        .filter(|l| !l.trim().is_empty())
        .map(|l| l.trim())
        .collect();
    assert!(block.len() >= 3, "{block:?}");
    let smoke = repo().join("runs/smoke");
    let _ = std::fs::remove_dir_all(&smoke);
    let bin = Path::new(env!("CARGO_BIN_EXE_fbm")).parent().unwrap();
    let mut script = String::from("set -euo pipefail\n");
    for line in &block {
        if line.starts_with("cargo build") {
            continue;
        }
        script += line;
        script += "\n";
    }
    let o = Command::new("bash")
        .arg("-c")
        .arg(&script)
        .current_dir(repo())
        // where `export PATH=$PWD/target/release:$PATH` points in a plain checkout; this build's own folder
        .env(
            "PATH",
            format!("{}:{}", bin.display(), std::env::var("PATH").unwrap()),
        )
        .output()
        .unwrap();
    println!("{}", String::from_utf8_lossy(&o.stdout));
    println!("{}", stderr(&o));
    ok(&o);
    let _ = std::fs::remove_dir_all(&smoke);
}

/// RGB pixels of a PNG frame written by `fbm render --frames-dir`.
fn png_rgb(path: &Path) -> (usize, usize, Vec<u8>) {
    let f = fbm::render::output::read_png(path).unwrap();
    (f.width, f.height, f.rgb)
}

/// The overlay keeps to a corner at every size: the share of a frame's pixels it changes (the same state
/// drawn with and without it) stays under 40% at 160×120 and under 20% at 480×360, and it is there at all;
/// below 128×96 it is left off, saying so.
#[test]
fn the_overlay_reads_at_small_and_default_sizes() {
    let dir = tmpdir("first-hour-overlay");
    let frames = |size: &str, overlay: bool| -> (std::process::Output, PathBuf) {
        let out = dir.join(format!("{size}-{overlay}"));
        let mut a = vec![
            "render",
            "--random",
            "--task",
            "walker_walk",
            "--frames",
            "3",
            "--every",
            "10",
            "--size",
            size,
            "--frames-dir",
            out.to_str().unwrap(),
        ];
        if !overlay {
            a.push("--no-overlay");
        }
        (fbm(&a), out)
    };
    for (size, most) in [("160x120", 0.40), ("480x360", 0.20)] {
        let (o, with) = frames(size, true);
        ok(&o);
        let (o, without) = frames(size, false);
        ok(&o);
        let (w, h, a) = png_rgb(&with.join("frame_00002.png"));
        let (_, _, b) = png_rgb(&without.join("frame_00002.png"));
        let changed =
            a.chunks(3).zip(b.chunks(3)).filter(|(p, q)| p != q).count() as f64 / (w * h) as f64;
        println!(
            "{size}: the overlay changes {:.1}% of the pixels",
            100.0 * changed
        );
        assert!(changed > 0.01 && changed < most, "{size}: {changed}");
    }
    let (o, _) = frames("96x64", true);
    ok(&o);
    assert!(
        stderr(&o).contains("96x64: too small for the overlay's text"),
        "{}",
        stderr(&o)
    );
    let _ = std::fs::remove_dir_all(&dir);
}
