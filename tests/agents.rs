//! One conformance suite for every agent, driven by the method registry (`agents::REGISTRY`): each method
//! (FB-M with each of its memory models) on each engine its row names, built, trained and served through
//! the registry's functions alone, as `fbm train` and `fbm eval` reach them. A new method with a registry
//! row is in this suite without an edit here.
//!
//! - Exact resume: an agent saved after two updates and loaded back takes its third update exactly as the
//!   agent that was never saved (every metric equal to the bit).
//! - Two engines, one truth: the fused engine's first update equals Burn's on the same batch and draws
//!   (every metric within 2e-4 relative), and its second stays close (1e-2), for every method that has both.
//! - The inference side: z from labelled states and from a goal row has d entries on the √d sphere, and the
//!   policy returns finite actions in [-1, 1] for every episode it serves.
//! - The resolved `[agent]` of every method keeps exactly the sections its registry row says it reads.

use burn::backend::{Autodiff, NdArray};
use fbm::agents::{
    Agent, AgentConfig, Dims, Engine, Method, Metrics, REGISTRY, Reads, build_agent, load_agent,
};
use fbm::collect::{Collector, random::collect};
use fbm::data::Dataset;
use fbm::data::views::Views;
use fbm::env::{Domain, Dynamics, Occlusion};
use rand::SeedableRng;
use rand::rngs::StdRng;

use crate::common::{self, tmpdir};

type B = Autodiff<NdArray>;

/// A small `[agent]` for every method: the FB family's base carries `[agent.stack]` and `[agent.memory]`
/// (a sweep's shared base does too; each method keeps what it reads), HILP's `[agent.memory]`.
fn section(method: Method, memory_model: &str) -> toml::Table {
    let fb = method.entry().family == fbm::agents::Family::Fb;
    let mut text = String::from(
        "batch_size = 8\n[archi]\nz_dim = 8\npreprocessor_dim = 16\nforward_hidden = 16\nbackward_hidden = 16\nactor_hidden = 16\n",
    );
    if fb {
        text += "[stack]\nl = 3\nl_b = 2\n";
    } else {
        text = format!("phi_hidden = 16\n{text}");
    }
    text += &format!(
        "[memory]\nl = 3\nl_b = 2\ngru_dim = 8\nmodel = \"{memory_model}\"\n[memory.transformer]\ndim = 8\nheads = 2\nff = 16\ndropout = 0.0\n"
    );
    toml::from_str(&text).unwrap()
}

/// Every method of the registry, FB-M once per memory model: (label, method, its resolved config).
fn variants() -> Vec<(String, Method, AgentConfig)> {
    let mut out = Vec::new();
    for e in REGISTRY {
        let models: &[&str] = match (e.method, e.reads) {
            (Method::Fbm, _) => &["gru", "s4d", "transformer"],
            _ => &["gru"],
        };
        for m in models {
            let cfg = AgentConfig::parse(e.method, &section(e.method, m))
                .unwrap_or_else(|err| panic!("{}: {err}", e.name));
            let label = match e.method {
                Method::Fbm => format!("{}/{m}", e.name),
                _ => e.name.to_string(),
            };
            out.push((label, e.method, cfg));
        }
    }
    out
}

/// Two random-policy cheetah episodes, F/π view noisy and B view flickering (the oracle's own view is the
/// caller's choice: these tests exercise the agents, not the occlusion rules).
fn data() -> (Dataset, Views) {
    let ds = collect(
        Domain::Cheetah,
        Collector::Random,
        2,
        5,
        Dynamics::default(),
        &|| {},
    )
    .unwrap();
    let views = Views::new(
        &ds,
        Occlusion::Noisy { std: 0.2 },
        Occlusion::Flickering { p: 0.2 },
        3,
    );
    (ds, views)
}

const DIMS: Dims = Dims {
    obs: 17,
    act: 6,
    goal: 17,
};

/// `steps` updates from step `from` on, each on the batch the agent asks for and the draws of the training
/// loop's per-step stream; the metrics of every update.
fn train(
    agent: &mut dyn Agent,
    ds: &Dataset,
    views: &Views,
    from: u64,
    steps: u64,
) -> Vec<Metrics> {
    agent.read_metrics(true);
    (from..from + steps)
        .map(|step| {
            let mut rng = StdRng::seed_from_u64(1000 + step);
            let batch =
                fbm::train::sample_batch(agent.batch_spec(), ds, views, &mut rng, &mut None);
            agent.step(&batch, &mut rng)
        })
        .collect()
}

fn engines(method: Method) -> &'static [Engine] {
    method.entry().engines
}

#[test]
fn every_agent_resumes_its_next_update_exactly() {
    let _serial = common::serial();
    let (ds, views) = data();
    let device = Default::default();
    for (label, method, cfg) in variants() {
        for &engine in engines(method) {
            let what = format!("{label} on {engine:?}");
            let mut a = build_agent::<B>(method, &cfg, DIMS, engine, 7, &device).expect(&what);
            train(a.as_mut(), &ds, &views, 0, 2);
            let dir = tmpdir(&format!(
                "agents_resume_{}_{engine:?}",
                label.replace('/', "_")
            ));
            a.save(&dir).unwrap_or_else(|e| panic!("{what}: {e}"));
            let mut b = load_agent::<B>(method, &cfg, DIMS, engine, &dir, &device).expect(&what);
            let (ma, mb) = (
                train(a.as_mut(), &ds, &views, 2, 1),
                train(b.as_mut(), &ds, &views, 2, 1),
            );
            assert!(!ma[0].0.is_empty(), "{what}: no metrics");
            assert_eq!(ma, mb, "{what}: the loaded agent's update differs");
        }
    }
}

