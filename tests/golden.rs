//! Parity with dm_control 1.0.50 on MuJoCo 3.17.0: fixtures written by `scripts/make_golden.py`.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::process::Command;

use fbm::env::{Domain, Dynamics, ResetSampler, Simulator};
use serde_json::Value;

fn fixture(domain: Domain) -> Value {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join(format!("tests/fixtures/golden_{}.json", domain.name()));
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

fn f64s(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

/// 1e-6 absolute, or relative for values above 1 in magnitude.
fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * b.abs().max(1.0)
}

fn assert_close(what: &str, got: &[f64], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(close(*g, *w, tol), "{what}[{i}]: fbm {g} vs dm_control {w}");
    }
}

/// Hands out the draws dm_control's task made, in order.
struct Replayed {
    uniform: VecDeque<f64>,
    normal: VecDeque<f64>,
}

impl ResetSampler for Replayed {
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        let x = self
            .uniform
            .pop_front()
            .expect("fbm drew more uniforms than dm_control");
        assert!(lo <= x && x < hi, "recorded draw {x} outside [{lo}, {hi})");
        x
    }
    fn normal(&mut self) -> f64 {
        self.normal
            .pop_front()
            .expect("fbm drew more normals than dm_control")
    }
}

fn obs_as_f64(sim: &Simulator) -> Vec<f64> {
    sim.observation().iter().map(|&x| x as f64).collect()
}

/// Fixture observations are float32 values written as float64; compare them as float32.
fn want_obs(v: &Value) -> Vec<f64> {
    f64s(v).into_iter().map(|x| x as f32 as f64).collect()
}

fn reset_parity(domain: Domain) {
    let g = fixture(domain);
    let mut sim = Simulator::new(domain, Dynamics::default()).unwrap();
    for r in g["resets"].as_array().unwrap() {
        let mut draws = Replayed {
            uniform: f64s(&r["uniform"]).into(),
            normal: f64s(&r["normal"]).into(),
        };
        sim.reset(&mut draws).unwrap();
        assert!(
            draws.uniform.is_empty() && draws.normal.is_empty(),
            "fbm used fewer draws than dm_control"
        );
        let seed = &r["seed"];
        assert_close(
            &format!("{domain} reset seed {seed} physics"),
            &sim.state(),
            &f64s(&r["physics"]),
            1e-9,
        );
        assert_close(
            &format!("{domain} reset seed {seed} observation"),
            &obs_as_f64(&sim),
            &want_obs(&r["observation"]),
            1e-6,
        );
    }
}

fn replay_parity(domain: Domain) {
    let g = fixture(domain);
    let mut sim = Simulator::new(domain, Dynamics::default()).unwrap();
    let tasks = domain.task_names();
    for (k, rep) in g["replays"].as_array().unwrap().iter().enumerate() {
        sim.set_state(&f64s(&rep["physics"])).unwrap();
        let actions = rep["actions"].as_array().unwrap();
        assert!(actions.len() >= 50);
        for (t, (a, want)) in actions
            .iter()
            .zip(rep["steps"].as_array().unwrap())
            .enumerate()
        {
            let a: Vec<f32> = f64s(a).into_iter().map(|x| x as f32).collect();
            sim.step(&a).unwrap();
            let what = format!("{domain} replay {k} step {t}");
            assert_close(
                &format!("{what} physics"),
                &sim.state(),
                &f64s(&want["physics"]),
                1e-6,
            );
            assert_close(
                &format!("{what} observation"),
                &obs_as_f64(&sim),
                &want_obs(&want["observation"]),
                1e-6,
            );
            let want_r: Vec<f64> = tasks
                .iter()
                .map(|n| want["rewards"][n].as_f64().unwrap())
                .collect();
            assert_close(&format!("{what} rewards"), &sim.rewards(), &want_r, 1e-6);
        }
    }
}

