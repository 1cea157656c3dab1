//! FB-M (algorithms §5), the FB agent with a memory: its losses on sampled algorithms §5.2 windows against a
//! direct computation that builds every window here; carried-state evaluation against re-running the memory
//! over the whole prefix (GRU and S4d); the (o, z) memory of the actor; the cue POMDP that FB-M solves and FB
//! cannot. The memory models themselves are tested in `tests/memory_models/`.

use burn::backend::{Autodiff, NdArray};
use burn::module::{AutodiffModule, Module, ModuleVisitor, Param};
use burn::prelude::*;
use fbm::agents::core::nets::{Archi, Inputs, MemoryConfig, MemoryEval, MemoryModel};
use fbm::agents::core::step::StepInputs;
use fbm::agents::fb::policy::FbZeroShot;
use fbm::agents::fb::{FbAgent, FbConfig, FbModel};
use fbm::agents::{Dims, ZeroShot};
use fbm::collect::Collector;
use fbm::collect::random::collect;
use fbm::data::sampler::{Padding, WindowBatch, WindowSpec, gather_windows, plan_windows};
use fbm::data::views::Views;
use fbm::env::{Domain, Dynamics, Occlusion};
use fbm::nn::fused::burn_io::parameters;
use fbm::nn::memory::{TransformerConfig, Windows};
use fbm::nn::polyak;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::common;
use common::{assert_close, direct_losses, dot, random, rows, t, vals};

type B = Autodiff<NdArray>;
type I = NdArray;

// ------------------------------------------------------------------------------------------------ FB-M

fn small_cfg(n: usize) -> FbConfig {
    FbConfig {
        archi: Archi {
            z_dim: 4,
            preprocessor_dim: 12,
            forward_hidden: 16,
            backward_hidden: 12,
            actor_hidden: 16,
        },
        batch_size: n,
        ..FbConfig::default()
    }
}

fn memory(l: usize, l_b: usize) -> MemoryConfig {
    MemoryConfig {
        l,
        l_b,
        gru_dim: 10,
        ..MemoryConfig::default()
    }
}

/// Per row, `[o_k, a_k]` pairs for k over the window, written out here (oldest first).
fn pairs(obs: &[f32], act: &[f32], n: usize, l: usize, od: usize, ad: usize) -> Vec<f32> {
    let mut v = Vec::new();
    for i in 0..n {
        for k in 0..l {
            v.extend_from_slice(&obs[(i * l + k) * od..(i * l + k + 1) * od]);
            v.extend_from_slice(&act[(i * l + k) * ad..(i * l + k + 1) * ad]);
        }
    }
    v
}

/// Two random-policy cheetah episodes (seed 5), the data of the FB-M step tests.
fn two_cheetah_episodes() -> fbm::data::Dataset {
    collect(
        Domain::Cheetah,
        Collector::Random,
        2,
        5,
        Dynamics::default(),
        &|| {},
    )
    .unwrap()
}

/// The algorithms §5.2 windows (zero-padded) of the sampled transitions `plan`.
fn zero_padded_windows(
    ds: &fbm::data::Dataset,
    views: &Views,
    l: usize,
    l_b: usize,
    plan: &[fbm::data::sampler::TransitionIdx],
) -> WindowBatch {
    let mut w = WindowBatch::default();
    let spec = WindowSpec {
        l,
        l_b,
        padding: Padding::Zeros,
    };
    gather_windows(ds, views, spec, plan, &mut w);
    w
}

