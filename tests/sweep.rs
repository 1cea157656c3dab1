//! Sweeps: the paper's grids plan exactly the paper's cells; the sweep-file forms (keys, zipped keys,
//! variants, templates, exclusions) and their errors; a local sweep killed midway and run again finishes
//! every cell once, with the same files as an uninterrupted sweep; failed and unbuildable cells never block
//! the others; the Slurm array script. (The real Slurm cluster test is scripts/test_slurm.sh.)

use crate::common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::{fbm, fbm_command, ok, strip, tiny_config, tmpdir};
use fbm::sweep::cell::{self, CellState};
use fbm::sweep::slurm::{SlurmOptions, ranges, script};
use fbm::sweep::{Plan, Sweep};

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

fn plan_of(file: &str) -> Plan {
    // configs name datasets relative to the repository root, where the sweeps are planned
    std::env::set_current_dir(env!("CARGO_MANIFEST_DIR")).unwrap();
    let sweep = Sweep::load(&repo(file)).unwrap();
    let plan = sweep.plan(&[]).unwrap();
    assert!(plan.duplicates().is_none(), "{file}: two cells are one run");
    plan
}

/// A planned cell's resolved config, parsed back.
fn cell_config(c: &fbm::sweep::PlanCell) -> fbm::train::config::TrainConfig {
    fbm::train::config::TrainConfig::parse(c.config.as_ref().unwrap(), Path::new("cell"), &[])
        .unwrap_or_else(|e| panic!("{}: {e}", c.name))
}

fn count_by<F: Fn(&fbm::sweep::PlanCell) -> String>(plan: &Plan, f: F) -> BTreeMap<String, usize> {
    let mut m = BTreeMap::new();
    for c in &plan.cells {
        *m.entry(f(c)).or_insert(0) += 1;
    }
    m
}

#[test]
fn table3_plans_the_papers_cells() {
    let plan = plan_of("sweeps/table3.toml");
    // FB, HILP, FB-stack, FB-M × 3 domains × 2 occlusions × 5 seeds, and the oracle once per domain and seed
    assert_eq!(plan.cells.len(), 4 * 3 * 2 * 5 + 3 * 5);
    assert!(plan.cells.iter().all(|c| c.invalid.is_none()));
    let by_method = count_by(&plan, |c| c.method.clone());
    let expect: BTreeMap<String, usize> = [
        ("fb", 30),
        ("hilp", 30),
        ("fb_stack", 30),
        ("fbm", 30),
        ("mdp", 15),
    ]
    .into_iter()
    .map(|(m, n)| (m.to_string(), n))
    .collect();
    assert_eq!(by_method, expect);
    for method in ["fb", "hilp", "fb_stack", "fbm"] {
        for domain in ["walker", "cheetah", "quadruped"] {
            for setting in ["noisy", "flickering"] {
                let mut seeds: Vec<u64> = plan
                    .cells
                    .iter()
                    .filter(|c| c.method == method && c.domain == domain && c.setting == setting)
                    .map(|c| c.seed)
                    .collect();
                seeds.sort();
                assert_eq!(seeds, [0, 1, 2, 3, 4], "{method} {domain} {setting}");
            }
        }
    }
    assert!(
        plan.cells
            .iter()
            .filter(|c| c.method == "mdp")
            .all(|c| c.setting == "none")
    );
    // the paper's protocol in every cell: 1M updates, an evaluation every 20k steps, 10 rollouts
    for c in &plan.cells {
        let cfg = cell_config(c);
        assert_eq!(
            (cfg.run.steps, cfg.eval.every, cfg.eval.episodes),
            (1_000_000, 20_000, 10)
        );
    }
    // HILP's per-domain settings come from its configs
    let hilp_walker = plan
        .cells
        .iter()
        .find(|c| c.method == "hilp" && c.domain == "walker")
        .unwrap();
    assert!(
        hilp_walker
            .config
            .as_ref()
            .unwrap()
            .contains("phi_discount = 0.96")
    );
}

