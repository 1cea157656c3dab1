//! `fbm train` / `fbm eval` end to end: the smoke config, exact resume, bad input, flat memory.

use crate::common;

use burn::module::AutodiffModule;
use std::path::{Path, PathBuf};

use burn::backend::{Autodiff, NdArray};
use common::{
    fbm, fbm_command, interrupted_and_whole_runs, ok, strip, tiny_config, tmpdir, train_output,
};
use fbm::agents::core::nets::Rows;
use fbm::agents::fb::FbAgent;
use fbm::train::checkpoint;

type B = Autodiff<NdArray>;

/// The FB training agent and step of a checkpoint.
fn load_agent(dir: &Path) -> (FbAgent<B>, u64) {
    let (state, cfg) = checkpoint::read_state(dir).unwrap();
    let agent = fbm::agents::fb::agent::load_fb_agent::<B>(
        cfg.agent.as_fb().expect("an FB checkpoint"),
        state.dims(),
        dir,
        &Default::default(),
    )
    .unwrap();
    (agent, state.step)
}

#[test]
fn smoke_config_trains_evaluates_and_reports() {
    let _serial = common::serial();
    let dir = tmpdir("smoke");
    let run = dir.join("run");
    let o = fbm(&[
        "train",
        "--config",
        "configs/smoke.toml",
        "--out",
        run.to_str().unwrap(),
    ]);
    ok(&o);
    for f in [
        "config.toml",
        "run.json",
        "train.csv",
        "eval.csv",
        "checkpoints/latest/model.mpk",
        "checkpoints/step_100/state.json",
    ] {
        assert!(run.join(f).exists(), "{f} missing");
    }
    let train = std::fs::read_to_string(run.join("train.csv")).unwrap();
    assert!(train.starts_with("step,fb/loss,fb/diag,"), "{train}");
    assert_eq!(train.lines().count(), 1 + 4, "rows at 50, 100, 150, 200");
    let eval = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    // steps 0, 100, 200 × 2 tasks × 2 episodes
    assert_eq!(eval.lines().count(), 1 + 3 * 2 * 2);
    // the wall time at each evaluation, rising, with the sitting's worker threads
    let timing = std::fs::read_to_string(run.join("timing.csv")).unwrap();
    let rows: Vec<Vec<f64>> = timing
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
        .collect();
    assert!(timing.starts_with("step,seconds,threads\n"), "{timing}");
    assert_eq!(
        rows.iter().map(|r| r[0]).collect::<Vec<_>>(),
        [0.0, 100.0, 200.0],
        "{timing}"
    );
    assert!(
        rows.windows(2).all(|w| w[1][1] >= w[0][1]) && rows[2][1] > 0.0,
        "{timing}"
    );
    assert!(rows.iter().all(|r| r[2] >= 1.0), "{timing}");
    let o = fbm(&[
        "eval",
        "--checkpoint",
        run.to_str().unwrap(),
        "--episodes",
        "1",
        "--json",
    ]);
    ok(&o);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["step"], 200);
    assert_eq!(v["tasks"].as_array().unwrap().len(), 2);
    let r = v["tasks"][0]["mean"].as_f64().unwrap();
    assert!((0.0..=1000.0).contains(&r));
    let o = fbm(&[
        "report",
        run.to_str().unwrap(),
        "--out",
        dir.join("report").to_str().unwrap(),
        "--reps",
        "500",
        "--no-figures",
    ]);
    ok(&o);
    assert!(
        std::fs::read_to_string(dir.join("report/tables.md"))
            .unwrap()
            .contains("| walker | noisy | walker_stand |")
    );
}

/// Same weights after N + M steps whether or not the run was interrupted at N.
#[test]
fn resume_continues_exactly() {
    let _serial = common::serial();
    resume_check("fb", "ndarray");
}

/// FB-stack too (windows, stacked inputs, sliding-window evaluation).
#[test]
fn fb_stack_resume_continues_exactly() {
    let _serial = common::serial();
    resume_check("fb_stack", "ndarray");
}

