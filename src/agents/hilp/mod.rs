//! HILP (Park et al. 2024; algorithms §4): a Hilbert representation φ trained so that ‖φ(s) − φ(g)‖ is the
//! temporal distance from s to g, successor features ψ of the centred cumulant φ(s') − φ̄, and FB's actor on
//! Q = ψ·z. Tasks are inferred by least squares of rewards on φ.
//!
//! [`HilpAgent`] is the training agent in Burn: two online φ networks with Polyak targets (one optimiser),
//! ψ with its target (FB's F network), the actor, three Adam optimisers and the running mean φ̄.
//! `fused.rs` is the same step on the fused CPU engine; `agent.rs` puts both behind the agent interface.

pub mod agent;
pub mod fused;

use burn::module::{AutodiffModule, Module};
use burn::optim::adaptor::OptimizerAdaptor;
use burn::optim::{Adam, GradientsParams, Optimizer};
use burn::prelude::*;
use burn::tensor::backend::AutodiffBackend;
use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};

use super::core::nets::{Actor, Archi, ForwardMap, Inputs, MemoryConfig};
use super::core::step::{FlatBatch, NextRows, StepInputs, StepNoise, actor_loss, last_step};
use crate::data::sampler::{HilpBatch, HilpGoalSpec, HilpWindowBatch, stack_pairs};
use crate::nn::linalg::{gram, least_squares, pinv_symmetric, to_sqrt_d};
use crate::nn::memory::{Encoder, GruEncoder};
use crate::nn::{
    AdamSettings, Mlp, MlpOptions, adam, materialize, normalize_sqrt_d, polyak, scalar, tensor2,
    to_vec,
};

/// HILP's hyper-parameters; the defaults are algorithms §4 and §7 (bfms-with-memory's HILP, with the
/// decisions table's unnormalised φ and centred cumulant).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HilpConfig {
    /// Widths of ψ (FB's F) and the actor; `z_dim` is d, φ's output width (`backward_hidden` is unused:
    /// φ's width is `phi_hidden`).
    pub archi: Archi,
    /// Hidden width of φ: `Linear(g→h) → LN → Tanh → Linear(h→h) → ReLU → Linear(h→d)`.
    pub phi_hidden: usize,
    /// Adam learning rate of ψ and the actor.
    pub lr: f64,
    /// Adam learning rate of φ (the reference's lr_coef 5 × 1e-4).
    pub phi_lr: f64,
    /// Adam epsilon (PyTorch's 1e-8).
    pub adam_epsilon: f32,
    /// Element-wise gradient clamp before each Adam step (`None`: off).
    pub grad_clip: Option<f32>,
    /// Discount γ of the successor features.
    pub discount: f64,
    /// Polyak coefficient of ψ's target.
    pub tau: f64,
    /// Discount γ_H of the temporal-distance value (0.98; walker 0.96).
    pub phi_discount: f64,
    /// Polyak coefficient of the φ targets.
    pub phi_tau: f64,
    /// Expectile τ_e of the value loss (0.5: symmetric MSE).
    pub expectile: f64,
    /// Rate of the running mean φ̄ of φ(s): `φ̄ ← (1 − rate) φ̄ + rate · batch mean`.
    pub mean_rate: f64,
    /// Probability that a row's z is the pseudo-inverse projection of another batch state's feature.
    pub z_mix_ratio: f64,
    /// Policy smoothing noise σ and its clip c.
    pub actor_noise_std: f64,
    pub actor_noise_clip: f64,
    /// Minibatch size N.
    pub batch_size: usize,
    /// Goal sampling of the φ loss (algorithms §4.2).
    pub goals: HilpGoalSpec,
    /// The reference's "q_loss" form of the ψ loss, on ψ·z instead of ψ (its quadruped setting).
    pub q_loss: bool,
    /// bfms-with-memory's φ normalised to radius √d (off: original HILP; algorithms §9 item 14).
    pub phi_norm: bool,
    /// HILP-M's memory (`[agent.memory]`, set for `run.method = "hilp_m"` only): FB-M's, with φ in B's place
    /// (`on = "b"`: φ alone; `"f_pi"`: ψ and the actor).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub memory: Option<MemoryConfig>,
}

