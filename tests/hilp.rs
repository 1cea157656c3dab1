//! HILP (algorithms §4): the small linear algebra against closed forms, the losses of a step against a
//! direct computation written out here, the fused step against Burn's autodiff step, φ's temporal distances
//! on a chain whose distances are known, least-squares task inference, and exact resume through the CLI.

use crate::common;

use burn::backend::{Autodiff, NdArray};
use burn::module::AutodiffModule;
use burn::prelude::*;
use common::*;
use fbm::agents::Dims;
use fbm::agents::ZeroShot;
use fbm::agents::core::nets::{Archi, Inputs, MemoryConfig, MemoryOn};
use fbm::agents::core::step::StepNoise;
use fbm::agents::hilp::agent::{HilpZeroShot, load_hilp_agent};
use fbm::agents::hilp::fused::FusedHilp;
use fbm::agents::hilp::{HilpAgent, HilpConfig, HilpInputs, HilpMetrics};
use fbm::nn::fused::burn_io::parameters;
use fbm::nn::linalg::{least_squares, pinv_symmetric, symmetric_eigen};
use fbm::nn::tensor2;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

type B = Autodiff<NdArray>;

fn small(n: usize) -> HilpConfig {
    HilpConfig {
        archi: Archi {
            z_dim: 6,
            preprocessor_dim: 24,
            forward_hidden: 40,
            backward_hidden: 24,
            actor_hidden: 40,
        },
        phi_hidden: 20,
        batch_size: n,
        lr: 1e-3,
        phi_lr: 2e-3,
        ..HilpConfig::default()
    }
}

fn matmul(a: &[f64], b: &[f64], n: usize) -> Vec<f64> {
    (0..n * n)
        .map(|k| (0..n).map(|j| a[k / n * n + j] * b[j * n + k % n]).sum())
        .collect()
}

fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// The eigen-decomposition of a full-rank symmetric matrix satisfies A v = λ v with orthonormal vectors, and A⁺
/// is its inverse; of a rank-deficient one it satisfies the four
/// Moore–Penrose conditions; least squares recovers the weights of an exactly linear target.
#[test]
fn pseudo_inverse_and_least_squares_match_closed_forms() {
    let _serial = common::serial();
    let mut rng = StdRng::seed_from_u64(0);
    let d = 7;
    // full rank: a = xᵀx + I
    let x: Vec<f64> = (0..d * d).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut a = vec![0.0; d * d];
    for i in 0..d {
        for j in 0..d {
            a[i * d + j] = (0..d).map(|k| x[k * d + i] * x[k * d + j]).sum::<f64>();
        }
        a[i * d + i] += 1.0;
    }
    // eigen-decomposition: A v_k = λ_k v_k, VᵀV = I
    let (values, vectors) = symmetric_eigen(&a, d);
    for k in 0..d {
        for i in 0..d {
            let av: f64 = (0..d).map(|j| a[i * d + j] * vectors[j * d + k]).sum();
            assert!(
                (av - values[k] * vectors[i * d + k]).abs() < 1e-10,
                "A v = λ v"
            );
        }
        for l in 0..d {
            let dot: f64 = (0..d)
                .map(|i| vectors[i * d + k] * vectors[i * d + l])
                .sum();
            assert!((dot - (k == l) as u8 as f64).abs() < 1e-12, "VᵀV = I");
        }
    }
    let inv = pinv_symmetric(&a, d);
    let eye: Vec<f64> = (0..d * d).map(|k| (k / d == k % d) as u8 as f64).collect();
    assert!(max_diff(&matmul(&a, &inv, d), &eye) < 1e-10);
    // rank 3: a = Σ_k v_k v_kᵀ
    let v: Vec<f64> = (0..3 * d).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut r = vec![0.0; d * d];
    for k in 0..3 {
        for i in 0..d {
            for j in 0..d {
                r[i * d + j] += v[k * d + i] * v[k * d + j];
            }
        }
    }
    let p = pinv_symmetric(&r, d);
    assert!(max_diff(&matmul(&matmul(&r, &p, d), &r, d), &r) < 1e-10);
    assert!(max_diff(&matmul(&matmul(&p, &r, d), &p, d), &p) < 1e-8);
    let (rp, pr) = (matmul(&r, &p, d), matmul(&p, &r, d));
    assert!(max_diff(&rp, &pr) < 1e-10, "AA⁺ symmetric and equal to A⁺A");
    // least squares on exactly linear data
    let (m, d) = (500, 12);
    let w: Vec<f64> = (0..d).map(|_| rng.random_range(-1.0..1.0)).collect();
    let feats: Vec<f32> = (0..m * d).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    let y: Vec<f32> = feats
        .chunks_exact(d)
        .map(|row| row.iter().zip(&w).map(|(a, b)| *a as f64 * b).sum::<f64>() as f32)
        .collect();
    let got = least_squares(&feats, &y, d);
    assert!(max_diff(&got, &w) < 1e-4, "{got:?} vs {w:?}");
}

