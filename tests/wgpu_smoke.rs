//! The wgpu backend runs the FB, FB-M, HILP and HILP-M updates and agrees with ndarray on the same batch and weights. On a
//! machine without a GPU it runs on Mesa's software Vulkan driver (lavapipe / llvmpipe), which `.ci/run`
//! installs.
#![cfg(feature = "wgpu")]

mod common;
use common::small_fb;

use burn::backend::{Autodiff, NdArray, Wgpu};
use fbm::agents::core::nets::{Inputs, MemoryConfig, MemoryModel};
use fbm::agents::core::step::{FlatBatch, StepNoise};
use fbm::agents::fb::{FbAgent, FbConfig, FbMetrics};
use fbm::nn::memory::TransformerConfig;
use rand::SeedableRng;
use rand::rngs::StdRng;

/// An agent on ndarray and the same weights on wgpu (copied through a record file), both with their targets
/// equal to their online networks.
fn agents(
    name: &str,
    cfg: FbConfig,
    inputs: Inputs,
    od: usize,
    ad: usize,
) -> (FbAgent<Autodiff<NdArray>>, FbAgent<Autodiff<Wgpu>>) {
    let cpu_dev = Default::default();
    let mut cpu = FbAgent::<Autodiff<NdArray>>::with_inputs(cfg, inputs, od, ad, od, 0, &cpu_dev);
    let gpu_dev = Default::default();
    let record = burn::module::Module::into_record(cpu.model.clone());
    let tmp = std::env::temp_dir().join(format!("fbm-wgpu-{name}-{}", std::process::id()));
    let rec = burn::record::NamedMpkFileRecorder::<burn::record::FullPrecisionSettings>::new();
    burn::record::Recorder::<Autodiff<NdArray>>::record(&rec, record, tmp.clone()).unwrap();
    let loaded =
        burn::record::Recorder::<Autodiff<Wgpu>>::load(&rec, tmp.clone(), &gpu_dev).unwrap();
    let _ = std::fs::remove_file(tmp.with_extension("mpk"));
    let model = burn::module::Module::load_record(
        fbm::agents::fb::FbModel::<Autodiff<Wgpu>>::with_inputs(
            od, ad, od, &cfg.archi, inputs, &gpu_dev,
        ),
        loaded,
    );
    let valid = burn::module::AutodiffModule::valid(&model.nets);
    let gpu = FbAgent::<Autodiff<Wgpu>>::assemble(
        cfg,
        model,
        (valid.f, valid.b),
        fbm::agents::Dims {
            obs: od,
            act: ad,
            goal: od,
        },
        &gpu_dev,
    );
    let valid = burn::module::AutodiffModule::valid(&cpu.model.nets);
    cpu.f_target = valid.f;
    cpu.b_target = valid.b;
    (cpu, gpu)
}

/// Waits for the device's queued work, so that no kernel is still running (or being compiled by the
/// software driver) when a test, or the process, ends.
fn settle() {
    <Wgpu as burn::tensor::backend::Backend>::sync(&Default::default()).unwrap();
}

fn assert_close(a: &FbMetrics, b: &FbMetrics, what: &str) {
    eprintln!("{what} ndarray {a:?}\n{what} wgpu    {b:?}");
    let close = |x: f32, y: f32| (x - y).abs() <= 1e-3 * x.abs().max(1.0);
    for (name, x, y) in [
        ("fb_loss", a.fb_loss, b.fb_loss),
        ("fb_offdiag", a.fb_offdiag, b.fb_offdiag),
        ("ortho_loss", a.ortho_loss, b.ortho_loss),
        ("actor_loss", a.actor_loss, b.actor_loss),
    ] {
        assert!(close(x, y), "{what} {name}: ndarray {x} vs wgpu {y}");
    }
}

#[test]
fn fb_update_on_wgpu_matches_ndarray() {
    let n = 16;
    let cfg = small_fb(n, 8, 32);
    let batch = FlatBatch::random(n, 17, 6, 17, &mut StdRng::seed_from_u64(0));
    let noise = cfg.draw_noise(n, 8, 6, &mut StdRng::seed_from_u64(1));
    let (mut cpu, mut gpu) = agents("fb", cfg, Inputs::Flat, 17, 6);
    assert_close(
        &cpu.update(&batch, &noise),
        &gpu.update(&batch, &noise),
        "FB",
    );
    let b2 = gpu.update(&batch, &noise);
    assert!(b2.fb_loss.is_finite() && b2.actor_loss.is_finite());
    settle();
}

/// FB-M (memory on F, B and π, L = L_B = 3) on wgpu agrees with ndarray for each memory model: one update
/// from the same weights (the transformer without dropout, whose masks come from each backend's generator).
#[test]
fn fbm_update_on_wgpu_matches_ndarray() {
    let (n, od, ad) = (8, 5, 2);
    let cfg = small_fb(n, 4, 16);
    for model in MemoryModel::ALL {
        let inputs = Inputs::Memory(MemoryConfig {
            l: 3,
            l_b: 3,
            gru_dim: 8,
            s4d_modes: 4,
            model,
            transformer: TransformerConfig {
                dim: 8,
                heads: 2,
                ff: 16,
                dropout: 0.0,
                ..TransformerConfig::default()
            },
            ..MemoryConfig::default()
        });
        let x = fbm::bench::random_fb_inputs(inputs, n, od, ad, &mut StdRng::seed_from_u64(0));
        let noise = cfg.draw_noise(n, 4, ad, &mut StdRng::seed_from_u64(1));
        let (mut cpu, mut gpu) = agents(&format!("fbm-{}", model.name()), cfg, inputs, od, ad);
        let what = format!("FB-M {}", model.name());
        assert_close(&cpu.step(&x, &noise), &gpu.step(&x, &noise), &what);
        settle();
    }
}