/// With `agent.memory.actor_obs_z` a Burn FB-M step trains the actor's (o, z) memory (every one of its
/// parameter tensors moves) and leaves the unused `Preprocessor(o, z)` as it was; the fused engine and HILP-M
/// refuse the option in one sentence.
#[test]
fn actor_obs_z_memory_trains_on_burn_and_is_refused_elsewhere() {
    let _serial = common::serial();
    let ds = two_cheetah_episodes();
    let views = Views::new(&ds, Occlusion::None, Occlusion::Flickering { p: 0.3 }, 3);
    let (od, ad) = (ds.meta.obs_dim, ds.meta.act_dim);
    let (n, l, l_b, d) = (6, 3, 2, 4);
    let cfg = small_cfg(n);
    let inputs = Inputs::Memory(MemoryConfig {
        actor_obs_z: true,
        ..memory(l, l_b)
    });
    let dev = Default::default();
    let mut agent = FbAgent::<B>::with_inputs(cfg, inputs, od, ad, od, 3, &dev);
    let mut rng = StdRng::seed_from_u64(2);
    let plan = plan_windows(&ds, n, &mut rng);
    let w = zero_padded_windows(&ds, &views, l, l_b, &plan);
    let x = StepInputs::windows(&w, inputs, od, ad, od);
    let tensors = |agent: &FbAgent<B>| -> Vec<Vec<f32>> {
        struct Each(Vec<Vec<f32>>);
        impl ModuleVisitor<I> for Each {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<I, D>>) {
                self.0.push(vals(p.val()));
            }
        }
        let mut each = Each(Vec::new());
        let actor = agent.model.actor.valid();
        actor.sz_mem.expect("built").visit(&mut each);
        each.0
    };
    let (mem_before, sz_before) = (tensors(&agent), parameters(&agent.model.actor.valid().sz));
    for _ in 0..2 {
        let noise = cfg.draw_noise(n, d, ad, &mut rng);
        agent.step(&x, &noise);
    }
    let mem_after = tensors(&agent);
    assert_eq!(mem_before.len(), mem_after.len());
    for (k, (a, b)) in mem_before.iter().zip(&mem_after).enumerate() {
        assert!(
            a.iter().zip(b).any(|(x, y)| x != y),
            "(o, z) memory tensor {k} did not move"
        );
    }
    assert_eq!(
        sz_before,
        parameters(&agent.model.actor.valid().sz),
        "the unused (o, z) preprocessor"
    );

    use fbm::agents::{AgentConfig, Engine, Method, check_engine};
    let section: toml::Table = toml::from_str("[memory]\nactor_obs_z = true").unwrap();
    let cfg = AgentConfig::parse(Method::Fbm, &section).unwrap();
    assert!(check_engine(Method::Fbm, &cfg, Engine::Burn).is_ok());
    let fused = check_engine(Method::Fbm, &cfg, Engine::Fused).expect_err("fused refuses it");
    assert!(
        fused.contains("agent.memory.actor_obs_z") && fused.contains("ndarray"),
        "{fused}"
    );
    // HILP-M reads [agent.memory] and has no (o, z) memory; FB reads no [agent.memory] and drops it
    let e = AgentConfig::parse(Method::HilpM, &section).expect_err("HILP-M's actor has none");
    assert!(e.contains("agent.memory.actor_obs_z"), "{e}");
    let fb = AgentConfig::parse(Method::Fb, &section).unwrap();
    assert_eq!(fb.as_fb().unwrap().memory, None);
    assert!(!fb.to_table().unwrap().contains_key("memory"));
    let on_b: toml::Table = toml::from_str("[memory]\nactor_obs_z = true\non = \"b\"").unwrap();
    let e = AgentConfig::parse(Method::Fbm, &on_b).expect_err("no actor memory to pair it with");
    assert!(e.contains("agent.memory.on"), "{e}");
}

