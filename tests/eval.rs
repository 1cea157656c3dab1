//! Zero-shot evaluation (`train::eval`) against direct computations: which states task inference labels,
//! their rewards relabelled by the simulator under the asked dynamics, the view B reads there, FB's z
//! written out, and rollouts under changed dynamics checked through the physics' masses.

use std::cell::RefCell;
use std::path::Path;

use crate::common;
use common::{fbm, ok, tiny_config, tmpdir};

use burn::backend::NdArray;
use fbm::agents::core::nets::{Archi, Inputs};
use fbm::agents::fb::FbModel;
use fbm::agents::fb::policy::FbZeroShot;
use fbm::agents::{Dims, LabelInput, ZeroShot};
use fbm::collect;
use fbm::data::views::Views;
use fbm::env::{Domain, Dynamics, Env, Environment, Occlusion, Simulator, Task};
use fbm::rollout::Policy;
use fbm::train::eval::{EvalSpec, evaluate, infer_task_z};

type I = NdArray;

/// A real FB model that records what task inference hands it and what its policy sees.
struct Recording {
    inner: FbZeroShot<I>,
    inferred: RefCell<Vec<(Vec<f32>, Vec<usize>, Vec<f32>)>>,
    seen: RefCell<Vec<Vec<f32>>>,
}

impl ZeroShot for Recording {
    fn z_dim(&self) -> usize {
        self.inner.z_dim()
    }
    fn label_input(&self) -> LabelInput {
        self.inner.label_input()
    }
    fn infer_z(&self, labels: &[f32], t_last: &[usize], rewards: &[f32]) -> Vec<f32> {
        self.inferred
            .borrow_mut()
            .push((labels.to_vec(), t_last.to_vec(), rewards.to_vec()));
        self.inner.infer_z(labels, t_last, rewards)
    }
    fn infer_goal_z(&self, label: &[f32], t_last: usize) -> Vec<f32> {
        self.inner.infer_goal_z(label, t_last)
    }
    fn policy(&self, z: Vec<f32>) -> Box<dyn Policy + '_> {
        Box::new(ZeroActions {
            seen: &self.seen,
            act: self.inner.dims.act,
            n: z.len() / self.z_dim(),
        })
    }
}

/// Zero actions, recording every observation batch it is shown.
struct ZeroActions<'a> {
    seen: &'a RefCell<Vec<Vec<f32>>>,
    act: usize,
    n: usize,
}

impl Policy for ZeroActions<'_> {
    fn reset(&mut self) {}
    fn act(&mut self, obs: &[f32]) -> Vec<f32> {
        self.seen.borrow_mut().push(obs.to_vec());
        vec![0.0; self.n * self.act]
    }
}

fn recording_fb(domain: Domain) -> Recording {
    let (od, ad) = (domain.obs_dim(), domain.act_dim());
    let archi = Archi {
        z_dim: 6,
        preprocessor_dim: 16,
        forward_hidden: 16,
        backward_hidden: 16,
        actor_hidden: 16,
    };
    let dev = Default::default();
    Recording {
        inner: FbZeroShot {
            model: FbModel::<I>::with_inputs(od, ad, od, &archi, Inputs::Flat, &dev),
            dims: Dims {
                obs: od,
                act: ad,
                goal: od,
            },
            device: dev,
        },
        inferred: RefCell::new(Vec::new()),
        seen: RefCell::new(Vec::new()),
    }
}

