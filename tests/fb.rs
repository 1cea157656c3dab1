//! FB against independent computations: the losses on a fixed batch written out with loops, a tabular chain
//! whose successor measure is known in closed form, and zero-shot task inference on a synthetic reward.

use burn::backend::{Autodiff, NdArray};
use burn::module::AutodiffModule;
use burn::prelude::*;
use burn::tensor::TensorData;
use fbm::agents::core::nets::{Archi, Rows};
use fbm::agents::core::step::{FlatBatch, StepInputs};
use fbm::agents::fb::{FbAgent, FbConfig};
use fbm::nn::fused::kernels::concat_rows;
use fbm::nn::polyak;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::common;
use common::{direct_losses, dot, rows};

type B = Autodiff<NdArray>;
type I = NdArray;

fn t2(v: &[f32], r: usize, c: usize) -> Tensor<I, 2> {
    Tensor::from_data(TensorData::new(v.to_vec(), [r, c]), &Default::default())
}

fn small_cfg(n: usize) -> FbConfig {
    FbConfig {
        archi: Archi {
            z_dim: 4,
            preprocessor_dim: 16,
            forward_hidden: 24,
            backward_hidden: 16,
            actor_hidden: 24,
        },
        batch_size: n,
        ..FbConfig::default()
    }
}

/// F's (s, a) input `[o, a]`.
fn sa(obs: &[f32], act: &[f32], od: usize, ad: usize) -> Tensor<I, 2> {
    t2(&concat_rows(obs, od, act, ad), obs.len() / od, od + ad)
}

#[test]
fn losses_equal_a_direct_computation() {
    let _serial = common::serial();
    let (n, od, ad) = (7, 5, 3);
    let cfg = small_cfg(n);
    let dev = Default::default();
    let mut agent = FbAgent::<B>::new(cfg, od, ad, od, 3, &dev);
    // make the targets differ from the online networks, as after training
    let perturbed = FbAgent::<B>::new(cfg, od, ad, od, 4, &dev)
        .model
        .nets
        .valid();
    agent.f_target = polyak(agent.f_target.clone(), &perturbed.f, 0.5);
    agent.b_target = polyak(agent.b_target.clone(), &perturbed.b, 0.5);
    let mut rng = StdRng::seed_from_u64(1);
    let mut batch = FlatBatch::random(n, od, ad, od, &mut rng);
    batch.discount[2] = 0.0; // a terminal row: γ_i = 0
    let noise = cfg.draw_noise(n, 4, ad, &mut rng);
    assert!(noise.mix.iter().any(|&m| m) && noise.mix.iter().any(|&m| !m));
    let inputs = StepInputs::flat(&batch, od, ad);
    let (total, metrics, z_used) = agent.fb_loss(&inputs, &noise);
    let total = total.into_scalar().elem::<f32>() as f64;

    // ---- the same loss, written out
    let m = agent.model.valid();
    let b_goal = rows(m.nets.b.forward(t2(&batch.goal, n, od)));
    let z: Vec<Vec<f64>> = (0..n)
        .map(|i| {
            if noise.mix[i] {
                b_goal[noise.perm[i]].clone()
            } else {
                noise.z_prior[i * 4..(i + 1) * 4]
                    .iter()
                    .map(|&x| x as f64)
                    .collect()
            }
        })
        .collect();
    let zf: Vec<f32> = z.iter().flatten().map(|&x| x as f32).collect();
    let used = rows(z_used.clone().inner());
    for i in 0..n {
        for k in 0..4 {
            assert!((used[i][k] - z[i][k]).abs() < 1e-6, "z mixing row {i}");
        }
    }
    // target action: tanh head + clamped noise, clamped to ±(1 - 1e-6)
    let mu = rows(m.actor.mean(
        t2(&batch.next_obs, n, od),
        t2(&batch.next_obs, n, od),
        t2(&zf, n, 4),
    ));
    let a_next: Vec<f32> = (0..n * ad)
        .map(|j| {
            (mu[j / ad][j % ad] + (noise.target_noise[j] as f64).clamp(-0.3, 0.3))
                .clamp(-1.0 + 1e-6, 1.0 - 1e-6) as f32
        })
        .collect();
    let (tf1, tf2) = agent.f_target.forward(
        sa(&batch.next_obs, &a_next, od, ad),
        t2(&batch.next_obs, n, od),
        t2(&zf, n, 4),
    );
    let (tf1, tf2) = (rows(tf1), rows(tf2));
    let tb = rows(agent.b_target.forward(t2(&batch.next_goal, n, od)));
    let (f1, f2) = m.nets.f.forward(
        sa(&batch.obs, &batch.action, od, ad),
        t2(&batch.obs, n, od),
        t2(&zf, n, 4),
    );
    let bn = rows(m.nets.b.forward(t2(&batch.next_goal, n, od)));
    for row in &bn {
        assert!((dot(row, row) - 4.0).abs() < 1e-4, "B rows have norm √d");
    }
    let gamma: Vec<f64> = batch.discount.iter().map(|&g| 0.98 * g as f64).collect();
    let (f1, f2) = (rows(f1), rows(f2));
    let direct = direct_losses([&f1, &f2], &bn, (&tf1, &tf2), &tb, &gamma);
    let (fb, diag_sum, off_sum, ortho) = (direct.fb, direct.diag, direct.offdiag, direct.ortho);
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-4 * b.abs().max(1.0);
    assert!(
        close(metrics.fb_loss as f64, fb),
        "FB loss {} vs direct {fb}",
        metrics.fb_loss
    );
    assert!(close(metrics.fb_diag as f64, diag_sum) && close(metrics.fb_offdiag as f64, off_sum));
    assert!(
        close(metrics.ortho_loss as f64, ortho),
        "ortho {} vs {ortho}",
        metrics.ortho_loss
    );
    assert!(close(total, fb + ortho));

    // ---- the actor loss: -mean min_k F_k(s', a, z)·z with a the smoothed action on s'
    let actor_loss = agent
        .actor_loss(&inputs, &noise, z_used)
        .into_scalar()
        .elem::<f32>() as f64;
    let a: Vec<f32> = (0..n * ad)
        .map(|j| {
            (mu[j / ad][j % ad] + (noise.actor_noise[j] as f64).clamp(-0.3, 0.3))
                .clamp(-1.0 + 1e-6, 1.0 - 1e-6) as f32
        })
        .collect();
    let (g1, g2) = m.nets.f.forward(
        sa(&batch.next_obs, &a, od, ad),
        t2(&batch.next_obs, n, od),
        t2(&zf, n, 4),
    );
    let (g1, g2) = (rows(g1), rows(g2));
    let direct = -(0..n)
        .map(|i| dot(&g1[i], &z[i]).min(dot(&g2[i], &z[i])))
        .sum::<f64>()
        / n as f64;
    assert!(
        close(actor_loss, direct),
        "actor loss {actor_loss} vs direct {direct}"
    );

    // ---- an update moves F, B and the actor, and the targets by τ
    let before = agent.f_target.clone();
    let metrics = agent.update(&batch, &noise);
    assert!(metrics.fb_loss.is_finite() && metrics.actor_loss.is_finite());
    let online = agent.model.nets.valid();
    let expect = polyak(before, &online.f, 0.01);
    let (e1, _) = expect.forward(
        sa(&batch.obs, &batch.action, od, ad),
        t2(&batch.obs, n, od),
        t2(&zf, n, 4),
    );
    let (g1, _) = agent.f_target.forward(
        sa(&batch.obs, &batch.action, od, ad),
        t2(&batch.obs, n, od),
        t2(&zf, n, 4),
    );
    let (e1, g1) = (rows(e1), rows(g1));
    for i in 0..n {
        for k in 0..4 {
            assert!((e1[i][k] - g1[i][k]).abs() < 1e-5);
        }
    }
}