#[test]
fn the_other_paper_sweeps_plan_their_cells() {
    let t4 = plan_of("sweeps/table4.toml");
    assert_eq!(t4.cells.len(), 5 * 3 * 5);
    assert!(t4.cells.iter().all(|c| c.invalid.is_none()));
    for c in &t4.cells {
        let cfg = c.config.as_ref().unwrap();
        assert!(cfg.contains("mass = 2.0"), "{}", c.name);
        // the methods train on the ×0.5/×1.5 union; the oracle on its own ×2.0 data
        let union = cfg.contains("mass = 0.5") && cfg.contains("mass = 1.5");
        assert_eq!(union, c.method != "mdp", "{}", c.name);
    }
    assert_oracles_train_where_they_are_evaluated(&t4, 1000, 5);

    let loc = plan_of("sweeps/memory_location.toml");
    assert_eq!(loc.cells.len(), 2 * 2 * 3 * 5);
    let settings = count_by(&loc, |c| format!("{}/{}", c.method, c.setting));
    for m in ["fb", "fbm"] {
        for s in [
            "noisy_b",
            "noisy_f",
            "noisy",
            "flickering_b",
            "flickering_f",
            "flickering",
        ] {
            assert_eq!(settings[&format!("{m}/{s}")], 5, "{m} {s}");
        }
    }
    for c in loc.cells.iter().filter(|c| c.method == "fbm") {
        let location = &c.labels.iter().find(|(a, _)| a == "location").unwrap().1;
        assert!(
            c.config
                .as_ref()
                .unwrap()
                .contains(&format!("on = \"{location}\""))
        );
    }

    let strength = plan_of("sweeps/pomdp_strength.toml");
    assert_eq!(strength.cells.len(), 6 * 5);
    assert_eq!(count_by(&strength, |c| c.setting.clone()).len(), 6);

    let context = plan_of("sweeps/context_length.toml");
    assert_eq!(context.cells.len(), 2 * 10 * 5);
    assert!(
        context
            .cells
            .iter()
            .all(|c| c.invalid.is_none() && c.method == "fbm")
    );
    assert_eq!(count_by(&context, |c| c.setting.clone()).len(), 20);

    // every memory model is built: all 45 cells run, each with its model
    let model = plan_of("sweeps/memory_model.toml");
    assert_eq!(model.cells.len(), 3 * 3 * 5);
    for c in &model.cells {
        let m = &c.labels.iter().find(|(a, _)| a == "model").unwrap().1;
        assert!(c.invalid.is_none(), "{:?}", c.invalid);
        assert!(
            c.config
                .as_ref()
                .unwrap()
                .contains(&format!("model = \"{m}\""))
        );
    }
    // the CPU-sized check of the three models beside FB
    let check = plan_of("sweeps/memory_model_check.toml");
    assert_eq!(check.cells.len(), 4 * 2);
    assert!(check.cells.iter().all(|c| c.invalid.is_none()));
    // the CPU-sized runs at 100k: the memory in F, B and the actor, and in F and the actor only
    for (file, on) in [
        ("sweeps/memory_model_rnd_100k.toml", None),
        (
            "sweeps/memory_model_fpi_rnd_100k.toml",
            Some("on = \"f_pi\""),
        ),
    ] {
        let plan = plan_of(file);
        for c in &plan.cells {
            assert!(c.invalid.is_none(), "{file}: {:?}", c.invalid);
            let config = c.config.as_ref().unwrap();
            assert!(config.contains("steps = 100000"), "{file}: {}", c.name);
            if let Some(on) = on {
                assert!(config.contains(on), "{file}: {}", c.name);
            }
        }
    }
}

fn parse(text: &str) -> Result<Sweep, String> {
    Sweep::parse(text, Path::new("sweeps/x.toml")).map_err(|e| e.to_string())
}