#[test]
fn the_fused_engine_steps_as_burn_does() {
    let _serial = common::serial();
    let (ds, views) = data();
    let device = Default::default();
    let mut compared = 0;
    for (label, method, cfg) in variants() {
        if !(engines(method).contains(&Engine::Fused) && engines(method).contains(&Engine::Burn)) {
            continue;
        }
        if cfg
            .as_fb()
            .and_then(|c| c.memory)
            .is_some_and(|m| m.actor_obs_z)
        {
            continue; // the fused engine refuses it (tests/fbm.rs)
        }
        let mut burn = build_agent::<B>(method, &cfg, DIMS, Engine::Burn, 7, &device).unwrap();
        let mut fused = build_agent::<B>(method, &cfg, DIMS, Engine::Fused, 7, &device).unwrap();
        let (mb, mf) = (
            train(burn.as_mut(), &ds, &views, 0, 2),
            train(fused.as_mut(), &ds, &views, 0, 2),
        );
        for (step, (b, f)) in mb.iter().zip(&mf).enumerate() {
            assert_eq!(
                b.names().collect::<Vec<_>>(),
                f.names().collect::<Vec<_>>(),
                "{label}: the engines name other metrics"
            );
            // The first update's losses are computed on the same initial weights: equal to rounding. The
            // second's follow one Adam step, which at ε = 1e-8 moves a parameter whose gradient is zero up to
            // rounding by a full learning rate in whichever direction rounding picks (tests/fused.rs), so
            // they agree to a looser bound; tests/fused.rs and tests/hilp.rs bound every parameter instead.
            let rel = if step == 0 { 2e-4 } else { 1e-2 };
            for ((name, x), (_, y)) in b.0.iter().zip(&f.0) {
                let tol = rel * x.abs().max(1.0);
                assert!(
                    (x - y).abs() <= tol,
                    "{label} update {step} {name}: Burn {x}, fused {y}"
                );
            }
        }
        compared += 1;
    }
    assert!(compared >= 8, "only {compared} methods compared");
}

#[test]
fn every_agent_serves_finite_z_and_actions() {
    let _serial = common::serial();
    let (ds, views) = data();
    let device = Default::default();
    let tasks = [fbm::env::Task {
        domain: Domain::Cheetah,
        index: 1,
    }];
    for (label, method, cfg) in variants() {
        let engine = engines(method)[0];
        let mut agent = build_agent::<B>(method, &cfg, DIMS, engine, 7, &device).unwrap();
        train(agent.as_mut(), &ds, &views, 0, 2);
        let model = agent.zero_shot();
        let d = cfg.z_dim();
        assert_eq!(model.z_dim(), d, "{label}");
        let spec = fbm::train::eval::EvalSpec {
            dataset: &ds,
            views: &views,
            tasks: &tasks,
            episodes: 2,
            labels: 50,
            occlusion: Occlusion::None,
            dynamics: Dynamics::default(),
            seed: 11,
        };
        let on_sphere = |z: &[f32], what: &str| {
            assert_eq!(z.len(), d, "{label} {what}");
            assert!(z.iter().all(|v| v.is_finite()), "{label} {what}: {z:?}");
            let norm = z.iter().map(|v| v * v).sum::<f32>().sqrt();
            assert!(
                (norm - (d as f32).sqrt()).abs() < 1e-3,
                "{label} {what}: |z| = {norm}"
            );
        };
        let z = fbm::train::eval::infer_task_z(model.as_ref(), &spec, tasks[0]).unwrap();
        on_sphere(&z, "task z");
        let g = fbm::train::eval::goal_z_of_row(model.as_ref(), &ds, &views, 500).unwrap();
        on_sphere(&g, "goal z");
        let mut policy = model.policy([z.clone(), g].concat());
        policy.reset();
        for t in 0..4 {
            let od = DIMS.obs;
            let rows = views.f.obs(&ds);
            let obs: Vec<f32> = [t, 1001 + t]
                .iter()
                .flat_map(|&r| rows[r * od..(r + 1) * od].to_vec())
                .collect();
            let a = policy.act(&obs);
            assert_eq!(a.len(), 2 * DIMS.act, "{label} step {t}");
            assert!(
                a.iter().all(|x| x.is_finite() && x.abs() <= 1.0),
                "{label} step {t}: {a:?}"
            );
        }
    }
}

#[test]
fn resolved_configs_keep_only_the_sections_their_method_reads() {
    for (label, method, cfg) in variants() {
        let t = cfg.to_table().unwrap();
        let reads = method.entry().reads;
        assert_eq!(
            t.contains_key("stack"),
            reads == Reads::Stack,
            "{label}: {t:?}"
        );
        assert_eq!(
            t.contains_key("memory"),
            reads == Reads::Memory,
            "{label}: {t:?}"
        );
        // the resolved table parses back to the same config (what a run directory's config.toml holds)
        assert_eq!(AgentConfig::parse(method, &t).unwrap(), cfg, "{label}");
    }
    // an unknown key is still an error, naming it
    let mut bad = section(Method::Fb, "gru");
    bad.insert("bogus".into(), toml::Value::Integer(1));
    let e = AgentConfig::parse(Method::Fb, &bad).unwrap_err();
    assert!(e.contains("bogus"), "{e}");
}