/// `V = −√max(‖a − b‖², 1e-6)` in f64.
fn v(a: &[f64], b: &[f64]) -> f64 {
    let sq: f64 = a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum();
    -sq.max(1e-6).sqrt()
}

fn rows_of<Bk: Backend>(t: Tensor<Bk, 2>) -> Vec<Vec<f64>> {
    rows(t)
}

/// `x Σ⁻¹` by Gauss–Jordan elimination (independent of `nn::linalg`), Σ full rank.
fn solve_right(x: &[f64], sigma: &[Vec<f64>]) -> Vec<f64> {
    let d = x.len();
    // solve Σᵀ yᵀ = xᵀ, Σ symmetric
    let mut m: Vec<Vec<f64>> = (0..d)
        .map(|i| {
            let mut r = sigma[i].clone();
            r.push(x[i]);
            r
        })
        .collect();
    for c in 0..d {
        let p = (c..d)
            .max_by(|&a, &b| m[a][c].abs().total_cmp(&m[b][c].abs()))
            .unwrap();
        m.swap(c, p);
        let piv = m[c][c];
        for k in c..=d {
            m[c][k] /= piv;
        }
        for r in 0..d {
            if r != c {
                let f = m[r][c];
                for k in c..=d {
                    m[r][k] -= f * m[c][k];
                }
            }
        }
    }
    m.iter().map(|r| r[d]).collect()
}

/// The φ value loss, the running mean, the z mixing and the ψ loss of one Burn step equal the same maths
/// written here with loops in f64 on the networks' outputs before the step; the actor loss equals it on the
/// updated ψ. Checked for the plain ψ loss and the reference's q_loss form.
#[test]
fn hilp_losses_equal_a_direct_computation() {
    let _serial = common::serial();
    for q_loss in [false, true] {
        direct_check(HilpConfig {
            q_loss,
            ..small(16)
        });
    }
}