fn relabel_parity(domain: Domain) {
    let g = fixture(domain);
    let mut sim = Simulator::new(domain, Dynamics::default()).unwrap();
    let rl = &g["relabel"];
    let states = rl["states"].as_array().unwrap();
    assert!(states.len() >= 20);
    for (i, s) in states.iter().enumerate() {
        sim.set_state(&f64s(s)).unwrap();
        for (n, r) in domain.task_names().iter().zip(sim.rewards()) {
            let want = rl["rewards"][i][n].as_f64().unwrap();
            assert!(
                (r - want).abs() <= 1e-9,
                "{domain} relabel state {i} task {n}: fbm {r} vs dm_control {want}"
            );
        }
        assert_close(
            &format!("{domain} relabel {i} observation"),
            &obs_as_f64(&sim),
            &want_obs(&rl["observations"][i]),
            1e-6,
        );
    }
}

#[test]
fn walker_matches_dm_control() {
    reset_parity(Domain::Walker);
    replay_parity(Domain::Walker);
    relabel_parity(Domain::Walker);
}

#[test]
fn cheetah_matches_dm_control() {
    reset_parity(Domain::Cheetah);
    replay_parity(Domain::Cheetah);
    relabel_parity(Domain::Cheetah);
}

#[test]
fn quadruped_matches_dm_control() {
    reset_parity(Domain::Quadruped);
    replay_parity(Domain::Quadruped);
    relabel_parity(Domain::Quadruped);
}