#[test]
fn sweep_file_forms_and_their_errors() {
    let s = parse(
        r#"
config = "../configs/{domain}_{occlusion}.toml"
set = { "run.steps" = 10 }
[[axis]]
name = "method"
variant = [
  { label = "fb" },
  { label = "hilp", config = "../configs/hilp/{domain}_{occlusion}.toml", set = { agent = { phi_discount = 0.9 } } },
]
[[axis]]
name = "domain"
values = ["walker", "cheetah"]
[[axis]]
name = "occlusion"
keys = ["env.occlusion_f", "env.occlusion_b"]
values = [["noisy:0.2", "noisy:0.2"], ["flickering:0.2", "none"]]
labels = ["noisy", "flickering"]
[[axis]]
key = "run.seed"
values = [0, 7]
[[exclude]]
method = "hilp"
domain = ["cheetah"]
"#,
    )
    .unwrap();
    let cells = s.cells().unwrap();
    // 2 × 2 × 2 × 2 = 16, less hilp × cheetah (4)
    assert_eq!(cells.len(), 12);
    assert_eq!(
        cells[0].name,
        "method=fb__domain=walker__occlusion=noisy__seed=0"
    );
    assert_eq!(
        cells[1].name,
        "method=fb__domain=walker__occlusion=noisy__seed=7"
    );
    assert_eq!(cells[0].config, Path::new("configs/walker_noisy.toml"));
    let hilp = cells
        .iter()
        .find(|c| c.name == "method=hilp__domain=walker__occlusion=flickering__seed=7")
        .unwrap();
    assert_eq!(
        hilp.config,
        Path::new("configs/hilp/walker_flickering.toml")
    );
    let set: Vec<String> = hilp.set.iter().map(|(k, v)| format!("{k}={v}")).collect();
    assert_eq!(
        set,
        [
            "run.steps=10",
            "agent.phi_discount=0.9",
            "env.occlusion_f=\"flickering:0.2\"",
            "env.occlusion_b=\"none\"",
            "run.seed=7"
        ]
    );
    assert!(
        !cells
            .iter()
            .any(|c| c.name.contains("hilp") && c.name.contains("cheetah"))
    );

    let errors = [
        (
            "[[axis]]\nkey = \"run.seed\"\nvalues = [0]\n[[exclude]]\nmethod = \"fb\"",
            "exclude #1: no axis is named 'method'",
        ),
        (
            "[[axis]]\nkey = \"run.seed\"\nvalues = [0, 0]",
            "two values are labelled '0'",
        ),
        (
            "config = \"{nope}.toml\"\n[[axis]]\nkey = \"run.seed\"\nvalues = [0]",
            "no axis is named 'nope'",
        ),
        (
            "[[axis]]\nname = \"o\"\nkeys = [\"a.b\", \"a.c\"]\nvalues = [[1]]",
            "each value of a zipped axis is a list of 2",
        ),
        (
            "[[axis]]\nkey = \"run.seed\"\nvalues = [0]\n[[axis]]\nkey = \"other.seed\"\nvalues = [1]",
            "two axes are named 'seed'",
        ),
        ("configs = \"x\"", "unknown field `configs`"),
        (
            "[[axis]]\nkey = \"run.seed\"\nvalues = []",
            "it has no values",
        ),
        (
            "[[axis]]\nkey = \"run.seed\"\nvalues = [0]",
            "cell seed=0 has no config file",
        ),
    ];
    for (text, want) in errors {
        let e = parse(text).and_then(|s| s.cells().map_err(|e| e.to_string()));
        let e = e.expect_err(text);
        assert!(
            e.starts_with("sweeps/x.toml: ") && e.contains(want),
            "{text}\n→ {e}"
        );
    }
}

#[test]
fn slurm_script_runs_one_cell_per_array_task() {
    assert_eq!(ranges(&[0, 1, 2, 3, 5, 7, 8, 9]), "0-3,5,7-9");
    assert_eq!(ranges(&[4]), "4");
    let plan = plan_of("sweeps/smoke.toml");
    let opts = SlurmOptions {
        partition: Some("gpu".into()),
        time: Some("1-00:00:00".into()),
        cpus: 4,
        gpus: Some(1),
        mem: Some("16G".into()),
        max_running: Some(2),
    };
    let s = script(
        Path::new("/opt/fbm"),
        Path::new("/data/sw"),
        &plan,
        &[0, 1, 2, 3],
        &opts,
    );
    for line in [
        "#SBATCH --array=0-3%2",
        "#SBATCH --requeue",
        "#SBATCH --output=/data/sw/slurm/%A_%a.out",
        "#SBATCH --cpus-per-task=4",
        "#SBATCH --partition=gpu",
        "#SBATCH --gpus=1",
        "#SBATCH --mem=16G",
        "#SBATCH --time=1-00:00:00",
        "exec '/opt/fbm' sweep cell --dir '/data/sw' --index \"$SLURM_ARRAY_TASK_ID\"",
    ] {
        assert!(s.lines().any(|l| l == line), "missing {line}:\n{s}");
    }
}

fn status_of(dir: &Path) -> Vec<cell::CellStatus> {
    let plan = Plan::read(dir).unwrap();
    plan.cells.iter().map(|c| cell::status(dir, c)).collect()
}