impl HilpConfig {
    fn adam_with(&self, lr: f64) -> AdamSettings {
        AdamSettings {
            lr,
            beta_1: 0.9,
            beta_2: 0.999,
            epsilon: self.adam_epsilon,
            grad_clip: self.grad_clip,
        }
    }
    /// The settings of ψ's and the actor's Adam.
    pub fn adam(&self) -> AdamSettings {
        self.adam_with(self.lr)
    }
    /// The settings of φ's Adam.
    pub fn phi_adam(&self) -> AdamSettings {
        self.adam_with(self.phi_lr)
    }
}

impl Default for HilpConfig {
    fn default() -> Self {
        HilpConfig {
            archi: Archi::PAPER,
            phi_hidden: 512,
            lr: 1e-4,
            phi_lr: 5e-4,
            adam_epsilon: 1e-8,
            grad_clip: Some(1.0),
            discount: 0.98,
            tau: 0.01,
            phi_discount: 0.98,
            phi_tau: 0.005,
            expectile: 0.5,
            mean_rate: 0.005,
            z_mix_ratio: 0.5,
            actor_noise_std: 0.2,
            actor_noise_clip: 0.3,
            batch_size: 512,
            goals: HilpGoalSpec::default(),
            q_loss: false,
            phi_norm: false,
            memory: None,
        }
    }
}

// ------------------------------------------------------------------------------------------------ networks

/// φ(g): an MLP trunk to d (HILP-M: B's GRU encoder over `(g_k, a_k)` windows), optionally normalised to √d.
#[derive(Module, Debug)]
pub struct Phi<B: Backend> {
    pub enc: Encoder<B>,
    #[module(skip)]
    pub norm: bool,
}

impl<B: Backend> Phi<B> {
    pub fn new(
        goal_dim: usize,
        act_dim: usize,
        cfg: &HilpConfig,
        inputs: Inputs,
        device: &B::Device,
    ) -> Self {
        let (h, d) = (cfg.phi_hidden, cfg.archi.z_dim);
        let enc = match inputs {
            Inputs::Memory(m) if inputs.b_steps().is_some() => Encoder::Gru(GruEncoder::new(
                goal_dim + act_dim,
                cfg.archi.preprocessor_dim,
                m.gru_dim,
                d,
                false,
                device,
            )),
            _ => Encoder::Mlp(Mlp::new(goal_dim, h, 2, d, MlpOptions::LAYER_NORM, device)),
        };
        Phi {
            enc,
            norm: cfg.phi_norm,
        }
    }

    /// # Shapes
    /// goal `[N, g]` -> `[N, d]`
    pub fn forward(&self, goal: Tensor<B, 2>) -> Tensor<B, 2> {
        let out = self.enc.forward(goal);
        if self.norm {
            normalize_sqrt_d(out)
        } else {
            out
        }
    }
}

/// The two φ networks that the value loss trains with one optimiser.
#[derive(Module, Debug)]
pub struct PhiNets<B: Backend> {
    pub phi1: Phi<B>,
    pub phi2: Phi<B>,
}

/// `V(s, g) = −√max(‖φ(s) − φ(g)‖², 1e-6)` from the embeddings. `[N, d]`, `[N, d]` -> `[N, 1]`.
pub fn value<B: Backend>(phi_s: Tensor<B, 2>, phi_g: Tensor<B, 2>) -> Tensor<B, 2> {
    (phi_s - phi_g)
        .powi_scalar(2)
        .sum_dim(1)
        .clamp_min(1e-6)
        .sqrt()
        .neg()
}

// ------------------------------------------------------------------------------------------------ batches

/// What the networks read for one batch, row-major: ψ and the actor read `fb` as FB's F and actor do, with
/// `fb.goal` and `fb.next_goal` φ's view of s and s' (HILP-M: B's windows ending there).
#[derive(Clone, Debug, Default)]
pub struct HilpInputs {
    pub fb: StepInputs,
    /// `[N, b_dim]` φ's view of the goal g⁺.
    pub future_goal: Vec<f32>,
    /// `[N]` 1 where the goal is reached (`‖s − g⁺‖ < 1e-6`), else 0.
    pub reached: Vec<f32>,
}