/// HILP and HILP-M (GRU memory on φ, ψ and π) on wgpu agree with ndarray: one update from the same weights
/// (copied parameter by parameter, targets included).
#[test]
fn hilp_update_on_wgpu_matches_ndarray() {
    use burn::module::AutodiffModule;
    use fbm::agents::hilp::{HilpAgent, HilpConfig, HilpInputs};
    use fbm::nn::fused::burn_io::{parameters, scatter};
    let (n, od, ad) = (8, 5, 2);
    let flat = Inputs::Flat;
    let memory = Inputs::Memory(MemoryConfig {
        l: 3,
        l_b: 3,
        gru_dim: 8,
        ..MemoryConfig::default()
    });
    for inputs in [flat, memory] {
        let fb = small_fb(n, 4, 16);
        let cfg = HilpConfig {
            archi: fb.archi,
            phi_hidden: 16,
            batch_size: n,
            ..HilpConfig::default()
        };
        let mut rng = StdRng::seed_from_u64(0);
        let x = if inputs == flat {
            HilpInputs::random(n, od, ad, &mut rng)
        } else {
            let fb = fbm::bench::random_fb_inputs(inputs, n, od, ad, &mut rng);
            let (future_goal, reached) = (fb.goal.iter().rev().copied().collect(), vec![0.0; n]);
            HilpInputs {
                fb,
                future_goal,
                reached,
            }
        };
        let noise = StepNoise::sample(n, 4, ad, 0.5, 0.2, &mut StdRng::seed_from_u64(1));
        let mut cpu = HilpAgent::<Autodiff<NdArray>>::with_inputs(
            cfg,
            inputs,
            od,
            ad,
            od,
            0,
            &Default::default(),
        );
        let mut gpu = HilpAgent::<Autodiff<Wgpu>>::with_inputs(
            cfg,
            inputs,
            od,
            ad,
            od,
            1,
            &Default::default(),
        );
        gpu.phi = scatter(gpu.phi, &parameters(&cpu.phi.valid()));
        gpu.phi_target = scatter(gpu.phi_target, &parameters(&cpu.phi_target));
        gpu.sf = scatter(gpu.sf, &parameters(&cpu.sf.valid()));
        gpu.sf_target = scatter(gpu.sf_target, &parameters(&cpu.sf_target));
        gpu.actor = scatter(gpu.actor, &parameters(&cpu.actor.valid()));
        let (a, b) = (cpu.step(&x, &noise), gpu.step(&x, &noise));
        eprintln!("HILP {inputs:?}\n ndarray {a:?}\n wgpu    {b:?}");
        let close = |x: f32, y: f32| (x - y).abs() <= 1e-3 * x.abs().max(1.0);
        for (name, x, y) in [
            ("phi_loss", a.phi_loss, b.phi_loss),
            ("sf_loss", a.sf_loss, b.sf_loss),
            ("actor_loss", a.actor_loss, b.actor_loss),
        ] {
            assert!(close(x, y), "HILP {name}: ndarray {x} vs wgpu {y}");
        }
    }
    settle();
}

#[test]
fn rnd_update_on_wgpu_matches_ndarray() {
    use fbm::agents::rnd::{Explorer, RndAgent, RndBatch, RndConfig, RndNoise};
    use rand::Rng;
    let cfg = RndConfig {
        hidden: 32,
        rnd_rep_dim: 16,
        batch: 16,
        lr: 1e-3,
        ..RndConfig::default()
    };
    let (od, ad) = (24, 6);
    // the weights are drawn on the CPU from the seed: the same on both backends
    let mut cpu = RndAgent::<Autodiff<NdArray>>::new(cfg.clone(), od, ad, 4, &Default::default());
    let mut gpu = RndAgent::<Autodiff<Wgpu>>::new(cfg.clone(), od, ad, 4, &Default::default());
    let mut rng = StdRng::seed_from_u64(0);
    for step in 0..2 {
        let mut draw =
            |k: usize| -> Vec<f32> { (0..k).map(|_| rng.random_range(-1.0f32..1.0)).collect() };
        let batch = RndBatch {
            n: cfg.batch,
            obs: draw(cfg.batch * od),
            action: draw(cfg.batch * ad),
            next_obs: draw(cfg.batch * od),
        };
        let noise = RndNoise::draw(cfg.batch, ad, &cfg, &mut rng);
        let a = cpu.update(&batch, &noise);
        let b = gpu.update(&batch, &noise);
        eprintln!("rnd step {step}: ndarray {a:?}\nrnd step {step}: wgpu    {b:?}");
        for ((name, x), (_, y)) in a.named().0.iter().zip(&b.named().0) {
            assert!(
                (x - y).abs() <= 1e-3 * x.abs().max(1.0),
                "step {step} {name}: {x} against {y}"
            );
        }
    }
    settle();
}
