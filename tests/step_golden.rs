//! The training update against PyTorch for FB, FB-stack, FB-M (GRU on F, B and π; on F and π; on B), HILP
//! and HILP-M (GRU on φ, ψ and π):
//! two updates from the same weights, batches and random draws, computed by `scripts/make_step_golden.py`
//! with torch.nn layers, torch.nn.GRU, autograd and torch.optim.Adam in float64 from docs/algorithms.md (algorithms
//! algorithms §1–§5), and by both fbm engines (Burn's autodiff and the fused CPU step).
//!
//! `tests/fixtures/step_inputs_*.json` (weights, batches, draws) are written by fbm (`cargo test --release
//! --test suite step_golden::write_ -- --ignored`); the script reads them and writes
//! `tests/fixtures/step_golden_*.json` (the losses, F ∪ B's FB-loss gradients before the ±1 clamp, and every
//! weight after each update: F, B, the actor and both targets; for HILP φ₁, φ₂, ψ, the actor, their targets
//! and φ̄).

use std::path::PathBuf;

use burn::backend::{Autodiff, NdArray};
use burn::module::{AutodiffModule, Module, ModuleVisitor, Param};
use burn::prelude::Tensor;
use burn::tensor::backend::AutodiffBackend;
use fbm::agents::core::nets::{Archi, Inputs, MemoryConfig, MemoryOn, StackConfig};
use fbm::agents::core::step::{FlatBatch, StepInputs, StepNoise};
use fbm::agents::fb::fused::FusedFb;
use fbm::agents::fb::{FbAgent, FbConfig, FbMetrics};
use fbm::agents::hilp::fused::FusedHilp;
use fbm::agents::hilp::{HilpAgent, HilpConfig, HilpInputs, HilpMetrics};
use fbm::nn::fused::burn_io::{parameters, scatter};
use fbm::nn::fused::layers::ParamIndex;
use rand::SeedableRng;
use rand::rngs::StdRng;
use serde_json::{Value, json};

use crate::common;

type B = Autodiff<NdArray>;

const N: usize = 16;
const OBS: usize = 7;
const ACT: usize = 3;
const STEPS: usize = 2;

/// A small FB; Adam's ε at 1e-3 for the reason tests/fused.rs gives (a rounding-level gradient must not move a
/// weight by a full lr), so that the weights after Adam can be held to a small fraction of lr.
fn cfg() -> FbConfig {
    FbConfig {
        archi: Archi {
            z_dim: 4,
            preprocessor_dim: 16,
            forward_hidden: 24,
            backward_hidden: 16,
            actor_hidden: 24,
        },
        batch_size: N,
        lr: 1e-3,
        adam_epsilon: 1e-3,
        ..FbConfig::default()
    }
}

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// A fixture file's JSON.
fn read_fixture(name: &str) -> Value {
    serde_json::from_str(&std::fs::read_to_string(fixture(name)).unwrap()).unwrap()
}

/// A module's tensors in Burn's visit order, each as `{shape, values}`.
fn tensors<BK: burn::prelude::Backend, M: Module<BK>>(m: &M) -> Value {
    let ix = ParamIndex::of(m);
    let flat = parameters(m);
    Value::Array(
        ix.params
            .iter()
            .map(|(_, at, shape)| {
                let len: usize = shape.iter().product();
                json!({"shape": shape, "values": flat[*at..at + len]})
            })
            .collect(),
    )
}