impl HilpInputs {
    pub fn new(b: &HilpBatch, obs_dim: usize, act_dim: usize) -> Self {
        let fb = StepInputs::transitions(&b.transitions, obs_dim, act_dim);
        let reached = reached(&fb.goal, &b.future_goal, obs_dim);
        HilpInputs {
            fb,
            future_goal: b.future_goal.clone(),
            reached,
        }
    }

    /// HILP-M from windows: ψ and the actor read FB-M's windows (`StepInputs::windows`), φ B's windows ending
    /// at s, s' and g⁺ (or their last step when φ has no memory). The goal is reached when the last
    /// observations of the windows at s and at g⁺ are the same.
    pub fn windows(
        b: &HilpWindowBatch,
        inputs: Inputs,
        obs_dim: usize,
        act_dim: usize,
        goal_dim: usize,
    ) -> Self {
        let w = &b.windows;
        let n = w.positions.len();
        let l_b = inputs.window().expect("inputs that read windows").l_b;
        let fb = StepInputs::windows(w, inputs, obs_dim, act_dim, goal_dim);
        let future_last = last_step(&b.future_goal_hist, l_b, goal_dim);
        let reached = reached(
            &last_step(&w.goal_hist, l_b, goal_dim),
            &future_last,
            goal_dim,
        );
        let future_goal = match inputs.b_steps() {
            Some(_) => stack_pairs(
                &b.future_goal_hist,
                &b.future_goal_act_hist,
                n,
                l_b,
                goal_dim,
                act_dim,
            ),
            None => future_last,
        };
        HilpInputs {
            fb,
            future_goal,
            reached,
        }
    }
}

impl HilpInputs {
    /// Synthetic inputs of uniform values in [-1, 1) (benchmarks and tests): FB's random batch, random
    /// goals, and every fourth goal the current state (reached).
    pub fn random(n: usize, obs_dim: usize, act_dim: usize, rng: &mut StdRng) -> Self {
        let fb = StepInputs::flat(
            &FlatBatch::random(n, obs_dim, act_dim, obs_dim, rng),
            obs_dim,
            act_dim,
        );
        let mut future_goal = FlatBatch::random(n, obs_dim, 1, 1, rng).obs;
        for i in (0..n).step_by(4) {
            future_goal[i * obs_dim..(i + 1) * obs_dim]
                .copy_from_slice(&fb.goal[i * obs_dim..(i + 1) * obs_dim]);
        }
        let reached = reached(&fb.goal, &future_goal, obs_dim);
        HilpInputs {
            fb,
            future_goal,
            reached,
        }
    }
}

/// `1[‖s_i − g_i‖ < 1e-6]` row by row.
pub fn reached(s: &[f32], g: &[f32], dim: usize) -> Vec<f32> {
    s.chunks_exact(dim)
        .zip(g.chunks_exact(dim))
        .map(|(a, b)| {
            let sq: f32 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
            if sq.sqrt() < 1e-6 { 1.0 } else { 0.0 }
        })
        .collect()
}

// ------------------------------------------------------------------------------------------ shared maths

/// The z of a training batch (algorithms §4.5): the sphere prior, with the mixed rows replaced by
/// `normalize_sqrt_d(φ_{P(i)} Σ⁺)`, Σ = φᵀφ / N the features' second moment over the batch. `features
/// [N·d]` are the centred features φ(g') − φ̄ of the batch's next states.
pub fn mix_z(features: &[f32], noise: &StepNoise, d: usize) -> Vec<f32> {
    let n = noise.mix.len();
    let mut z = noise.z_prior.clone();
    if !noise.mix.iter().any(|&m| m) {
        return z;
    }
    let mut cov = gram(features, d);
    cov.iter_mut().for_each(|c| *c /= n as f64);
    let pinv = pinv_symmetric(&cov, d);
    for i in (0..n).filter(|&i| noise.mix[i]) {
        let f = &features[noise.perm[i] * d..(noise.perm[i] + 1) * d];
        let row: Vec<f64> = (0..d)
            .map(|j| (0..d).map(|k| f[k] as f64 * pinv[k * d + j]).sum())
            .collect();
        z[i * d..(i + 1) * d].copy_from_slice(&to_sqrt_d(&row));
    }
    z
}