fn latest_step(run: &Path) -> u64 {
    std::fs::read_to_string(run.join("checkpoints/latest/state.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v["step"].as_u64())
        .unwrap_or(0)
}

/// `fbm sweep run SWEEP --jobs 2 --out OUT` and further arguments.
fn sweep_run(sweep: &str, out: &Path, more: &[&str]) -> std::process::Command {
    let mut args = vec![
        "sweep",
        "run",
        sweep,
        "--jobs",
        "2",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend(more);
    fbm_command(&args)
}

#[test]
#[ignore = "slow (about 73 s): scripts/test.sh runs it; by hand: cargo test --release -- --ignored slow_"]
fn slow_a_local_sweep_killed_midway_and_run_again_finishes_every_cell_once() {
    let tmp = tmpdir("sweep-local");
    let whole = tmp.join("whole");
    let cut = tmp.join("cut");
    let smoke = repo("sweeps/smoke.toml");
    let smoke = smoke.to_str().unwrap();
    ok(&sweep_run(smoke, &whole, &[]).output().unwrap());

    // the same sweep, its runner killed (SIGKILL) once a HILP cell is past its first checkpoint
    let mut runner = sweep_run(smoke, &cut, &[])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let hilp = cut.join("cells/method=hilp__seed=0/run");
    let t0 = Instant::now();
    while latest_step(&hilp) < 200 {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "no HILP checkpoint"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    runner.kill().unwrap();
    runner.wait().unwrap();
    // its trainings died with it: no cell is held, and the HILP cell is short of its steps
    std::thread::sleep(Duration::from_millis(300));
    let states = status_of(&cut);
    assert!(
        states.iter().all(|s| s.state != CellState::Running),
        "{states:?}"
    );
    let h = states
        .iter()
        .find(|s| s.cell == "method=hilp__seed=0")
        .unwrap();
    assert_eq!(h.state, CellState::Interrupted);
    assert!(h.step >= 200 && h.step < 600, "{h:?}");

    ok(&sweep_run(smoke, &cut, &[]).output().unwrap());
    let states = status_of(&cut);
    assert!(
        states
            .iter()
            .all(|s| s.state == CellState::Done && s.step == 600),
        "{states:?}"
    );
    let log = std::fs::read_to_string(cut.join("cells/method=hilp__seed=0/train.log")).unwrap();
    assert!(log.contains("resuming from step"), "{log}");
    // every cell once: the same evaluations and training rows as the uninterrupted sweep
    for s in &states {
        let a = whole.join("cells").join(&s.cell).join("run");
        let b = cut.join("cells").join(&s.cell).join("run");
        assert_eq!(
            std::fs::read_to_string(a.join("eval.csv")).unwrap(),
            std::fs::read_to_string(b.join("eval.csv")).unwrap(),
            "{}",
            s.cell
        );
        assert_eq!(
            strip(&a.join("train.csv")),
            strip(&b.join("train.csv")),
            "{}",
            s.cell
        );
    }

    // a third run does nothing; a changed config for cells that ran is refused, unless only its steps grew
    let o = sweep_run(smoke, &cut, &[]).output().unwrap();
    ok(&o);
    assert_eq!(
        String::from_utf8_lossy(&o.stderr)
            .matches("already done")
            .count(),
        4
    );
    let o = sweep_run(smoke, &cut, &["--set", "agent.batch_size=32"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("already ran with another config"), "{e}");
    let longer = tmp.join("longer");
    common::copy_dir(&cut, &longer);
    let o = sweep_run(smoke, &longer, &["--set", "run.steps=800"])
        .output()
        .unwrap();
    ok(&o);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(e.matches("(resumed from step 600)").count(), 4, "{e}");
    let states = status_of(&longer);
    assert!(
        states
            .iter()
            .all(|s| s.state == CellState::Done && s.step == 800 && s.steps == 800),
        "{states:?}"
    );
    let eval =
        std::fs::read_to_string(longer.join("cells/method=fb__seed=0/run/eval.csv")).unwrap();
    let steps: std::collections::BTreeSet<&str> = eval
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').next())
        .collect();
    assert_eq!(
        steps.into_iter().collect::<Vec<_>>(),
        ["0", "200", "400", "600", "800"]
    );

    // the report over the sweep directory: both methods, two seeds each
    let rep = tmp.join("report");
    let o = fbm(&[
        "sweep",
        "report",
        cut.to_str().unwrap(),
        "--report",
        rep.to_str().unwrap(),
        "--",
        "--no-figures",
        "--reps",
        "500",
    ]);
    ok(&o);
    let table = String::from_utf8_lossy(&o.stdout);
    for m in ["fb", "hilp"] {
        let row = table
            .lines()
            .find(|l| l.starts_with(m) && l.contains("walker/noisy"))
            .unwrap_or_else(|| panic!("{table}"));
        assert!(row.trim_end().ends_with(" 2"), "{row}");
    }
    assert!(rep.join("tables.md").is_file());
    let _ = std::fs::remove_dir_all(&tmp);
}

#[test]
fn failed_and_unbuildable_cells_do_not_block_the_others() {
    let tmp = tmpdir("sweep-failed");
    std::fs::write(tmp.join("tiny.toml"), tiny_config(&tmp, 20, 10)).unwrap();
    std::fs::write(
        tmp.join("sweep.toml"),
        r#"
config = "tiny.toml"
[[axis]]
name = "case"
variant = [
  { label = "ok" },
  { label = "missing_data", set = { "run.seed" = 4, "data.datasets" = [{ path = "/nonexistent/data.parquet" }] } },
  { label = "not_built", set = { "run.method" = "fbm", agent = { memory = { model = "lstm" } } } },
]
"#,
    )
    .unwrap();
    let sweep = tmp.join("sweep.toml");
    let dir = tmp.join("out");
    let o = fbm(&[
        "sweep",
        "plan",
        sweep.to_str().unwrap(),
        "--out",
        dir.to_str().unwrap(),
    ]);
    ok(&o);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("case=not_built") && text.contains("not runnable in this fbm"),
        "{text}"
    );

    let o = fbm(&[
        "sweep",
        "run",
        sweep.to_str().unwrap(),
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("case=missing_data: FAILED")
            && e.contains("1 of the sweep's cells did not finish"),
        "{e}"
    );

    let states = status_of(&dir);
    assert_eq!(states[0].state, CellState::Done);
    match &states[1].state {
        CellState::Failed(why) => assert!(
            why.contains("/nonexistent/data.parquet is missing"),
            "{why}"
        ),
        s => panic!("{s:?}"),
    }
    match &states[2].state {
        CellState::Invalid(why) => assert!(why.contains("lstm"), "{why}"),
        s => panic!("{s:?}"),
    }
    // the status table quotes the error
    let o = fbm(&["sweep", "status", dir.to_str().unwrap()]);
    ok(&o);
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(
        table.contains("failed") && table.contains("is missing"),
        "{table}"
    );
    assert!(
        table.contains("3 cells: 1 done, 1 failed, 1 invalid"),
        "{table}"
    );
    let _ = std::fs::remove_dir_all(&tmp);
}

#[test]
fn table3_mini_plans_81_cells_of_one_size() {
    let plan = plan_of("sweeps/table3_mini.toml");
    assert_eq!(plan.cells.len(), 3 * 2 * 4 * 3 + 3 * 3);
    assert!(
        plan.cells.iter().all(|c| c.invalid.is_none()),
        "{:?}",
        plan.cells.iter().find(|c| c.invalid.is_some())
    );
    for method in ["fb", "hilp", "fb_stack", "fbm"] {
        for domain in ["walker", "quadruped", "cheetah"] {
            for setting in ["noisy", "flickering"] {
                let seeds: Vec<u64> = plan
                    .cells
                    .iter()
                    .filter(|c| c.method == method && c.domain == domain && c.setting == setting)
                    .map(|c| c.seed)
                    .collect();
                assert_eq!(seeds, [0, 1, 2], "{method} {domain} {setting}");
            }
        }
    }
    let oracle: Vec<(String, String, u64)> = plan
        .cells
        .iter()
        .filter(|c| c.method == "mdp")
        .map(|c| (c.domain.clone(), c.setting.clone(), c.seed))
        .collect();
    assert_eq!(oracle.len(), 9);
    assert!(oracle.iter().all(|(_, s, _)| s == "none"));
    // the seed axis is the slowest: the first 27 cells are seed 0's whole table
    assert!(plan.cells[..27].iter().all(|c| c.seed == 0));
    // the 54 committed cells keep their names
    let committed = std::fs::read_dir(repo("results/table3_mini"))
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect::<Vec<_>>();
    assert_eq!(committed.len(), 54);
    for name in &committed {
        assert!(plan.cells.iter().any(|c| &c.name == name), "{name}");
    }
    for c in &plan.cells {
        let cfg = cell_config(c);
        let text = c.config.as_ref().unwrap();
        // one size, data, budget and protocol for every method and domain
        assert_eq!(
            (
                cfg.run.steps,
                cfg.eval.every,
                cfg.eval.episodes,
                cfg.eval.labels
            ),
            (100_000, 20_000, 5, 10_000),
            "{}",
            c.name
        );
        for line in [
            "batch_size = 128",
            "z_dim = 50",
            "forward_hidden = 128",
            "backward_hidden = 128",
            "actor_hidden = 128",
            "preprocessor_dim = 128",
            &format!("path = \"datasets/{}_rnd_200.parquet\"", c.domain),
        ] {
            assert!(text.contains(line), "{}: no `{line}`", c.name);
        }
        // the memory's sizes only where the method has a memory (resolved configs keep what the method reads)
        assert_eq!(
            text.contains("gru_dim = 128"),
            c.method == "fbm",
            "{}: gru_dim",
            c.name
        );
        let occlusion = match c.setting.as_str() {
            "noisy" => "noisy:0.2",
            "flickering" => "flickering:0.2",
            _ => "none",
        };
        assert!(
            text.contains(&format!("occlusion_f = \"{occlusion}\"")),
            "{}",
            c.name
        );
        assert!(
            text.contains(&format!("occlusion_b = \"{occlusion}\"")),
            "{}",
            c.name
        );
        match c.method.as_str() {
            "fbm" => assert!(text.contains("l = 4\nl_b = 4") && text.contains("on = \"all\"")),
            "fb_stack" => assert!(text.contains("[agent.stack]\nb_relu = false\nl = 4\nl_b = 4")),
            "hilp" => {
                assert!(text.contains("phi_hidden = 128"), "{}", c.name);
                // the paper's per-domain settings: walker γ_H 0.96, quadruped the Q-loss, cheetah the defaults
                let (discount, q_loss) = match c.domain.as_str() {
                    "walker" => ("phi_discount = 0.96", "q_loss = false"),
                    "quadruped" => ("phi_discount = 0.98", "q_loss = true"),
                    _ => ("phi_discount = 0.98", "q_loss = false"),
                };
                assert!(text.contains(discount), "{}", c.name);
                assert!(text.contains(q_loss), "{}", c.name);
            }
            _ => {}
        }
    }
}

/// The long-sweep workflow: export the finished cells' small files, report from them, and a later run on
/// another folder runs only the cells missing there, to the same evaluations.
#[test]
#[ignore = "slow (about 45 s): scripts/test.sh runs it; by hand: cargo test --release -- --ignored slow_"]
fn slow_exported_results_are_reported_and_skipped_by_a_later_run() {
    let tmp = tmpdir("sweep-results");
    let first = tmp.join("first");
    let results = tmp.join("results");
    let smoke = repo("sweeps/smoke.toml");
    let smoke = smoke.to_str().unwrap();
    ok(&sweep_run(smoke, &first, &[]).output().unwrap());
    ok(&fbm(&[
        "sweep",
        "export",
        first.to_str().unwrap(),
        "--to",
        results.to_str().unwrap(),
    ]));
    let cells = [
        "method=fb__seed=0",
        "method=fb__seed=1",
        "method=hilp__seed=0",
        "method=hilp__seed=1",
    ];
    for c in cells {
        let mut files: Vec<String> = std::fs::read_dir(results.join(c))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        files.sort();
        assert_eq!(
            files,
            [
                "config.toml",
                "eval.csv",
                "run.json",
                "timing.csv",
                "train.csv"
            ],
            "{c}"
        );
    }
    // a second export writes nothing
    let o = fbm(&[
        "sweep",
        "export",
        first.to_str().unwrap(),
        "--to",
        results.to_str().unwrap(),
    ]);
    ok(&o);
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("0 cells written"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );

    // `fbm report` reads the results folder itself: both methods, two seeds each
    let rep = tmp.join("report");
    let o = fbm(&[
        "report",
        results.to_str().unwrap(),
        "--out",
        rep.to_str().unwrap(),
        "--no-figures",
        "--reps",
        "200",
    ]);
    ok(&o);
    let table = String::from_utf8_lossy(&o.stdout);
    for m in ["fb", "hilp"] {
        let row = table
            .lines()
            .find(|l| l.starts_with(m) && l.contains("walker/noisy"))
            .unwrap_or_else(|| panic!("{table}"));
        assert!(row.trim_end().ends_with(" 2"), "{row}");
    }

    // one cell missing, one whose committed config differs: a run elsewhere runs exactly those two
    std::fs::remove_dir_all(results.join("method=hilp__seed=1")).unwrap();
    let other = results.join("method=fb__seed=1/config.toml");
    let text = std::fs::read_to_string(&other).unwrap();
    std::fs::write(&other, text.replace("seed = 1", "seed = 7")).unwrap();
    let second = tmp.join("second");
    let r = results.to_str().unwrap();
    let o = sweep_run(smoke, &second, &["--results", r])
        .output()
        .unwrap();
    ok(&o);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("2 of 4 cells are finished in"), "{e}");
    for (c, ran) in [
        (cells[0], false),
        (cells[1], true),
        (cells[2], false),
        (cells[3], true),
    ] {
        let run = second.join("cells").join(c).join("run");
        assert_eq!(run.join("eval.csv").is_file(), ran, "{c}");
        if ran {
            // the rerun gives the first run's evaluations exactly
            assert_eq!(
                std::fs::read_to_string(run.join("eval.csv")).unwrap(),
                std::fs::read_to_string(first.join("cells").join(c).join("run/eval.csv")).unwrap(),
                "{c}"
            );
        }
    }
    // status counts the committed cells
    let o = fbm(&[
        "sweep",
        "status",
        second.to_str().unwrap(),
        "--results",
        r,
        "--json",
    ]);
    ok(&o);
    let states: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let names: Vec<(&str, &str)> = states
        .as_array()
        .unwrap()
        .iter()
        .map(|s| (s["cell"].as_str().unwrap(), s["state"].as_str().unwrap()))
        .collect();
    assert_eq!(
        names,
        [
            (cells[0], "committed"),
            (cells[1], "done"),
            (cells[2], "committed"),
            (cells[3], "done")
        ]
    );
    let _ = std::fs::remove_dir_all(&tmp);
}

/// Every oracle cell of a changed-dynamics sweep trains on one dataset of its own, collected at the dynamics
/// it is evaluated at (×2.0), `episodes` long, and is evaluated there alone, once per seed and domain; every
/// other cell trains on the ×0.5/×1.5 union and is evaluated at ×1.0 and ×2.0 (the paper's Table 4).
fn assert_oracles_train_where_they_are_evaluated(plan: &Plan, episodes: usize, seeds: usize) {
    let two = fbm::env::Dynamics {
        mass: 2.0,
        damping: 2.0,
        set_const: true,
    };
    let mut oracles = 0;
    for c in &plan.cells {
        let cfg = cell_config(c);
        let data: Vec<(f64, f64)> = cfg
            .data
            .datasets
            .iter()
            .map(|d| {
                let dy = d
                    .dynamics
                    .expect("a changed-dynamics dataset names its dynamics");
                (dy.mass, dy.damping)
            })
            .collect();
        let evaluated: Vec<(f64, f64)> = cfg
            .eval
            .dynamics
            .iter()
            .map(|d| (d.mass, d.damping))
            .collect();
        if c.method == "mdp" {
            oracles += 1;
            assert_eq!(data, [(2.0, 2.0)], "{}", c.name);
            assert_eq!(evaluated, [(2.0, 2.0)], "{}", c.name);
            assert_eq!(cfg.setting(&two), "dynamics_2x", "{}", c.name);
            let d = &cfg.data.datasets[0];
            assert!(d.path.to_string_lossy().contains("mass2.0"), "{}", c.name);
            let collect = d
                .collect
                .as_ref()
                .expect("the oracle's data is collected when missing");
            assert_eq!(collect.episodes, episodes, "{}", c.name);
        } else {
            assert_eq!(data, [(0.5, 0.5), (1.5, 1.5)], "{}", c.name);
            assert_eq!(evaluated, [(1.0, 1.0), (2.0, 2.0)], "{}", c.name);
        }
    }
    assert_eq!(oracles, 3 * seeds);
}

#[test]
fn table4_mini_plans_45_cells_and_its_oracle_trains_at_2x() {
    let plan = plan_of("sweeps/table4_mini.toml");
    assert_eq!(plan.cells.len(), 4 * 3 * 3 + 3 * 3);
    assert!(
        plan.cells.iter().all(|c| c.invalid.is_none()),
        "{:?}",
        plan.cells.iter().find(|c| c.invalid.is_some())
    );
    assert_oracles_train_where_they_are_evaluated(&plan, 200, 3);
    assert!(plan.cells[..15].iter().all(|c| c.seed == 0));
    for c in &plan.cells {
        let cfg = cell_config(c);
        // Table 3-mini's size and protocol in every cell
        assert_eq!(
            (
                cfg.run.steps,
                cfg.eval.every,
                cfg.eval.episodes,
                cfg.eval.labels
            ),
            (100_000, 20_000, 5, 10_000),
            "{}",
            c.name
        );
        let text = c.config.as_ref().unwrap();
        for line in [
            "batch_size = 128\n",
            "z_dim = 50\n",
            "forward_hidden = 128\n",
        ] {
            assert!(text.contains(line), "{}: no `{line}`", c.name);
        }
        assert_eq!(
            text.contains("gru_dim = 128\n"),
            c.method == "fbm",
            "{}: gru_dim",
            c.name
        );
        for d in &cfg.data.datasets {
            assert_eq!(d.collect.as_ref().unwrap().episodes, 200, "{}", c.name);
            assert_eq!(d.collect.as_ref().unwrap().seed, 0, "{}", c.name);
        }
    }
}

/// The combined cells: batch 512 and widths 256 together, 300k updates, on the probe's base data and
/// evaluation, seed 0, one cell per domain.
#[test]
fn the_scale_probe_combined_cells_join_batch_and_widths() {
    let plan = plan_of("sweeps/scale_probe_combined.toml");
    assert_eq!(plan.cells.len(), 2);
    for c in &plan.cells {
        assert!(
            c.invalid.is_none() && c.method == "mdp" && c.seed == 0,
            "{}",
            c.name
        );
        let cfg = cell_config(c);
        assert_eq!(
            (
                cfg.run.steps,
                cfg.eval.every,
                cfg.eval.episodes,
                cfg.eval.labels
            ),
            (300_000, 20_000, 10, 10_000),
            "{}",
            c.name
        );
        assert_eq!(
            cfg.setting(&cfg.eval_dynamics()[0]),
            "combined",
            "{}",
            c.name
        );
        let text = c.config.as_ref().unwrap();
        let mut want = vec!["batch_size = 512\n".to_string(), "z_dim = 50\n".to_string()];
        for key in [
            "preprocessor_dim",
            "forward_hidden",
            "backward_hidden",
            "actor_hidden",
        ] {
            want.push(format!("{key} = 256\n"));
        }
        want.push(format!("path = \"datasets/{}_rnd_200.parquet\"", c.domain));
        for line in want {
            assert!(text.contains(&line), "{}: no `{line}`", c.name);
        }
    }
    assert_eq!(
        plan.cells
            .iter()
            .map(|c| c.domain.as_str())
            .collect::<Vec<_>>(),
        ["walker", "quadruped"]
    );
}

#[test]
fn the_scale_probe_changes_one_factor_at_a_time() {
    let plan = plan_of("sweeps/scale_probe.toml");
    assert_eq!(plan.cells.len(), 2 * 2 * 4);
    assert!(
        plan.cells
            .iter()
            .all(|c| c.invalid.is_none() && c.method == "mdp")
    );
    // seed 0's four walker cells come first
    assert!(
        plan.cells[..4]
            .iter()
            .all(|c| c.seed == 0 && c.domain == "walker")
    );
    for c in &plan.cells {
        let text = c.config.as_ref().unwrap();
        let factor = &c.labels.iter().find(|(a, _)| a == "factor").unwrap().1;
        let cfg = cell_config(c);
        // the paper's evaluation in every cell
        assert_eq!(
            (cfg.eval.every, cfg.eval.episodes, cfg.eval.labels),
            (20_000, 10, 10_000)
        );
        let steps = if matches!(factor.as_str(), "budget" | "data") {
            300_000
        } else {
            100_000
        };
        assert_eq!(cfg.run.steps, steps, "{}", c.name);
        let batch = if factor == "batch" { 512 } else { 128 };
        assert!(
            text.contains(&format!("batch_size = {batch}\n")),
            "{}",
            c.name
        );
        let width = if factor == "widths" { 256 } else { 128 };
        for key in [
            "preprocessor_dim",
            "forward_hidden",
            "backward_hidden",
            "actor_hidden",
        ] {
            assert!(
                text.contains(&format!("{key} = {width}\n")),
                "{}: {key}",
                c.name
            );
        }
        assert!(text.contains("z_dim = 50\n"), "{}", c.name);
        let episodes = if factor == "data" { 1000 } else { 200 };
        assert_eq!(cfg.data.datasets.len(), 1);
        assert!(
            text.contains(&format!(
                "path = \"datasets/{}_rnd_{episodes}.parquet\"",
                c.domain
            )),
            "{}",
            c.name
        );
    }
}