fn direct_check(cfg: HilpConfig) {
    let (n, od, ad, d) = (cfg.batch_size, 5, 3, cfg.archi.z_dim);
    let dev = Default::default();
    let mut agent = HilpAgent::<B>::new(cfg, od, ad, od, 3, &dev);
    agent.running_mean = (0..d).map(|i| 0.1 * i as f32).collect();
    let mut rng = StdRng::seed_from_u64(11);
    let x = HilpInputs::random(n, od, ad, &mut rng);
    let noise = StepNoise::sample(n, d, ad, 0.5, 0.2, &mut rng);
    assert!(x.reached.iter().filter(|&&r| r == 1.0).count() >= n / 4);
    let t = |v: &[f32], w: usize| tensor2::<NdArray>(v, n, w, &dev);
    let b = &x.fb;

    // φ loss
    let (pt, po) = (&agent.phi_target, agent.phi.valid());
    let emb = |phi: &fbm::agents::hilp::Phi<NdArray>, v: &[f32]| rows_of(phi.forward(t(v, od)));
    let (t1s, t1n, t1g) = (
        emb(&pt.phi1, &b.goal),
        emb(&pt.phi1, &b.next_goal),
        emb(&pt.phi1, &x.future_goal),
    );
    let (t2s, t2n, t2g) = (
        emb(&pt.phi2, &b.goal),
        emb(&pt.phi2, &b.next_goal),
        emb(&pt.phi2, &x.future_goal),
    );
    let (o1s, o1g) = (emb(&po.phi1, &b.goal), emb(&po.phi1, &x.future_goal));
    let (o2s, o2g) = (emb(&po.phi2, &b.goal), emb(&po.phi2, &x.future_goal));
    let gh = cfg.phi_discount;
    let (mut phi_loss, mut v1_sum) = (0.0, 0.0);
    for i in 0..n {
        let e = x.reached[i] as f64;
        let (r, m) = (e - 1.0, 1.0 - e);
        let (n1, n2) = (v(&t1n[i], &t1g[i]), v(&t2n[i], &t2g[i]));
        let q = r + gh * m * n1.min(n2);
        let adv = q - 0.5 * (v(&t1s[i], &t1g[i]) + v(&t2s[i], &t2g[i]));
        let w = if adv >= 0.0 {
            cfg.expectile
        } else {
            1.0 - cfg.expectile
        };
        let (v1, v2) = (v(&o1s[i], &o1g[i]), v(&o2s[i], &o2g[i]));
        phi_loss +=
            w * ((r + gh * m * n1 - v1).powi(2) + (r + gh * m * n2 - v2).powi(2)) / n as f64;
        v1_sum += v1;
    }

    // features with φ̄ from before the step (algorithms §4.8), then the running mean's update, z
    let before: Vec<f64> = agent.running_mean.iter().map(|&m| m as f64).collect();
    let mean: Vec<f64> = (0..d)
        .map(|j| {
            let batch = o1s.iter().map(|r| r[j]).sum::<f64>() / n as f64;
            (1.0 - cfg.mean_rate) * agent.running_mean[j] as f64 + cfg.mean_rate * batch
        })
        .collect();
    let feats: Vec<Vec<f64>> = emb(&po.phi1, &b.next_goal)
        .into_iter()
        .map(|r| r.iter().zip(&before).map(|(a, m)| a - m).collect())
        .collect();
    let sigma: Vec<Vec<f64>> = (0..d)
        .map(|i| {
            (0..d)
                .map(|j| feats.iter().map(|f| f[i] * f[j]).sum::<f64>() / n as f64)
                .collect()
        })
        .collect();
    let z: Vec<Vec<f64>> = (0..n)
        .map(|i| {
            if !noise.mix[i] {
                return noise.z_prior[i * d..(i + 1) * d]
                    .iter()
                    .map(|&v| v as f64)
                    .collect();
            }
            let y = solve_right(&feats[noise.perm[i]], &sigma);
            let norm = y.iter().map(|v| v * v).sum::<f64>().sqrt();
            y.iter().map(|v| v * (d as f64).sqrt() / norm).collect()
        })
        .collect();
    let z32: Vec<f32> = z.iter().flatten().map(|&v| v as f32).collect();

    // ψ loss
    let actor0 = agent.actor.valid();
    let smoothed = |mu: Vec<Vec<f64>>, eps: &[f32]| -> Vec<f32> {
        let c = cfg.actor_noise_clip;
        mu.iter()
            .flatten()
            .zip(eps)
            .map(|(m, e)| (m + (*e as f64).clamp(-c, c)).clamp(-1.0 + 1e-6, 1.0 - 1e-6) as f32)
            .collect()
    };
    let mu = rows_of(actor0.mean(t(&b.next_pi, od), t(&b.next_obs, od), t(&z32, d)));
    let a_next = smoothed(mu.clone(), &noise.target_noise);
    let sa_next = fbm::nn::fused::kernels::concat_rows(&b.next_obs, od, &a_next, ad);
    let (tf1, tf2) = agent
        .sf_target
        .forward(t(&sa_next, od + ad), t(&b.next_obs, od), t(&z32, d));
    let (tf1, tf2) = (rows_of(tf1), rows_of(tf2));
    let sf0 = agent.sf.valid();
    let (p1, p2) = sf0.forward(t(&b.sa, od + ad), t(&b.obs, od), t(&z32, d));
    let (p1, p2) = (rows_of(p1), rows_of(p2));
    let mut sf_loss = 0.0;
    for i in 0..n {
        let chosen = if dot(&tf1[i], &z[i]) <= dot(&tf2[i], &z[i]) {
            &tf1[i]
        } else {
            &tf2[i]
        };
        let gamma = cfg.discount * b.discount[i] as f64;
        let target: Vec<f64> = (0..d).map(|j| feats[i][j] + gamma * chosen[j]).collect();
        for p in [&p1[i], &p2[i]] {
            sf_loss += if cfg.q_loss {
                (dot(p, &z[i]) - dot(&target, &z[i])).powi(2) / n as f64
            } else {
                p.iter()
                    .zip(&target)
                    .map(|(a, b)| (a - b).powi(2))
                    .sum::<f64>()
                    / (n * d) as f64
            };
        }
    }

    let m = agent.step(&x, &noise);
    let close = |name: &str, got: f32, want: f64| {
        assert!(
            (got as f64 - want).abs() <= 1e-4 * want.abs().max(1.0),
            "{name}: step {got} vs direct {want} ({cfg:?})"
        );
    };
    close("phi_loss", m.phi_loss, phi_loss);
    close("phi_v", m.phi_v, v1_sum / n as f64);
    close("sf_loss", m.sf_loss, sf_loss);
    for (got, want) in agent.running_mean.iter().zip(&mean) {
        close("running mean", *got, *want);
    }
    // actor loss: the updated ψ at (s', smoothed μ(s', z)) with the actor before its step
    let a = smoothed(mu, &noise.actor_noise);
    let sa = fbm::nn::fused::kernels::concat_rows(&b.next_obs, od, &a, ad);
    let (f1, f2) = agent
        .sf
        .valid()
        .forward(t(&sa, od + ad), t(&b.next_obs, od), t(&z32, d));
    let (f1, f2) = (rows_of(f1), rows_of(f2));
    let actor: f64 = -(0..n)
        .map(|i| dot(&f1[i], &z[i]).min(dot(&f2[i], &z[i])))
        .sum::<f64>()
        / n as f64;
    close("actor_loss", m.actor_loss, actor);
}