/// `φ̄ ← (1 − rate) φ̄ + rate · mean_i φ_i` for `phi [N·d]`.
pub fn update_mean(mean: &mut [f32], phi: &[f32], rate: f64) {
    let d = mean.len();
    let n = phi.len() / d;
    let mut batch = vec![0.0f64; d];
    for row in phi.chunks_exact(d) {
        for (b, &v) in batch.iter_mut().zip(row) {
            *b += v as f64;
        }
    }
    for (m, b) in mean.iter_mut().zip(batch) {
        *m = ((1.0 - rate) * *m as f64 + rate * b / n as f64) as f32;
    }
}

/// `φ − φ̄` row by row.
pub fn centred(phi: &[f32], mean: &[f32]) -> Vec<f32> {
    phi.chunks_exact(mean.len())
        .flat_map(|row| row.iter().zip(mean).map(|(v, m)| v - m))
        .collect()
}

/// Task inference (algorithms §4.7): the least-squares z of `Φ z ≈ r` over K labelled features `[K·d]`, normalised to √d.
pub fn infer_z(features: &[f32], rewards: &[f32], d: usize) -> Vec<f32> {
    to_sqrt_d(&least_squares(features, rewards, d))
}

/// The mean of float32 values, summed in float64.
fn mean_f64(v: &[f32]) -> f32 {
    v.iter().map(|&a| a as f64).sum::<f64>() as f32 / v.len() as f32
}

/// The weights of the value loss: τ_e where adv ≥ 0, else 1 − τ_e.
pub fn expectile_weight(adv: f32, expectile: f64) -> f32 {
    if adv >= 0.0 {
        expectile as f32
    } else {
        (1.0 - expectile) as f32
    }
}

/// The scalars one update reports.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct HilpMetrics {
    pub phi_loss: f32,
    /// Mean online V_1(s, g⁺) (minus the mean temporal distance).
    pub phi_v: f32,
    /// Mean advantage of the value targets.
    pub phi_adv: f32,
    pub sf_loss: f32,
    pub actor_loss: f32,
    pub q: f32,
}

type Inner<B> = <B as AutodiffBackend>::InnerBackend;

// ------------------------------------------------------------------------------------------------ agent

/// The training agent.
pub struct HilpAgent<B: AutodiffBackend> {
    pub cfg: HilpConfig,
    /// Flat (HILP) or HILP-M's memory.
    pub inputs: Inputs,
    pub phi: PhiNets<B>,
    pub phi_target: PhiNets<Inner<B>>,
    pub sf: ForwardMap<B>,
    pub sf_target: ForwardMap<Inner<B>>,
    pub actor: Actor<B>,
    pub phi_optim: OptimizerAdaptor<Adam, PhiNets<B>, B>,
    pub sf_optim: OptimizerAdaptor<Adam, ForwardMap<B>, B>,
    pub actor_optim: OptimizerAdaptor<Adam, Actor<B>, B>,
    /// The running mean φ̄ of φ_1(s) `[d]`.
    pub running_mean: Vec<f32>,
    /// Whether [`HilpAgent::step`] reads its metrics back to the host (five reads). Two reads per update
    /// remain whatever it says: φ_1(s) for the running mean φ̄ and the features φ_1(s') − φ̄ for z mixing,
    /// whose pseudo-inverse is taken on the host in float64 (algorithms §4.5).
    pub read_metrics: bool,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub goal_dim: usize,
    pub device: B::Device,
}

/// ψ, φ and the actor of a fresh agent (also the shapes a checkpoint loads into).
pub struct HilpNets<B: Backend> {
    pub phi: PhiNets<B>,
    pub sf: ForwardMap<B>,
    pub actor: Actor<B>,
}

impl<B: Backend> HilpNets<B> {
    pub fn new(
        cfg: &HilpConfig,
        inputs: Inputs,
        (obs_dim, act_dim, goal_dim): (usize, usize, usize),
        device: &B::Device,
    ) -> Self {
        let a = &cfg.archi;
        let nets = HilpNets {
            phi: PhiNets {
                phi1: Phi::new(goal_dim, act_dim, cfg, inputs, device),
                phi2: Phi::new(goal_dim, act_dim, cfg, inputs, device),
            },
            sf: ForwardMap::new(obs_dim, act_dim, a, inputs, device),
            actor: Actor::new(obs_dim, act_dim, a, inputs, device),
        };
        materialize(&nets.phi);
        materialize(&nets.sf);
        materialize(&nets.actor);
        nets
    }
}