/// `agent.memory.actor_obs_z` end to end through `fbm train` and `fbm eval` on ndarray; `--backend fused`
/// is refused in one sentence with nothing written, and `--backend ndarray` rescues a config that names the
/// fused engine (the config is checked with the flag's backend).
#[test]
fn fbm_with_actor_obs_z_trains_evaluates_and_is_refused_by_fused() {
    let _serial = common::serial();
    let set = [
        "run.method=fbm",
        "agent.memory.actor_obs_z=true",
        "agent.memory.l=3",
        "agent.memory.l_b=2",
        "agent.memory.gru_dim=8",
    ];
    let (dir, args) = common::memory_end_to_end("obs-z-train", &set, Some("(o, z)"));
    let rescued = dir.join("rescued");
    let mut a: Vec<&str> = args.iter().map(String::as_str).collect();
    a.extend(["--set", "run.backend=\"fused\"", "--set", "run.steps=5"]);
    a.extend(["--backend", "ndarray", "--out", rescued.to_str().unwrap()]);
    common::ok(&common::fbm(&a));
    let written = std::fs::read_to_string(rescued.join("config.toml")).unwrap();
    assert!(
        written.contains("backend = \"ndarray\"") && written.contains("actor_obs_z = true"),
        "{written}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The FB-M losses of algorithms §5.4 on windows sampled from a real (noisy / flickering) dataset equal a direct
/// computation that builds every window here from the sampler's histories: z mixed from B of the permuted
/// goal windows; the target action from the actor on the staggered s' windows `(o_{k+1}, a_k)`; F̄ on the
/// s' windows with the action window shifted and a' in its last slot; B̄ and B on the next-goal windows;
/// the actor loss at the s' windows.
#[test]
fn fbm_losses_equal_a_direct_computation() {
    let _serial = common::serial();
    let ds = two_cheetah_episodes();
    let views = Views::new(
        &ds,
        Occlusion::Noisy { std: 0.2 },
        Occlusion::Flickering { p: 0.3 },
        3,
    );
    let (od, ad) = (ds.meta.obs_dim, ds.meta.act_dim);
    let (n, l, l_b, d) = (6, 3, 2, 4);
    let cfg = small_cfg(n);
    let inputs = Inputs::Memory(memory(l, l_b));
    let dev = Default::default();
    let mut agent = FbAgent::<B>::with_inputs(cfg, inputs, od, ad, od, 3, &dev);
    let perturbed = FbAgent::<B>::with_inputs(cfg, inputs, od, ad, od, 4, &dev)
        .model
        .nets
        .valid();
    agent.f_target = polyak(agent.f_target.clone(), &perturbed.f, 0.5);
    agent.b_target = polyak(agent.b_target.clone(), &perturbed.b, 0.5);

    let mut rng = StdRng::seed_from_u64(2);
    let mut plan = plan_windows(&ds, n - 1, &mut rng);
    plan.push(fbm::data::sampler::TransitionIdx { episode: 1, j: 1 }); // padded at the episode start
    let w = zero_padded_windows(&ds, &views, l, l_b, &plan);
    let x = StepInputs::windows(&w, inputs, od, ad, od);
    let noise = cfg.draw_noise(n, d, ad, &mut rng);
    assert!(noise.mix.iter().any(|&m| m) && noise.mix.iter().any(|&m| !m));
    let (total, metrics, z_used) = agent.fb_loss(&x, &noise);
    let total = total.into_scalar().elem::<f32>() as f64;

    // ---- the same losses from the histories
    let m = agent.model.valid();
    let (fw, bw) = (l * (od + ad), l_b * (od + ad));
    let goal_win = pairs(&w.goal_hist, &w.goal_act_hist, n, l_b, od, ad);
    let next_goal_win = pairs(&w.next_goal_hist, &w.next_goal_act_hist, n, l_b, od, ad);
    let obs_win = pairs(&w.obs_hist, &w.act_hist, n, l, od, ad);
    let pi_win = pairs(&w.next_obs_hist, &w.act_hist, n, l, od, ad); // staggered (o_{k+1}, a_k)
    let last = |hist: &[f32], len: usize| -> Vec<f32> {
        (0..n)
            .flat_map(|i| hist[(i * len + len - 1) * od..(i * len + len) * od].to_vec())
            .collect()
    };
    let (o_t, o_next) = (last(&w.obs_hist, l), last(&w.next_obs_hist, l));
    let b_goal = rows(m.nets.b.forward(t(&goal_win, [n, bw])));
    let z: Vec<Vec<f64>> = (0..n)
        .map(|i| match noise.mix[i] {
            true => b_goal[noise.perm[i]].clone(),
            false => noise.z_prior[i * d..(i + 1) * d]
                .iter()
                .map(|&v| v as f64)
                .collect(),
        })
        .collect();
    let zf: Vec<f32> = z.iter().flatten().map(|&v| v as f32).collect();
    let used = rows(z_used.clone().inner());
    for i in 0..n {
        for k in 0..d {
            assert!((used[i][k] - z[i][k]).abs() < 1e-5, "z row {i}");
        }
    }
    let mu = rows(
        m.actor
            .mean(t(&pi_win, [n, fw]), t(&o_next, [n, od]), t(&zf, [n, d])),
    );
    let smoothed = |eps: &[f32]| -> Vec<f32> {
        (0..n * ad)
            .map(|j| {
                (mu[j / ad][j % ad] + (eps[j] as f64).clamp(-0.3, 0.3))
                    .clamp(-1.0 + 1e-6, 1.0 - 1e-6) as f32
            })
            .collect()
    };
    // the s' window of F: a_{t-L+2} … a_t, then the new action in the last slot
    let shifted = |a_new: &[f32]| -> Vec<f32> {
        let mut acts = Vec::new();
        for i in 0..n {
            acts.extend_from_slice(&w.act_hist[(i * l + 1) * ad..(i + 1) * l * ad]);
            acts.extend_from_slice(&a_new[i * ad..(i + 1) * ad]);
        }
        pairs(&w.next_obs_hist, &acts, n, l, od, ad)
    };
    let a_next = smoothed(&noise.target_noise);
    let (tf1, tf2) = agent.f_target.forward(
        t(&shifted(&a_next), [n, fw]),
        t(&o_next, [n, od]),
        t(&zf, [n, d]),
    );
    let (tf1, tf2) = (rows(tf1), rows(tf2));
    let tb = rows(agent.b_target.forward(t(&next_goal_win, [n, bw])));
    let (f1, f2) = m
        .nets
        .f
        .forward(t(&obs_win, [n, fw]), t(&o_t, [n, od]), t(&zf, [n, d]));
    let bn = rows(m.nets.b.forward(t(&next_goal_win, [n, bw])));
    let (f1, f2) = (rows(f1), rows(f2));
    let direct = direct_losses([&f1, &f2], &bn, (&tf1, &tf2), &tb, &vec![0.98; n]);
    let (fb, ortho) = (direct.fb, direct.ortho);
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-4 * b.abs().max(1.0);
    assert!(
        close(metrics.fb_loss as f64, fb),
        "FB loss {} vs {fb}",
        metrics.fb_loss
    );
    assert!(
        close(metrics.ortho_loss as f64, ortho),
        "ortho {} vs {ortho}",
        metrics.ortho_loss
    );
    assert!(close(total, fb + ortho));

    let actor_loss = agent
        .actor_loss(&x, &noise, z_used)
        .into_scalar()
        .elem::<f32>() as f64;
    let a = smoothed(&noise.actor_noise);
    let (g1, g2) = m.nets.f.forward(
        t(&shifted(&a), [n, fw]),
        t(&o_next, [n, od]),
        t(&zf, [n, d]),
    );
    let (g1, g2) = (rows(g1), rows(g2));
    let direct = -(0..n)
        .map(|i| dot(&g1[i], &z[i]).min(dot(&g2[i], &z[i])))
        .sum::<f64>()
        / n as f64;
    assert!(
        close(actor_loss, direct),
        "actor loss {actor_loss} vs {direct}"
    );
}

/// Carried-state evaluation (the paper's mode): the actions of the policy stepped one `(o_t, a_{t-1})` at a
/// time equal μ of the actor's memory re-run from h0 = 0 over the whole prefix `(o_0, 0) … (o_t, a_{t-1})`,
/// for two episodes in lockstep; after `reset`, the same actions again.
#[test]
fn carried_state_actions_equal_rerunning_the_prefix() {
    let _serial = common::serial();
    policy_equals_rerunning(MemoryModel::Gru, 1e-5, false);
    policy_equals_rerunning(MemoryModel::S4d, 1e-5, false);
}

/// The actor's (o, z) memory (`agent.memory.actor_obs_z`, the reference's `actor_obs_z_encoder`): its
/// carried state gives the actions of re-running it over the prefix of `(o_k, a_{k-1}, z)` steps written
/// out here, for the GRU, S4d and (sliding window) the transformer.
#[test]
fn actor_obs_z_memory_equals_rerunning_the_prefix() {
    let _serial = common::serial();
    policy_equals_rerunning(MemoryModel::Gru, 1e-5, true);
    policy_equals_rerunning(MemoryModel::S4d, 1e-5, true);
    policy_equals_rerunning(MemoryModel::Transformer, 1e-6, true);
}

/// The transformer has no step mode: at env step τ the actor reads the sliding window of the last L
/// staggered pairs, zero-padded like training, at positions τ − L + 1 … τ.
#[test]
fn transformer_slides_a_window_at_the_env_step_positions() {
    let _serial = common::serial();
    policy_equals_rerunning(MemoryModel::Transformer, 1e-6, false);
}

/// The policy's actions at every step equal the actor re-run on what it should read there, built here from
/// the observations and its own earlier actions (`a_{-1} = 0`): the whole prefix through a recurrent memory
/// (the carried state), or the last L pairs, zero-padded, at the step's positions (window encoders); reset
/// starts again from the first step. With `obs_z`, the actor's (o, z) branch is a second memory, re-run here
/// on the same steps with z appended to each (and the mean checked against `Actor::mean`'s).
fn policy_equals_rerunning(model: MemoryModel, tol: f32, obs_z: bool) {
    let (od, ad, d, steps, episodes, l) = (5, 2, 4, 12, 2, 4);
    let dev = Default::default();
    let archi = small_cfg(2).archi;
    let inputs = Inputs::Memory(MemoryConfig {
        eval: MemoryEval::Carried,
        model,
        s4d_modes: 4,
        transformer: TransformerConfig {
            dim: 8,
            heads: 2,
            ff: 8,
            ..TransformerConfig::default()
        },
        actor_obs_z: obs_z,
        ..memory(l, 3)
    });
    let zs = FbZeroShot {
        model: FbModel::<I>::with_inputs(od, ad, od, &archi, inputs, &dev),
        dims: Dims {
            obs: od,
            act: ad,
            goal: od,
        },
        device: dev,
    };
    let mut rng = StdRng::seed_from_u64(9);
    let z = random(episodes * d, &mut rng);
    let obs: Vec<Vec<f32>> = (0..steps)
        .map(|_| random(episodes * od, &mut rng))
        .collect();
    let mut policy = zs.policy(z.clone());
    let run = |policy: &mut Box<dyn fbm::agents::Policy + '_>| -> Vec<Vec<f32>> {
        obs.iter().map(|o| policy.act(o)).collect()
    };
    let actions = run(&mut policy);
    let m = &zs.model;
    assert_eq!(
        m.actor.sz_mem.is_some(),
        obs_z,
        "the (o, z) memory exists only when asked for"
    );
    let pair = od + ad;
    for e in 0..episodes {
        let mut prefix = Vec::new();
        for step in 0..steps {
            prefix.extend_from_slice(&obs[step][e * od..(e + 1) * od]);
            match step {
                0 => prefix.extend(std::iter::repeat_n(0.0, ad)),
                _ => prefix.extend_from_slice(&actions[step - 1][e * ad..(e + 1) * ad]),
            }
            let (input, t_last) = if m.actor.s.recurrent() {
                (prefix.clone(), None)
            } else {
                let kept = (step + 1).min(l);
                let mut window = vec![0.0; (l - kept) * pair];
                window.extend_from_slice(&prefix[(step + 1 - kept) * pair..]);
                (window, Some([step]))
            };
            let t_last = t_last.as_ref().map(|t| t.as_slice());
            let mu = vals(m.actor.mean(
                Windows::at(t(&input, [1, input.len()]), t_last),
                t(&obs[step][e * od..(e + 1) * od], [1, od]),
                t(&z[e * d..(e + 1) * d], [1, d]),
            ));
            if obs_z {
                // the (o, z) memory's input written out: each (o_k, a_{k-1}) step, then z
                let sz_mem = m
                    .actor
                    .sz_mem
                    .as_ref()
                    .expect("actor_obs_z builds the (o, z) memory");
                let with_z: Vec<f32> = input
                    .chunks_exact(pair)
                    .flat_map(|p| p.iter().chain(&z[e * d..(e + 1) * d]).copied())
                    .collect();
                let e_sz = sz_mem.forward(Windows::at(t(&with_z, [1, with_z.len()]), t_last));
                let e_s = m
                    .actor
                    .s
                    .forward(Windows::at(t(&input, [1, input.len()]), t_last));
                let direct = vals(m.actor.mean_from(e_s, e_sz));
                assert_close(
                    &mu,
                    &direct,
                    1e-6,
                    &format!("{model:?} (o, z) memory: episode {e} step {step}"),
                );
            }
            assert_close(
                &actions[step][e * ad..(e + 1) * ad],
                &mu,
                tol,
                &format!("{model:?}: episode {e} step {step}"),
            );
        }
    }
    policy.reset();
    assert_eq!(run(&mut policy), actions, "reset starts from step 0 again");
}

// ------------------------------------------------------------------------------------------------ a POMDP

/// The cue task, a T-maze in time: each episode draws a cue `c = ±1`, which the F/π view `[c·1{t = 0}]` shows
/// at the first step only. The true state is `(a_{t-1}, c)`, B sees whether the last action agreed with the
/// cue (the one-hot of the bin of a_{t-1}·c: 2 bins, `CUE_BINS`), and the reward is `1{a_{t-1}·c > 0}`:
/// every action should point the cue's way. A memory-free policy sees `[0]` from the second step on, whatever
/// the cue, so it points the right way in about half the episodes at best; the actor's memory sees the cue and
/// its own past actions. `CUE_GRADED=1` is the harder variant of earlier sessions: 8 bins and the graded
/// reward `(1 + a_{t-1}·c)/2`, whose optimum a = c asks F to rank the size of a·c through its memory too.
mod cue {
    use rand::Rng;
    use rand::rngs::StdRng;

    pub const T: usize = 6;
    /// Steps at which the F/π view shows the cue.
    pub const VISIBLE: usize = 1;
    /// The graded variant (`CUE_GRADED`): 8 bins and the reward (1 + a·c)/2.
    pub fn graded() -> bool {
        std::env::var("CUE_GRADED").is_ok()
    }

    /// Bins of the previous action's agreement with the cue in B's view (2, graded 8; `CUE_BINS`).
    pub fn bins() -> usize {
        std::env::var("CUE_BINS").map_or(if graded() { 8 } else { 2 }, |s| s.parse().unwrap())
    }

    pub struct Episode {
        /// `T + 1` F/π views and true states `(a_{t-1}, c)`, `T` actions.
        pub f: Vec<[f32; 1]>,
        pub g: Vec<[f32; 2]>,
        pub a: Vec<f32>,
    }

    pub fn view(c: f32, t: usize, oracle: bool) -> [f32; 1] {
        [if t < VISIBLE || oracle { c } else { 0.0 }]
    }

    /// `1{a·c > 0}`; graded `(1 + a·c)/2`; with `CUE_STEP_REWARD`, `1{a·c > 0.5}`.
    pub fn reward(g: [f32; 2]) -> f32 {
        if std::env::var("CUE_STEP_REWARD").is_ok() {
            return f32::from(g[0] * g[1] > 0.5);
        }
        if graded() {
            return (1.0 + g[0] * g[1]) / 2.0;
        }
        f32::from(g[0] * g[1] > 0.0)
    }

    /// Whether B sees the agreement a_{t-1}·c alone (the default) or, with `CUE_JOINT`, (a_{t-1}, c).
    pub fn agreement() -> bool {
        std::env::var("CUE_JOINT").is_err()
    }

    /// The width of B's view.
    pub fn b_width() -> usize {
        if agreement() { bins() } else { 2 * bins() }
    }

    /// B's view of the true state: the one-hot of the bin of a_{t-1}·c, `bins()` wide (so every task z asks
    /// for an agreement with the cue, and the best action is c times a function of z); or, with
    /// `CUE_JOINT`, the one-hot of (bin of a_{t-1}, c), `2·bins()` wide (the best action for a z is then an
    /// argmax within the cue's half of z).
    pub fn b_view(g: [f32; 2]) -> Vec<f32> {
        let bins = bins();
        let bin = |x: f32| (((x + 1.0) / 2.0 * bins as f32) as usize).min(bins - 1);
        let mut v = vec![0.0; b_width()];
        if agreement() {
            v[bin(g[0] * g[1])] = 1.0;
        } else {
            v[bin(g[0]) + if g[1] > 0.0 { bins } else { 0 }] = 1.0;
        }
        v
    }

    /// An episode of uniformly random actions.
    pub fn random_episode(rng: &mut StdRng, oracle: bool) -> Episode {
        let c = if rng.random::<bool>() { 1.0 } else { -1.0 };
        let mut e = Episode {
            f: vec![view(c, 0, oracle)],
            g: vec![[0.0, c]],
            a: Vec::new(),
        };
        for t in 0..T {
            let a = rng.random_range(-1.0f32..1.0);
            e.a.push(a);
            e.f.push(view(c, t + 1, oracle));
            e.g.push([a, c]);
        }
        e
    }
}

/// `len` rows ending at index `last` of a per-step sequence (oldest first), zeros before the start.
fn seq_window<const W: usize>(rows: &[[f32; W]], last: isize, len: usize) -> Vec<f32> {
    (0..len as isize)
        .flat_map(|i| {
            let k = last - len as isize + 1 + i;
            if k < 0 { [0.0; W] } else { rows[k as usize] }
        })
        .collect()
}

/// Trains FB (flat inputs) or FB-M (GRU memory on F and π over the whole episode) on the cue task's random
/// data with the fused engine, then returns the mean reward of the steps after the first over 200 episodes and the
/// fraction of those steps whose action points the cue's way (a·c > 0)
/// (half of each cue), acting for z inferred from 4,000 labelled states.
fn cue_success(inputs: Inputs, steps: usize) -> (f64, f64) {
    use fbm::agents::core::step::FlatBatch;
    use fbm::agents::fb::fused::FusedFb;
    let (n, od, ad, gd) = (128, 1, 1, cue::b_width());
    let seed: u64 = std::env::var("CUE_SEED").map_or(0, |s| s.parse().unwrap());
    let mut rng = StdRng::seed_from_u64(seed);
    let oracle = std::env::var("CUE_ORACLE").is_ok();
    let data: Vec<cue::Episode> = (0..2000)
        .map(|_| cue::random_episode(&mut rng, oracle))
        .collect();
    let cfg = FbConfig {
        archi: Archi {
            z_dim: 16,
            preprocessor_dim: 64,
            forward_hidden: 64,
            backward_hidden: 64,
            actor_hidden: std::env::var("CUE_ACTOR_HIDDEN").map_or(512, |s| s.parse().unwrap()),
        },
        batch_size: n,
        lr: std::env::var("CUE_LR").map_or(1e-4, |s| s.parse().unwrap()),
        discount: 0.9,
        ..FbConfig::default()
    };
    let dev = Default::default();
    let mut agent = FbAgent::<B>::with_inputs(cfg, inputs, od, ad, gd, 1 + seed, &dev);
    let burn = std::env::var("CUE_BURN").is_ok();
    let mut engine = (!burn).then(|| FusedFb::from_agent(&agent));
    let l = cue::T;
    for step in 0..steps {
        let rows: Vec<(usize, usize)> = (0..n)
            .map(|_| {
                (
                    rng.random_range(0..data.len()),
                    rng.random_range(0..cue::T - 1),
                )
            })
            .collect();
        let x = match inputs {
            Inputs::Flat => {
                let mut b = FlatBatch::default();
                for &(e, t) in &rows {
                    let ep = &data[e];
                    b.obs.extend(ep.f[t]);
                    b.action.push(ep.a[t]);
                    b.next_obs.extend(ep.f[t + 1]);
                    b.goal.extend(cue::b_view(ep.g[t]));
                    b.next_goal.extend(cue::b_view(ep.g[t + 1]));
                    b.discount.push(1.0);
                }
                StepInputs::flat(&b, od, ad)
            }
            _ => {
                let mut w = WindowBatch::default();
                for &(e, t) in &rows {
                    let ep = &data[e];
                    let acts: Vec<[f32; 1]> = ep.a.iter().map(|&a| [a]).collect();
                    let t = t as isize;
                    w.obs_hist.extend(seq_window(&ep.f, t, l));
                    w.next_obs_hist.extend(seq_window(&ep.f, t + 1, l));
                    w.act_hist.extend(seq_window(&acts, t, l));
                    w.next_act_hist.extend(seq_window(&acts, t + 1, l));
                    // B reads the true state itself (memory on F and π only): windows of one
                    w.goal_hist.extend(cue::b_view(ep.g[t as usize]));
                    w.goal_act_hist.extend(seq_window(&acts, t, 1));
                    w.next_goal_hist.extend(cue::b_view(ep.g[t as usize + 1]));
                    w.next_goal_act_hist.extend(seq_window(&acts, t + 1, 1));
                    w.positions.push(t as usize + 1);
                }
                StepInputs::windows(&w, inputs, od, ad, gd)
            }
        };
        let noise = cfg.draw_noise(n, cfg.archi.z_dim, ad, &mut rng);
        let m = match engine.as_mut() {
            Some(engine) => engine.step(&x, &noise),
            None => agent.step(&x, &noise),
        };
        // (logging must not draw from the training stream: the result would depend on CUE_LOG)
        if std::env::var("CUE_LOG").is_ok() && step % 500 == 0 {
            eprintln!("{m:?}");
        }
    }
    if let Some(engine) = &engine {
        engine.export_into(&mut agent);
    }

    let zs = FbZeroShot {
        model: agent.model.valid(),
        dims: Dims {
            obs: od,
            act: ad,
            goal: gd,
        },
        device: dev,
    };
    let labels: Vec<[f32; 2]> = (0..4000)
        .map(|_| data[rng.random_range(0..data.len())].g[rng.random_range(0..=cue::T)])
        .collect();
    let rewards: Vec<f32> = labels.iter().map(|&g| cue::reward(g)).collect();
    let label_views: Vec<f32> = labels.iter().flat_map(|&g| cue::b_view(g)).collect();
    let z = zs.infer_z(&label_views, &vec![0; rewards.len()], &rewards);
    if std::env::var("CUE_LOG").is_ok() && inputs.f_steps().is_some() {
        // Q(s, a, z_R) at t = 3 for each cue over a grid of actions: does F read the cue from its history, and
        // is its Q monotone in a·c (the reward is) or peaked at a small action?
        let m = &zs.model;
        for c in [1.0f32, -1.0] {
            for a in [1.0f32, 0.6, 0.3, 0.15, 0.0, -0.15, -0.3, -0.6, -1.0] {
                let mut win = Vec::new();
                for k in 0..l {
                    let t = k as isize - (l as isize - 4); // the window ends at t = 3
                    if t < 0 {
                        win.extend([0.0, 0.0]);
                    } else {
                        let o = cue::view(c, t as usize, oracle)[0];
                        win.extend([o, if t == 3 { a } else { c }]);
                    }
                }
                let (f1, f2) = m.nets.f.forward(
                    t::<I, 2>(&win, [1, l * 2]),
                    t::<I, 2>(&[0.0], [1, 1]),
                    t::<I, 2>(&z, [1, z.len()]),
                );
                let q = |f: Vec<f32>| f.iter().zip(&z).map(|(x, y)| x * y).sum::<f32>();
                eprintln!("c {c} a {a}: Q1 {:.3} Q2 {:.3}", q(vals(f1)), q(vals(f2)));
            }
            // the actor's memory at t = 3: staggered pairs (o_{k+1}, a_k), (o_0, 0) first
            let mut win = Vec::new();
            for k in 0..l {
                let t = k as isize - (l as isize - 4);
                if t < 0 {
                    win.extend([0.0, 0.0]);
                } else {
                    win.extend([
                        cue::view(c, t as usize, oracle)[0],
                        if t == 0 { 0.0 } else { c },
                    ]);
                }
            }
            let e_s = vals(m.actor.s.forward(t::<I, 2>(&win, [1, l * 2])));
            let mu = vals(m.actor.mean(
                t::<I, 2>(&win, [1, l * 2]),
                t::<I, 2>(&[0.0], [1, 1]),
                t::<I, 2>(&z, [1, z.len()]),
            ));
            let e_f = vals(m.nets.f.sa.forward(t::<I, 2>(&win, [1, l * 2])));
            let alive = |v: &[f32]| v.iter().filter(|&&x| x > 0.0).count();
            eprintln!(
                "c {c}: actor memory units alive {}/{} (F's {}/{}), e_s {:?} mu {mu:?}",
                alive(&e_s),
                e_s.len(),
                alive(&e_f),
                e_f.len(),
                &e_s[..12]
            );
        }
    }
    let episodes = 200;
    let cues: Vec<f32> = (0..episodes)
        .map(|i| if i % 2 == 0 { 1.0 } else { -1.0 })
        .collect();
    let mut policy = zs.policy(z.repeat(episodes));
    let (mut rewarded, mut pointing) = (0.0, 0.0);
    for t in 0..cue::T {
        let obs: Vec<f32> = cues.iter().flat_map(|&c| cue::view(c, t, oracle)).collect();
        let a = policy.act(&obs);
        if std::env::var("CUE_LOG").is_ok() {
            eprintln!("t {t} actions {:?}", &a[..4]);
        }
        if t > 0 {
            rewarded += (0..episodes)
                .map(|i| cue::reward([a[i], cues[i]]) as f64)
                .sum::<f64>();
            pointing += (0..episodes).filter(|&i| a[i] * cues[i] > 0.0).count() as f64;
        }
    }
    let steps = (episodes * (cue::T - 1)) as f64;
    (rewarded / steps, pointing / steps)
}

/// Memory helps where it must: on the cue task, FB-M (a GRU on F and π over the episode) points the cue's way
/// at every step of every episode, which memory-free FB cannot do (its action after the first step is one
/// constant whatever the cue: it points the right way in half the steps and earns exactly 0.5). Same data,
/// updates (5,000 of batch 128, graded 15,000; `CUE_STEPS`), lr 1e-4 (`CUE_LR`), actor head 512 wide
/// (`CUE_ACTOR_HIDDEN`), seed `CUE_SEED` (default 0: data and draws from it, the agent from 1 + it). About a
/// minute on 2 cores.
///
/// Measured here with the fused engine, mean reward (fraction of steps pointing the cue's way):
///
/// | seed | FB (each budget) | FB-M, 3,000 | FB-M, 5,000 | FB-M, 15,000 |
/// |---|---|---|---|---|
/// | 0 | 0.500 (0.500) | – | 1.000 (1.000) | 1.000 (1.000) |
/// | 1 | 0.500 (0.500) | 1.000 (1.000) | – | 1.000 (1.000) |
/// | 2 | 0.500 (0.500) | 1.000 (1.000) | – | 1.000 (1.000) |
/// | 3 | 0.500 (0.500) | – | 1.000 (1.000) | 1.000 (1.000) |
///
/// The graded variant (`CUE_GRADED=1`, 15,000 updates) is not solved: FB-M's actions follow the cue from
/// the carried GRU state but stay small, so it earns well above FB but far below the optimum 1.0:
///
/// | seed | FB | FB-M |
/// |---|---|---|
/// | 0 | 0.500 (0.500) | 0.593 (1.000) |
/// | 1 | 0.500 (0.500) | 0.609 (1.000) |
/// | 2 | 0.500 (0.500) | 0.562 (1.000) |
/// | 3 | 0.500 (0.500) | 0.619 (0.700) |
///
/// Where its gap is not (seed 0):
/// - not the budget: 40,000 updates give 0.569 (pointing 1.000);
/// - not the task or task inference: with the cue visible at every step (`CUE_ORACLE=1`), FB earns 0.855
///   and FB-M 1.000 after 15,000 updates;
/// - not the cue meeting z only in the actor's head: the reference's `actor_obs_z_encoder`
///   (`agent.memory.actor_obs_z`, Burn only: `CUE_BURN=1 CUE_OBS_Z=1`) earns 0.608, against 0.598 for the
///   default on Burn;
/// - not the actor: F's own Q(s, a, z_R) at t = 3 (`CUE_LOG=1`, a grid of actions) peaks at a = 0.15·c
///   (31.0 against 28.9 at a = c for c = +1; 31.2 against 29.4 for c = −1), and the actor sits there
///   (μ = 0.16 and −0.20). The gap is in F's fit of the size of a·c through its memory;
/// - not the memories' width: GRU 128 (`CUE_GRU=128`) earns 0.569, F's Q again peaking at a = 0.15·c (35.8
///   against 33.9 at a = c for c = +1).
///
/// With B seeing (a_{t-1}, c) (`CUE_JOINT=1`, graded, the task of earlier sessions) FB-M's action also
/// depends on the cue, but its sign for the inferred task depends on the stream and its size is tiny: seed 0
/// earned 0.491 and pointed the wrong way at every step (|a| ≈ 0.02), with F's Q(s, a, z_R) at t = 3
/// preferring a = c (30.0 against 25.3 at c = +1, 35.4 against 30.1 at c = −1), the same with the
/// sliding-window evaluation (`CUE_WINDOW=1`). Earlier measurements with that view:
/// - Head 64, lr 5e-4: 0.500 after 3,000 and after 10,000 updates. The actor's memory units die: ReLU units
///   alive fall from 36/64 at init to 17/64 after 1,000 updates.
/// - Head 64, lr 1e-4: 0.503 after 6,000.
/// - Burn's engine (`CUE_BURN=1`): 0.500 after 3,000, like the fused one.
/// - The step reward 1{a·c > 0.5} (`CUE_STEP_REWARD=1`): the actor saturated at ±1 on the reward's plateau.
/// - Cue visible at every step (`CUE_ORACLE=1`): FB reaches 0.963 after 3,000, so the task, data and task
///   inference are sound.
///
/// `CUE_LOG=1` prints Q(s, a, z_R) at t = 3 for each cue and action, the live memory units and the actions;
/// `CUE_GRU` sets the memories' GRU width (32).
#[test]
#[ignore = "slow (about 71 s): scripts/test.sh runs it; by hand: cargo test --release -- --ignored slow_"]
fn slow_fbm_remembers_a_cue_that_fb_cannot() {
    let _serial = common::serial();
    let default_steps = if cue::graded() { 15_000 } else { 5_000 };
    let steps: usize = std::env::var("CUE_STEPS").map_or(default_steps, |s| s.parse().unwrap());
    let only = std::env::var("CUE_ONLY").unwrap_or_default();
    let (fb, fb_pointing) = if only == "fbm" {
        (0.5, 0.5)
    } else {
        cue_success(Inputs::Flat, steps)
    };
    let (fbm, fbm_pointing) = if only == "fb" {
        (1.0, 1.0)
    } else {
        cue_success(
            Inputs::Memory(MemoryConfig {
                on: fbm::agents::core::nets::MemoryOn::FPi,
                l: cue::T,
                l_b: 1,
                gru_dim: std::env::var("CUE_GRU").map_or(32, |s| s.parse().unwrap()),
                eval: if std::env::var("CUE_WINDOW").is_ok() {
                    fbm::agents::core::nets::MemoryEval::Window
                } else {
                    fbm::agents::core::nets::MemoryEval::Carried
                },
                // the reference's actor_obs_z_encoder (Burn only: with CUE_BURN=1)
                actor_obs_z: std::env::var("CUE_OBS_Z").is_ok(),
                ..MemoryConfig::default()
            }),
            steps,
        )
    };
    eprintln!(
        "cue task after {steps} updates: FB mean reward {fb:.3} (points the cue's way {fb_pointing:.3}), \
         FB-M {fbm:.3} ({fbm_pointing:.3})"
    );
    assert!(
        fb_pointing <= 0.51 && (fb - 0.5).abs() < 0.01,
        "FB cannot know the cue after the first step: {fb} {fb_pointing}"
    );
    assert!(
        fbm_pointing > 0.9,
        "FB-M should remember the cue: {fbm_pointing}"
    );
    assert!(
        fbm > fb + 0.05,
        "FB-M should earn more than FB: {fbm} against {fb}"
    );
    if !cue::graded() && std::env::var("CUE_STEP_REWARD").is_err() {
        assert!(
            fbm > 0.95,
            "FB-M should solve the cue task (reward 1.0 when every action points the cue's way): {fbm}"
        );
    }
}
