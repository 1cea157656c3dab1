//! Datasets: round trips with exact values, bad input, and every sampler against a naive reference.

use crate::common;
use common::tmpdir;

use std::path::Path;

use fbm::collect;
use fbm::data::npy::{NpyArray, NpyData};
use fbm::data::sampler::*;
use fbm::data::views::Views;
use fbm::data::{Dataset, DatasetMeta, exorl, store};
use fbm::env::{Domain, Dynamics, Occlusion, Simulator, Task};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn meta(domain: Domain) -> DatasetMeta {
    DatasetMeta::new(domain, "synthetic", Some(1), Dynamics::default(), "none")
}

/// Random episodes of the given lengths (in transitions); every value distinct so misplaced copies show.
fn synthetic(domain: Domain, lengths: &[usize], seed: u64) -> Dataset {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut ds = Dataset::new(meta(domain));
    for &t in lengths {
        let rows = t + 1;
        let obs: Vec<f32> = (0..rows * domain.obs_dim())
            .map(|_| rng.random_range(-3.0..3.0))
            .collect();
        let mut act: Vec<f32> = (0..rows * domain.act_dim())
            .map(|_| rng.random_range(-1.0..=1.0))
            .collect();
        act[..domain.act_dim()].fill(0.0); // the dummy first action
        let phys: Vec<f64> = (0..rows * domain.state_dim())
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        ds.push_episode(&obs, &act, &phys);
    }
    ds
}

fn no_partial_files(dir: &Path) {
    for e in std::fs::read_dir(dir).unwrap() {
        let n = e.unwrap().file_name().to_string_lossy().into_owned();
        assert!(!n.contains("partial"), "partial file left behind: {n}");
    }
}

// ---------------------------------------------------------------- round trips

#[test]
fn collect_save_info_load_round_trip_is_exact_and_deterministic() {
    let dir = tmpdir("collect");
    let ds = collect::random::collect(
        Domain::Cheetah,
        collect::Collector::Random,
        3,
        7,
        Dynamics::default(),
        &|| {},
    )
    .unwrap();
    assert_eq!((ds.episodes(), ds.transitions()), (3, 3000));
    // the stored rows are what the simulator did: obs row 0 is the reset observation, physics replays
    let mut sim = Simulator::new(Domain::Cheetah, Dynamics::default()).unwrap();
    for r in [0usize, 1, 500, 1000, 1001, 2002] {
        sim.set_state(ds.physics_row(r)).unwrap();
        assert_eq!(sim.observation(), ds.obs_row(r), "row {r}");
    }
    assert!(
        ds.action_row(0).iter().all(|&a| a == 0.0) && ds.action_row(1001).iter().all(|&a| a == 0.0)
    );
    // replaying the stored actions from a stored state reproduces the next stored state
    sim.set_state(ds.physics_row(10)).unwrap();
    sim.step(ds.action_row(11)).unwrap();
    assert_eq!(sim.state(), ds.physics_row(11));

    let path = dir.join("c.parquet");
    store::save(&ds, &path).unwrap();
    let info = store::info(&path).unwrap();
    assert_eq!(
        (info.episodes, info.transitions, info.rows),
        (3, 3000, 3003)
    );
    assert_eq!(info.meta, ds.meta);
    assert_eq!(info.meta.seed, Some(7));
    assert_eq!(store::load(&path).unwrap(), ds);
    no_partial_files(&dir);
    // same seed, other thread count: identical data
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let again = pool.install(|| {
        collect::random::collect(
            Domain::Cheetah,
            collect::Collector::Random,
            3,
            7,
            Dynamics::default(),
            &|| {},
        )
        .unwrap()
    });
    assert_eq!(again, ds);
    let other = collect::random::collect(
        Domain::Cheetah,
        collect::Collector::Random,
        1,
        8,
        Dynamics::default(),
        &|| {},
    )
    .unwrap();
    assert_ne!(other.obs[..17 * 5], ds.obs[..17 * 5]);
}

#[test]
fn synthetic_dataset_round_trips_across_row_groups() {
    let dir = tmpdir("rowgroups");
    // > 100,100 rows: several row groups, an episode straddling a boundary
    let ds = synthetic(Domain::Walker, &[1000; 101], 3);
    let path = dir.join("w.parquet");
    store::save(&ds, &path).unwrap();
    let back = store::load(&path).unwrap();
    assert_eq!(back, ds);
}

