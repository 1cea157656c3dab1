//! FB's training step on the fused CPU engine (`--backend fused`): the same networks, losses, Adam and
//! Polyak update as [`FbAgent`] (algorithms §2, §3), written as loss maths over the layers of
//! `nn::fused`, with the backward pass spelled out.
//!
//! Every parameter of an optimiser lives in one buffer in Burn's visit order (F ∪ B, and the actor), with
//! the layers' offsets read off the Burn modules, so an engine converts losslessly to and from an `FbAgent`
//! (weights, targets and both Adam states): checkpoints, evaluation and resume go through the Burn agent,
//! and `tests/fused.rs` checks one step of each against the other. Two savings over a plain autodiff step:
//! the actor's forward pass at (s', z) serves both the target action and the actor loss (the actor is not
//! updated in between), and the actor loss back-propagates through F to the action without F's weight
//! gradients (they would be discarded).

use burn::module::AutodiffModule;
use burn::optim::Optimizer;
use burn::tensor::backend::AutodiffBackend;

use super::{FbAgent, FbConfig, FbMetrics, FbNets};
use crate::agents::core::fused::{ActorNet, ActorStep, BNet, FNet, smoothed};
use crate::agents::core::nets::{Actor, Inputs};
use crate::agents::core::step::{StepInputs, StepNoise, at};
use crate::nn::adam;
use crate::nn::fused::burn_io::{adam_from_burn, adam_to_burn, buffer, parameters, scatter};
use crate::nn::fused::kernels::{Product, concat_rows as cat, matmul};
use crate::nn::fused::layers::{ParamIndex, two_mut};
use crate::nn::fused::memory::{InputGrad, Keep, PassOptions};
use crate::nn::fused::optim::Adam;
use crate::nn::memory::{Pass, Schedule};

// ------------------------------------------------------------------------------------------------ engine

/// The engine: F ∪ B parameters (Burn's `FbNets` visit order) with their targets and Adam, the actor's with
/// its Adam.
pub struct FusedFb {
    pub cfg: FbConfig,
    inputs: Inputs,
    obs_dim: usize,
    act_dim: usize,
    goal_dim: usize,
    f: FNet,
    b: BNet,
    actor: ActorNet,
    /// Layouts of F ∪ B and of the actor.
    nets_ix: ParamIndex,
    actor_ix: ParamIndex,
    /// Length of F's part of `nets` (B follows).
    f_len: usize,
    nets: Vec<f32>,
    target: Vec<f32>,
    actor_p: Vec<f32>,
    nets_g: Vec<f32>,
    actor_g: Vec<f32>,
    nets_adam: Adam,
    actor_adam: Adam,
    /// `(offset, length)` in `nets` (and `target`) of the parameters without gradients (u and v).
    frozen: Vec<(usize, usize)>,
}

impl FusedFb {
    /// The engine holding exactly an agent's weights, targets and Adam states.
    pub fn from_agent<B: AutodiffBackend>(agent: &FbAgent<B>) -> Self {
        assert!(
            agent.model.actor.sz_mem.is_none(),
            "the fused engine has no (o, z) memory for the actor: refused when the agent is built"
        );
        let cfg = agent.cfg;
        let (p, d) = (cfg.archi.preprocessor_dim, cfg.archi.z_dim);
        let nets = agent.model.nets.valid();
        let actor = agent.model.actor.valid();
        let nets_ix = ParamIndex::of(&nets);
        let actor_ix = ParamIndex::of(&actor);
        let f_ix = ParamIndex::of(&nets.f);
        let mut target = buffer(&agent.f_target, &f_ix, "F target");
        target.extend(buffer(
            &agent.b_target,
            &ParamIndex::of(&nets.b),
            "B target",
        ));
        let settings = cfg.adam();
        let trainable = ParamIndex::of_trainable(&agent.model.nets);
        let frozen = trainable
            .params
            .iter()
            .filter(|(id, _, _)| trainable.frozen.contains(id))
            .map(|(_, offset, shape)| (*offset, shape.iter().product()))
            .collect();
        FusedFb {
            cfg,
            frozen,
            inputs: agent.model.inputs,
            obs_dim: agent.obs_dim,
            act_dim: agent.act_dim,
            goal_dim: agent.goal_dim,
            f: FNet::from_burn(&nets.f, &nets_ix, p),
            b: BNet::from_burn(&nets.b, &nets_ix, d),
            actor: ActorNet::from_burn(&actor, &actor_ix, p),
            nets_g: vec![0.0; nets_ix.len],
            actor_g: vec![0.0; actor_ix.len],
            nets_adam: adam_from_burn::<B, FbNets<B>>(
                &agent.fb_optim.to_record(),
                &nets_ix,
                settings,
            ),
            actor_adam: adam_from_burn::<B, Actor<B>>(
                &agent.actor_optim.to_record(),
                &actor_ix,
                settings,
            ),
            nets: parameters(&nets),
            actor_p: parameters(&actor),
            f_len: f_ix.len,
            target,
            nets_ix,
            actor_ix,
        }
    }