/// The hand-written CPU step: its state goes through the Burn agent at each checkpoint and comes back exactly.
#[test]
fn fused_backend_resume_continues_exactly() {
    let _serial = common::serial();
    resume_check("fb", "fused");
    resume_check("fb_stack", "fused");
}

/// FB-M (GRU memory on F, B and π; carried-state evaluation), on Burn and on the fused engine.
#[test]
fn fbm_resume_continues_exactly() {
    let _serial = common::serial();
    resume_check("fbm", "ndarray");
    resume_check("fbm", "fused");
}

/// The transformer's dropout masks and power-iteration vectors resume too, on Burn and on the fused engine
/// (its own masks, from each update's dropout seed); and S4d on the fused engine.
#[test]
#[ignore = "slow (about 22 s): scripts/test.sh runs it; by hand: cargo test --release -- --ignored slow_"]
fn slow_fbm_transformer_resume_continues_exactly() {
    let _serial = common::serial();
    resume_check("fbm:transformer", "ndarray");
    resume_check("fbm:transformer", "fused");
    resume_check("fbm:s4d", "fused");
}

fn resume_check(method: &str, backend: &str) {
    let (method, model) = method.split_once(':').unwrap_or((method, "gru"));
    let dir = tmpdir(&format!("resume-{method}-{model}-{backend}"));
    let cfg = dir.join("c.toml");
    let mut text = tiny_config(&dir, 40, 20).replace(
        "method = \"fb\"",
        &format!("method = \"{method}\"\nbackend = \"{backend}\""),
    );
    if method == "fbm" {
        text += &format!("\n[agent.memory]\nl = 4\nl_b = 4\ngru_dim = 16\nmodel = \"{model}\"\n");
        if model == "transformer" {
            text += "\n[agent.memory.transformer]\ndim = 8\nheads = 2\nff = 16\n";
        }
    }
    std::fs::write(&cfg, text).unwrap();
    let (a, b) = interrupted_and_whole_runs(&cfg, &dir);
    // and identical weights
    let dev = Default::default();
    let (ma, sa) = load_agent(&a.join("checkpoints/latest"));
    let (mb, sb) = load_agent(&b.join("checkpoints/latest"));
    // the inference models (a training agent's model applies the transformer's dropout in every pass)
    let (ma, mb) = (
        ma.model.valid().train_mode(false),
        mb.model.valid().train_mode(false),
    );
    assert_eq!((sa, sb), (40, 40));
    let obs: Vec<f32> = (0..17 * 3).map(|i| (i as f32 * 0.37).sin()).collect();
    let z: Vec<f32> = (0..8 * 3).map(|i| (i as f32 * 0.11).cos()).collect();
    // FB-stack and FB-M: windows of 4 (obs 17 + act 6) pairs
    let (pd, gd) = if method == "fb" {
        (17, 17)
    } else {
        (4 * 23, 4 * 23)
    };
    let pi: Vec<f32> = (0..pd * 3).map(|i| (i as f32 * 0.21).sin()).collect();
    let t3 = [0, 7, 500];
    assert_eq!(
        ma.act(Rows::new(&pi, pd).at(Some(&t3)), &obs, &z, &dev),
        mb.act(Rows::new(&pi, pd).at(Some(&t3)), &obs, &z, &dev)
    );
    let goals: Vec<f32> = (0..gd * 4).map(|i| (i as f32 * 0.05).cos()).collect();
    let times = [0, 5, 100, 998];
    assert_eq!(
        ma.backward(Rows::new(&goals, gd).at(Some(&times)), &dev),
        mb.backward(Rows::new(&goals, gd).at(Some(&times)), &dev)
    );
    // fbm eval runs the checkpoint (FB-stack: sliding windows; FB-M: the carried state)
    let o = fbm(&[
        "eval",
        "--checkpoint",
        a.to_str().unwrap(),
        "--episodes",
        "1",
        "--labels",
        "100",
        "--json",
    ]);
    ok(&o);
}