impl<B: AutodiffBackend> HilpAgent<B> {
    /// HILP's agent on flat inputs.
    pub fn new(
        cfg: HilpConfig,
        obs_dim: usize,
        act_dim: usize,
        goal_dim: usize,
        seed: u64,
        device: &B::Device,
    ) -> Self {
        Self::with_inputs(cfg, Inputs::Flat, obs_dim, act_dim, goal_dim, seed, device)
    }

    /// HILP (flat inputs) or HILP-M (`Inputs::Memory`).
    pub fn with_inputs(
        cfg: HilpConfig,
        inputs: Inputs,
        obs_dim: usize,
        act_dim: usize,
        goal_dim: usize,
        seed: u64,
        device: &B::Device,
    ) -> Self {
        B::seed(device, seed);
        let nets = HilpNets::<B>::new(&cfg, inputs, (obs_dim, act_dim, goal_dim), device);
        let (phi_target, sf_target) = (nets.phi.valid(), nets.sf.valid());
        let mean = vec![0.0; cfg.archi.z_dim];
        Self::assemble(
            cfg,
            inputs,
            nets,
            phi_target,
            sf_target,
            mean,
            (obs_dim, act_dim, goal_dim),
            device,
        )
    }

    /// An agent from its parts (a checkpoint's modules), with fresh optimisers.
    #[allow(clippy::too_many_arguments)]
    pub fn assemble(
        cfg: HilpConfig,
        inputs: Inputs,
        nets: HilpNets<B>,
        phi_target: PhiNets<Inner<B>>,
        sf_target: ForwardMap<Inner<B>>,
        running_mean: Vec<f32>,
        (obs_dim, act_dim, goal_dim): (usize, usize, usize),
        device: &B::Device,
    ) -> Self {
        HilpAgent {
            cfg,
            inputs,
            phi: nets.phi,
            phi_target,
            sf: nets.sf,
            sf_target,
            actor: nets.actor,
            phi_optim: adam(&cfg.phi_adam()),
            sf_optim: adam(&cfg.adam()),
            actor_optim: adam(&cfg.adam()),
            running_mean,
            read_metrics: true,
            obs_dim,
            act_dim,
            goal_dim,
            device: device.clone(),
        }
    }