/// A deterministic cycle of `n` one-hot states (s → s+1 mod n, actions irrelevant), data uniform over states:
/// the successor measure of any policy is `M(s, s') = Σ_{t≥0} γ^t 1[s_{t+1} = s'] = γ^k / (1 - γ^n)` with
/// `k = (s' - s - 1) mod n`, and FB's fixed point is `F(s, a, z)ᵀ B(s') = M(s, s') / ρ(s') = n M(s, s')`.
#[test]
#[ignore = "slow (about 26 s): scripts/test.sh runs it; by hand: cargo test --release -- --ignored slow_"]
fn slow_tabular_chain_successor_measure() {
    let _serial = common::serial();
    let (n_states, gamma) = (6usize, 0.8f64);
    let bsz = 64;
    let cfg = FbConfig {
        archi: Archi {
            z_dim: n_states,
            preprocessor_dim: 64,
            forward_hidden: 64,
            backward_hidden: 64,
            actor_hidden: 32,
        },
        batch_size: bsz,
        discount: gamma,
        lr: 1e-3,
        tau: 0.05,
        ..FbConfig::default()
    };
    let dev = Default::default();
    let mut agent = FbAgent::<B>::new(cfg, n_states, 1, n_states, 0, &dev);
    let onehot = |s: usize| {
        (0..n_states)
            .map(|i| if i == s { 1.0f32 } else { 0.0 })
            .collect::<Vec<_>>()
    };
    let mut rng = StdRng::seed_from_u64(5);
    for _ in 0..3000 {
        let mut b = FlatBatch::default();
        for _ in 0..bsz {
            let s = rng.random_range(0..n_states);
            let s2 = (s + 1) % n_states;
            b.obs.extend(onehot(s));
            b.goal.extend(onehot(s));
            b.next_obs.extend(onehot(s2));
            b.next_goal.extend(onehot(s2));
            b.action.push(rng.random_range(-1.0..1.0));
            b.discount.push(1.0);
        }
        let noise = cfg.draw_noise(bsz, n_states, 1, &mut rng);
        agent.update(&b, &noise);
    }
    let m = agent.model.valid();
    let (mut err2, mut norm2) = (0.0, 0.0);
    let z = fbm::agents::core::step::sample_z_prior(1, n_states, &mut rng);
    for s in 0..n_states {
        let goals: Vec<f32> = (0..n_states).flat_map(onehot).collect();
        let fb = m.successor_measure(&onehot(s), n_states, &[0.3], 1, &z, &goals, n_states, &dev);
        for (s2, &v) in fb.iter().enumerate() {
            let k = (s2 + n_states - s - 1) % n_states;
            let truth =
                n_states as f64 * gamma.powi(k as i32) / (1.0 - gamma.powi(n_states as i32));
            err2 += (v as f64 - truth).powi(2);
            norm2 += truth * truth;
        }
    }
    let rel = (err2 / norm2).sqrt();
    eprintln!("tabular chain: relative error of FᵀB against n·M^π = {rel:.4}");
    assert!(rel < 0.15, "relative error {rel}");

    // zero-shot inference: rewards r(s) = w·B(s) on uniform states give z ∝ E[B Bᵀ] w ≈ w (B orthonormal under ρ)
    let w: Vec<f32> = vec![0.5, -1.0, 0.2, 0.0, 0.8, -0.3];
    let mut goals = Vec::new();
    let mut rewards = Vec::new();
    for k in 0..600 {
        let g = onehot(k % n_states);
        let bg = m.backward(Rows::new(&g, n_states), &dev);
        rewards.push(bg.iter().zip(&w).map(|(a, b)| a * b).sum::<f32>());
        goals.extend(g);
    }
    let z = m.infer_z(Rows::new(&goals, n_states), &rewards, &dev);
    let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
    assert!(
        (norm(&z) - (n_states as f32).sqrt()).abs() < 1e-3,
        "z on the √d sphere"
    );
    let cos = z.iter().zip(&w).map(|(a, b)| a * b).sum::<f32>() / (norm(&z) * norm(&w));
    eprintln!("z inference: cosine(z, w) = {cos:.4}");
    assert!(cos > 0.95, "cosine {cos}");
    // and infer_z is exactly normalize(mean r B)
    let bs = m.backward(Rows::new(&goals, n_states), &dev);
    let mut mean = vec![0.0f64; n_states];
    for (row, r) in bs.chunks(n_states).zip(&rewards) {
        for (a, x) in mean.iter_mut().zip(row) {
            *a += (*r * *x) as f64 / rewards.len() as f64;
        }
    }
    let nm = mean.iter().map(|x| x * x).sum::<f64>().sqrt();
    for (a, b) in z.iter().zip(&mean) {
        assert!((*a as f64 - b / nm * (n_states as f64).sqrt()).abs() < 1e-4);
    }
}