fn all_params(a: &HilpAgent<B>) -> Vec<f32> {
    let mut v = parameters(&a.phi.valid());
    v.extend(parameters(&a.phi_target));
    v.extend(parameters(&a.sf.valid()));
    v.extend(parameters(&a.sf_target));
    v.extend(parameters(&a.actor.valid()));
    v.extend(&a.running_mean);
    v
}

fn close_metrics(a: &HilpMetrics, b: &HilpMetrics, ctx: &str) {
    common::close_metric_pairs(
        ctx,
        &[
            ("phi_loss", a.phi_loss, b.phi_loss),
            ("phi_v", a.phi_v, b.phi_v),
            ("phi_adv", a.phi_adv, b.phi_adv),
            ("sf_loss", a.sf_loss, b.sf_loss),
            ("actor_loss", a.actor_loss, b.actor_loss),
        ],
    );
}

/// The state in groups: (name, values, the learning rate that moves them).
fn groups(a: &HilpAgent<B>) -> Vec<(&'static str, Vec<f32>, f32)> {
    let (lr, phi_lr) = (a.cfg.lr as f32, a.cfg.phi_lr as f32);
    vec![
        ("phi", parameters(&a.phi.valid()), phi_lr),
        ("phi_target", parameters(&a.phi_target), phi_lr),
        ("sf", parameters(&a.sf.valid()), lr),
        ("sf_target", parameters(&a.sf_target), lr),
        ("actor", parameters(&a.actor.valid()), lr),
        ("running_mean", a.running_mean.clone(), phi_lr),
    ]
}

/// Every value of every group within 5% of the group's learning rate after one step from the same state, no
/// allowance. The check runs with Adam's ε at 1e-3 (as tests/fused.rs, which says why): at the default 1e-8
/// a gradient that is zero up to rounding (φ's last biases when φ is not normalised: V(s, g) reads
/// φ(s) − φ(g), where they cancel) moves its parameter by ±lr in whichever direction rounding picks.
fn close_params(a: &HilpAgent<B>, b: &HilpAgent<B>, ctx: &str) {
    for ((name, x, lr), (_, y, _)) in groups(a).into_iter().zip(groups(b)) {
        let (at, worst) = common::worst_difference(&x, &y);
        eprintln!(
            "{ctx} {name}: {} values, worst difference {worst:e} = {:.4} lr (value {at})",
            x.len(),
            worst / lr
        );
        assert!(
            worst <= 0.05 * lr,
            "{ctx} {name}: value {at} differs by {worst:e} = {:.3} lr (bound 0.05 lr)",
            worst / lr
        );
    }
}