/// Task inference on a small random dataset whose B view flickers (p = 0.5) and whose F view is exact: every
/// label is the B-view row of the dataset state at its time index (never the F view), its reward is the
/// simulator's at that state's stored physics under mass × 2 (uniform scaling leaves it equal to the nominal
/// one: walker's rewards read positions, orientations and centre-of-mass velocities), and
/// FB's z is √d · normalise(mean_k r_k B(label_k)), written out here from B's outputs.
#[test]
fn task_inference_labels_states_as_written_out() {
    let _serial = common::serial();
    let domain = Domain::Walker;
    let ds = collect::random::collect(
        domain,
        collect::Collector::Random,
        3,
        1,
        Dynamics::default(),
        &|| {},
    )
    .unwrap();
    let views = Views::new(&ds, Occlusion::None, Occlusion::Flickering { p: 0.5 }, 4);
    let heavy = Dynamics {
        mass: 2.0,
        ..Dynamics::default()
    };
    let task: Task = "walker_run".parse().unwrap();
    let model = recording_fb(domain);
    let spec = EvalSpec {
        dataset: &ds,
        views: &views,
        tasks: &[task],
        episodes: 1,
        labels: 200,
        occlusion: Occlusion::None,
        dynamics: heavy,
        seed: 7,
    };
    let z = infer_task_z(&model, &spec, task).unwrap();
    let (labels, t_last, rewards) = model.inferred.borrow()[0].clone();
    let od = domain.obs_dim();
    assert_eq!(
        (labels.len(), t_last.len(), rewards.len()),
        (200 * od, 200, 200)
    );
    let (b_view, f_view) = (views.b.obs(&ds), views.f.obs(&ds));
    let mut heavy_sim = Simulator::new(domain, heavy).unwrap();
    let mut nominal_sim = Simulator::new(domain, Dynamics::default()).unwrap();
    let mut zeroed = 0;
    for k in 0..200 {
        let label = &labels[k * od..(k + 1) * od];
        // the dataset rows at this time index whose B view is the label
        let rows: Vec<usize> = (0..ds.episodes())
            .map(|e| ds.episode_starts[e] + t_last[k])
            .filter(|&r| {
                r < ds.episode_starts[ds.episodes()] && &b_view[r * od..(r + 1) * od] == label
            })
            .collect();
        assert!(
            !rows.is_empty(),
            "label {k} is no B-view state at time {}",
            t_last[k]
        );
        assert!(
            (1..=ds.episode_len(0)).contains(&t_last[k]),
            "label {k} at time {}",
            t_last[k]
        );
        // a flickered (zero) label may match several episodes at this time: its reward must be one of theirs
        let reward_at = |sim: &mut Simulator, r: usize| {
            sim.set_state(ds.physics_row(r)).unwrap();
            sim.reward(task.index) as f32
        };
        let r = rows
            .iter()
            .copied()
            .find(|&r| reward_at(&mut heavy_sim, r) == rewards[k])
            .unwrap_or_else(|| {
                panic!(
                    "label {k}: reward {} is no candidate's under mass × 2",
                    rewards[k]
                )
            });
        if label.iter().all(|&v| v == 0.0) {
            zeroed += 1;
            assert_ne!(
                &f_view[r * od..(r + 1) * od],
                label,
                "a flickered label must come from B's view"
            );
        } else {
            assert_eq!(rows.len(), 1, "label {k}");
        }
        // uniform mass scaling leaves these centre-of-mass rewards unchanged, so mass × 2 is not told apart
        // from the nominal model here; the rollout test below checks the scaled physics
        assert_eq!(reward_at(&mut nominal_sim, r), rewards[k], "label {k}");
    }
    assert!(
        zeroed > 50,
        "p = 0.5 flickering should zero about half the labels, got {zeroed}"
    );

    // FB's task inference written out: B of each label, the reward-weighted mean, √d-normalised
    let dev = Default::default();
    let b = fbm::nn::to_vec(
        model
            .inner
            .model
            .nets
            .b
            .forward(fbm::nn::tensor2::<I>(&labels, 200, od, &dev)),
    );
    let d = model.z_dim();
    let mut mean = vec![0.0f64; d];
    for k in 0..200 {
        for j in 0..d {
            mean[j] += rewards[k] as f64 * b[k * d + j] as f64 / 200.0;
        }
    }
    let norm = mean.iter().map(|v| v * v).sum::<f64>().sqrt();
    for j in 0..d {
        let want = mean[j] * (d as f64).sqrt() / norm;
        assert!(
            (z[j] as f64 - want).abs() < 1e-5,
            "z[{j}] {} against {want}",
            z[j]
        );
    }
}

/// `evaluate` under mass × 2 rolls out the scaled model: the first observations its policy sees are those of
/// an env built here with the same reset seed and dynamics, whose physics' masses are twice the nominal
/// model's; the nominal env's trajectory differs.
#[test]
fn evaluation_rolls_out_the_scaled_model() {
    let _serial = common::serial();
    let domain = Domain::Walker;
    let ds = collect::random::collect(
        domain,
        collect::Collector::Random,
        2,
        1,
        Dynamics::default(),
        &|| {},
    )
    .unwrap();
    let views = Views::new(&ds, Occlusion::None, Occlusion::None, 0);
    let heavy = Dynamics {
        mass: 2.0,
        ..Dynamics::default()
    };
    let task: Task = "walker_walk".parse().unwrap();
    let model = recording_fb(domain);
    let spec = EvalSpec {
        dataset: &ds,
        views: &views,
        tasks: &[task],
        episodes: 1,
        labels: 50,
        occlusion: Occlusion::None,
        dynamics: heavy,
        seed: 11,
    };
    let returns = evaluate(&model, &spec).unwrap();
    assert_eq!(returns.len(), 1);
    let seen = model.seen.borrow();
    assert_eq!(
        seen.len(),
        1000,
        "one observation batch per step of the episode"
    );
    // the same episode written out: the reset seed of (task 0, episode 0) as evaluation derives it
    let (reset_seed, _, _) = fbm::rollout::episode_seeds(spec.seed ^ 1 << 32, 0);
    let od = domain.obs_dim();
    let run = |dynamics: Dynamics| -> (Vec<Vec<f32>>, Vec<f64>) {
        let mut env = Env::new(task, reset_seed, dynamics).unwrap();
        let mut obs = vec![0.0; od];
        env.reset(&mut obs).unwrap();
        let mut out = vec![obs.clone()];
        for _ in 0..999 {
            env.step(&vec![0.0; domain.act_dim()], &mut obs).unwrap();
            out.push(obs.clone());
        }
        (out, env.simulator().physics().body_mass().to_vec())
    };
    let (scaled, masses) = run(heavy);
    let (nominal, nominal_masses) = run(Dynamics::default());
    for (m, n) in masses.iter().zip(&nominal_masses) {
        assert!((m - 2.0 * n).abs() < 1e-12, "mass {m} against 2 × {n}");
    }
    assert_eq!(
        &seen[..],
        &scaled[..],
        "evaluation's observations are the scaled env's"
    );
    assert_ne!(
        &seen[..],
        &nominal[..],
        "the nominal env's trajectory is another"
    );
}