    /// The Hilbert value loss (algorithms §4.3) on the autodiff graph, with its metrics, φ_1(s) (for the running
    /// mean, without a graph) and the next states s' as uploaded (φ_1(s') reads them again). Targets come
    /// from the target φs without a graph.
    #[allow(clippy::type_complexity)]
    pub fn phi_loss(
        &self,
        x: &HilpInputs,
    ) -> (
        Tensor<B, 1>,
        HilpMetrics,
        Tensor<Inner<B>, 2>,
        Tensor<Inner<B>, 2>,
    ) {
        let (n, gd, dev) = (x.reached.len(), self.phi_width(), &self.device);
        let gamma = self.cfg.phi_discount;
        let s = tensor2::<Inner<B>>(&x.fb.goal, n, gd, dev); // [N, g]
        let next_s = tensor2::<Inner<B>>(&x.fb.next_goal, n, gd, dev); // [N, g]
        let goal = tensor2::<Inner<B>>(&x.future_goal, n, gd, dev); // [N, g]
        let t = &self.phi_target;
        let target_values = |phi: &Phi<Inner<B>>| {
            let g = phi.forward(goal.clone());
            (
                value(phi.forward(s.clone()), g.clone()),
                value(phi.forward(next_s.clone()), g),
            ) // V̄(s, g⁺), V̄(s', g⁺): [N, 1] each
        };
        let (v1_s, v1_next) = target_values(&t.phi1);
        let (v2_s, v2_next) = target_values(&t.phi2);
        let reached = tensor2::<Inner<B>>(&x.reached, n, 1, dev); // [N, 1]
        let reward = reached.clone().sub_scalar(1.0); // 0 at the goal, else −1
        let not_done = reached.neg().add_scalar(1.0);
        let next_v = v1_next.clone().min_pair(v2_next.clone());
        let q = reward.clone() + not_done.clone().mul(next_v).mul_scalar(gamma);
        let v_target = (v1_s + v2_s).mul_scalar(0.5);
        let adv = q - v_target; // [N, 1]
        // the expectile weights on the device: τ_e where adv ≥ 0, else 1 − τ_e ([`expectile_weight`])
        let (above, below) = (
            expectile_weight(0.0, self.cfg.expectile),
            expectile_weight(-1.0, self.cfg.expectile),
        );
        let weight = Tensor::<Inner<B>, 2>::full([n, 1], below, dev)
            .mask_fill(adv.clone().greater_equal_elem(0.0), above);
        let weight = Tensor::<B, 2>::from_inner(weight); // [N, 1]
        let q1 = reward.clone() + not_done.clone().mul(v1_next).mul_scalar(gamma);
        let q2 = reward + not_done.mul(v2_next).mul_scalar(gamma);

        let s = Tensor::<B, 2>::from_inner(s);
        let goal = Tensor::<B, 2>::from_inner(goal);
        let phi1_s = self.phi.phi1.forward(s.clone()); // [N, d]
        let v1 = value(phi1_s.clone(), self.phi.phi1.forward(goal.clone())); // [N, 1]
        let v2 = value(self.phi.phi2.forward(s), self.phi.phi2.forward(goal));
        let v1_mean = self.read_metrics.then(|| scalar(v1.clone().mean()));
        let mut loss = Tensor::<B, 1>::zeros([1], dev);
        for (q_k, v_k) in [(q1, v1), (q2, v2)] {
            let err = Tensor::<B, 2>::from_inner(q_k) - v_k; // [N, 1]
            loss = loss + (err.powi_scalar(2) * weight.clone()).mean();
        }
        let metrics = match v1_mean {
            Some(phi_v) => HilpMetrics {
                phi_loss: scalar(loss.clone()),
                phi_v,
                phi_adv: mean_f64(&to_vec(adv)),
                ..Default::default()
            },
            None => HilpMetrics::default(),
        };
        (loss, metrics, phi1_s.inner(), next_s)
    }

    /// Width of φ's input: a goal, or B's window of `(g_k, a_k)` pairs.
    pub fn phi_width(&self) -> usize {
        self.inputs.b_dim(self.goal_dim, self.act_dim)
    }

    /// φ_1(g) of rows `goals [N, phi_width]` on the device with the current online φ_1 (no graph).
    pub fn phi1_of(&self, goals: Tensor<Inner<B>, 2>) -> Tensor<Inner<B>, 2> {
        self.phi.phi1.valid().forward(goals)
    }

    /// The successor-feature TD loss (algorithms §4.4) for the z of this batch; `features` are φ(s') − φ̄, `next` the
    /// batch's next-state rows on the device.
    pub fn sf_loss(
        &self,
        x: &HilpInputs,
        next: &NextRows<Inner<B>>,
        noise: &StepNoise,
        features: &[f32],
        z: &[f32],
    ) -> Tensor<B, 1> {
        let b = &x.fb;
        let (n, d, dev) = (b.discount.len(), self.cfg.archi.z_dim, &self.device);
        let (od, ad) = (self.obs_dim, self.act_dim);
        let sd = self.inputs.sa_dim(od, ad);
        let z_inner = tensor2::<Inner<B>>(z, n, d, dev); // [N, d]
        let next_obs = next.obs.clone(); // [N, obs]
        let a_next = self.actor.valid().noisy(
            next.pi.clone(),
            next_obs.clone(),
            z_inner.clone(),
            tensor2(&noise.target_noise, n, ad, dev),
            self.cfg.actor_noise_clip,
        ); // [N, act]
        let next_sa = Tensor::cat(vec![next.sa_prefix.clone(), a_next], 1); // [N, sa_dim]
        let (t1, t2) = self.sf_target.forward(next_sa, next_obs, z_inner.clone()); // [N, d] each
        // the head with the smaller ψ̄_k·z, row by row
        let q1 = (t1.clone() * z_inner.clone()).sum_dim(1);
        let q2 = (t2.clone() * z_inner.clone()).sum_dim(1);
        let first = q1.lower_equal(q2).float(); // [N, 1]
        let psi_next = t1 * first.clone() + t2 * first.neg().add_scalar(1.0); // [N, d]
        let gamma: Vec<f32> = b
            .discount
            .iter()
            .map(|&g| g * self.cfg.discount as f32)
            .collect();
        let target = tensor2::<Inner<B>>(features, n, d, dev)
            + psi_next * tensor2::<Inner<B>>(&gamma, n, 1, dev); // [N, d]
        let target = Tensor::<B, 2>::from_inner(target);

        let sa = tensor2::<B>(&b.sa, n, sd, dev);
        let obs = tensor2::<B>(&b.obs, n, od, dev);
        let z = Tensor::<B, 2>::from_inner(z_inner);
        let (psi1, psi2) = self.sf.forward(sa, obs, z.clone()); // [N, d] each
        if self.cfg.q_loss {
            let tz = (target * z.clone()).sum_dim(1); // [N, 1]
            let e1 = (psi1 * z.clone()).sum_dim(1) - tz.clone();
            let e2 = (psi2 * z).sum_dim(1) - tz;
            e1.powi_scalar(2).mean() + e2.powi_scalar(2).mean()
        } else {
            (psi1 - target.clone()).powi_scalar(2).mean() + (psi2 - target).powi_scalar(2).mean()
        }
    }