/// φ's learning rate is small here: the rounding-driven steps of its last biases (see [`groups`]) shift the
/// cumulant, which would otherwise make the two engines' ψ losses drift apart by rounding alone.
/// Random inputs of the widths `inputs` reads (HILP-M: random windows), every fourth goal reached.
fn random_inputs(inputs: Inputs, n: usize, od: usize, ad: usize, rng: &mut StdRng) -> HilpInputs {
    if inputs == Inputs::Flat {
        return HilpInputs::random(n, od, ad, rng);
    }
    let fb = fbm::bench::random_fb_inputs(inputs, n, od, ad, rng);
    let w = inputs.b_dim(od, ad);
    let mut future_goal: Vec<f32> = (0..n * w).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    for i in (0..n).step_by(4) {
        future_goal[i * w..(i + 1) * w].copy_from_slice(&fb.goal[i * w..(i + 1) * w]);
    }
    let reached = fbm::agents::hilp::reached(&fb.goal, &future_goal, w);
    HilpInputs {
        fb,
        future_goal,
        reached,
    }
}

fn fused_check(cfg: HilpConfig) {
    fused_check_on(cfg, Inputs::Flat);
}

fn fused_check_on(cfg: HilpConfig, inputs: Inputs) {
    let cfg = HilpConfig {
        phi_lr: 1e-5,
        adam_epsilon: 1e-3,
        ..cfg
    };
    let (n, od, ad, d) = (cfg.batch_size, 9, 4, cfg.archi.z_dim);
    let dev = Default::default();
    let ctx = format!("phi_norm {} q_loss {} {inputs:?}", cfg.phi_norm, cfg.q_loss);
    let mut burn = HilpAgent::<B>::with_inputs(cfg, inputs, od, ad, od, 5, &dev);
    let mut rng = StdRng::seed_from_u64(7);
    let mut out = HilpAgent::<B>::with_inputs(cfg, inputs, od, ad, od, 99, &dev);
    // step by step from the same state (Adam moments included): metrics and the whole state after the step.
    // Each step starts again from Burn's state, so that rounding cannot compound through the discrete
    // choices (the min-Q head, Adam's sign on a near-zero gradient) into a divergence
    for s in 0..4 {
        let mut fused = FusedHilp::from_agent(&burn);
        let x = random_inputs(inputs, n, od, ad, &mut rng);
        let noise = StepNoise::sample(n, d, ad, cfg.z_mix_ratio, cfg.actor_noise_std, &mut rng);
        close_metrics(
            &burn.step(&x, &noise),
            &fused.step(&x, &noise),
            &format!("{ctx} step {s}"),
        );
        fused.export_into(&mut out);
        close_params(&burn, &out, &format!("{ctx} after step {s}"));
    }
    // the exported Adam moments: one more Burn step of the exported agent and of the original
    let x = random_inputs(inputs, n, od, ad, &mut rng);
    let noise = StepNoise::sample(n, d, ad, cfg.z_mix_ratio, cfg.actor_noise_std, &mut rng);
    close_metrics(
        &burn.step(&x, &noise),
        &out.step(&x, &noise),
        &format!("{ctx} exported Adam"),
    );
    close_params(&burn, &out, &format!("{ctx} exported"));
    // a round trip through a HilpAgent loses nothing
    let mut again = HilpAgent::<B>::with_inputs(cfg, inputs, od, ad, od, 123, &dev);
    FusedHilp::from_agent(&out).export_into(&mut again);
    assert_eq!(all_params(&out), all_params(&again));
}

/// The hand-written CPU step against Burn's autodiff step: the same metrics, and the same weights, targets,
/// Adam states and running mean after several steps, for the default φ, bfms' normalised φ, and q_loss.
#[test]
fn fused_step_equals_burn_hilp() {
    let _serial = common::serial();
    fused_check(small(24));
    fused_check(HilpConfig {
        phi_norm: true,
        ..small(24)
    });
    fused_check(HilpConfig {
        q_loss: true,
        ..small(24)
    });
}

fn memory(on: MemoryOn) -> Inputs {
    Inputs::Memory(MemoryConfig {
        on,
        l: 4,
        l_b: 3,
        gru_dim: 16,
        ..MemoryConfig::default()
    })
}

/// HILP-M: the same with GRU memory on φ, ψ and π, and at each memory location.
#[test]
fn fused_step_equals_burn_hilp_m() {
    let _serial = common::serial();
    for on in [MemoryOn::All, MemoryOn::FPi, MemoryOn::B] {
        fused_check_on(small(16), memory(on));
    }
}