/// The oracle sees true states whatever the occlusion asked for: both training views and the evaluation
/// rollouts' occlusion are `none` for `mdp`, and as asked for every other method.
#[test]
fn the_oracle_sees_true_states_whatever_the_occlusion() {
    let _serial = common::serial();
    use fbm::train::config::TrainConfig;
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/smoke.toml");
    for method in ["mdp", "fb", "fbm", "hilp"] {
        let overrides = [
            format!("run.method={method}"),
            "env.occlusion_f=flickering:0.3".to_string(),
            "env.occlusion_b=noisy:0.1".to_string(),
        ];
        let cfg = TrainConfig::load_with(&path, &[], &overrides).unwrap();
        let want = if method == "mdp" {
            (Occlusion::None, Occlusion::None)
        } else {
            (
                Occlusion::Flickering { p: 0.3 },
                Occlusion::Noisy { std: 0.1 },
            )
        };
        assert_eq!(cfg.views(), want, "{method}");
    }
}

/// A `--rewards` Parquet file with columns `__index_level_0__` (int64), `row` (int64) and `reward` (float).
fn write_rewards_parquet(path: &Path, rows: &[i64], rewards: &[f32]) {
    use parquet::data_type::{FloatType, Int64Type};
    use parquet::file::writer::SerializedFileWriter;
    let schema = parquet::schema::parser::parse_message_type(
        "message schema { required int64 __index_level_0__; required int64 row; required float reward; }",
    )
    .unwrap();
    let file = std::fs::File::create(path).unwrap();
    let mut w =
        SerializedFileWriter::new(file, std::sync::Arc::new(schema), Default::default()).unwrap();
    let mut rg = w.next_row_group().unwrap();
    let index: Vec<i64> = (0..rows.len() as i64).collect();
    for c in 0..3 {
        let mut col = rg.next_column().unwrap().unwrap();
        match c {
            0 => col.typed::<Int64Type>().write_batch(&index, None, None),
            1 => col.typed::<Int64Type>().write_batch(rows, None, None),
            _ => col.typed::<FloatType>().write_batch(rewards, None, None),
        }
        .unwrap();
        col.close().unwrap();
    }
    rg.close().unwrap();
    w.close().unwrap();
}

fn json(o: &std::process::Output) -> serde_json::Value {
    ok(o);
    serde_json::from_slice(&o.stdout).unwrap()
}