    /// One training step (algorithms §4.8, bfms' order): the φ loss (its targets Polyak-averaged towards the online φs
    /// before φ steps, as the reference does inside the loss), the features φ(s') − φ̄ with the φ̄ of before
    /// this step, the running mean's update, z, the ψ loss and step, the
    /// φ step, the actor loss with the updated ψ and its step, the Polyak update of ψ's target.
    pub fn step(&mut self, x: &HilpInputs, noise: &StepNoise) -> HilpMetrics {
        let (n, d) = (x.reached.len(), self.cfg.archi.z_dim);
        assert_eq!(n, self.cfg.batch_size, "batch of the wrong size");
        let (phi_loss, mut metrics, phi1_s, next_s) = self.phi_loss(x);
        // z mixing and the cumulant φ(s') − φ̄ read φ̄ from before this step's update (algorithms §4.8); φ_1(s') and
        // φ_1(s) come to the host in one read (the pseudo-inverse and the float64 mean are taken there)
        let phi1_next = self.phi1_of(next_s); // [N, d]
        let both = to_vec(Tensor::cat(vec![phi1_next, phi1_s], 0)); // [2N, d]
        let (phi1_next, phi1_s) = both.split_at(n * d);
        let features = centred(phi1_next, &self.running_mean); // [N, d]
        update_mean(&mut self.running_mean, phi1_s, self.cfg.mean_rate);
        let z = mix_z(&features, noise, d);

        let dims = (self.obs_dim, self.act_dim);
        let next = NextRows::upload(&x.fb, self.inputs, dims, &self.device);
        let sf_loss = self.sf_loss(x, &next, noise, &features, &z);
        if self.read_metrics {
            metrics.sf_loss = scalar(sf_loss.clone());
        }
        let grads = GradientsParams::from_grads(sf_loss.backward(), &self.sf);
        self.sf = self.sf_optim.step(self.cfg.lr, self.sf.clone(), grads);

        self.phi_target = polyak(self.phi_target.clone(), &self.phi.valid(), self.cfg.phi_tau);
        let grads = GradientsParams::from_grads(phi_loss.backward(), &self.phi);
        self.phi = self
            .phi_optim
            .step(self.cfg.phi_lr, self.phi.clone(), grads);

        let z = tensor2::<B>(&z, n, d, &self.device);
        let clip = self.cfg.actor_noise_clip;
        let loss = actor_loss(
            &self.sf,
            &self.actor,
            self.act_dim,
            &x.fb,
            &next,
            noise,
            z,
            clip,
        );
        if self.read_metrics {
            metrics.actor_loss = scalar(loss.clone());
            metrics.q = -metrics.actor_loss;
        }
        let grads = GradientsParams::from_grads(loss.backward(), &self.actor);
        self.actor = self
            .actor_optim
            .step(self.cfg.lr, self.actor.clone(), grads);

        self.sf_target = polyak(self.sf_target.clone(), &self.sf.valid(), self.cfg.tau);
        metrics
    }
}