/// HILP-M's goal windows: B's window of `(g_k, a_k)` ending at the drawn goal (its index clamped to T − 1),
/// zero-padded before the episode start, exactly as a window written out by hand here.
#[test]
fn hilp_m_goal_windows_end_at_the_goal() {
    let _serial = common::serial();
    use fbm::data::sampler::{
        HilpWindowBatch, WindowSpec, gather_hilp_windows, hilp_goal_row, plan_hilp_windows,
    };
    use fbm::data::views::Views;
    use fbm::env::Occlusion;
    let ds = chain_dataset(5, 8, 20);
    let views = Views::new(&ds, Occlusion::None, Occlusion::None, 0);
    let spec = fbm::data::sampler::HilpGoalSpec::default();
    let window = WindowSpec {
        l: 3,
        l_b: 4,
        padding: Default::default(),
    };
    let mut rng = StdRng::seed_from_u64(3);
    let draws = plan_hilp_windows(&ds, 300, spec, &mut rng);
    let mut out = HilpWindowBatch::default();
    gather_hilp_windows(&ds, &views, window, spec, &draws, &mut out);
    let (od, ad, lb) = (ds.meta.obs_dim, ds.meta.act_dim, window.l_b);
    for (i, d) in draws.iter().enumerate() {
        let row = hilp_goal_row(&ds, spec, d);
        let e = ds.episode_starts.partition_point(|&s| s <= row) - 1;
        let start = ds.episode_starts[e];
        let j = (row - start).min(ds.episode_len(e) - 1);
        for k in 0..lb {
            let t = j as isize - (lb - 1 - k) as isize;
            let (obs, act): (Vec<f32>, Vec<f32>) = if t < 0 {
                (vec![0.0; od], vec![0.0; ad])
            } else {
                let r = start + t as usize;
                (ds.obs_row(r).to_vec(), ds.action_row(r + 1).to_vec())
            };
            assert_eq!(
                &out.future_goal_hist[(i * lb + k) * od..][..od],
                &obs[..],
                "draw {i} step {k}"
            );
            assert_eq!(
                &out.future_goal_act_hist[(i * lb + k) * ad..][..ad],
                &act[..],
                "draw {i} step {k}"
            );
        }
    }
}

/// Spearman's rank correlation (average ranks for ties).
fn spearman(a: &[f64], b: &[f64]) -> f64 {
    fn ranks(x: &[f64]) -> Vec<f64> {
        let mut idx: Vec<usize> = (0..x.len()).collect();
        idx.sort_by(|&i, &j| x[i].total_cmp(&x[j]));
        let mut r = vec![0.0; x.len()];
        let mut k = 0;
        while k < idx.len() {
            let mut e = k;
            while e + 1 < idx.len() && x[idx[e + 1]] == x[idx[k]] {
                e += 1;
            }
            for &i in &idx[k..=e] {
                r[i] = (k + e) as f64 / 2.0;
            }
            k = e + 1;
        }
        r
    }
    let (ra, rb) = (ranks(a), ranks(b));
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (ma, mb) = (mean(&ra), mean(&rb));
    let cov: f64 = ra.iter().zip(&rb).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = ra.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = rb.iter().map(|y| (y - mb).powi(2)).sum();
    cov / (va * vb).sqrt()
}

/// A random walk on a chain of `states` states (one-hot observations, actions ±1, reflecting ends):
/// `episodes` episodes of `steps` transitions from uniform starts.
fn chain_dataset(states: usize, episodes: usize, steps: usize) -> fbm::data::Dataset {
    use fbm::data::{Dataset, DatasetMeta};
    use fbm::env::{Domain, Dynamics};
    let mut meta = DatasetMeta::new(
        Domain::Walker,
        "chain",
        Some(0),
        Dynamics::default(),
        "none",
    );
    (meta.obs_dim, meta.act_dim, meta.physics_dim) = (states, 1, 1);
    let mut ds = Dataset::new(meta);
    let mut rng = StdRng::seed_from_u64(0);
    for _ in 0..episodes {
        let mut s = rng.random_range(0..states);
        let (mut obs, mut act, mut phys) = (Vec::new(), vec![0.0f32], Vec::new());
        for t in 0..=steps {
            obs.extend((0..states).map(|k| (k == s) as u8 as f32));
            phys.push(s as f64);
            if t < steps {
                let a: f32 = if rng.random::<bool>() { 1.0 } else { -1.0 };
                act.push(a);
                s = (s as i64 + a as i64).clamp(0, states as i64 - 1) as usize;
            }
        }
        ds.push_episode(&obs, &act, &phys);
    }
    ds
}