    /// Writes the engine's weights, targets and Adam states into `agent` (same architecture).
    pub fn export_into<B: AutodiffBackend>(&self, agent: &mut FbAgent<B>) {
        let dev = agent.device.clone();
        // the same layout, with the receiving agent's parameter ids (which its Adam records are keyed by)
        let nets_ix = ParamIndex::of_trainable(&agent.model.nets);
        let actor_ix = ParamIndex::of_trainable(&agent.model.actor);
        assert_eq!(
            (nets_ix.len, actor_ix.len),
            (self.nets_ix.len, self.actor_ix.len),
            "another architecture"
        );
        agent.model.nets = scatter(agent.model.nets.clone(), &self.nets);
        agent.model.actor = scatter(agent.model.actor.clone(), &self.actor_p);
        agent.f_target = scatter(agent.f_target.clone(), &self.target[..self.f_len]);
        agent.b_target = scatter(agent.b_target.clone(), &self.target[self.f_len..]);
        let fb_optim = std::mem::replace(&mut agent.fb_optim, adam(&self.cfg.adam()));
        agent.fb_optim = fb_optim.load_record(adam_to_burn::<B, FbNets<B>>(
            &self.nets_adam,
            &nets_ix,
            &dev,
        ));
        let actor_optim = std::mem::replace(&mut agent.actor_optim, adam(&self.cfg.adam()));
        agent.actor_optim = actor_optim.load_record(adam_to_burn::<B, Actor<B>>(
            &self.actor_adam,
            &actor_ix,
            &dev,
        ));
    }