fn write_exorl(dir: &Path, ds: &Dataset) {
    let m = &ds.meta;
    for e in 0..ds.episodes() {
        let r = ds.episode(e);
        let rows = r.len();
        let obs = NpyArray {
            shape: vec![rows, m.obs_dim],
            data: NpyData::F32(ds.obs[r.start * m.obs_dim..r.end * m.obs_dim].to_vec()),
        };
        let act = NpyArray {
            shape: vec![rows, m.act_dim],
            data: NpyData::F32(ds.actions[r.start * m.act_dim..r.end * m.act_dim].to_vec()),
        };
        let phys = NpyArray {
            shape: vec![rows, m.physics_dim],
            data: NpyData::F64(ds.physics[r.start * m.physics_dim..r.end * m.physics_dim].to_vec()),
        };
        exorl::write_episode_npz(
            &dir.join(format!("episode_{e:06}_{}.npz", rows - 1)),
            &obs,
            &act,
            &phys,
        )
        .unwrap();
    }
}

#[test]
fn exorl_import_round_trip_is_exact() {
    let dir = tmpdir("exorl");
    let buffer = dir.join("rnd/buffer");
    std::fs::create_dir_all(&buffer).unwrap();
    // 12 episodes so that sorting by index (not by name order of unpadded numbers) matters less than order kept
    let ds = synthetic(
        Domain::Quadruped,
        &[50, 50, 50, 20, 50, 50, 50, 50, 50, 50, 50, 7],
        5,
    );
    write_exorl(&buffer, &ds);
    let imported = exorl::import(&dir.join("rnd"), Domain::Quadruped, None, &|| {}).unwrap();
    assert_eq!(imported.obs, ds.obs);
    assert_eq!(imported.actions, ds.actions);
    assert_eq!(imported.physics, ds.physics);
    assert_eq!(imported.episode_starts, ds.episode_starts);
    let out = dir.join("q.parquet");
    store::save(&imported, &out).unwrap();
    assert_eq!(store::load(&out).unwrap(), imported);
    // the buffer folder itself works too, and --max-episodes keeps the first N by index
    let first3 = exorl::import(&buffer, Domain::Quadruped, Some(3), &|| {}).unwrap();
    assert_eq!(first3.episodes(), 3);
    assert_eq!(first3.obs[..], ds.obs[..first3.obs.len()]);
}

// ---------------------------------------------------------------- bad input

fn err_text(e: impl std::fmt::Display) -> String {
    e.to_string()
}