/// On a chain of 12 states (one-hot observations) explored by a random walk, the temporal distance between
/// states i and j is |i − j| steps. HILP's φ, trained by the fused engine on batches from the library's
/// HILP goal sampler, orders all state pairs by it: Spearman's ρ between ‖φ(i) − φ(j)‖ and |i − j| above
/// 0.9 (the untrained φ's ρ is printed beside it).
#[test]
fn hilp_phi_orders_chain_states_by_temporal_distance() {
    let _serial = common::serial();
    use fbm::data::sampler::{HilpBatch, gather_hilp, plan_hilp_goals};
    use fbm::data::views::Views;
    use fbm::env::Occlusion;
    let mut rng = StdRng::seed_from_u64(0);
    let states = 12;
    let ds = chain_dataset(states, 60, 100);
    let views = Views::new(&ds, Occlusion::None, Occlusion::None, 0);
    let cfg = HilpConfig {
        archi: Archi {
            z_dim: 8,
            preprocessor_dim: 32,
            forward_hidden: 32,
            backward_hidden: 32,
            actor_hidden: 32,
        },
        phi_hidden: 64,
        batch_size: 128,
        ..HilpConfig::default()
    };
    let dev = Default::default();
    let agent = HilpAgent::<B>::new(cfg, states, 1, states, 1, &dev);
    let rho_of = |agent: &HilpAgent<B>| {
        let eye: Vec<f32> = (0..states * states)
            .map(|k| (k / states == k % states) as u8 as f32)
            .collect();
        let phi = rows_of(
            agent
                .phi
                .phi1
                .valid()
                .forward(tensor2::<NdArray>(&eye, states, states, &dev)),
        );
        let (mut learned, mut truth) = (Vec::new(), Vec::new());
        for i in 0..states {
            for j in 0..states {
                if i != j {
                    learned.push(-v(&phi[i], &phi[j]));
                    truth.push((i as f64 - j as f64).abs());
                }
            }
        }
        spearman(&learned, &truth)
    };
    let untrained = rho_of(&agent);
    let mut fused = FusedHilp::from_agent(&agent);
    let mut batch = HilpBatch::default();
    let steps = 3000;
    for _ in 0..steps {
        let plan = plan_hilp_goals(&ds, cfg.batch_size, cfg.goals, &mut rng);
        gather_hilp(&ds, &views, cfg.goals, &plan, &mut batch);
        let x = HilpInputs::new(&batch, states, 1);
        let noise = StepNoise::sample(cfg.batch_size, 8, 1, 0.5, 0.2, &mut rng);
        fused.step(&x, &noise);
    }
    let mut trained = HilpAgent::<B>::new(cfg, states, 1, states, 2, &dev);
    fused.export_into(&mut trained);
    let rho = rho_of(&trained);
    eprintln!(
        "chain of {states}: Spearman ρ(‖φ(i) − φ(j)‖, |i − j|) = {rho:.4} after {steps} updates (untrained {untrained:.4})"
    );
    assert!(rho > 0.9, "ρ = {rho}");
}

/// On rewards that are a linear function of the centred features, least-squares task inference recovers
/// the weights' direction (cosine above 0.99), also with small reward noise.
#[test]
fn hilp_task_inference_recovers_linear_rewards() {
    let _serial = common::serial();
    let (od, ad, d, k) = (9, 4, 6, 4000);
    let cfg = small(8);
    let dev = Default::default();
    let agent = HilpAgent::<B>::new(cfg, od, ad, od, 4, &dev);
    let zs = HilpZeroShot {
        phi: agent.phi.phi1.valid(),
        actor: agent.actor.valid(),
        running_mean: (0..d).map(|i| 0.05 * i as f32 - 0.1).collect(),
        z_dim: d,
        inputs: Inputs::Flat,
        dims: Dims {
            obs: od,
            act: ad,
            goal: od,
        },
        device: dev,
    };
    let mut rng = StdRng::seed_from_u64(9);
    let goals: Vec<f32> = (0..k * od)
        .map(|_| rng.random_range(-1.0f32..1.0))
        .collect();
    let feats = zs.features(&goals);
    let w: Vec<f64> = (0..d).map(|_| rng.random_range(-1.0..1.0)).collect();
    let wn = w.iter().map(|x| x * x).sum::<f64>().sqrt();
    for noise in [0.0, 0.01] {
        let rewards: Vec<f32> = feats
            .chunks_exact(d)
            .map(|f| {
                let r: f64 = f.iter().zip(&w).map(|(a, b)| *a as f64 * b).sum();
                (r + noise * rng.random_range(-1.0..1.0)) as f32
            })
            .collect();
        let z = zs.infer_z(&goals, &vec![0; rewards.len()], &rewards);
        let zn = z.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
        assert!((zn - (d as f64).sqrt()).abs() < 1e-4, "‖z‖ = {zn}");
        let cos = z.iter().zip(&w).map(|(a, b)| *a as f64 * b).sum::<f64>() / (zn * wn);
        eprintln!("reward noise {noise}: cosine(z, w) = {cos:.6}");
        assert!(cos > 0.99, "cosine {cos}");
    }
}