/// The user-facing harness gives the same numbers as the library: `fbm env replay` and `fbm env relabel`.
#[test]
fn cli_replay_and_relabel_match_dm_control() {
    let exe = env!("CARGO_BIN_EXE_fbm");
    let dir = std::env::temp_dir().join(format!("fbm-golden-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for domain in Domain::ALL {
        let g = fixture(domain);
        let rep = &g["replays"][1];
        let input = dir.join(format!("{domain}_replay.json"));
        let body = serde_json::json!({"domain": domain.name(), "physics": rep["physics"], "actions": rep["actions"]});
        std::fs::write(&input, body.to_string()).unwrap();
        let out = Command::new(exe)
            .args(["env", "replay", "--input"])
            .arg(&input)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let got: Value = serde_json::from_slice(&out.stdout).unwrap();
        let steps = got["steps"].as_array().unwrap();
        assert_eq!(steps.len(), rep["steps"].as_array().unwrap().len());
        for (t, (s, w)) in steps
            .iter()
            .zip(rep["steps"].as_array().unwrap())
            .enumerate()
        {
            assert_close(
                &format!("cli {domain} step {t} physics"),
                &f64s(&s["physics"]),
                &f64s(&w["physics"]),
                1e-6,
            );
            let got_obs: Vec<f64> = f64s(&s["observation"])
                .into_iter()
                .map(|x| x as f32 as f64)
                .collect();
            assert_close(
                &format!("cli {domain} step {t} observation"),
                &got_obs,
                &want_obs(&w["observation"]),
                1e-6,
            );
            for n in domain.task_names() {
                assert!(close(
                    s["rewards"][n].as_f64().unwrap(),
                    w["rewards"][n].as_f64().unwrap(),
                    1e-6
                ));
            }
        }
        let input = dir.join(format!("{domain}_relabel.json"));
        let body = serde_json::json!({"domain": domain.name(), "states": g["relabel"]["states"]});
        std::fs::write(&input, body.to_string()).unwrap();
        let out = Command::new(exe)
            .args(["env", "relabel", "--input"])
            .arg(&input)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let got: Value = serde_json::from_slice(&out.stdout).unwrap();
        for (i, r) in got["rewards"].as_array().unwrap().iter().enumerate() {
            for n in domain.task_names() {
                let (a, b) = (
                    r[n].as_f64().unwrap(),
                    g["relabel"]["rewards"][i][n].as_f64().unwrap(),
                );
                assert!(
                    (a - b).abs() <= 1e-9,
                    "cli relabel {domain} {i} {n}: {a} vs {b}"
                );
            }
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// Every task's reward against the code that defines it (dm_control's suite, ExORL's and controllable_agent's
/// custom tasks; `scripts/make_task_golden.py`), on states far outside the data: speeds to ±16 m/s, spins,
/// lifted, tipped and upside-down bodies, so every branch of every reward is reached (the fixture records the
/// quantities each reward branches on, read with the reference's accessors, and this test checks the coverage
/// from them too).
#[test]
fn every_task_matches_its_defining_code_on_every_branch() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/golden_tasks.json");
    let g: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    for domain in Domain::ALL {
        let d = &g[domain.name()];
        let mut sim = Simulator::new(domain, Dynamics::default()).unwrap();
        let states = d["states"].as_array().unwrap();
        assert!(states.len() >= 100, "{domain}: {} states", states.len());
        let mut worst = 0.0f64;
        for (i, s) in states.iter().enumerate() {
            sim.set_state(&f64s(s)).unwrap();
            for (n, r) in domain.task_names().iter().zip(sim.rewards()) {
                let want = d["rewards"][i][n].as_f64().unwrap();
                worst = worst.max((r - want).abs());
                assert!(
                    (r - want).abs() <= 1e-9,
                    "{domain} state {i} task {n}: fbm {r} vs {} {want}",
                    d["references"][n]
                );
            }
        }
        // the branches: each reward's upper plateau, its slope and its floor are reached
        let q = |name: &str| -> Vec<f64> {
            d["regions"]
                .as_array()
                .unwrap()
                .iter()
                .map(|r| r[name].as_f64().unwrap())
                .collect()
        };
        let reached = |name: &str, lo: f64, hi: f64| {
            let n = q(name).iter().filter(|&&x| lo <= x && x < hi).count();
            assert!(n >= 2, "{domain}: {n} states with {name} in [{lo}, {hi})");
        };
        let inf = f64::INFINITY;
        match domain {
            Domain::Walker => {
                // stand: height ≥ 1.2 plateau, the Gaussian slope down to 0.6 and below; walk 1 m/s with a
                // 0.5 margin, run 8 m/s with a 4 margin; flip: angular momentum 5 with a 5 margin
                for (lo, hi) in [(1.2, inf), (0.6, 1.2), (-inf, 0.6)] {
                    reached("torso_height", lo, hi);
                }
                for (lo, hi) in [(8.0, inf), (4.0, 8.0), (1.0, 4.0), (0.0, 1.0), (-inf, 0.0)] {
                    reached("horizontal_velocity", lo, hi);
                }
                for (lo, hi) in [(5.0, inf), (0.0, 5.0), (-inf, 0.0)] {
                    reached("angmomentum", lo, hi);
                }
                reached("torso_upright", -1.0, -0.5);
            }
            Domain::Cheetah => {
                // run 10 and walk 2 m/s forward and backward, each linear from 0
                for (lo, hi) in [
                    (10.0, inf),
                    (2.0, 10.0),
                    (0.0, 2.0),
                    (-2.0, 0.0),
                    (-10.0, -2.0),
                    (-inf, -10.0),
                ] {
                    reached("speed", lo, hi);
                }
            }
            Domain::Quadruped => {
                // jump: centre of mass at 1 m (linear from 0.5 at the ground); walk 0.5 and run 5 m/s in the
                // torso's frame; upright from upside down to level
                for (lo, hi) in [(1.0, inf), (0.0, 1.0)] {
                    reached("com_height", lo, hi);
                }
                for (lo, hi) in [(5.0, inf), (0.5, 5.0), (0.0, 0.5), (-inf, 0.0)] {
                    reached("torso_velocity_x", lo, hi);
                }
                reached("torso_upright", -1.0, -0.5);
                reached("torso_upright", 0.9, 1.0 + 1e-9);
            }
        }
        eprintln!(
            "{domain}: {} states, worst reward difference {worst:e}",
            states.len()
        );
    }
}