fn flat_of(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .flat_map(|t| t["values"].as_array().unwrap().iter())
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

fn f32s(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

/// The methods checked: FB, FB-stack (F and π read 3 stacked steps, B 2, B with its final ReLU) and FB-M
/// with its GRU on F, B and π, on F and π only, and on B only (the paper's memory-location ablation).
fn cases() -> [(&'static str, Inputs); 5] {
    [
        ("fb", Inputs::Flat),
        (
            "fb_stack",
            Inputs::Stack(StackConfig {
                l: 3,
                l_b: 2,
                b_relu: true,
                ..StackConfig::default()
            }),
        ),
        ("fbm", fbm_on(MemoryOn::All)),
        ("fbm_f_pi", fbm_on(MemoryOn::FPi)),
        ("fbm_b", fbm_on(MemoryOn::B)),
    ]
}

/// FB-M with a GRU of width 8 on the given networks (F and π over windows of 3 steps, B over 2).
fn fbm_on(on: MemoryOn) -> Inputs {
    Inputs::Memory(MemoryConfig {
        on,
        l: 3,
        l_b: 2,
        gru_dim: 8,
        ..MemoryConfig::default()
    })
}

fn draws(inputs: Inputs, rng: &mut StdRng) -> (StepInputs, StepNoise) {
    let c = cfg();
    let x = match inputs {
        Inputs::Flat => {
            let mut b = FlatBatch::random(N, OBS, ACT, OBS, rng);
            b.discount[3] = 0.0;
            StepInputs::flat(&b, OBS, ACT)
        }
        windowed => {
            let mut x = fbm::bench::random_fb_inputs(windowed, N, OBS, ACT, rng);
            x.discount[3] = 0.0;
            x
        }
    };
    let noise = c.draw_noise(N, c.archi.z_dim, ACT, rng);
    (x, noise)
}

/// Writes the inputs the PyTorch script reads: the initial weights, and each update's batch and draws.
#[test]
#[ignore = "writes tests/fixtures/step_inputs_*.json; run by hand before scripts/make_step_golden.py"]
fn write_step_inputs() {
    let _serial = common::serial();
    let dev = Default::default();
    let c = cfg();
    for (name, inputs) in cases() {
        let agent = FbAgent::<B>::with_inputs(c, inputs, OBS, ACT, OBS, 3, &dev);
        let m = agent.model.valid();
        let mut rng = StdRng::seed_from_u64(11);
        let steps: Vec<Value> = (0..STEPS)
            .map(|_| {
                let (x, noise) = draws(inputs, &mut rng);
                json!({
                    "obs": x.obs, "sa": x.sa, "next_obs": x.next_obs, "next_sa_prefix": x.next_sa_prefix,
                    "next_pi": x.next_pi, "goal": x.goal, "next_goal": x.next_goal, "discount": x.discount,
                    "z_prior": noise.z_prior, "mix": noise.mix, "perm": noise.perm,
                    "target_noise": noise.target_noise, "actor_noise": noise.actor_noise,
                })
            })
            .collect();
        let body = json!({
            "method": name, "n": N, "obs_dim": OBS, "act_dim": ACT, "z_dim": c.archi.z_dim,
            "sa_dim": inputs.sa_dim(OBS, ACT), "pi_dim": inputs.pi_dim(OBS, ACT),
            "b_dim": inputs.b_dim(OBS, ACT), "b_relu": inputs.b_relu(),
            "memory": match inputs {
                Inputs::Memory(m) => json!({"on": m.on, "gru_dim": m.gru_dim}),
                _ => Value::Null,
            },
            "lr": c.lr, "adam_epsilon": c.adam_epsilon, "grad_clip": c.grad_clip, "discount": c.discount,
            "tau": c.tau, "ortho_coef": c.ortho_coef, "actor_noise_clip": c.actor_noise_clip,
            "f": tensors(&m.nets.f), "b": tensors(&m.nets.b), "actor": tensors(&m.actor),
            "steps": steps,
        });
        std::fs::write(
            fixture(&format!("step_inputs_{name}.json")),
            body.to_string(),
        )
        .unwrap();
    }
}

/// An agent holding the fixture's initial weights (targets equal to the online networks, fresh Adam).
fn agent_from(kind: Inputs, inputs: &Value) -> FbAgent<B> {
    agent_on::<B>(kind, inputs)
}

/// [`agent_from`] on any autodiff backend (float64 NdArray for the gradients' rounding-free check).
fn agent_on<BK: AutodiffBackend>(kind: Inputs, inputs: &Value) -> FbAgent<BK> {
    let dev = Default::default();
    let mut a = FbAgent::<BK>::with_inputs(cfg(), kind, OBS, ACT, OBS, 99, &dev);
    a.model.nets.f = scatter(a.model.nets.f.clone(), &flat_of(&inputs["f"]));
    a.model.nets.b = scatter(a.model.nets.b.clone(), &flat_of(&inputs["b"]));
    a.model.actor = scatter(a.model.actor.clone(), &flat_of(&inputs["actor"]));
    a.f_target = a.model.nets.f.valid();
    a.b_target = a.model.nets.b.valid();
    a
}

fn step_of(s: &Value) -> (StepInputs, StepNoise) {
    let x = StepInputs {
        obs: f32s(&s["obs"]),
        sa: f32s(&s["sa"]),
        next_obs: f32s(&s["next_obs"]),
        next_sa_prefix: f32s(&s["next_sa_prefix"]),
        next_pi: f32s(&s["next_pi"]),
        goal: f32s(&s["goal"]),
        next_goal: f32s(&s["next_goal"]),
        discount: f32s(&s["discount"]),
        t: Vec::new(),
    };
    let noise = StepNoise {
        z_prior: f32s(&s["z_prior"]),
        mix: s["mix"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_bool().unwrap())
            .collect(),
        perm: s["perm"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect(),
        target_noise: f32s(&s["target_noise"]),
        actor_noise: f32s(&s["actor_noise"]),
        dropout_seed: None,
    };
    (x, noise)
}

/// Each named metric within 1e-5 of PyTorch's, relative to max(|PyTorch's|, 1); the worst returned.
fn metrics_within(got: &[(&str, f32)], want: &Value, ctx: &str) -> f32 {
    let mut worst = 0.0f32;
    for &(name, x) in got {
        let y = want[name].as_f64().unwrap() as f32;
        let rel = (x - y).abs() / y.abs().max(1.0);
        worst = worst.max(rel);
        assert!(rel <= 1e-5, "{ctx} {name}: fbm {x} vs PyTorch {y}");
    }
    worst
}

/// Every weight of every named network within 5% of lr of PyTorch's (the bound of tests/fused.rs), the worst
/// returned in units of lr.
fn weights_within(nets: Vec<(&str, Vec<f32>)>, want: &Value, lr: f32, ctx: &str) -> f32 {
    let mut worst = 0.0f32;
    for (name, got) in nets {
        let w = flat_of(&want[name]);
        assert_eq!(got.len(), w.len(), "{ctx} {name}: parameter count");
        for (i, (x, y)) in got.iter().zip(&w).enumerate() {
            let d = (x - y).abs() / lr;
            worst = worst.max(d);
            assert!(
                d <= 0.05,
                "{ctx} {name}[{i}]: fbm {x} vs PyTorch {y} ({d:.3} lr)"
            );
        }
    }
    worst
}

fn check_metrics(got: &FbMetrics, want: &Value, ctx: &str) -> f32 {
    let got = [
        ("fb_loss", got.fb_loss),
        ("fb_diag", got.fb_diag),
        ("fb_offdiag", got.fb_offdiag),
        ("ortho_loss", got.ortho_loss),
        ("ortho_offdiag", got.ortho_offdiag),
        ("actor_loss", got.actor_loss),
    ];
    metrics_within(&got, want, ctx)
}

fn check_weights(a: &FbAgent<B>, want: &Value, ctx: &str) -> f32 {
    let m = a.model.valid();
    let nets = vec![
        ("f", parameters(&m.nets.f)),
        ("b", parameters(&m.nets.b)),
        ("actor", parameters(&m.actor)),
        ("f_target", parameters(&a.f_target)),
        ("b_target", parameters(&a.b_target)),
    ];
    weights_within(nets, want, cfg().lr as f32, ctx)
}

/// `grad_tol`: the gradients' bound, relative to max(|PyTorch's|, 1).
fn matches_pytorch(name: &str, kind: Inputs, grad_tol: f32) {
    let _serial = common::serial();
    let inputs = read_fixture(&format!("step_inputs_{name}.json"));
    let golden = read_fixture(&format!("step_golden_{name}.json"));
    let steps = inputs["steps"].as_array().unwrap();
    let want = golden["steps"].as_array().unwrap();
    assert_eq!((steps.len(), want.len()), (STEPS, STEPS));

    // the FB loss's gradients on F ∪ B at the first update, before the ±1 clamp: Burn's autodiff in float32
    // (the engine that trains) to `grad_tol`, and the same graph in float64 to 1e-6
    let (worst_grad, worst_at) = gradients_within::<B>(name, kind, &inputs, &want[0], grad_tol);
    let worst_64 = float64_gradients(name);

    // two whole updates on each engine
    let mut burn = agent_from(kind, &inputs);
    let mut fused = FusedFb::from_agent(&burn);
    let mut out = agent_from(kind, &inputs);
    let (mut worst_m, mut worst_w) = ([0.0f32; 2], [0.0f32; 2]);
    for (s, (step, want)) in steps.iter().zip(want).enumerate() {
        let (x, noise) = step_of(step);
        worst_m[0] = worst_m[0].max(check_metrics(
            &burn.step(&x, &noise),
            &want["metrics"],
            &format!("{name} burn step {s}"),
        ));
        worst_m[1] = worst_m[1].max(check_metrics(
            &fused.step(&x, &noise),
            &want["metrics"],
            &format!("{name} fused step {s}"),
        ));
        worst_w[0] = worst_w[0].max(check_weights(
            &burn,
            &want["weights"],
            &format!("{name} burn after step {s}"),
        ));
        fused.export_into(&mut out);
        worst_w[1] = worst_w[1].max(check_weights(
            &out,
            &want["weights"],
            &format!("{name} fused after step {s}"),
        ));
    }
    eprintln!(
        "{name} against PyTorch {}: gradients worst relative {worst_grad:e} ({worst_at}), in float64 {worst_64:e}; metrics worst relative burn {:e}, fused {:e}; weights worst burn {:.4} lr, fused {:.4} lr",
        golden["torch"], worst_m[0], worst_m[1], worst_w[0], worst_w[1]
    );
}

#[test]
fn fb_update_matches_pytorch() {
    matches_pytorch("fb", cases()[0].1, 1e-5);
}

#[test]
fn fb_stack_update_matches_pytorch() {
    matches_pytorch("fb_stack", cases()[1].1, 1e-5);
}

/// FB-M's float32 gradients to 2e-4 where B has the GRU: a few entries of B's first-layer weight differ from
/// float64 PyTorch's by 1.2e-4 (memory on all) and 1.3e-4 (on B) in Burn's float32 autodiff, every other entry
/// by ~1e-6. It is float32 rounding, not a wrong graph: the same Burn graph in float64 agrees with PyTorch to
/// 1.8e-7 on every entry (held to 1e-6). The fused engine's weights after the update agree with PyTorch's to
/// 1e-4 lr, Burn's to 0.006 lr.
#[test]
fn fbm_update_matches_pytorch() {
    matches_pytorch("fbm", cases()[2].1, 2e-4);
}

#[test]
fn fbm_memory_on_f_pi_update_matches_pytorch() {
    matches_pytorch("fbm_f_pi", cases()[3].1, 1e-5);
}

#[test]
fn fbm_memory_on_b_update_matches_pytorch() {
    matches_pytorch("fbm_b", cases()[4].1, 2e-4);
}

/// Burn's FB-loss gradients for case `name` computed in float64, against PyTorch's to 1e-6; the worst relative
/// difference. Burn keeps one default float dtype per device for the whole process, set by the first tensor
/// made (f32 here, by the other tests), so the float64 graph runs in a child process of this test binary
/// ([`float64_gradients_child`]), which checks that its tensors really are float64.
fn float64_gradients(name: &str) -> f32 {
    // the child's test name: this module's path inside the test crate (`step_golden::…` in the suite)
    let child = match module_path!().split_once("::") {
        Some((_, module)) => format!("{module}::float64_gradients_child"),
        None => "float64_gradients_child".to_string(),
    };
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--exact", &child, "--ignored", "--nocapture"])
        .env("FBM_STEP_GOLDEN_CASE", name)
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{name} float64 gradients:\n{text}");
    let line = text
        .lines()
        .find_map(|l| l.strip_prefix("float64 worst "))
        .unwrap_or_else(|| panic!("{name}: the child printed no result:\n{text}"));
    line.trim().parse().unwrap()
}

/// The child of [`float64_gradients`]; without `FBM_STEP_GOLDEN_CASE` (a plain `--ignored` run) it does nothing.
#[test]
#[ignore = "run by float64_gradients in a process of its own"]
fn float64_gradients_child() {
    let _serial = common::serial();
    type B64 = Autodiff<NdArray<f64>>;
    let Ok(name) = std::env::var("FBM_STEP_GOLDEN_CASE") else {
        return;
    };
    let probe = Tensor::<B64, 1>::from_floats([1.0], &Default::default());
    assert_eq!(
        probe.dtype(),
        burn::tensor::DType::F64,
        "the child's tensors are not float64"
    );
    let kind = cases().into_iter().find(|(n, _)| *n == name).unwrap().1;
    let inputs = read_fixture(&format!("step_inputs_{name}.json"));
    let golden = read_fixture(&format!("step_golden_{name}.json"));
    let (worst, at) = gradients_within::<B64>(&name, kind, &inputs, &golden["steps"][0], 1e-6);
    eprintln!("{name} float64 gradients, worst at {at}");
    println!("float64 worst {worst:e}");
}

/// A module's gradients in visit order (zeros where a parameter got none), as f32.
fn grad_values<BK: AutodiffBackend, M: Module<BK>>(m: &M, grads: &BK::Gradients) -> Vec<f32> {
    struct Visit<'a, BK: AutodiffBackend> {
        grads: &'a BK::Gradients,
        out: Vec<f32>,
    }
    impl<BK: AutodiffBackend> ModuleVisitor<BK> for Visit<'_, BK> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<BK, D>>) {
            let v = p.val();
            match v.grad(self.grads) {
                Some(g) => self
                    .out
                    .extend(g.into_data().convert::<f32>().to_vec::<f32>().unwrap()),
                None => self
                    .out
                    .extend(std::iter::repeat_n(0.0, v.shape().num_elements())),
            }
        }
    }
    let mut v = Visit::<BK> {
        grads,
        out: Vec::new(),
    };
    m.visit(&mut v);
    v.out
}

/// The FB loss's gradients on F ∪ B at the fixture's first update, before the ±1 clamp, on backend `BK`,
/// against PyTorch's: each entry within `tol` of PyTorch's relative to max(|PyTorch's|, 1). The worst
/// relative difference and where it is.
fn gradients_within<BK: AutodiffBackend>(
    name: &str,
    kind: Inputs,
    inputs: &Value,
    want: &Value,
    tol: f32,
) -> (f32, String) {
    let mut agent = agent_on::<BK>(kind, inputs);
    let (x, noise) = step_of(&inputs["steps"][0]);
    let (loss, _, _) = agent.fb_loss(&x, &noise);
    let grads = loss.backward();
    let (mut worst, mut at) = (0.0f32, String::new());
    for (net, want_g) in [("f", &want["grad_f"]), ("b", &want["grad_b"])] {
        let got = if net == "f" {
            grad_values(&agent.model.nets.f, &grads)
        } else {
            grad_values(&agent.model.nets.b, &grads)
        };
        let w = flat_of(want_g);
        assert_eq!(got.len(), w.len());
        for (i, (g, y)) in got.iter().zip(&w).enumerate() {
            let d = (g - y).abs() / y.abs().max(1.0);
            if d > worst {
                (worst, at) = (d, format!("{net}[{i}]: fbm {g} vs PyTorch {y}"));
            }
            assert!(d <= tol, "{name} grad {net}[{i}]: fbm {g} vs PyTorch {y}");
        }
    }
    (worst, at)
}

// ------------------------------------------------------------------------------------------------ HILP

/// A small HILP with the running mean φ̄ started away from zero (so that the order of its update matters), φ
/// unnormalised, γ_H 0.96, an expectile of 0.7 (so that the value loss's weights differ); Adam's ε as above.
fn hilp_cfg() -> HilpConfig {
    HilpConfig {
        archi: cfg().archi,
        phi_hidden: 16,
        batch_size: N,
        lr: 1e-3,
        phi_lr: 1e-3,
        adam_epsilon: 1e-3,
        phi_discount: 0.96,
        expectile: 0.7,
        ..HilpConfig::default()
    }
}

/// HILP, and HILP-M with a GRU of width 8 on φ, ψ and π (windows of 3 steps, φ's of 2).
fn hilp_cases() -> [(&'static str, Inputs); 2] {
    [("hilp", Inputs::Flat), ("hilp_m", fbm_on(MemoryOn::All))]
}

fn hilp_draws(inputs: Inputs, rng: &mut StdRng) -> (HilpInputs, StepNoise) {
    let c = hilp_cfg();
    let mut x = match inputs {
        Inputs::Flat => HilpInputs::random(N, OBS, ACT, rng),
        windowed => {
            // FB-M's random windows; every fourth g⁺ window is the one at s, so that goal is reached
            let fb = fbm::bench::random_fb_inputs(windowed, N, OBS, ACT, rng);
            let w = windowed.b_dim(OBS, ACT);
            let mut future_goal = FlatBatch::random(N, w, 1, 1, rng).obs;
            let mut reached = vec![0.0; N];
            for i in (0..N).step_by(4) {
                future_goal[i * w..(i + 1) * w].copy_from_slice(&fb.goal[i * w..(i + 1) * w]);
                reached[i] = 1.0;
            }
            HilpInputs {
                fb,
                future_goal,
                reached,
            }
        }
    };
    x.fb.discount[3] = 0.0;
    let noise = StepNoise::sample(N, c.archi.z_dim, ACT, c.z_mix_ratio, c.actor_noise_std, rng);
    (x, noise)
}

#[test]
#[ignore = "writes tests/fixtures/step_inputs_hilp*.json; run by hand before scripts/make_step_golden.py"]
fn write_hilp_step_inputs() {
    let _serial = common::serial();
    let dev = Default::default();
    let c = hilp_cfg();
    for (name, inputs) in hilp_cases() {
        let agent = HilpAgent::<B>::with_inputs(c, inputs, OBS, ACT, OBS, 3, &dev);
        let mut rng = StdRng::seed_from_u64(12);
        let running_mean: Vec<f32> = (0..c.archi.z_dim).map(|k| 0.1 * (k as f32 - 1.5)).collect();
        let steps: Vec<Value> = (0..STEPS)
            .map(|_| {
                let (x, noise) = hilp_draws(inputs, &mut rng);
                let b = &x.fb;
                json!({
                    "obs": b.obs, "sa": b.sa, "next_obs": b.next_obs, "next_sa_prefix": b.next_sa_prefix,
                    "next_pi": b.next_pi, "goal": b.goal, "next_goal": b.next_goal, "discount": b.discount,
                    "future_goal": x.future_goal,
                    "reached": x.reached, "z_prior": noise.z_prior, "mix": noise.mix, "perm": noise.perm,
                    "target_noise": noise.target_noise, "actor_noise": noise.actor_noise,
                })
            })
            .collect();
        let phi = agent.phi.valid();
        let mut body = json!({
            "method": name, "n": N, "obs_dim": OBS, "act_dim": ACT, "z_dim": c.archi.z_dim,
            "lr": c.lr, "phi_lr": c.phi_lr, "adam_epsilon": c.adam_epsilon, "grad_clip": c.grad_clip,
            "discount": c.discount, "tau": c.tau, "phi_discount": c.phi_discount, "phi_tau": c.phi_tau,
            "expectile": c.expectile, "mean_rate": c.mean_rate, "actor_noise_clip": c.actor_noise_clip,
            "phi1": tensors(&phi.phi1), "phi2": tensors(&phi.phi2), "psi": tensors(&agent.sf.valid()),
            "actor": tensors(&agent.actor.valid()), "running_mean": running_mean, "steps": steps,
        });
        if let Inputs::Memory(m) = inputs {
            body["memory"] = json!({"on": m.on, "gru_dim": m.gru_dim});
            body["sa_dim"] = json!(inputs.sa_dim(OBS, ACT));
            body["pi_dim"] = json!(inputs.pi_dim(OBS, ACT));
            body["b_dim"] = json!(inputs.b_dim(OBS, ACT));
        }
        std::fs::write(
            fixture(&format!("step_inputs_{name}.json")),
            body.to_string(),
        )
        .unwrap();
    }
}

fn hilp_from(kind: Inputs, inputs: &Value) -> HilpAgent<B> {
    let dev = Default::default();
    let mut a = HilpAgent::<B>::with_inputs(hilp_cfg(), kind, OBS, ACT, OBS, 99, &dev);
    a.phi.phi1 = scatter(a.phi.phi1.clone(), &flat_of(&inputs["phi1"]));
    a.phi.phi2 = scatter(a.phi.phi2.clone(), &flat_of(&inputs["phi2"]));
    a.sf = scatter(a.sf.clone(), &flat_of(&inputs["psi"]));
    a.actor = scatter(a.actor.clone(), &flat_of(&inputs["actor"]));
    a.phi_target = a.phi.valid();
    a.sf_target = a.sf.valid();
    a.running_mean = f32s(&inputs["running_mean"]);
    a
}

fn hilp_step_of(s: &Value) -> (HilpInputs, StepNoise) {
    let (fb, noise) = step_of(s);
    let x = HilpInputs {
        fb,
        future_goal: f32s(&s["future_goal"]),
        reached: f32s(&s["reached"]),
    };
    (x, noise)
}

fn hilp_check(a: &HilpAgent<B>, m: &HilpMetrics, want: &Value, ctx: &str) -> (f32, f32) {
    let got = [
        ("phi_loss", m.phi_loss),
        ("phi_v", m.phi_v),
        ("phi_adv", m.phi_adv),
        ("sf_loss", m.sf_loss),
        ("actor_loss", m.actor_loss),
    ];
    let worst_m = metrics_within(&got, &want["metrics"], ctx);
    let phi = a.phi.valid();
    let nets = vec![
        ("phi1", parameters(&phi.phi1)),
        ("phi2", parameters(&phi.phi2)),
        ("phi1_target", parameters(&a.phi_target.phi1)),
        ("phi2_target", parameters(&a.phi_target.phi2)),
        ("psi", parameters(&a.sf.valid())),
        ("psi_target", parameters(&a.sf_target)),
        ("actor", parameters(&a.actor.valid())),
    ];
    let worst_w = weights_within(nets, &want["weights"], hilp_cfg().lr as f32, ctx);
    let mean = f32s(&want["running_mean"]);
    for (k, (x, y)) in a.running_mean.iter().zip(&mean).enumerate() {
        assert!(
            (x - y).abs() <= 1e-6,
            "{ctx} running mean [{k}]: fbm {x} vs PyTorch {y}"
        );
    }
    (worst_m, worst_w)
}

fn hilp_matches_pytorch(name: &str, kind: Inputs) {
    let _serial = common::serial();
    let inputs = read_fixture(&format!("step_inputs_{name}.json"));
    let golden = read_fixture(&format!("step_golden_{name}.json"));
    let steps = inputs["steps"].as_array().unwrap();
    let want = golden["steps"].as_array().unwrap();
    assert_eq!((steps.len(), want.len()), (STEPS, STEPS));
    let mut burn = hilp_from(kind, &inputs);
    let mut fused = FusedHilp::from_agent(&burn);
    let mut out = hilp_from(kind, &inputs);
    let (mut worst_m, mut worst_w) = ([0.0f32; 2], [0.0f32; 2]);
    for (s, (step, want)) in steps.iter().zip(want).enumerate() {
        let (x, noise) = hilp_step_of(step);
        let m = burn.step(&x, &noise);
        let (a, b) = hilp_check(&burn, &m, want, &format!("{name} burn step {s}"));
        worst_m[0] = worst_m[0].max(a);
        worst_w[0] = worst_w[0].max(b);
        let m = fused.step(&x, &noise);
        fused.export_into(&mut out);
        let (a, b) = hilp_check(&out, &m, want, &format!("{name} fused step {s}"));
        worst_m[1] = worst_m[1].max(a);
        worst_w[1] = worst_w[1].max(b);
    }
    eprintln!(
        "{name} against PyTorch {}: metrics worst relative burn {:e}, fused {:e}; weights worst burn {:.4} lr, fused {:.4} lr",
        golden["torch"], worst_m[0], worst_m[1], worst_w[0], worst_w[1]
    );
}

#[test]
fn hilp_update_matches_pytorch() {
    hilp_matches_pytorch("hilp", hilp_cases()[0].1);
}

#[test]
fn hilp_m_update_matches_pytorch() {
    hilp_matches_pytorch("hilp_m", hilp_cases()[1].1);
}