/// Targets start as exact copies of the online networks, and a saved model loads back to the same weights
/// (Burn initialises parameters lazily; an unmaterialised clone would draw other values).
#[test]
fn targets_start_as_copies_and_records_round_trip() {
    let _serial = common::serial();
    let (n, od, ad) = (5, 4, 2);
    let cfg = small_cfg(n);
    let dev = Default::default();
    let agent = FbAgent::<B>::new(cfg, od, ad, od, 9, &dev);
    let mut rng = StdRng::seed_from_u64(2);
    let batch = FlatBatch::random(n, od, ad, od, &mut rng);
    let z: Vec<f32> = (0..n * 4).map(|i| (i as f32 * 0.3).sin()).collect();
    let m = agent.model.valid();
    let (f_on, _) = m.nets.f.forward(
        sa(&batch.obs, &batch.action, od, ad),
        t2(&batch.obs, n, od),
        t2(&z, n, 4),
    );
    let (f_tg, _) = agent.f_target.forward(
        sa(&batch.obs, &batch.action, od, ad),
        t2(&batch.obs, n, od),
        t2(&z, n, 4),
    );
    assert_eq!(rows(f_on), rows(f_tg));
    assert_eq!(
        rows(m.nets.b.forward(t2(&batch.goal, n, od))),
        rows(agent.b_target.forward(t2(&batch.goal, n, od)))
    );
    let path = std::env::temp_dir().join(format!("fbm-fb-record-{}", std::process::id()));
    let rec = burn::record::NamedMpkFileRecorder::<burn::record::FullPrecisionSettings>::new();
    burn::module::Module::save_file(agent.model.clone(), path.clone(), &rec).unwrap();
    let back = burn::module::Module::load_file(
        fbm::agents::fb::FbModel::<B>::new(od, ad, od, &cfg.archi, &dev),
        path.clone(),
        &rec,
        &dev,
    )
    .unwrap();
    let obs = &batch.obs;
    assert_eq!(
        agent.model.valid().act(Rows::new(obs, od), obs, &z, &dev),
        back.valid().act(Rows::new(obs, od), obs, &z, &dev)
    );
    let _ = std::fs::remove_file(path.with_extension("mpk"));
}