/// Same weights, targets, Adam states and running mean after N + M steps whether or not the run was
/// interrupted at N, on Burn and on the fused engine; `fbm eval` runs the checkpoint.
#[test]
fn hilp_resume_continues_exactly() {
    let _serial = common::serial();
    for (method, backend) in [
        ("hilp", "ndarray"),
        ("hilp", "fused"),
        ("hilp_m", "ndarray"),
        ("hilp_m", "fused"),
    ] {
        let dir = tmpdir(&format!("{method}-resume-{backend}"));
        let cfg = dir.join("c.toml");
        let text = tiny_config(&dir, 40, 20).replace(
            "method = \"fb\"",
            &format!("method = \"{method}\"\nbackend = \"{backend}\""),
        );
        let mut text = text.replace(
            "[agent]\nbatch_size = 32",
            "[agent]\nbatch_size = 32\nphi_hidden = 32",
        );
        if method == "hilp_m" {
            text += "\n[agent.memory]\nl = 4\nl_b = 4\ngru_dim = 16\n";
        }
        std::fs::write(&cfg, text).unwrap();
        let (a, b) = interrupted_and_whole_runs(&cfg, &dir);
        let header = std::fs::read_to_string(a.join("train.csv")).unwrap();
        assert!(
            header.starts_with("step,hilp/phi_loss,"),
            "{}",
            &header[..80.min(header.len())]
        );
        let load = |run: &std::path::Path| {
            let ck = run.join("checkpoints/latest");
            let text = std::fs::read_to_string(ck.join("config.toml")).unwrap();
            let c: toml::Table = toml::from_str(&text).unwrap();
            let section = c["agent"].as_table().unwrap().clone();
            let dims = Dims {
                obs: 17,
                act: 6,
                goal: 17,
            };
            let m: fbm::agents::Method = method.parse().unwrap();
            let cfg = fbm::agents::AgentConfig::parse(m, &section).unwrap();
            load_hilp_agent::<B>(cfg.as_hilp().unwrap(), dims, &ck, &Default::default()).unwrap()
        };
        assert_eq!(
            all_params(&load(&a)),
            all_params(&load(&b)),
            "{method} {backend}"
        );
        ok(&fbm(&[
            "eval",
            "--checkpoint",
            a.to_str().unwrap(),
            "--episodes",
            "1",
            "--labels",
            "100",
            "--json",
        ]));
    }
}

/// Bad `[agent]` input for HILP and HILP-M is one sentence naming the key, and exit 1.
#[test]
fn hilp_bad_agent_keys_are_one_clear_error() {
    let _serial = common::serial();
    let cfg = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/configs/hilp_m/walker_flickering.toml"
    );
    for (set, says) in [
        ("agent.phi_width=3", "phi_width"),
        ("agent.memory.b_relu=true", "agent.memory.b_relu"),
        (
            "agent.goals.p_rand=0.9",
            "agent.goals.p_cur and agent.goals.p_rand",
        ),
        ("agent.memory.l=0", "agent.memory.l"),
    ] {
        let o = fbm(&["config", "--config", cfg, "--set", set]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{set}: {err}");
        assert!(err.contains(says), "{set}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{set}: {err}");
    }
    let o = fbm(&["config", "--config", cfg]);
    ok(&o);
    assert!(String::from_utf8_lossy(&o.stdout).contains("method = \"hilp_m\""));
}