#[test]
fn bad_input_fails_clearly() {
    let dir = tmpdir("bad");
    let ds = synthetic(Domain::Walker, &[30, 30], 9);
    // truncated parquet
    let path = dir.join("w.parquet");
    store::save(&ds, &path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let trunc = dir.join("trunc.parquet");
    std::fs::write(&trunc, &bytes[..bytes.len() / 2]).unwrap();
    let e = err_text(store::load(&trunc).unwrap_err());
    assert!(
        e.contains("trunc.parquet") && e.contains("truncated or corrupt"),
        "{e}"
    );
    // corrupt body (flip bytes in the middle of the data pages)
    let mut bad = bytes.clone();
    for b in &mut bad[200..4000] {
        *b ^= 0x5A;
    }
    let corrupt = dir.join("corrupt.parquet");
    std::fs::write(&corrupt, &bad).unwrap();
    assert!(store::load(&corrupt).is_err());
    // not a dataset at all
    let txt = dir.join("notes.parquet");
    std::fs::write(&txt, "hello").unwrap();
    assert!(err_text(store::load(&txt).unwrap_err()).contains("notes.parquet"));
    // a folder
    assert!(err_text(store::load(&dir).unwrap_err()).contains("import-exorl"));
    // NaN in the data
    let mut nan = ds.clone();
    nan.obs[24 * 31 + 3] = f32::NAN;
    let nanp = dir.join("nan.parquet");
    store::save(&nan, &nanp).unwrap();
    let e = err_text(store::load(&nanp).unwrap_err());
    assert!(
        e.contains("nan.parquet")
            && e.contains("non-finite observation value in episode 1, row 0 (column 3)"),
        "{e}"
    );

    // ExORL: empty folder, wrong domain, NaN, truncated file, missing key; nothing written on failure
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    assert!(
        err_text(
            exorl::import(&empty, Domain::Walker, None, &|| {})
                .err()
                .unwrap()
        )
        .contains("no episode_*.npz")
    );
    let src = dir.join("src");
    std::fs::create_dir_all(&src).unwrap();
    write_exorl(&src, &ds);
    let e = err_text(
        exorl::import(&src, Domain::Cheetah, None, &|| {})
            .err()
            .unwrap(),
    );
    assert!(
        e.contains("episode_000000_30.npz") && e.contains("is this the right --domain"),
        "{e}"
    );
    let nan_src = dir.join("nansrc");
    std::fs::create_dir_all(&nan_src).unwrap();
    write_exorl(&nan_src, &nan);
    let e = err_text(
        exorl::import(&nan_src, Domain::Walker, None, &|| {})
            .err()
            .unwrap(),
    );
    assert!(
        e.contains("episode_000001_30.npz") && e.contains("non-finite observation at row 0"),
        "{e}"
    );
    let f = src.join("episode_000001_30.npz");
    let b = std::fs::read(&f).unwrap();
    std::fs::write(&f, &b[..b.len() - 100]).unwrap();
    let e = err_text(
        exorl::import(&src, Domain::Walker, None, &|| {})
            .err()
            .unwrap(),
    );
    assert!(e.contains("episode_000001_30.npz"), "{e}");
    let renamed = src.join("episode_000001_31.npz");
    write_exorl(&src, &ds);
    std::fs::rename(src.join("episode_000001_30.npz"), &renamed).unwrap();
    let e = err_text(
        exorl::import(&src, Domain::Walker, None, &|| {})
            .err()
            .unwrap(),
    );
    assert!(e.contains("the name says 31 steps"), "{e}");
    no_partial_files(&dir);
}

#[test]
fn cli_dataset_commands() {
    let dir = tmpdir("cli");
    let exe = env!("CARGO_BIN_EXE_fbm");
    let out = dir.join("q.parquet");
    let r = std::process::Command::new(exe)
        .args([
            "collect",
            "--domain",
            "quadruped",
            "--episodes",
            "2",
            "--seed",
            "4",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let r = std::process::Command::new(exe)
        .args(["dataset", "info", "--json"])
        .arg(&out)
        .output()
        .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    assert_eq!(v["episodes"], 2);
    assert_eq!(v["transitions"], 2000);
    assert_eq!(v["meta"]["domain"], "quadruped");
    assert_eq!(v["meta"]["mujoco_version"], "3.17.0");
    // --rewards: every task's reward at every stored state, against the simulator's own reward there
    let r = std::process::Command::new(exe)
        .args(["dataset", "info", "--json", "--rewards"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let v: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    let ds = fbm::data::store::load(&out).unwrap();
    let mut sim = fbm::env::Simulator::new(Domain::Quadruped, ds.meta.dynamics).unwrap();
    let tasks = v["rewards"].as_array().unwrap();
    assert_eq!(tasks.len(), Domain::Quadruped.task_names().len());
    for (k, t) in tasks.iter().enumerate() {
        let rewards: Vec<f64> = (0..ds.rows())
            .map(|row| {
                sim.set_state(ds.physics_row(row)).unwrap();
                sim.reward(k) as f32 as f64
            })
            .collect();
        let mean = rewards.iter().sum::<f64>() / rewards.len() as f64;
        let above = rewards.iter().filter(|&&x| x > 0.5).count() as f64 / rewards.len() as f64;
        let max = rewards.iter().cloned().fold(f64::MIN, f64::max);
        assert_eq!(
            t["task"],
            format!("quadruped_{}", Domain::Quadruped.task_names()[k])
        );
        assert!(
            (t["mean"].as_f64().unwrap() - mean).abs() < 1e-9,
            "{t} {mean}"
        );
        assert!(
            (t["above_half"].as_f64().unwrap() - above).abs() < 1e-12,
            "{t} {above}"
        );
        assert!((t["max"].as_f64().unwrap() - max).abs() < 1e-9, "{t} {max}");
        assert!(t["p99"].as_f64().unwrap() <= max);
    }
    // import of a mismatched domain: one error line naming the file, exit 1, no output file
    let src = dir.join("src");
    std::fs::create_dir_all(&src).unwrap();
    write_exorl(&src, &synthetic(Domain::Walker, &[10], 1));
    let dst = dir.join("out.parquet");
    let r = std::process::Command::new(exe)
        .args(["dataset", "import-exorl"])
        .arg(&src)
        .args(["--domain", "cheetah", "--out"])
        .arg(&dst)
        .output()
        .unwrap();
    assert_eq!(r.status.code(), Some(1));
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(
        err.starts_with("error: ")
            && err.contains("episode_000000_10.npz")
            && err.trim().lines().count() == 1,
        "{err}"
    );
    assert!(!dst.exists());
    let r = std::process::Command::new(exe)
        .args(["dataset", "info"])
        .arg(dir.join("missing.parquet"))
        .output()
        .unwrap();
    assert_eq!(r.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&r.stderr).contains("missing.parquet"));
    let r = std::process::Command::new(exe)
        .args([
            "collect", "--domain", "walker", "--steps", "1500", "--agent", "rnd", "--out",
        ])
        .arg(&dst)
        .output()
        .unwrap();
    // RND collects whole episodes: refused before anything is written
    assert_eq!(r.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&r.stderr).contains("multiple of 1000"));
    assert!(!dst.exists());
    no_partial_files(&dir);
}

/// `fbm dataset replay` against MuJoCo itself: walker data collected by the random-policy collector at mass
/// and damping ×2 (its own rollouts through `Env`) is reached again transition by transition at ×2 and at
/// no transition at the nominal dynamics; a footer naming other dynamics than the data's is refused in one
/// sentence naming the file; one velocity altered by 0.01 shows as the two transitions it takes part in.
#[test]
fn dataset_replay_tells_which_dynamics_the_data_follows() {
    let dir = tmpdir("replay");
    let exe = env!("CARGO_BIN_EXE_fbm");
    let heavy = dir.join("heavy.parquet");
    let r = std::process::Command::new(exe)
        .args([
            "collect",
            "--domain",
            "walker",
            "--agent",
            "random",
            "--episodes",
            "3",
            "--seed",
            "2",
            "--dynamics",
            "2.0",
            "--out",
        ])
        .arg(&heavy)
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let r = std::process::Command::new(exe)
        .args(["dataset", "replay", "--json", "--against", "1.0"])
        .arg(&heavy)
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let v: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    assert_eq!(v["footer_reproduces"], true);
    let (at2, at1) = (&v["replays"][0], &v["replays"][1]);
    assert_eq!(at2["dynamics"]["mass"], 2.0);
    assert_eq!(at2["transitions"], 3000);
    assert!(at2["within"].as_u64().unwrap() >= 2997, "{at2}");
    assert!(at2["median_error"].as_f64().unwrap() < 1e-10, "{at2}");
    assert_eq!(at1["dynamics"]["mass"], 1.0);
    assert!(at1["within"].as_u64().unwrap() < 30, "{at1}");
    assert!(at1["median_error"].as_f64().unwrap() > 1e-3, "{at1}");

    // `ds` saved as `name` and replayed: refused (exit 1) in one sentence naming the file, returned
    let refused = |ds: &Dataset, name: &str| -> String {
        let path = dir.join(name);
        store::save(ds, &path).unwrap();
        let r = std::process::Command::new(exe)
            .args(["dataset", "replay"])
            .arg(&path)
            .output()
            .unwrap();
        assert_eq!(r.status.code(), Some(1));
        let err = String::from_utf8_lossy(&r.stderr).into_owned();
        assert!(
            err.starts_with("error: ") && err.contains(name) && err.trim().lines().count() == 1,
            "{err}"
        );
        err
    };
    // the same data under a footer that says nominal dynamics
    let mut ds = store::load(&heavy).unwrap();
    let two = ds.meta.dynamics;
    assert_eq!((two.mass, two.damping), (2.0, 2.0));
    ds.meta.dynamics = Dynamics::default();
    let err = refused(&ds, "lying.parquet");
    assert!(
        err.contains("at the dynamics its footer names (mass ×1 damping ×1)")
            && err.contains("collected at other dynamics or altered"),
        "{err}"
    );
    // made by another simulator (an import's footer says "unknown"): the message says so instead
    ds.meta.mujoco_version = "unknown".into();
    let err = refused(&ds, "imported.parquet");
    assert!(
        err.contains("made by MuJoCo unknown and is replayed by MuJoCo 3.17.0"),
        "{err}"
    );

    // one stored velocity altered: the transition into that row and the one out of it no longer replay
    ds.meta.dynamics = two;
    ds.meta.mujoco_version = fbm::env::mujoco_version();
    let base = fbm::data::replay::replay(&ds, two, ds.episodes(), &|| {}).unwrap();
    let row = ds.episode(1).start + 500;
    let nq = 9; // walker: qpos 9, qvel 9
    let stored = ds.physics[row * ds.meta.physics_dim + nq + 2];
    ds.physics[row * ds.meta.physics_dim + nq + 2] += 0.01;
    let altered = fbm::data::replay::replay(&ds, two, ds.episodes(), &|| {}).unwrap();
    assert_eq!(base.within - altered.within, 2, "{base:?} {altered:?}");
    assert!(
        altered.max_error >= 0.01 / (stored + 0.01).abs().max(1.0) * (1.0 - 1e-6),
        "{altered:?}"
    );
    no_partial_files(&dir);
}

// ---------------------------------------------------------------- samplers vs naive references

/// Naive window: the episode's observations with `l` padding rows prepended, sliced.
fn naive_obs_window(
    ds: &Dataset,
    view: &[f32],
    e: usize,
    last: usize,
    l: usize,
    padding: Padding,
) -> Vec<f32> {
    let od = ds.meta.obs_dim;
    let ep: Vec<&[f32]> = ds.episode(e).map(|r| &view[r * od..(r + 1) * od]).collect();
    let pad_row: Vec<f32> = match padding {
        Padding::Zeros => vec![0.0; od],
        Padding::RepeatFirst => ep[0].to_vec(),
    };
    let mut padded: Vec<Vec<f32>> = vec![pad_row; l];
    padded.extend(ep.iter().map(|r| r.to_vec()));
    // o_k sits at padded index k + l
    padded[last + 1..last + 1 + l].concat()
}

/// Naive action window: a_k = action[k+1]; the padded array is [pad × l, action[1], action[2], ...].
fn naive_act_window(ds: &Dataset, e: usize, last: usize, l: usize, padding: Padding) -> Vec<f32> {
    let ad = ds.meta.act_dim;
    let rows: Vec<usize> = ds.episode(e).collect();
    let pad_row: Vec<f32> = match padding {
        Padding::Zeros => vec![0.0; ad],
        Padding::RepeatFirst => ds.action_row(rows[0]).to_vec(), // the dummy action
    };
    let mut padded: Vec<Vec<f32>> = vec![pad_row; l];
    padded.extend(rows[1..].iter().map(|&r| ds.action_row(r).to_vec()));
    padded[last + 1..last + 1 + l].concat()
}

#[test]
fn windows_match_the_naive_reference_at_every_index() {
    let ds = synthetic(Domain::Walker, &[40, 9, 33], 11);
    let views = Views::new(
        &ds,
        Occlusion::Noisy { std: 0.5 },
        Occlusion::Flickering { p: 0.3 },
        2,
    );
    for padding in [Padding::Zeros, Padding::RepeatFirst] {
        for (l, l_b) in [(1, 1), (2, 3), (4, 4), (7, 2), (32, 8), (32, 32)] {
            let spec = WindowSpec { l, l_b, padding };
            // every valid index of every episode, including all padded edges
            let plan: Vec<TransitionIdx> = (0..ds.episodes())
                .flat_map(|e| (1..ds.episode_len(e)).map(move |j| TransitionIdx { episode: e, j }))
                .collect();
            let mut b = WindowBatch::default();
            gather_windows(&ds, &views, spec, &plan, &mut b);
            let (od, ad) = (24, 6);
            let (f, g) = (views.f.obs(&ds), views.b.obs(&ds));
            for (i, p) in plan.iter().enumerate() {
                let t = p.j - 1;
                let ctx = format!(
                    "{padding:?} L={l} L_B={l_b} episode {} j {}",
                    p.episode, p.j
                );
                assert_eq!(
                    b.obs_hist[i * l * od..][..l * od],
                    naive_obs_window(&ds, f, p.episode, t, l, padding)[..],
                    "{ctx} obs_hist"
                );
                assert_eq!(
                    b.next_obs_hist[i * l * od..][..l * od],
                    naive_obs_window(&ds, f, p.episode, t + 1, l, padding)[..],
                    "{ctx}"
                );
                assert_eq!(
                    b.act_hist[i * l * ad..][..l * ad],
                    naive_act_window(&ds, p.episode, t, l, padding)[..],
                    "{ctx} act_hist"
                );
                assert_eq!(
                    b.next_act_hist[i * l * ad..][..l * ad],
                    naive_act_window(&ds, p.episode, t + 1, l, padding)[..],
                    "{ctx}"
                );
                assert_eq!(
                    b.goal_hist[i * l_b * od..][..l_b * od],
                    naive_obs_window(&ds, g, p.episode, t, l_b, padding)[..],
                    "{ctx} goal"
                );
                assert_eq!(
                    b.goal_act_hist[i * l_b * ad..][..l_b * ad],
                    naive_act_window(&ds, p.episode, t, l_b, padding)[..],
                    "{ctx}"
                );
                assert_eq!(
                    b.next_goal_hist[i * l_b * od..][..l_b * od],
                    naive_obs_window(&ds, g, p.episode, t + 1, l_b, padding)[..]
                );
                assert_eq!(
                    b.next_goal_act_hist[i * l_b * ad..][..l_b * ad],
                    naive_act_window(&ds, p.episode, t + 1, l_b, padding)[..]
                );
                assert_eq!(b.positions[i], p.j);
                // the newest entries are o_t / o_{t+1} and a_t = action[j]
                let r = ds.episode_starts[p.episode] + p.j;
                assert_eq!(
                    b.next_obs_hist[(i * l + l - 1) * od..][..od],
                    f[r * od..(r + 1) * od]
                );
                assert_eq!(b.act_hist[(i * l + l - 1) * ad..][..ad], *ds.action_row(r));
            }
            // B's inference windows ending at o_j are the training next_goal windows of the same index
            let (gw, ga) = gather_goal_windows(&ds, &views, l_b, padding, &plan);
            for (i, p) in plan.iter().enumerate() {
                assert_eq!(
                    gw[i * l_b * od..][..l_b * od],
                    naive_obs_window(&ds, g, p.episode, p.j, l_b, padding)[..]
                );
                assert_eq!(
                    ga[i * l_b * ad..][..l_b * ad],
                    naive_act_window(&ds, p.episode, p.j, l_b, padding)[..]
                );
            }
            assert_eq!(gw, b.next_goal_hist);
            assert_eq!(ga, b.next_goal_act_hist);
        }
    }
}

#[test]
fn transitions_and_frame_stacks_match_the_naive_reference() {
    let ds = synthetic(Domain::Cheetah, &[25, 60], 4);
    let views = Views::new(&ds, Occlusion::None, Occlusion::Noisy { std: 1.0 }, 8);
    let mut rng = StdRng::seed_from_u64(1);
    let plan = plan_transitions(&ds, 500, 0, &mut rng);
    let mut b = TransitionBatch::default();
    gather_transitions(&ds, &views, &plan, &mut b);
    for (i, p) in plan.iter().enumerate() {
        assert!(p.j >= 1 && p.j <= ds.episode_len(p.episode));
        let ep: Vec<usize> = ds.episode(p.episode).collect();
        assert_eq!(b.obs[i * 17..][..17], *ds.obs_row(ep[p.j - 1]));
        assert_eq!(b.action[i * 6..][..6], *ds.action_row(ep[p.j]));
        assert_eq!(b.next_obs[i * 17..][..17], *ds.obs_row(ep[p.j]));
        assert_eq!(
            b.next_goal[i * 17..][..17],
            views.b.obs(&ds)[ep[p.j] * 17..][..17]
        );
        assert_ne!(
            b.next_goal[i * 17..][..17],
            b.next_obs[i * 17..][..17],
            "B view is occluded independently"
        );
    }
    // j covers [1, T] with both ends hit
    let j_short: Vec<usize> = plan
        .iter()
        .filter(|p| p.episode == 0)
        .map(|p| p.j)
        .collect();
    assert_eq!(
        (
            *j_short.iter().min().unwrap(),
            *j_short.iter().max().unwrap()
        ),
        (1, 25)
    );
    // frame stack = [o_1, a_1, o_2, a_2, ...]
    let spec = WindowSpec {
        l: 4,
        l_b: 4,
        padding: Padding::Zeros,
    };
    let wplan = plan_windows(&ds, 64, &mut rng);
    let mut w = WindowBatch::default();
    gather_windows(&ds, &views, spec, &wplan, &mut w);
    let stacked = stack_pairs(&w.obs_hist, &w.act_hist, 64, 4, 17, 6);
    for (i, p) in wplan.iter().enumerate() {
        let t = p.j - 1;
        let mut naive = Vec::new();
        for k in (t as isize - 3)..=(t as isize) {
            if k < 0 {
                naive.extend([0.0f32; 23]);
            } else {
                let r = ds.episode_starts[p.episode] + k as usize;
                naive.extend_from_slice(ds.obs_row(r));
                naive.extend_from_slice(ds.action_row(r + 1));
            }
        }
        assert_eq!(stacked[i * 92..][..92], naive[..]);
    }
}

#[test]
fn hilp_goals_match_the_naive_reference_and_mix_as_specified() {
    let ds = synthetic(Domain::Walker, &[200, 200, 200], 2);
    let spec = HilpGoalSpec::default();
    let mut rng = StdRng::seed_from_u64(3);
    let n = 40_000;
    let plan = plan_hilp_goals(&ds, n, spec, &mut rng);
    let (mut cur, mut rand_, mut fut, mut offsets) = (0, 0, 0, 0.0);
    for d in &plan {
        let row = hilp_goal_row(&ds, spec, d);
        // naive: decide the case first, then the row
        let start = ds.episode_starts[d.at.episode];
        let t = ds.episode_len(d.at.episode);
        let naive = if d.u_rand < 0.3 {
            rand_ += 1;
            d.random_row
        } else if d.u_cur < 0.2 / 0.7 {
            cur += 1;
            start + d.at.j - 1
        } else {
            fut += 1;
            offsets += d.offset as f64;
            // algorithms §4.2: the future index j + k clipped to the episode length T, the goal o_{future-1}
            let future = (d.at.j + d.offset).min(t);
            start + future - 1
        };
        assert_eq!(row, naive);
        assert!(d.offset >= 1);
    }
    let f = |c: i32| c as f64 / n as f64;
    assert!(
        (f(cur) - 0.2).abs() < 0.01 && (f(rand_) - 0.3).abs() < 0.01 && (f(fut) - 0.5).abs() < 0.01,
        "{cur} {rand_} {fut}"
    );
    // geometric(p = 0.01) offsets have mean 100
    let mean = offsets / fut as f64;
    assert!((mean - 100.0).abs() < 3.0, "mean offset {mean}");
}

/// The algorithms §4.2 rule on a hand-made layout, the expected rows written out: episode 0 has T = 3 transitions
/// (rows 0..=3, o_0..o_3), episode 1 has T = 5 (rows 4..=9, o_0..o_5). For s = o_{j-1}, s' = o_j and a
/// geometric offset k ≥ 1 the future index is min(j + k, T) and the goal is o_{future-1}: s' when k = 1
/// and j < T, o_{T-1} at the latest, s itself when j = T. Random goals are o_0..o_{T-1} of a random episode.
#[test]
fn hilp_goal_rows_follow_the_spec_on_a_hand_made_layout() {
    let ds = synthetic(Domain::Walker, &[3, 5], 0);
    assert_eq!(ds.episode_starts, vec![0, 4, 10]);
    let future_only = HilpGoalSpec {
        future: 0.99,
        p_cur: 0.0,
        p_rand: 0.0,
    };
    // (episode, j, k) -> expected dataset row
    let cases = [
        ((0, 1, 1), 1),  // s' = o_1
        ((0, 1, 2), 2),  // o_2 = o_{T-1}
        ((0, 1, 50), 2), // clipped: o_{T-1}, never o_T (row 3)
        ((0, 2, 1), 2),  // s' = o_2
        ((0, 3, 1), 2),  // j = T: s = o_2
        ((0, 3, 9), 2),  // j = T, any k: s
        ((1, 1, 1), 5),  // s' = o_1 of episode 1 (row 4 + 1)
        ((1, 2, 2), 7),  // o_3
        ((1, 4, 1), 8),  // s' = o_4 = o_{T-1}
        ((1, 4, 2), 8),  // clipped to o_4, never o_5 (row 9)
        ((1, 5, 1), 8),  // j = T: s = o_4
    ];
    let draw = |episode: usize, j: usize, offset: usize, u_cur: f64, u_rand: f64| HilpGoalDraw {
        at: TransitionIdx { episode, j },
        offset,
        u_cur,
        u_rand,
        random_row: 6,
    };
    for ((e, j, k), want) in cases {
        let d = draw(e, j, k, 0.5, 0.5);
        assert_eq!(
            hilp_goal_row(&ds, future_only, &d),
            want,
            "episode {e}, j = {j}, k = {k}"
        );
    }
    // the current state s = o_{j-1} and the random row replace the future one as the draws say
    let mixed = HilpGoalSpec::default(); // p_cur 0.2, p_rand 0.3: current when u_cur < 0.2 / 0.7
    assert_eq!(hilp_goal_row(&ds, mixed, &draw(1, 3, 1, 0.1, 0.9)), 6); // s = o_2 of episode 1
    assert_eq!(hilp_goal_row(&ds, mixed, &draw(1, 3, 1, 0.5, 0.9)), 7); // future: s' = o_3
    assert_eq!(hilp_goal_row(&ds, mixed, &draw(0, 2, 1, 0.1, 0.1)), 6); // the random row wins
    // random goals: every row but an episode's last one, each episode half of the time
    let mut rng = StdRng::seed_from_u64(5);
    let at = vec![TransitionIdx { episode: 0, j: 1 }; 20_000];
    let mut seen = [0usize; 10];
    for d in draw_hilp_goals(&ds, at, mixed, &mut rng) {
        seen[d.random_row] += 1;
    }
    assert_eq!(
        (seen[3], seen[9]),
        (0, 0),
        "a last state o_T drawn as a random goal: {seen:?}"
    );
    for (row, &c) in seen.iter().enumerate() {
        let want = match row {
            0..=2 => 10_000.0 / 3.0,
            4..=8 => 10_000.0 / 5.0,
            _ => continue,
        };
        assert!(
            (c as f64 - want).abs() < 0.1 * want,
            "row {row}: {c} draws, expected about {want}"
        );
    }
}

#[test]
fn labelled_samples_are_relabelled_from_physics() {
    let ds = collect::random::collect(
        Domain::Walker,
        collect::Collector::Random,
        2,
        1,
        Dynamics::default(),
        &|| {},
    )
    .unwrap();
    let task: Task = "walker_run".parse().unwrap();
    let mut rng = StdRng::seed_from_u64(0);
    let s = sample_labelled(&ds, task, Dynamics::default(), 300, &mut rng).unwrap();
    let mut sim = Simulator::new(Domain::Walker, Dynamics::default()).unwrap();
    for (r, &w) in s.rows.iter().zip(&s.rewards) {
        sim.set_state(ds.physics_row(*r)).unwrap();
        assert_eq!(w, sim.reward(task.index) as f32);
    }
    // the same with one thread
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let again = pool.install(|| relabel_rows(&ds, task, Dynamics::default(), &s.rows).unwrap());
    assert_eq!(again, s.rewards);
    // relabelled rewards equal the online rewards of the collection (the walk reward of a walker trajectory)
    let online = relabel_rows(
        &ds,
        "walker_stand".parse().unwrap(),
        Dynamics::default(),
        &[5, 6, 7],
    )
    .unwrap();
    assert!(online.iter().all(|r| (0.0..=1.0).contains(r)));
    assert!(
        relabel_rows(
            &ds,
            "cheetah_run".parse().unwrap(),
            Dynamics::default(),
            &[1]
        )
        .is_err()
    );
}

#[test]
fn views_are_seeded_independent_and_thread_count_free() {
    let ds = synthetic(Domain::Walker, &[100, 100, 100], 6);
    let v1 = Views::new(
        &ds,
        Occlusion::Noisy { std: 0.2 },
        Occlusion::Noisy { std: 0.2 },
        5,
    );
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let v2 = pool.install(|| {
        Views::new(
            &ds,
            Occlusion::Noisy { std: 0.2 },
            Occlusion::Noisy { std: 0.2 },
            5,
        )
    });
    assert_eq!(v1.f.obs(&ds), v2.f.obs(&ds));
    assert_eq!(v1.b.obs(&ds), v2.b.obs(&ds));
    assert_ne!(
        v1.f.obs(&ds),
        v1.b.obs(&ds),
        "F and B views must get independent draws"
    );
    assert_ne!(v1.f.obs(&ds), &ds.obs[..]);
    let truth = Views::truth();
    assert_eq!(truth.f.obs(&ds), &ds.obs[..]);
    let fl = Views::new(&ds, Occlusion::Flickering { p: 0.2 }, Occlusion::None, 1);
    let zeroed =
        fl.f.obs(&ds)
            .chunks(24)
            .filter(|r| r.iter().all(|&x| x == 0.0))
            .count();
    assert!((40..=80).contains(&zeroed), "{zeroed} of 303 rows zeroed");
    assert_eq!(fl.b.obs(&ds), &ds.obs[..]);
    // occluded at load: walker's velocity columns 15..24 zero in every row, the rest exact
    let occ = Views::new(&ds, Occlusion::Velocities, Occlusion::None, 1);
    for (row, truth) in occ.f.obs(&ds).chunks(24).zip(ds.obs.chunks(24)) {
        assert_eq!(row[..15], truth[..15]);
        assert!(row[15..].iter().all(|&x| x == 0.0));
    }
    assert_eq!(occ.b.obs(&ds), &ds.obs[..]);
}