    /// One training step (algorithms §2.7), the same as `FbAgent::step`.
    pub fn step(&mut self, x: &StepInputs, noise: &StepNoise) -> FbMetrics {
        let cfg = self.cfg;
        let (n, d) = (x.discount.len(), cfg.archi.z_dim);
        let (od, ad) = (self.obs_dim, self.act_dim);
        let sd = self.inputs.sa_dim(od, ad);
        assert_eq!(n, cfg.batch_size, "batch of the wrong size");
        let clip = cfg.actor_noise_clip as f32;
        // the memory's schedule: a transformer's power steps (each network's own buffers in `nets`,
        // `target`, `actor_p`), how the targets follow, and each pass's dropout masks
        let schedule = Schedule::new(self.inputs.transformer(), noise.dropout_seed);
        schedule.per_update_with(|| {
            self.f.power_step(&mut self.nets);
            self.b.power_step(&mut self.nets);
            self.actor.power_step(&mut self.actor_p);
        });
        // time indices: s windows end at t, s' windows at t + 1
        let next_t = x.next_t();
        let (t, next_t) = (at(&x.t), at(&next_t));
        // a pass over s windows (`at_s`) or s' windows (`at_next`), with its dropout stream
        let at_s = |pass: Pass| PassOptions {
            t_last: t,
            dropout: schedule.dropout(pass),
        };
        let at_next = |pass: Pass| PassOptions {
            t_last: next_t,
            dropout: schedule.dropout(pass),
        };

        // z: the prior, with mixed rows replaced by B (online) of the permuted batch goals
        schedule.before_pass_with(|| self.b.power_step(&mut self.nets));
        let z = self.mix_z(x, noise, t, schedule.dropout(Pass::MixB));

        // target M̄ = γ_i min_k F̄_k(s', a', z) B̄(g')ᵀ. The actor is not updated before its own loss, so its
        // forward pass at (s', z) serves both the target action and the actor loss (unless the schedule
        // makes the loss's pass distinct: its own masks, or a power step between the two).
        schedule.before_pass_with(|| {
            self.actor.power_step(&mut self.actor_p);
            self.f.power_step(&mut self.target);
            self.b.power_step(&mut self.target);
        });
        let ac = self.actor.forward(
            &self.actor_p,
            x.next_pi.clone(),
            &x.next_obs,
            &z,
            n,
            at_next(Pass::TargetActor),
        );
        let a_next = smoothed(&ac.mu, &noise.target_noise, clip);
        let target = self.target_measure(
            x,
            &z,
            &a_next,
            at_next(Pass::TargetF),
            at_next(Pass::TargetB),
        );

        // online F(s, a, z), B(g')
        schedule.before_pass_with(|| {
            self.f.power_step(&mut self.nets);
            self.b.power_step(&mut self.nets);
        });
        let (fc, bc) = rayon::join(
            || {
                let win = at_s(Pass::OnlineF);
                self.f
                    .forward(&self.nets, x.sa.clone(), &x.obs, &z, n, Keep::All, win)
            },
            || {
                let win = at_next(Pass::OnlineB);
                self.b.forward(&self.nets, x.next_goal.clone(), n, win)
            },
        );
        let mut m = FbMetrics::default();
        let ([d1, d2], mut db) =
            fb_loss_grad([&fc.h1.out, &fc.h2.out], &bc.out, &target, n, d, &mut m);
        ortho_grad(&bc.out, n, d, cfg.ortho_coef as f32, &mut db, &mut m);

        // F's and B's backward passes side by side, into their own slices of the gradient buffer
        let (f, b, nets) = (&self.f, &self.b, &self.nets);
        let (g_f, g_b) = two_mut(&mut self.nets_g, f.range(), b.range());
        rayon::join(
            || f.backward(nets, Some(g_f), &fc, d1, d2, n, InputGrad::None),
            || b.backward_in(nets, g_b, &bc, &db, n),
        );
        self.nets_adam.step(&mut self.nets, &mut self.nets_g);

        // actor: -mean min_k F_k(s', a, z)·z with the updated F; gradients reach the actor only
        schedule.before_pass_with(|| {
            self.actor.power_step(&mut self.actor_p);
            self.f.power_step(&mut self.nets);
        });
        let parts = ActorStep {
            f: &self.f,
            f_weights: &self.nets,
            actor: &self.actor,
            sa_dim: sd,
            act_dim: ad,
            clip,
            f_pass: at_next(Pass::ActorLossF),
        };
        let ac_loss = schedule.distinct(Pass::ActorLoss).then(|| {
            let win = at_next(Pass::ActorLoss);
            self.actor
                .forward(&self.actor_p, x.next_pi.clone(), &x.next_obs, &z, n, win)
        });
        m.actor_loss = parts.update(
            &mut self.actor_p,
            &mut self.actor_g,
            &mut self.actor_adam,
            ac_loss.as_ref().unwrap_or(&ac),
            x,
            &z,
            &noise.actor_noise,
        );
        m.q = -m.actor_loss;

        let tau = cfg.tau as f32;
        schedule.follow_fused(&mut self.target, &self.nets, tau, &self.frozen);
        m
    }
}

impl FusedFb {
    /// z for each row: the prior, with the mixed rows replaced by B (online) of the permuted batch goals.
    fn mix_z(
        &self,
        x: &StepInputs,
        noise: &StepNoise,
        t: Option<&[usize]>,
        dropout: Option<u64>,
    ) -> Vec<f32> {
        let (n, d) = (x.discount.len(), self.cfg.archi.z_dim);
        let bd = self.inputs.b_dim(self.goal_dim, self.act_dim);
        let mut z = noise.z_prior.clone();
        let rows: Vec<usize> = (0..n).filter(|&i| noise.mix[i]).collect();
        if !rows.is_empty() {
            let goals: Vec<f32> = rows
                .iter()
                .flat_map(|&i| {
                    x.goal[noise.perm[i] * bd..(noise.perm[i] + 1) * bd]
                        .iter()
                        .copied()
                })
                .collect();
            let t_goals: Option<Vec<usize>> =
                t.map(|t| rows.iter().map(|&i| t[noise.perm[i]]).collect());
            let win = PassOptions {
                t_last: t_goals.as_deref(),
                dropout,
            };
            let bz = self.b.output(&self.nets, goals, rows.len(), win);
            for (k, &i) in rows.iter().enumerate() {
                z[i * d..(i + 1) * d].copy_from_slice(&bz[k * d..(k + 1) * d]);
            }
        }
        z
    }