#[test]
fn bad_input_is_one_clear_error_and_leaves_no_run_directory() {
    let _serial = common::serial();
    let dir = tmpdir("bad");
    let run = dir.join("run");
    let write = |name: &str, text: String| {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    let base = tiny_config(&dir, 10, 0);
    let cases: Vec<(PathBuf, Vec<&str>, &str)> = vec![
        (
            write(
                "unknown.toml",
                base.replace("log_every = 5", "log_every = 5\nlearning_rate = 3"),
            ),
            vec![],
            "unknown field `learning_rate`",
        ),
        (
            write(
                "nodata.toml",
                base.replace(
                    "collect = { agent = \"random\", episodes = 2, seed = 1 }",
                    "",
                ),
            ),
            vec![],
            "is missing; make it with `fbm collect",
        ),
        (
            write("badtask.toml", base.replace("cheetah_run", "walker_run")),
            vec![],
            "not a cheetah task",
        ),
        (
            write("badocc.toml", base.replace("noisy:0.1", "foggy")),
            vec![],
            "unknown occlusion 'foggy'",
        ),
    ];
    for (cfg, extra, want) in cases {
        let mut args = vec![
            "train",
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            run.to_str().unwrap(),
        ];
        args.extend(extra);
        let o = fbm(&args);
        assert_eq!(o.status.code(), Some(1), "{}", cfg.display());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains(want) && err.contains(cfg.file_name().unwrap().to_str().unwrap()),
            "{err}"
        );
        assert!(!run.exists(), "no run directory after a bad config");
    }
    // a bad --set on a good file names the --set (the file reads without it)
    let ok_cfg = write("ok.toml", base.clone());
    let o = fbm(&[
        "train",
        "--config",
        ok_cfg.to_str().unwrap(),
        "--set",
        "agent.nonsense=1",
        "--out",
        run.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--set agent.nonsense=1") && err.contains("unknown field `nonsense`"),
        "{err}"
    );
    assert!(!run.exists(), "no run directory after a bad --set");
    // a dataset of another domain
    let other = dir.join("walker.parquet");
    ok(&fbm(&[
        "collect",
        "--domain",
        "walker",
        "--episodes",
        "1",
        "--out",
        other.to_str().unwrap(),
    ]));
    let cfg = write(
        "otherdomain.toml",
        base.replace(
            &dir.join("data.parquet").display().to_string(),
            &other.display().to_string(),
        ),
    );
    let o = train_output(&cfg, &run, &[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&o.stderr)
            .contains("a walker dataset, but the config trains on cheetah")
    );
    assert!(!run.exists());
    // missing checkpoint, and checkpoints of another Burn version or agent
    let o = fbm(&[
        "eval",
        "--checkpoint",
        dir.join("nothing").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no checkpoint here"));
    let cfg = write("good.toml", tiny_config(&dir, 5, 0));
    ok(&fbm(&[
        "train",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
    ]));
    let state = run.join("checkpoints/latest/state.json");
    // an intact checkpoint of another Burn version or of an unknown agent (its state re-sealed)
    let original: checkpoint::CheckpointState =
        serde_json::from_str(&std::fs::read_to_string(&state).unwrap()).unwrap();
    let write_state = |s: checkpoint::CheckpointState| {
        std::fs::write(&state, serde_json::to_string(&s.sealed()).unwrap()).unwrap()
    };
    write_state(checkpoint::CheckpointState {
        burn: "0.19.1".into(),
        ..original.clone()
    });
    let o = fbm(&["eval", "--checkpoint", run.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("written by Burn 0.19.1"));
    write_state(checkpoint::CheckpointState {
        method: "td3".into(),
        ..original
    });
    let o = fbm(&["eval", "--checkpoint", run.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("a checkpoint of agent 'td3'"));
    // an existing run directory is not overwritten
    let o = train_output(&cfg, &run, &[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("already exists"));
}

/// A run killed with SIGKILL at a random moment between checkpoints (written every few milliseconds of wall
/// time here) resumes from its last complete checkpoint, its CSVs truncated to it, and ends with exactly the
/// weights and CSVs of an uninterrupted run.
#[test]
fn killed_run_resumes_from_its_last_checkpoint_exactly() {
    let _serial = common::serial();
    use rand::{Rng, SeedableRng};
    let dir = tmpdir("kill");
    let cfg = dir.join("c.toml");
    std::fs::write(&cfg, tiny_config(&dir, 400, 100)).unwrap();
    let a = dir.join("a");
    let t = std::time::Instant::now();
    ok(&fbm(&[
        "train",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        a.to_str().unwrap(),
    ]));
    let run_ms = t.elapsed().as_millis() as u64;
    let seed = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut killed_at = Vec::new();
    for trial in 0..3 {
        let b = dir.join(format!("b{trial}"));
        let mut child = fbm_command(&[
            "train",
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            b.to_str().unwrap(),
            "--set",
            "run.checkpoint_minutes=0.0002",
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
        // wait for a first checkpoint, then kill at a random moment of the rest of the run
        let latest = b.join("checkpoints/latest");
        let started = std::time::Instant::now();
        while !latest.join("state.json").exists() && started.elapsed().as_secs() < 120 {
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
        let delay = rng.random_range(0..run_ms.max(2));
        std::thread::sleep(std::time::Duration::from_millis(delay));
        let _ = child.kill(); // SIGKILL
        child.wait().unwrap();
        let ckpt = checkpoint::resolve(&b).unwrap();
        let (state, _) = checkpoint::read_state(&ckpt).unwrap();
        killed_at.push((delay, state.step));
        ok(&fbm(&["train", "--resume", b.to_str().unwrap()]));
        assert_eq!(
            strip(&a.join("train.csv")),
            strip(&b.join("train.csv")),
            "trial {trial} (seed {seed}, killed {delay} ms after the first checkpoint, resumed at step {})",
            state.step
        );
        assert_eq!(
            std::fs::read_to_string(a.join("eval.csv")).unwrap(),
            std::fs::read_to_string(b.join("eval.csv")).unwrap(),
            "trial {trial} (seed {seed})"
        );
        let params = |d: &Path| {
            use fbm::nn::fused::burn_io::parameters;
            let (agent, step) = load_agent(d);
            let mut v = parameters(&agent.model);
            v.extend(parameters(&agent.f_target));
            v.extend(parameters(&agent.b_target));
            (step, v)
        };
        assert_eq!(
            params(&a.join("checkpoints/latest")),
            params(&b.join("checkpoints/latest")),
            "trial {trial} (seed {seed}): weights differ"
        );
    }
    eprintln!(
        "kill test (seed {seed}, run {run_ms} ms): (delay ms, resumed at step) {killed_at:?}"
    );
}

/// Every shipped config resolves; `extends` merges tables key by key, replaces values and arrays, and
/// refuses loops and missing bases with the file named.
#[test]
fn configs_resolve_through_their_bases() {
    let _serial = common::serial();
    use fbm::train::config::TrainConfig;
    let mut n = 0;
    for folder in [
        "/configs",
        "/configs/fbm",
        "/configs/hilp",
        "/configs/hilp_m",
        "/configs/fbm_s4d",
        "/configs/fbm_transformer",
    ] {
        let folder = format!("{}{folder}", env!("CARGO_MANIFEST_DIR"));
        for e in std::fs::read_dir(folder).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "toml") {
                TrainConfig::load(&p, &[]).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
                n += 1;
            }
        }
    }
    assert!(n >= 57, "{n} configs");
    let noisy = TrainConfig::load(
        Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/configs/cheetah_noisy.toml"
        )),
        &["agent.lr=3e-4".into()],
    )
    .unwrap();
    assert_eq!(noisy.env.domain.name(), "cheetah");
    assert_eq!(noisy.env.occlusion_f.to_string(), "noisy:0.2");
    assert_eq!(noisy.run.steps, 1_000_000);
    assert_eq!(noisy.eval.every, 20_000);
    assert_eq!(noisy.agent.to_table().unwrap()["lr"].as_float(), Some(3e-4));
    let dir = tmpdir("extends");
    let write = |name: &str, text: &str| {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    write(
        "base.toml",
        &tiny_config(&dir, 10, 0).replace(
            "[agent]\nbatch_size = 32",
            "[agent]\nbatch_size = 32\nlr = 0.5",
        ),
    );
    let child = write(
        "child.toml",
        "extends = \"base.toml\"\n[run]\nsteps = 77\n[agent]\nlr = 0.25\n[agent.archi]\nz_dim = 4\n[eval]\ntasks = [\"cheetah_walk\"]\n",
    );
    let c = TrainConfig::load(&child, &[]).unwrap();
    assert_eq!((c.run.steps, c.run.seed), (77, 3), "run merged key by key");
    assert_eq!(c.agent.to_table().unwrap()["lr"].as_float(), Some(0.25));
    assert_eq!(
        c.agent.to_table().unwrap()["batch_size"].as_integer(),
        Some(32)
    );
    assert_eq!(
        c.agent.to_table().unwrap()["archi"]["z_dim"].as_integer(),
        Some(4)
    );
    assert_eq!(
        c.agent.to_table().unwrap()["archi"]["forward_hidden"].as_integer(),
        Some(32)
    );
    assert_eq!(
        c.eval.tasks,
        vec!["cheetah_walk".to_string()],
        "arrays replaced"
    );
    let a = write("a.toml", "extends = \"b.toml\"\n");
    write("b.toml", "extends = \"a.toml\"\n");
    let e = TrainConfig::load(&a, &[]).unwrap_err().to_string();
    assert!(e.contains("loops back") && e.contains("b.toml"), "{e}");
    let m = write("m.toml", "extends = \"nowhere.toml\"\n");
    let e = TrainConfig::load(&m, &[]).unwrap_err().to_string();
    assert!(
        e.contains("m.toml") && e.contains("nowhere.toml") && e.contains("does not exist"),
        "{e}"
    );
}

/// Widths 16 and z 4: the host-traffic tests' networks.
fn tiny_archi() -> fbm::agents::core::nets::Archi {
    fbm::agents::core::nets::Archi {
        z_dim: 4,
        preprocessor_dim: 16,
        forward_hidden: 16,
        backward_hidden: 16,
        actor_hidden: 16,
    }
}

/// HILP on [`tiny_archi`] with φ of width 16, batch `n`.
fn tiny_hilp(n: usize) -> fbm::agents::hilp::HilpConfig {
    fbm::agents::hilp::HilpConfig {
        archi: tiny_archi(),
        phi_hidden: 16,
        batch_size: n,
        ..fbm::agents::hilp::HilpConfig::default()
    }
}

/// FB-M's memory (the GRU on F, B and π) at a tiny size: L = 3, L_B = 2, 8 units.
fn tiny_fbm_inputs() -> fbm::agents::core::nets::Inputs {
    use fbm::agents::core::nets::{Inputs, MemoryConfig, MemoryOn};
    Inputs::Memory(MemoryConfig {
        on: MemoryOn::All,
        l: 3,
        l_b: 2,
        gru_dim: 8,
        ..MemoryConfig::default()
    })
}

/// A Burn update makes no host read (`nn::host_reads`: every `to_vec` and `scalar` in the project) when
/// the training loop has not asked for its metrics, the loop's state between log steps: FB and FB-M (the GRU
/// on F, B and π) none at all, HILP the one its design needs (φ_1(s) for the running mean φ̄ and φ_1(s') for
/// the features whose pseudo-inverse mixes z, taken on the host, in one read). At a log step: FB's eight metric reads (two per F head, three for the losses, the actor's), HILP's
/// five more.
#[test]
fn burn_updates_read_the_host_only_at_log_steps() {
    use fbm::agents::core::nets::Inputs;
    use fbm::agents::core::step::StepNoise;
    use fbm::agents::fb::FbConfig;
    use fbm::agents::hilp::{HilpAgent, HilpInputs};
    use fbm::nn::host_reads;
    use rand::SeedableRng;
    use rand::rngs::StdRng;

    let _serial = common::serial();
    let (n, od, ad) = (16, 7, 3);
    let dev = Default::default();
    let archi = tiny_archi();
    let mut rng = StdRng::seed_from_u64(1);
    let fbm_inputs = tiny_fbm_inputs();
    for (name, inputs) in [("fb", Inputs::Flat), ("fbm", fbm_inputs)] {
        let cfg = FbConfig {
            archi,
            batch_size: n,
            ..FbConfig::default()
        };
        let mut agent = FbAgent::<B>::with_inputs(cfg, inputs, od, ad, od, 1, &dev);
        for (read, want) in [(false, 0), (true, 8), (false, 0)] {
            agent.read_metrics = read;
            let x = fbm::bench::random_fb_inputs(inputs, n, od, ad, &mut rng);
            let noise = cfg.draw_noise(n, 4, ad, &mut rng);
            let before = host_reads();
            let m = agent.step(&x, &noise);
            let reads = host_reads() - before;
            eprintln!("{name}: read_metrics {read}: {reads} host reads in one update");
            assert_eq!(reads, want, "{name} with read_metrics {read}");
            assert_eq!(
                m.fb_loss != 0.0,
                read,
                "{name}: metrics only when asked for"
            );
        }
    }
    let cfg = tiny_hilp(n);
    let mut agent = HilpAgent::<B>::new(cfg, od, ad, od, 1, &dev);
    for (read, want) in [(false, 1), (true, 6), (false, 1)] {
        agent.read_metrics = read;
        let x = HilpInputs::random(n, od, ad, &mut rng);
        let noise = StepNoise::sample(n, 4, ad, cfg.z_mix_ratio, cfg.actor_noise_std, &mut rng);
        let before = host_reads();
        agent.step(&x, &noise);
        let reads = host_reads() - before;
        eprintln!("hilp: read_metrics {read}: {reads} host reads in one update");
        assert_eq!(reads, want, "hilp with read_metrics {read}");
    }
}

/// A Burn update uploads each batch field once (`nn::host_uploads`: every `tensor2` and `upload`), never per
/// row or per window: the count is the same at batch 16 and 48, and for FB-M at windows of 2 and 6 steps.
/// FB's 13 are what its step reads: the batch's obs, (s, a), next obs, the actor's input at s', the next
/// (s, a) prefix, B's input at s' and at the goals, the goals' permutation, the z-mixing mask, the z prior,
/// both smoothing noises and the discounts; the actor loss reuses the next-state rows (`NextRows`) instead
/// of uploading them again (it did: 16). HILP's 15 are listed at its count below.
#[test]
fn burn_updates_upload_each_batch_field_once() {
    use fbm::agents::core::nets::{Inputs, MemoryConfig, MemoryOn};
    use fbm::agents::core::step::StepNoise;
    use fbm::agents::fb::FbConfig;
    use fbm::agents::hilp::{HilpAgent, HilpInputs};
    use fbm::nn::host_uploads;
    use rand::SeedableRng;
    use rand::rngs::StdRng;

    let _serial = common::serial();
    let (od, ad) = (7, 3);
    let dev = Default::default();
    let archi = tiny_archi();
    let mut rng = StdRng::seed_from_u64(2);
    let fbm_at = |l: usize| {
        Inputs::Memory(MemoryConfig {
            on: MemoryOn::All,
            l,
            l_b: l,
            gru_dim: 8,
            ..MemoryConfig::default()
        })
    };
    let mut counts = Vec::new();
    for (name, inputs) in [
        ("fb", Inputs::Flat),
        ("fbm l=2", fbm_at(2)),
        ("fbm l=6", fbm_at(6)),
    ] {
        for n in [16, 48] {
            let cfg = FbConfig {
                archi,
                batch_size: n,
                ..FbConfig::default()
            };
            let mut agent = FbAgent::<B>::with_inputs(cfg, inputs, od, ad, od, 1, &dev);
            agent.read_metrics = false;
            let x = fbm::bench::random_fb_inputs(inputs, n, od, ad, &mut rng);
            let noise = cfg.draw_noise(n, 4, ad, &mut rng);
            let before = host_uploads();
            agent.step(&x, &noise);
            let uploads = host_uploads() - before;
            eprintln!("{name}, batch {n}: {uploads} uploads in one update");
            counts.push((name, uploads));
        }
    }
    let fb = counts[0].1;
    assert!(
        counts.iter().all(|&(_, c)| c == fb),
        "uploads per update depend on the batch or the window: {counts:?}"
    );
    assert_eq!(fb, 13, "FB's step reads 13 fields: {counts:?}");
    let mut hilp = Vec::new();
    for n in [16, 48] {
        let cfg = tiny_hilp(n);
        let mut agent = HilpAgent::<B>::new(cfg, od, ad, od, 1, &dev);
        agent.read_metrics = false;
        let x = HilpInputs::random(n, od, ad, &mut rng);
        let noise = StepNoise::sample(n, 4, ad, cfg.z_mix_ratio, cfg.actor_noise_std, &mut rng);
        let before = host_uploads();
        agent.step(&x, &noise);
        hilp.push(host_uploads() - before);
    }
    eprintln!("hilp: {hilp:?} uploads in one update at batch 16, 48");
    assert!(
        hilp[0] == hilp[1],
        "HILP's uploads depend on the batch: {hilp:?}"
    );
    // φ's loss: s, s', the goals, the goal-reached flags (φ_1(s') reuses its s'); ψ's loss: z, the target's
    // smoothing noise, the next-state rows (obs, actor input, (s, a) prefix), the features, the discounts,
    // (s, a), obs; the actor loss: z again (mixed on the host) and its smoothing noise. (It was 19: s' and
    // the three next-state rows were uploaded twice.)
    assert_eq!(hilp[0], 15, "HILP's step reads 15 fields: {hilp:?}");
}

/// RND on Burn (`fbm collect --agent rnd --backend ndarray|wgpu`) reads its metrics back only when the
/// collection loop asks (the update before each progress report), all six in one read; otherwise none: the
/// intrinsic reward's running statistics stay on the device. The metrics then come back as 0, and the update
/// itself is the same: the next update's metrics and the statistics agree with those of an agent that read
/// everything.
#[test]
fn rnd_updates_read_the_host_only_at_progress_reports() {
    use fbm::agents::rnd::{Explorer, RndAgent, RndBatch, RndConfig, RndNoise};
    use fbm::nn::host_reads;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    let _serial = common::serial();
    let (od, ad, n) = (7, 3, 16);
    let dev = Default::default();
    let cfg = RndConfig {
        hidden: 32,
        rnd_rep_dim: 16,
        batch: n,
        ..RndConfig::default()
    };
    let mut quiet = RndAgent::<B>::new(cfg.clone(), od, ad, 5, &dev);
    let mut loud = RndAgent::<B>::new(cfg.clone(), od, ad, 5, &dev);
    let mut rng = StdRng::seed_from_u64(3);
    for (read, want) in [(false, 0), (false, 0), (true, 1)] {
        let mut draw =
            |k: usize| -> Vec<f32> { (0..k).map(|_| rng.random_range(-1.0..1.0)).collect() };
        let batch = RndBatch {
            n,
            obs: draw(n * od),
            action: draw(n * ad),
            next_obs: draw(n * od),
        };
        let noise = RndNoise::draw(n, ad, &cfg, &mut rng);
        quiet.read_metrics(read);
        let before = host_reads();
        let m = quiet.update(&batch, &noise);
        let reads = host_reads() - before;
        eprintln!("rnd: read_metrics {read}: {reads} host reads in one update");
        assert_eq!(reads, want, "rnd with read_metrics {read}");
        let full = loud.update(&batch, &noise);
        if read {
            assert_eq!(
                m, full,
                "the same updates, whether or not the losses were read"
            );
        } else {
            assert_eq!(m, fbm::agents::rnd::RndMetrics::default(), "nothing read");
            assert!(full.critic_loss > 0.0 && full.rnd_loss > 0.0 && full.reward_std > 0.0);
            assert_eq!(
                quiet.stats(),
                loud.stats(),
                "the intrinsic reward's statistics are kept on the device"
            );
        }
    }
}

/// Evaluation's lockstep policy uploads each step's observations once for all its episodes, never per
/// episode, and z once for the whole rollout: FB 1 upload per step after the first (obs; the first also
/// z), FB-M with the GRU state carried 2 (the step's (o, a) and the (o, z) branch's o), whether 3 or 12
/// episodes run in lockstep.
#[test]
fn evaluation_policies_upload_each_step_once_for_all_episodes() {
    use fbm::agents::Agent;
    use fbm::agents::core::nets::Inputs;
    use fbm::agents::fb::FbConfig;
    use fbm::nn::host_uploads;

    let _serial = common::serial();
    let (od, ad, d) = (7, 3, 4);
    let dev = Default::default();
    let fbm_inputs = tiny_fbm_inputs();
    for (name, inputs, per_step) in [("fb", Inputs::Flat, 1), ("fbm", fbm_inputs, 2)] {
        let cfg = FbConfig {
            archi: tiny_archi(),
            batch_size: 8,
            ..FbConfig::default()
        };
        let mut agent = FbAgent::<B>::with_inputs(cfg, inputs, od, ad, od, 1, &dev);
        let model = agent.zero_shot();
        for episodes in [3, 12] {
            let z: Vec<f32> = (0..episodes * d).map(|i| (i as f32 * 0.37).sin()).collect();
            let mut policy = model.policy(z);
            policy.reset();
            let mut counts = Vec::new();
            for t in 0..4 {
                let obs: Vec<f32> = (0..episodes * od)
                    .map(|i| ((i + t) as f32 * 0.11).cos())
                    .collect();
                let before = host_uploads();
                let a = policy.act(&obs);
                counts.push(host_uploads() - before);
                assert_eq!(a.len(), episodes * ad);
            }
            eprintln!("{name}, {episodes} episodes: uploads per step {counts:?}");
            assert_eq!(
                counts[0],
                per_step + 1,
                "{name}: the first step uploads z too"
            );
            assert!(
                counts[1..].iter().all(|&c| c == per_step),
                "{name}, {episodes} episodes: {counts:?}"
            );
        }
    }
}

/// Two cells starting together on a fresh machine need the same missing datasets (every Table 4 cell of a
/// domain needs the same two). While another process collects the first, a cell collects the second instead
/// of waiting, so both cores collect; the union still comes in the config's order.
#[test]
fn a_cell_collects_the_dataset_nobody_else_is_collecting() {
    let dir = tmpdir("collect_beside");
    let (a, b) = (dir.join("a.parquet"), dir.join("b.parquet"));
    let text = tiny_config(&dir, 10, 0).replace(
        &format!(
            "path = \"{}\"\ncollect = {{ agent = \"random\", episodes = 2, seed = 1 }}",
            dir.join("data.parquet").display()
        ),
        &format!(
            "path = \"{}\"\ncollect = {{ agent = \"random\", episodes = 2, seed = 1 }}\n\n\
             [[data.datasets]]\npath = \"{}\"\ncollect = {{ agent = \"random\", episodes = 3, seed = 2 }}",
            a.display(),
            b.display()
        ),
    );
    let cfg_path = dir.join("two.toml");
    std::fs::write(&cfg_path, &text).unwrap();
    let cfg = fbm::train::config::TrainConfig::load(&cfg_path, &[]).unwrap();
    assert_eq!(
        cfg.data.datasets.len(),
        2,
        "the test config names two datasets"
    );

    // another fbm process collecting a.parquet holds its lock file
    let held = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(dir.join(".a.parquet.lock"))
        .unwrap();
    held.try_lock().unwrap();
    let union = std::thread::scope(|s| {
        let cell =
            s.spawn(|| fbm::train::prepare_datasets(&cfg, &cfg_path, &fbm::train::NoProgress));
        let t0 = std::time::Instant::now();
        while !b.exists() {
            assert!(
                t0.elapsed().as_secs() < 120 && !cell.is_finished(),
                "b.parquet was not collected while a.parquet's lock was held"
            );
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        assert!(!a.exists(), "a.parquet is the other process's to collect");
        std::thread::sleep(std::time::Duration::from_millis(200));
        assert!(!cell.is_finished(), "the cell waits for a.parquet");
        // the other process gives up without writing it: this one collects a.parquet itself
        drop(held);
        cell.join().unwrap().unwrap()
    });
    let (da, db) = (
        fbm::data::store::load(&a).unwrap(),
        fbm::data::store::load(&b).unwrap(),
    );
    assert_eq!((da.episodes(), db.episodes()), (2, 3));
    assert_eq!(union.episodes(), 5);
    // the config's order: a's rows first
    assert_eq!(union.obs_row(0), da.obs_row(0));
    assert_eq!(union.obs_row(da.rows()), db.obs_row(0));
}
