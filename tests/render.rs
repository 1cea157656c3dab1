//! `fbm render` and the renderer under it, against dm_control: frames of fixed physics states drawn by fbm
//! equal dm_control's `physics.render` of the same states and cameras (scripts/make_render_golden.py wrote
//! them, `MUJOCO_GL=egl`, on the GL implementation states.json names), frames change as an episode runs, the
//! GIF holds the frames and size asked for, and a machine without EGL gets one sentence and no file.

use crate::common;

use std::path::{Path, PathBuf};

use fbm::env::{Domain, Dynamics, Simulator};
use fbm::render::{Camera, Frame, Renderer, output};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/render")
}

/// Mean and largest absolute channel difference, and the share of pixels with any channel off by more than 16.
fn compare(a: &Frame, b: &Frame) -> (f64, u8, f64) {
    assert_eq!((a.width, a.height), (b.width, b.height));
    let diffs: Vec<u8> = a
        .rgb
        .iter()
        .zip(&b.rgb)
        .map(|(x, y)| x.abs_diff(*y))
        .collect();
    let mean = diffs.iter().map(|&d| d as f64).sum::<f64>() / diffs.len() as f64;
    let worst = diffs.iter().copied().max().unwrap_or(0);
    let off = diffs
        .chunks_exact(3)
        .filter(|p| p.iter().any(|&d| d > 16))
        .count();
    (mean, worst, off as f64 / (a.width * a.height) as f64)
}