    /// The target measure `M̄ = γ_i min_k F̄_k(s', a', z) B̄(g')ᵀ` `[N, N]` from the target networks, at the
    /// smoothed target action `a_next`; their values alone (the target's memory keeps no caches).
    fn target_measure(
        &self,
        x: &StepInputs,
        z: &[f32],
        a_next: &[f32],
        f_pass: PassOptions,
        b_pass: PassOptions,
    ) -> Vec<f32> {
        let (n, d) = (x.discount.len(), self.cfg.archi.z_dim);
        let (od, ad) = (self.obs_dim, self.act_dim);
        let sd = self.inputs.sa_dim(od, ad);
        let next_sa = cat(&x.next_sa_prefix, sd - ad, a_next, ad);
        let (tf, tb) = rayon::join(
            || {
                self.f.forward(
                    &self.target,
                    next_sa,
                    &x.next_obs,
                    z,
                    n,
                    Keep::Nothing,
                    f_pass,
                )
            },
            || self.b.output(&self.target, x.next_goal.clone(), n, b_pass),
        );
        let (mut t1, mut t2) = (vec![0.0; n * n], vec![0.0; n * n]);
        matmul(&mut t1, &tf.h1.out, &tb, Product::new(n, d, n).b_t());
        matmul(&mut t2, &tf.h2.out, &tb, Product::new(n, d, n).b_t());
        let gamma: Vec<f32> = x
            .discount
            .iter()
            .map(|&g| g * self.cfg.discount as f32)
            .collect();
        t1.iter()
            .zip(&t2)
            .enumerate()
            .map(|(k, (a, b))| a.min(*b) * gamma[k / n])
            .collect()
    }
}

/// The FB loss of each of F's heads against the target (algorithms §2.3): `M = F Bᵀ`, loss `½ mean_{i≠j} (M − M̄)² −
/// mean_i M_ii`, summed over the heads into `m`. Returns each head's `dF = dM B` and `dB = Σ_k dM_kᵀ F_k`,
/// with `dM = (M − M̄)∘off / P − I / N` (P = N(N − 1) pairs).
fn fb_loss_grad(
    heads: [&[f32]; 2],
    b: &[f32],
    target: &[f32],
    n: usize,
    d: usize,
    m: &mut FbMetrics,
) -> ([Vec<f32>; 2], Vec<f32>) {
    let pairs = (n * (n - 1)) as f32;
    let mut db = vec![0.0f32; n * d];
    let mut df = Vec::new();
    for fo in heads {
        let mut mm = vec![0.0; n * n];
        matmul(&mut mm, fo, b, Product::new(n, d, n).b_t());
        let (mut off, mut diag) = (0.0f64, 0.0f64);
        // dM = (M - T)∘off / P - I / N
        for i in 0..n {
            for j in 0..n {
                let k = i * n + j;
                if i == j {
                    diag += mm[k] as f64;
                    mm[k] = -1.0 / n as f32;
                } else {
                    let e = mm[k] - target[k];
                    off += (e * e) as f64;
                    mm[k] = e / pairs;
                }
            }
        }
        let (off, diag) = (0.5 * off / pairs as f64, diag / n as f64);
        m.fb_offdiag += off as f32;
        m.fb_diag += diag as f32;
        m.fb_loss += (off - diag) as f32;
        let mut dfk = vec![0.0; n * d];
        matmul(&mut dfk, &mm, b, Product::new(n, n, d)); // dF = dM B
        matmul(&mut db, &mm, fo, Product::new(n, n, d).a_t().add()); // dB += dMᵀ F
        df.push(dfk);
    }
    let d2 = df.pop().expect("two heads");
    let d1 = df.pop().expect("two heads");
    ([d1, d2], db)
}

/// B's orthonormality loss (algorithms §2.4) `mean_{i≠j} C_ij² − 2 mean_i C_ii` with `C = B Bᵀ`, into `m`, and its
/// gradient with weight `lam` added to `db`: `dC = 2 C∘off / P − 2 I / N`, `dB += λ 2 dC B`.
fn ortho_grad(b: &[f32], n: usize, d: usize, lam: f32, db: &mut [f32], m: &mut FbMetrics) {
    let pairs = (n * (n - 1)) as f32;
    let mut c = vec![0.0; n * n];
    matmul(&mut c, b, b, Product::new(n, d, n).b_t());
    let (mut c_off, mut c_diag) = (0.0f64, 0.0f64);
    for i in 0..n {
        for j in 0..n {
            let k = i * n + j;
            if i == j {
                c_diag += c[k] as f64;
                c[k] = lam * 2.0 * (-2.0 / n as f32);
            } else {
                c_off += (c[k] * c[k]) as f64;
                c[k] = lam * 2.0 * (2.0 * c[k] / pairs);
            }
        }
    }
    m.ortho_offdiag = (c_off / pairs as f64) as f32;
    m.ortho_loss = (c_off / pairs as f64 - 2.0 * c_diag / n as f64) as f32;
    matmul(db, &c, b, Product::new(n, n, d).add());
}