/// `fbm prompt` by task equals `fbm eval` on that task (same z inference and episode seeds: the same
/// returns bit for bit); by rewards, the task prompt's own labelled rows and rewards (`--labels-out`) give
/// the same z and returns bit for bit; by a stored z (`--save-z`) the same returns; every rollout is scored
/// on all four tasks. Bad prompt files are one sentence naming the file, exit 1, and write nothing.
#[test]
fn prompts_by_task_rewards_and_z_agree_with_eval() {
    let _serial = common::serial();
    let dir = tmpdir("prompt");
    let cfg = dir.join("c.toml");
    std::fs::write(&cfg, tiny_config(&dir, 20, 20)).unwrap();
    let run = dir.join("run");
    common::train(&cfg, &run, &[]);
    let (run_s, d) = (run.to_str().unwrap(), |f: &str| {
        dir.join(f).to_str().unwrap().to_string()
    });
    let base = [
        "prompt",
        "--checkpoint",
        run_s,
        "--episodes",
        "2",
        "--labels",
        "300",
        "--json",
    ];
    let with =
        |more: &[&str]| -> Vec<String> { base.iter().chain(more).map(|s| s.to_string()).collect() };
    let call = |args: Vec<String>| fbm(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let by_task = json(&call(with(&[
        "--task",
        "cheetah_run",
        "--save-z",
        &d("z.json"),
        "--labels-out",
        &d("labels.csv"),
    ])));
    // prompt's default seed is 1; eval's is training's evaluation seed, so name it
    let eval = json(&fbm(&[
        "eval",
        "--checkpoint",
        run_s,
        "--tasks",
        "cheetah_run",
        "--episodes",
        "2",
        "--labels",
        "300",
        "--seed",
        "1",
        "--json",
    ]));
    let returns = |v: &serde_json::Value, task: &str| -> Vec<f64> {
        v["tasks"]
            .as_array()
            .unwrap()
            .iter()
            .find(|t| t["task"] == task)
            .unwrap_or_else(|| panic!("no {task} in {v}"))["returns"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    assert_eq!(
        returns(&by_task, "cheetah_run"),
        returns(&eval, "cheetah_run")
    );
    assert_eq!(
        by_task["tasks"].as_array().unwrap().len(),
        4,
        "scored on every cheetah task"
    );
    let labels = std::fs::read_to_string(dir.join("labels.csv")).unwrap();
    assert_eq!(labels.lines().count(), 301);
    assert!(labels.starts_with("row,reward\n"));

    // the same rows and rewards as a user's file: the same z and returns (rollouts seeded as cheetah_run's,
    // the domain's first task... so name it to compare)
    let by_rewards = json(&call(with(&["--rewards", &d("labels.csv")])));
    let by_z = json(&call(with(&["--z", &d("z.json")])));
    let first: fbm::env::Task = "cheetah_walk".parse().unwrap();
    assert_eq!(
        first.domain.tasks().next().unwrap(),
        first,
        "prompts without --task roll out as the first task"
    );
    assert_eq!(
        by_rewards["z"], by_task["z"],
        "z from the same labels and rewards"
    );
    assert_eq!(by_rewards["z"], by_z["z"]);
    // the same file as Parquet (as pandas writes it: an int64 row column, a float reward column, and an
    // index column fbm does not read), written here with the parquet crate's own writer
    let (rows, rewards): (Vec<i64>, Vec<f32>) = labels
        .lines()
        .skip(1)
        .map(|l| {
            let (r, w) = l.split_once(',').unwrap();
            (r.parse::<i64>().unwrap(), w.parse::<f32>().unwrap())
        })
        .unzip();
    write_rewards_parquet(&dir.join("labels.parquet"), &rows, &rewards);
    let by_parquet = json(&call(with(&["--rewards", &d("labels.parquet")])));
    assert_eq!(by_parquet["z"], by_task["z"], "z from the Parquet labels");
    for t in [
        "cheetah_walk",
        "cheetah_run",
        "cheetah_walk_backward",
        "cheetah_run_backward",
    ] {
        assert_eq!(returns(&by_rewards, t), returns(&by_z, t), "{t}");
    }

    // bad files: one line naming the file, exit 1, no --save-z written
    let bad_csv = dir.join("bad.csv");
    for (text, what) in [
        ("reward,row\n1.0,x\n", "numbers"),
        ("state,value\n3,1.0\n", "row` and `reward"),
        ("row,reward\n99999999,1.0\n", "past the dataset"),
    ] {
        std::fs::write(&bad_csv, text).unwrap();
        let out = d("never.json");
        let o = call(with(&[
            "--rewards",
            bad_csv.to_str().unwrap(),
            "--save-z",
            &out,
        ]));
        assert_eq!(o.status.code(), Some(1));
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(
            e.contains(bad_csv.to_str().unwrap()) && e.contains(what),
            "{e}"
        );
        assert_eq!(e.trim().lines().count(), 1, "{e}");
        assert!(!Path::new(&out).exists());
    }
    let bad_parquet = dir.join("bad.parquet");
    std::fs::write(&bad_parquet, b"PAR1 not really").unwrap();
    let o = call(with(&["--rewards", bad_parquet.to_str().unwrap()]));
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("bad.parquet") && e.contains("Parquet"), "{e}");
    assert_eq!(e.trim().lines().count(), 1, "{e}");
    let bad_z = dir.join("z_short.json");
    std::fs::write(&bad_z, r#"{"z": [1.0, 2.0]}"#).unwrap();
    let o = call(with(&["--z", bad_z.to_str().unwrap()]));
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("z_short.json") && e.contains("8"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Goal prompts: z for a goal row is the model's goal inference, which for FB is task inference with that
/// row as the only labelled state with reward 1 (z = √d·B(g)/‖B(g)‖: the same z bit for bit as `--rewards`
/// with one row), and for HILP the least-squares z of that one labelled state (its minimum-norm solution is
/// φ(g) − φ̄, normalised: equal to float tolerance, the pseudo-inverse being computed in float64); a goal
/// given as the row's physics state gives the same z as the row where B sees true observations; the
/// rollouts report their distance to the goal; bad goal files are one sentence.
#[test]
fn goal_prompts_are_one_labelled_state_with_reward_one() {
    let _serial = common::serial();
    let dir = tmpdir("goal");
    let cfg = dir.join("c.toml");
    std::fs::write(&cfg, tiny_config(&dir, 20, 20)).unwrap();
    let row = 1037usize; // episode 1, step 36
    std::fs::write(dir.join("one.csv"), format!("row,reward\n{row},1\n")).unwrap();
    let z_of = |v: &serde_json::Value| -> Vec<f64> {
        v["z"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    for (method, exact) in [("fb", true), ("hilp", false)] {
        let run = dir.join(method);
        common::train(
            &cfg,
            &run,
            &[&format!("run.method={method}"), "env.occlusion_b=none"],
        );
        let call = |more: &[&str]| {
            let mut a = vec![
                "prompt",
                "--checkpoint",
                run.to_str().unwrap(),
                "--episodes",
                "2",
                "--json",
            ];
            a.extend(more);
            fbm(&a)
        };
        let by_goal = json(&call(&["--goal-row", &row.to_string()]));
        let by_rewards = json(&call(&["--rewards", dir.join("one.csv").to_str().unwrap()]));
        let (zg, zr) = (z_of(&by_goal), z_of(&by_rewards));
        let d = zg.len() as f64;
        let norm = zg.iter().map(|x| x * x).sum::<f64>().sqrt();
        assert!(
            (norm - d.sqrt()).abs() < 1e-4,
            "{method}: ‖z‖ = {norm}, √d = {}",
            d.sqrt()
        );
        let worst = zg
            .iter()
            .zip(&zr)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        println!("{method}: goal z vs one-row reward z, worst |Δ| {worst:e}");
        if exact {
            assert_eq!(zg, zr, "{method}");
        } else {
            assert!(worst < 1e-4, "{method}: {worst}");
        }
        // distances: per episode, the closest approach is at most the final and the mean distance
        let dist = by_goal["goal_distance"].as_array().unwrap();
        assert_eq!(dist.len(), 2);
        for e in dist {
            let (f, c, m) = (
                e["final"].as_f64().unwrap(),
                e["closest"].as_f64().unwrap(),
                e["mean"].as_f64().unwrap(),
            );
            assert!(c <= f && c <= m && c >= 0.0, "{e}");
        }
        // the baseline: a random z of norm √d, measured against the same goal on the same episodes
        let base = json(&call(&["--goal-row", &row.to_string(), "--random-z"]));
        let zb = z_of(&base);
        let nb = zb.iter().map(|x| x * x).sum::<f64>().sqrt();
        assert!(
            (nb - d.sqrt()).abs() < 1e-4 && zb != zg,
            "{method}: random z {zb:?}"
        );
        assert_eq!(base["goal_distance"].as_array().unwrap().len(), 2);
        // the same goal as a physics state
        let ds = fbm::data::store::load(&dir.join("data.parquet")).unwrap();
        let goal = dir.join("goal.json");
        std::fs::write(
            &goal,
            serde_json::json!({"physics": ds.physics_row(row)}).to_string(),
        )
        .unwrap();
        let by_state = json(&call(&["--goal", goal.to_str().unwrap()]));
        let worst = z_of(&by_state)
            .iter()
            .zip(&zg)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-5, "{method}: goal state vs goal row: {worst}");
        // rewards over physics states: labelled rows given as their states give the rows' z (B sees true
        // observations here); three rows with their own rewards
        let labelled = [(row, 1.0f32), (1500, 0.25), (77, -0.5)];
        let mut rows_csv = String::from("row,reward\n");
        let sd = ds.meta.physics_dim;
        let mut head: Vec<String> = (0..sd).map(|k| format!("phys_{k}")).collect();
        head.push("reward".into());
        let mut states_csv = head.join(",") + "\n";
        for (r, w) in labelled {
            rows_csv += &format!("{r},{w}\n");
            let p: Vec<String> = ds.physics_row(r).iter().map(|x| format!("{x:?}")).collect();
            states_csv += &format!("{},{w}\n", p.join(","));
        }
        std::fs::write(dir.join("rows3.csv"), rows_csv).unwrap();
        std::fs::write(dir.join("states3.csv"), states_csv).unwrap();
        let z_rows = z_of(&json(&call(&[
            "--rewards",
            dir.join("rows3.csv").to_str().unwrap(),
        ])));
        let z_states = z_of(&json(&call(&[
            "--rewards",
            dir.join("states3.csv").to_str().unwrap(),
        ])));
        let worst = z_rows
            .iter()
            .zip(&z_states)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        println!("{method}: z from rows vs from their physics states, worst |Δ| {worst:e}");
        assert!(worst < 1e-4, "{method}: {worst}");
    }
    // bad goals: one sentence naming the file or the argument, exit 1
    let run = dir.join("fb");
    let short = dir.join("short.json");
    std::fs::write(&short, r#"{"physics": [0.0, 1.0]}"#).unwrap();
    let few = dir.join("few.csv");
    std::fs::write(&few, "phys_0,phys_1,reward\n0.1,0.2,1.0\n").unwrap();
    for (args, says) in [
        (
            vec!["--goal", short.to_str().unwrap()],
            "short.json: a cheetah physics state has 18 values",
        ),
        (vec!["--goal-row", "x7"], "expected ROW or DATASET:ROW"),
        (
            vec!["--rewards", few.to_str().unwrap()],
            "found 2 `phys_` columns, but a cheetah physics state has 18",
        ),
        (vec!["--goal-row", "99999999"], "past the dataset"),
        (
            vec!["--goal-row", "0", "--dataset", "/nonexistent/moved.parquet"],
            "/nonexistent/moved.parquet: no such dataset file",
        ),
    ] {
        let mut a = vec![
            "prompt",
            "--checkpoint",
            run.to_str().unwrap(),
            "--episodes",
            "1",
        ];
        a.extend(args);
        let o = fbm(&a);
        assert_eq!(o.status.code(), Some(1), "{a:?}");
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(e.contains(says), "{a:?}: {e}");
        assert_eq!(e.trim().lines().count(), 1, "{e}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The dataset `tests/fixtures/cheetah_oracle` was trained on, collected into `dir` as its README says (its
/// config names the path it was made at, so callers pass this one with `--dataset`).
fn oracle_fixture_dataset(dir: &Path) -> std::path::PathBuf {
    let dataset = dir.join("cheetah_random_20.parquet");
    common::ok(&fbm(&[
        "collect",
        "--domain",
        "cheetah",
        "--episodes",
        "20",
        "--seed",
        "0",
        "--out",
        dataset.to_str().unwrap(),
    ]));
    dataset
}

/// A goal prompt on a trained oracle gets closer to its goal than a random z does, on the same episodes
/// (same seed). The model is a committed checkpoint (`tests/fixtures/cheetah_oracle`, its README says how it
/// was trained: the cheetah oracle, widths 128, batch 256, 20,000 updates on 20 random-action episodes), the
/// goals eight of its dataset's states drawn as `scripts/goal_check.py --seed 1` draws them. Measured when the
/// fixture was made: the closest approach is nearer with the goal's z on 8 of 8 goals (mean 0.212 against
/// 0.327), the mean distance over the episode on 7 of 8, the final distance on 5 of 8 (mean 0.588 against
/// 0.671). A broken goal inference (z not B(g), a wrong normalisation, the goal's observation built wrong)
/// loses this margin: a random z is what such a z amounts to.
#[test]
fn goal_prompts_on_a_trained_oracle_beat_a_random_z() {
    let _serial = common::serial();
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/cheetah_oracle");
    let goals: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture.join("goals.json")).unwrap())
            .unwrap();
    let goals = goals["goals"].as_array().unwrap();
    assert_eq!(goals.len(), 8);
    let dir = tmpdir("goal_oracle");
    let dataset = oracle_fixture_dataset(&dir);
    let ds = dataset.to_str().unwrap();
    // per goal: (final, closest, mean) averaged over the episodes, for the goal's z and a random z
    let mut goal_z = Vec::new();
    let mut random_z = Vec::new();
    for g in goals {
        let file = dir.join(format!("goal_{}.json", g["row"]));
        std::fs::write(
            &file,
            serde_json::json!({"physics": g["physics"]}).to_string(),
        )
        .unwrap();
        let call = |random: bool| {
            let mut a = vec![
                "prompt",
                "--checkpoint",
                fixture.to_str().unwrap(),
                "--goal",
                file.to_str().unwrap(),
                "--episodes",
                "2",
                "--seed",
                "1",
                "--dataset",
                ds,
                "--json",
            ];
            if random {
                a.push("--random-z");
            }
            let out = json(&fbm(&a));
            let d = out["goal_distance"].as_array().unwrap().clone();
            assert_eq!(d.len(), 2);
            let avg = |k: &str| d.iter().map(|e| e[k].as_f64().unwrap()).sum::<f64>() / 2.0;
            [avg("final"), avg("closest"), avg("mean")]
        };
        goal_z.push(call(false));
        random_z.push(call(true));
    }
    for (k, name) in ["final", "closest", "mean"].iter().enumerate() {
        let wins = goal_z
            .iter()
            .zip(&random_z)
            .filter(|(a, b)| a[k] < b[k])
            .count();
        let mean = |v: &[[f64; 3]]| v.iter().map(|x| x[k]).sum::<f64>() / v.len() as f64;
        let (mg, mr) = (mean(&goal_z), mean(&random_z));
        println!("{name}: the goal z is closer on {wins} of 8 goals (mean {mg:.3} vs {mr:.3})");
        assert!(
            mg < mr,
            "{name}: goal z mean {mg} is not below the random z's {mr}"
        );
        let need = if *name == "closest" { 7 } else { 5 };
        assert!(
            wins >= need,
            "{name}: the goal z is closer on only {wins} of 8 goals"
        );
    }
}

/// `scripts/label_curve.py` (docs/results.md, the scale probe's evaluation noise) re-evaluates every
/// checkpoint of a run with more labels. It first checks that `fbm eval` on the first checkpoint, at the
/// run's own label count, gives the run's `eval.csv` returns exactly, and refuses a run where it does not:
/// here a tiny run with evaluations at steps 20 and 40, then the same run with one return of its `eval.csv`
/// changed.
#[test]
fn label_curve_reevaluates_each_checkpoint_and_checks_the_first_against_the_run() {
    let _serial = common::serial();
    let dir = tmpdir("label_curve");
    let cfg = dir.join("c.toml");
    std::fs::write(&cfg, tiny_config(&dir, 40, 20)).unwrap();
    let run = dir.join("run");
    common::train(&cfg, &run, &[]);
    let root = env!("CARGO_MANIFEST_DIR");
    let curve = |extra: &[&str]| {
        std::process::Command::new("python3")
            .arg(format!("{root}/scripts/label_curve.py"))
            .arg(&run)
            .args(["--labels", "400", "--fbm", env!("CARGO_BIN_EXE_fbm")])
            .args(extra)
            .output()
            .unwrap()
    };
    let out = dir.join("curve.json");
    let o = curve(&["--json", out.to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        stdout.contains(
            "step 20 re-evaluated with the run's labels gives its eval.csv's returns exactly"
        ),
        "{stdout}"
    );
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(j["steps"], serde_json::json!([20, 40]));
    // the run's own per-task score at step 40 is the IQM of its one episode: that episode's return
    let csv = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    let at40: f64 = csv
        .lines()
        .find(|l| l.starts_with("40,cheetah_run,0,"))
        .unwrap()
        .split(',')
        .nth(3)
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(j["run_iqm"]["40"]["cheetah_run"].as_f64(), Some(at40));
    // a run whose eval.csv the checkpoint does not reproduce is refused
    let changed = csv.replacen("20,cheetah_run,0,", "20,cheetah_run,0,1", 1);
    std::fs::write(run.join("eval.csv"), changed).unwrap();
    let o = curve(&[]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("not the run's eval.csv"));
}

/// `fbm prompt --values-out` on the trained cheetah oracle (`tests/fixtures/cheetah_oracle`), against the
/// definitions, from what other outputs of the same prompt record: the rollouts' states (`--states-out`,
/// whose rewards are relabelled here by the simulator from each physics state), the labelled rows and their
/// rewards (`--labels-out`) and z (`--save-z`). Per step t of each episode: `reward` is the task reward of
/// the state the step led to (dataset row t + 1), `return` is Σ_k γ^k r_{t+1+k} summed forwards to the
/// episode's end, and `q` is min over F's two heads of F(o_t, a_t, z)ᵀ w with o_t the state at row t, a_t
/// the action that left it (row t + 1 in the dataset layout) and w = mean_k r_k B(s_k) over the labelled
/// rows, whose √d-normalised direction is z. A HILP run is refused in one sentence naming the checkpoint and
/// its method, with no file written.
#[test]
fn a_prompts_critic_values_are_f_at_the_visited_states_beside_the_returns_earned_from_there() {
    use burn::backend::Autodiff;
    use fbm::agents::core::nets::Rows;
    let _serial = common::serial();
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/cheetah_oracle");
    let dir = tmpdir("values_out");
    let dataset = oracle_fixture_dataset(&dir);
    let (values, states, labels, zfile) = (
        dir.join("values.csv"),
        dir.join("states.parquet"),
        dir.join("labels.csv"),
        dir.join("z.json"),
    );
    let p = |x: &Path| x.to_str().unwrap().to_string();
    let out = fbm(&[
        "prompt",
        "--checkpoint",
        &p(&fixture),
        "--task",
        "cheetah_run",
        "--episodes",
        "2",
        "--labels",
        "2000",
        "--dataset",
        &p(&dataset),
        "--values-out",
        &p(&values),
        "--states-out",
        &p(&states),
        "--labels-out",
        &p(&labels),
        "--save-z",
        &p(&zfile),
        "--json",
    ]);
    ok(&out);
    let j = json(&out);
    // the run's FB discount, the paper's 0.98 (its config leaves agent.discount at the default)
    assert_eq!(j["values"]["discount"].as_f64(), Some(0.98));
    let gamma = 0.98f64;
    // values.csv: episode,t,q,reward,return
    let text = std::fs::read_to_string(&values).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("episode,t,q,reward,return"));
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 2 * 1000);
    let ds = fbm::data::store::load(&states).unwrap();
    assert_eq!(ds.episodes(), 2);
    let mut sim = Simulator::new(Domain::Cheetah, Dynamics::default()).unwrap();
    let k = Domain::Cheetah
        .task_names()
        .iter()
        .position(|t| *t == "run")
        .unwrap();
    // the model, loaded here, and w from the labelled rows of the run's dataset (B reads true states)
    let ck = fixture.join("checkpoints/latest");
    let cfg_text = std::fs::read_to_string(ck.join("config.toml")).unwrap();
    let c: toml::Table = toml::from_str(&cfg_text).unwrap();
    let section = c["agent"].as_table().unwrap().clone();
    let fb_cfg = fbm::agents::AgentConfig::parse("mdp".parse().unwrap(), &section).unwrap();
    let dims = Dims {
        obs: 17,
        act: 6,
        goal: 17,
    };
    let dev = Default::default();
    let agent = fbm::agents::fb::agent::load_fb_agent::<Autodiff<I>>(
        fb_cfg.as_fb().unwrap(),
        dims,
        &ck,
        &dev,
    )
    .unwrap();
    let m = &agent.model;
    let train_ds = fbm::data::store::load(&dataset).unwrap();
    let labelled: Vec<(usize, f64)> = std::fs::read_to_string(&labels)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| {
            let (r, w) = l.split_once(',').unwrap();
            (r.parse().unwrap(), w.parse().unwrap())
        })
        .collect();
    assert_eq!(labelled.len(), 2000);
    let d = m.z_dim;
    let mut w = vec![0.0f64; d];
    for &(row, r) in &labelled {
        let b = m.backward(Rows::new(train_ds.obs_row(row), 17), &dev);
        for (acc, x) in w.iter_mut().zip(&b) {
            *acc += r * *x as f64 / labelled.len() as f64;
        }
    }
    let norm = w.iter().map(|x| x * x).sum::<f64>().sqrt();
    let z: Vec<f32> =
        serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(&zfile).unwrap())
            .unwrap()["z"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect();
    for (zi, wi) in z.iter().zip(&w) {
        let want = wi * (d as f64).sqrt() / norm;
        assert!(
            (*zi as f64 - want).abs() < 1e-4,
            "z is not √d·w/|w|: {zi} vs {want}"
        );
    }
    let w32: Vec<f32> = w.iter().map(|&x| x as f32).collect();
    for e in 0..2 {
        let ep: Vec<&Vec<f64>> = rows.iter().filter(|r| r[0] == e as f64).collect();
        assert_eq!(ep.len(), 1000);
        let start = ds.episode(e).start;
        // rewards from the simulator at each state the steps led to
        let rewards: Vec<f64> = (0..1000)
            .map(|t| {
                sim.set_state(ds.physics_row(start + t + 1)).unwrap();
                sim.reward(k)
            })
            .collect();
        for t in 0..1000 {
            assert_eq!(ep[t][1], t as f64);
            assert!(
                (ep[t][3] - rewards[t]).abs() < 1e-9,
                "episode {e} t {t}: reward"
            );
        }
        for t in [0usize, 1, 499, 998, 999] {
            let g: f64 = (t..1000)
                .map(|s| gamma.powi((s - t) as i32) * rewards[s])
                .sum();
            assert!(
                (ep[t][4] - g).abs() < 1e-9 * g.max(1.0),
                "episode {e} t {t}: return {} vs {g}",
                ep[t][4]
            );
            let (o, a) = (ds.obs_row(start + t), ds.action_row(start + t + 1));
            let (q1, q2) = m.q_values(o, 17, a, 6, &z, &w32, &dev);
            let q = q1[0].min(q2[0]) as f64;
            assert!(
                (ep[t][2] - q).abs() < 1e-4 * q.abs().max(1.0),
                "episode {e} t {t}: q {} vs F(o_t, a_t, z)·w = {q}",
                ep[t][2]
            );
        }
        println!(
            "episode {e}: Q at t = 0 {:.2}, return earned {:.2}",
            ep[0][2], ep[0][4]
        );
    }
    // a HILP run has no F to read, FB-stack's F reads windows: each refused before its rollouts (HILP by its
    // method, FB-stack once its model is loaded), nothing written
    for (method, extra) in [("hilp", "\nphi_hidden = 32"), ("fb_stack", "")] {
        let hdir = tmpdir(&format!("values_out_{method}"));
        let hcfg = hdir.join("c.toml");
        let text = tiny_config(&hdir, 10, 0)
            .replace("method = \"fb\"", &format!("method = \"{method}\""))
            .replace(
                "[agent]\nbatch_size = 32",
                &format!("[agent]\nbatch_size = 32{extra}"),
            );
        std::fs::write(&hcfg, text).unwrap();
        let hrun = hdir.join("run");
        common::train(&hcfg, &hrun, &[]);
        let hvalues = hdir.join("values.csv");
        let o = fbm(&[
            "prompt",
            "--checkpoint",
            &p(&hrun),
            "--task",
            "cheetah_run",
            "--episodes",
            "1",
            "--values-out",
            &p(&hvalues),
        ]);
        assert_eq!(o.status.code(), Some(1), "{method}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains("--values-out") && err.contains(method) && err.contains(&p(&hrun)),
            "{method}: {err}"
        );
        assert!(!hvalues.exists(), "{method}");
        let _ = std::fs::remove_dir_all(&hdir);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `scripts/value_check.py` (docs/results.md, "The critic against the return it earns") over a tiny FB run's
/// two checkpoints: one row per (checkpoint, task) of the domain, and the row of step 40's `cheetah_run`
/// equal to the means computed here from `fbm prompt --values-out` on that checkpoint with the same seed,
/// episodes and labels: Q and G at t = 0 averaged over the episodes, and their per-episode means over
/// t < 500 averaged again; its score the prompt's mean return of the task.
#[test]
fn value_check_sets_each_checkpoints_critic_beside_its_returns() {
    let _serial = common::serial();
    let dir = tmpdir("value_check");
    let cfg = dir.join("c.toml");
    std::fs::write(&cfg, tiny_config(&dir, 40, 20)).unwrap();
    let run = dir.join("run");
    common::train(&cfg, &run, &[]);
    let root = env!("CARGO_MANIFEST_DIR");
    let table = dir.join("values.csv");
    let o = std::process::Command::new("python3")
        .arg(format!("{root}/scripts/value_check.py"))
        .arg(&run)
        .args([
            "--episodes",
            "2",
            "--labels",
            "300",
            "--fbm",
            env!("CARGO_BIN_EXE_fbm"),
        ])
        .args(["--csv", table.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&table).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 2 * 4, "two checkpoints × four cheetah tasks");
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let row = rows
        .iter()
        .find(|r| r[col("step")] == "40" && r[col("task")] == "cheetah_run")
        .unwrap();
    let got = |name: &str| row[col(name)].parse::<f64>().unwrap();
    // the same prompt by hand
    let values = dir.join("v.csv");
    let ck = run.join("checkpoints/step_40");
    let out = fbm(&[
        "prompt",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--task",
        "cheetah_run",
        "--episodes",
        "2",
        "--labels",
        "300",
        "--seed",
        "1",
        "--values-out",
        values.to_str().unwrap(),
        "--json",
    ]);
    ok(&out);
    let score = json(&out)["tasks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["task"] == "cheetah_run")
        .unwrap()["mean"]
        .as_f64()
        .unwrap();
    let v: Vec<Vec<f64>> = std::fs::read_to_string(&values)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
        .collect();
    let (mut q0, mut g0, mut qh, mut gh) = (0.0, 0.0, 0.0, 0.0);
    for e in 0..2 {
        let ep: Vec<&Vec<f64>> = v.iter().filter(|r| r[0] == e as f64).collect();
        q0 += ep[0][2] / 2.0;
        g0 += ep[0][4] / 2.0;
        let half: Vec<&&Vec<f64>> = ep.iter().filter(|r| r[1] < 500.0).collect();
        assert_eq!(half.len(), 500);
        qh += half.iter().map(|r| r[2]).sum::<f64>() / 500.0 / 2.0;
        gh += half.iter().map(|r| r[4]).sum::<f64>() / 500.0 / 2.0;
    }
    let close = |a: f64, b: f64, what: &str| {
        assert!(
            (a - b).abs() <= 1e-9 * b.abs().max(1.0),
            "{what}: {a} vs {b}"
        )
    };
    close(got("score"), score, "score");
    close(got("q0"), q0, "Q at t = 0");
    close(got("g0"), g0, "G at t = 0");
    close(got("q_half"), qh, "Q over t < 500");
    close(got("g_half"), gh, "G over t < 500");
    let _ = std::fs::remove_dir_all(&dir);
}