#[test]
fn frames_match_dm_control_physics_render() {
    let text = std::fs::read_to_string(fixtures().join("states.json")).unwrap();
    let fx: serde_json::Value = serde_json::from_str(&text).unwrap();
    let (w, h) = (
        fx["width"].as_u64().unwrap() as usize,
        fx["height"].as_u64().unwrap() as usize,
    );
    let mut worst_mean: f64 = 0.0;
    let mut worst_off: f64 = 0.0;
    let mut worst_px = 0u8;
    let mut gl = String::new();
    let mut drawn: Vec<(String, Frame)> = Vec::new();
    for f in fx["frames"].as_array().unwrap() {
        let domain: Domain = f["domain"].as_str().unwrap().parse().unwrap();
        let physics: Vec<f64> = f["physics"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        let camera = match &f["camera"] {
            serde_json::Value::String(s) => Camera::Name(s.clone()),
            v => {
                assert_eq!(v.as_i64(), Some(-1));
                Camera::Free
            }
        };
        let mut sim = Simulator::new(domain, Dynamics::default()).unwrap();
        sim.set_state(&physics).unwrap();
        let mut r = Renderer::new(&sim, w, h, &camera).unwrap();
        gl = r.gl_renderer().to_string();
        let ours = r.render(&sim, None);
        let file = f["file"].as_str().unwrap();
        let golden = output::read_png(&fixtures().join(file)).unwrap();
        let (mean, worst, off) = compare(&ours, &golden);
        println!(
            "{file}: mean |Δ| {mean:.4}, worst {worst}, pixels off by > 16: {:.3}%",
            100.0 * off
        );
        worst_mean = worst_mean.max(mean);
        worst_off = worst_off.max(off);
        worst_px = worst_px.max(worst);
        drawn.push((file.to_string(), ours));
    }
    println!(
        "worst over {} frames: mean |Δ| {worst_mean:.4}, largest channel difference {worst_px}, pixels off \
         {:.3}% (fbm on {gl}; golden frames on {})",
        drawn.len(),
        100.0 * worst_off,
        fx["gl"]
    );
    if gl == fx["gl"].as_str().unwrap() {
        // the same GL implementation draws the same pixels as dm_control
        assert_eq!(
            worst_px, 0,
            "fbm and dm_control differ on the same GL implementation"
        );
    }
    // a different GL implementation rasterises edges and shadows a little differently; the same state and
    // camera still agree on all but a few pixels
    assert!(worst_mean < 1.0, "mean difference {worst_mean}");
    assert!(
        worst_off < 0.01,
        "{:.3}% of pixels differ",
        100.0 * worst_off
    );
    // and the comparison can fail: a frame of the other state of the same domain and camera is far off
    let find = |name: &str| &drawn.iter().find(|(f, _)| f == name).unwrap().1;
    let (mean, _, off) = compare(
        find("walker_reset_side.png"),
        find("walker_walked_side.png"),
    );
    assert!(
        mean > 3.0 * worst_mean.max(0.1) && off > 0.02,
        "a different state looks the same: mean {mean}, off {off}"
    );
}

#[test]
fn frames_change_as_the_episode_runs_and_the_gif_holds_what_was_asked() {
    let _g = common::serial();
    let dir = common::tmpdir("render_gif");
    let gif = dir.join("walk.gif");
    let frames = dir.join("frames");
    let o = common::fbm(&[
        "render",
        "--random",
        "--task",
        "walker_walk",
        "--frames",
        "6",
        "--every",
        "5",
        "--size",
        "96x64",
        "--fps",
        "20",
        "--out",
        gif.to_str().unwrap(),
        "--frames-dir",
        frames.to_str().unwrap(),
    ]);
    common::ok(&o);
    // the GIF: 6 frames of 96 × 64, 5/100 s each, looping
    let mut opts = gif::DecodeOptions::new();
    opts.set_color_output(gif::ColorOutput::RGBA);
    let mut dec = opts.read_info(std::fs::File::open(&gif).unwrap()).unwrap();
    assert_eq!((dec.width(), dec.height()), (96, 64));
    let mut n = 0;
    while let Some(f) = dec.read_next_frame().unwrap() {
        assert_eq!((f.width, f.height, f.delay), (96, 64, 5));
        n += 1;
    }
    assert_eq!(n, 6);
    // the PNG frames: the walker moves (and the overlay's step counter changes) from frame to frame
    let read = |i: usize| output::read_png(&frames.join(format!("frame_{i:05}.png"))).unwrap();
    for i in 1..6 {
        let (mean, _, _) = compare(&read(i - 1), &read(i));
        assert!(
            mean > 0.05,
            "frames {} and {i} are alike (mean |Δ| {mean})",
            i - 1
        );
    }
    assert!(!frames.join("frame_00006.png").exists());
}

#[test]
fn a_rendered_prompt_earns_what_an_unrendered_one_does() {
    // rendering only reads the simulation: the same prompt with and without --render has the same returns
    let _g = common::serial();
    let dir = common::tmpdir("render_prompt");
    let cfg = dir.join("smoke.toml");
    std::fs::write(&cfg, common::tiny_config(&dir, 40, 40)).unwrap();
    let run = dir.join("run");
    common::train(&cfg, &run, &[]);
    let plain = common::fbm(&[
        "prompt",
        "--checkpoint",
        run.to_str().unwrap(),
        "--task",
        "cheetah_run",
        "--episodes",
        "2",
        "--json",
    ]);
    common::ok(&plain);
    let gif = dir.join("p.gif");
    let states = dir.join("states.parquet");
    let drawn = common::fbm(&[
        "prompt",
        "--checkpoint",
        run.to_str().unwrap(),
        "--task",
        "cheetah_run",
        "--episodes",
        "2",
        "--json",
        "--render",
        gif.to_str().unwrap(),
        "--frames",
        "3",
        "--size",
        "64x48",
        "--states-out",
        states.to_str().unwrap(),
    ]);
    common::ok(&drawn);
    let json = |o: &std::process::Output| -> serde_json::Value {
        serde_json::from_slice(&o.stdout).unwrap()
    };
    assert_eq!(json(&plain)["tasks"], json(&drawn)["tasks"]);
    assert!(std::fs::metadata(&gif).unwrap().len() > 0);
    // the states: two whole episodes in the dataset layout, whose relabelled run rewards sum to the returns
    let ds = fbm::data::store::load(&states).unwrap();
    assert_eq!(ds.episodes(), 2);
    assert_eq!(ds.meta.domain, Domain::Cheetah);
    let run_returns = json(&plain)["tasks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["task"] == "cheetah_run")
        .unwrap()["returns"]
        .clone();
    let mut sim = Simulator::new(Domain::Cheetah, Dynamics::default()).unwrap();
    let k = Domain::Cheetah
        .task_names()
        .iter()
        .position(|t| *t == "run")
        .unwrap();
    for e in 0..2 {
        let rows = ds.episode(e);
        assert_eq!(rows.len(), 1001);
        let mut ret = 0.0;
        for r in rows.skip(1) {
            sim.set_state(ds.physics_row(r)).unwrap();
            ret += sim.reward(k);
        }
        let want = run_returns[e].as_f64().unwrap();
        assert!(
            (ret - want).abs() < 1e-6 * want.abs().max(1.0),
            "episode {e}: {ret} vs {want}"
        );
    }
}

#[test]
fn a_machine_without_egl_gets_one_sentence_and_no_file() {
    let dir = common::tmpdir("render_no_egl");
    let gif = dir.join("x.gif");
    let o = common::fbm_command(&[
        "render",
        "--random",
        "--task",
        "walker_walk",
        "--frames",
        "2",
        "--out",
        gif.to_str().unwrap(),
    ])
    .env("FBM_EGL_LIBRARY", "/nonexistent/libEGL.so.1")
    .output()
    .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("apt-get install libegl1"), "{err}");
    assert!(!gif.exists());
    assert!(
        std::fs::read_dir(&dir).unwrap().next().is_none(),
        "a partial file was left"
    );
}

#[test]
fn bad_render_arguments_are_one_sentence() {
    let dir = common::tmpdir("render_bad");
    let gif = dir.join("x.gif");
    for (args, says) in [
        (
            vec!["--random", "--task", "walker_walk", "--camera", "front"],
            "no camera named 'front'",
        ),
        (
            vec!["--random", "--task", "walker_walk", "--camera", "7"],
            "the model has 2 cameras",
        ),
        (vec!["--random"], "--random needs --task"),
        (
            vec!["--replay", "/nonexistent/d.parquet", "--episode", "0"],
            "/nonexistent/d.parquet",
        ),
    ] {
        let mut a = vec!["render"];
        a.extend(args.iter().copied());
        a.extend(["--frames", "1", "--out", gif.to_str().unwrap()]);
        let o = common::fbm(&a);
        assert_eq!(o.status.code(), Some(1), "{a:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(says), "{a:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{err}");
        assert!(!gif.exists());
    }
}
