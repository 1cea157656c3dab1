//! FB: forward–backward representations (algorithms §2), as the paper's bfms-with-memory code defines them.
//!
//! [`FbModel`] is the inference-only model (F, B, actor; sample z, project z, infer z from labelled samples,
//! act) used by `fbm eval`. [`FbAgent`] is the training agent: the model on an autodiff backend, target copies
//! of F and B on the inner backend (so their forward passes build no graph), two Adam optimisers and
//! `update(batch) -> metrics`.

pub mod agent;
pub mod fused;
pub mod policy;

use burn::module::{AutodiffModule, Module};
use burn::optim::adaptor::OptimizerAdaptor;
use burn::optim::{Adam, GradientsParams, Optimizer};
use burn::prelude::*;
use burn::tensor::TensorData;
use burn::tensor::backend::AutodiffBackend;
use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};

use crate::agents::core::nets::{
    Actor, Archi, BackwardMap, ForwardMap, Inputs, MemoryConfig, Rows, StackConfig,
    normalize_sqrt_d,
};
use crate::agents::core::step::{FlatBatch, NextRows, StepInputs, StepNoise, actor_loss, at};
use crate::nn::fused::kernels::concat_rows;
use crate::nn::memory::{PowerIterated, Schedule, Windows};
use crate::nn::{AdamSettings, adam, materialize, scalar, tensor2, to_vec};

/// FB hyper-parameters; the defaults are the paper's (algorithms §7).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FbConfig {
    pub archi: Archi,
    /// Adam learning rate of F, B and the actor.
    pub lr: f64,
    /// Adam epsilon (PyTorch's 1e-8; Burn's default 1e-5 would differ).
    pub adam_epsilon: f32,
    /// Element-wise gradient clamp before each Adam step (`None`: off).
    pub grad_clip: Option<f32>,
    /// Discount γ.
    pub discount: f64,
    /// Polyak coefficient τ of the F and B targets.
    pub tau: f64,
    /// Weight λ of the orthonormality loss.
    pub ortho_coef: f64,
    /// Probability that a row's z is B of another batch state instead of the sphere prior.
    pub z_mix_ratio: f64,
    /// Policy smoothing noise σ and its clip c.
    pub actor_noise_std: f64,
    pub actor_noise_clip: f64,
    /// Minibatch size N.
    pub batch_size: usize,
    /// FB-stack's windows (`[agent.stack]`): set for `run.method = "fb_stack"` only.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stack: Option<StackConfig>,
    /// FB-M's memory (`[agent.memory]`): set for `run.method = "fbm"` only.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub memory: Option<MemoryConfig>,
}

impl FbConfig {
    /// One update's random draws with FB's z-mixing ratio and policy noise.
    pub fn draw_noise(&self, n: usize, d: usize, act_dim: usize, rng: &mut StdRng) -> StepNoise {
        StepNoise::sample(n, d, act_dim, self.z_mix_ratio, self.actor_noise_std, rng)
    }

    /// The settings of both Adam optimisers.
    pub fn adam(&self) -> AdamSettings {
        AdamSettings {
            lr: self.lr,
            beta_1: 0.9,
            beta_2: 0.999,
            epsilon: self.adam_epsilon,
            grad_clip: self.grad_clip,
        }
    }
}

impl Default for FbConfig {
    fn default() -> Self {
        FbConfig {
            archi: Archi::default(),
            lr: 1e-4,
            adam_epsilon: 1e-8,
            grad_clip: Some(1.0),
            discount: 0.98,
            tau: 0.01,
            ortho_coef: 1.0,
            z_mix_ratio: 0.5,
            actor_noise_std: 0.2,
            actor_noise_clip: 0.3,
            batch_size: 512,
            stack: None,
            memory: None,
        }
    }
}

/// F and B together: the modules the FB loss steps with one optimiser.
#[derive(Module, Debug)]
pub struct FbNets<B: Backend> {
    pub f: ForwardMap<B>,
    pub b: BackwardMap<B>,
}

/// The inference model: F, B and the actor.
#[derive(Module, Debug)]
pub struct FbModel<B: Backend> {
    pub nets: FbNets<B>,
    pub actor: Actor<B>,
    #[module(skip)]
    pub z_dim: usize,
    /// Flat (FB) or stacked (FB-stack) inputs.
    #[module(skip)]
    pub inputs: Inputs,
}

impl<B: Backend> FbModel<B> {
    /// FB's model on flat inputs.
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        goal_dim: usize,
        archi: &Archi,
        device: &B::Device,
    ) -> Self {
        Self::with_inputs(obs_dim, act_dim, goal_dim, archi, Inputs::Flat, device)
    }

    pub fn with_inputs(
        obs_dim: usize,
        act_dim: usize,
        goal_dim: usize,
        archi: &Archi,
        inputs: Inputs,
        device: &B::Device,
    ) -> Self {
        let model = FbModel {
            nets: FbNets {
                f: ForwardMap::new(obs_dim, act_dim, archi, inputs, device),
                b: BackwardMap::new(goal_dim, act_dim, archi, inputs, device),
            },
            actor: Actor::new(obs_dim, act_dim, archi, inputs, device),
            z_dim: archi.z_dim,
            inputs,
        };
        materialize(&model);
        model
    }

    /// A copy whose transformers apply dropout in every forward pass (`on`: the training agent's model) or
    /// only on the autodiff graph (inference).
    pub fn train_mode(mut self, on: bool) -> Self {
        self.nets.f = self.nets.f.train_mode(on);
        self.nets.b = self.nets.b.train_mode(on);
        self.actor = self.actor.train_mode(on);
        self
    }

    /// Whether any network applies dropout in training (the transformer memory).
    pub fn has_dropout(&self) -> bool {
        self.inputs.transformer().is_some_and(|t| t.dropout > 0.0)
    }

    /// `normalize_sqrt_d` of z rows. `[n·d] -> [n·d]`.
    pub fn project_z(&self, z: &[f32], device: &B::Device) -> Vec<f32> {
        let n = z.len() / self.z_dim;
        to_vec(normalize_sqrt_d(tensor2::<B>(z, n, self.z_dim, device)))
    }

    /// B of goals: goal rows, or FB-stack's and FB-M's goal windows (with their newest time indices for the
    /// transformer). `goals [n·g] -> [n·d]`.
    pub fn backward(&self, goals: Rows, device: &B::Device) -> Vec<f32> {
        to_vec(self.nets.b.forward(goals.tensor::<B>(device)))
    }

    /// Zero-shot task inference (algorithms §2.8): `z_R = normalize_sqrt_d(mean_k r_k B(g_k))`.
    /// `goals [K·g]`, `rewards [K]` -> `[d]`.
    pub fn infer_z(&self, goals: Rows, rewards: &[f32], device: &B::Device) -> Vec<f32> {
        self.project_z(&self.task_vector(goals, rewards, device), device)
    }

    /// The task vector before its normalisation, `w_R = mean_k r_k B(g_k)`, over chunks of goals so that
    /// large K fits in memory: since `M^π(s, a, ds') ≈ F(s, a, z)ᵀ B(s') ρ(ds')`, `F(s, a, z)ᵀ w_R` is the
    /// model's Q of reward R in R's own units (`fbm prompt --values-out`). `goals [K·g]`, `rewards [K]` ->
    /// `[d]`.
    pub fn task_vector(&self, goals: Rows, rewards: &[f32], device: &B::Device) -> Vec<f32> {
        let k = rewards.len();
        assert_eq!(goals.n(), k, "one reward per goal");
        let mut acc = vec![0.0f64; self.z_dim];
        for (g, r) in goals.chunks(4096).zip(rewards.chunks(4096)) {
            let b = self.backward(g, device); // [chunk·d]
            for (row, &w) in b.chunks_exact(self.z_dim).zip(r) {
                for (a, x) in acc.iter_mut().zip(row) {
                    *a += w as f64 * *x as f64;
                }
            }
        }
        acc.iter().map(|a| (a / k as f64) as f32).collect()
    }

    /// The deterministic action μ(π input, o_last, z) for a batch: `pi` the actor's input rows (the
    /// observations for FB, FB-stack's staggered windows, FB-M's windows with their newest time indices),
    /// `obs [n·o]` the last observations, `z [n·d]` -> `[n·a]`.
    pub fn act(&self, pi: Rows, obs: &[f32], z: &[f32], device: &B::Device) -> Vec<f32> {
        let n = pi.n();
        to_vec(self.actor.mean(
            pi.tensor::<B>(device),
            tensor2::<B>(obs, n, obs.len() / n, device),
            tensor2::<B>(z, n, self.z_dim, device),
        ))
    }

    /// `Q_k = F_k(s, a, z) · w` for both heads (flat inputs; `w` rows `[n·d]`: `w = z` is training's Q, the
    /// task vector `w_R` the Q of reward R in R's units). -> `([n], [n])`.
    #[allow(clippy::too_many_arguments)]
    pub fn q_values(
        &self,
        obs: &[f32],
        obs_dim: usize,
        action: &[f32],
        act_dim: usize,
        z: &[f32],
        w: &[f32],
        device: &B::Device,
    ) -> (Vec<f32>, Vec<f32>) {
        let n = obs.len() / obs_dim;
        let zt = tensor2::<B>(z, n, self.z_dim, device);
        let wt = tensor2::<B>(w, n, self.z_dim, device);
        let (f1, f2) = self.nets.f.forward(
            tensor2(
                &concat_rows(obs, obs_dim, action, act_dim),
                n,
                obs_dim + act_dim,
                device,
            ),
            tensor2(obs, n, obs_dim, device),
            zt,
        );
        (
            to_vec((f1 * wt.clone()).sum_dim(1)),
            to_vec((f2 * wt).sum_dim(1)),
        )
    }

    /// `F_1(s, a, z)ᵀ B(g)` matrices for inspection (tests, flat inputs): `[n·m]` for n (s, a) rows and m goals.
    pub fn successor_measure(
        &self,
        obs: &[f32],
        obs_dim: usize,
        action: &[f32],
        act_dim: usize,
        z: &[f32],
        goals: &[f32],
        goal_dim: usize,
        device: &B::Device,
    ) -> Vec<f32> {
        let n = obs.len() / obs_dim;
        let m = goals.len() / goal_dim;
        let (f1, _) = self.nets.f.forward(
            tensor2(
                &concat_rows(obs, obs_dim, action, act_dim),
                n,
                obs_dim + act_dim,
                device,
            ),
            tensor2(obs, n, obs_dim, device),
            tensor2(z, n, self.z_dim, device),
        );
        let b = self
            .nets
            .b
            .forward(tensor2::<B>(goals, m, goal_dim, device));
        to_vec(f1.matmul(b.transpose()))
    }
}

/// One power-iteration step of every memory's σ-reparameterised weights (F's, B's and the actor's; the
/// identity without a transformer).
impl<B: Backend> PowerIterated for FbModel<B> {
    fn power_step(mut self) -> Self {
        self.nets.f = self.nets.f.power_step();
        self.nets.b = self.nets.b.power_step();
        self.actor = self.actor.power_step();
        self
    }
}

/// The scalars one update reports.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct FbMetrics {
    pub fb_loss: f32,
    pub fb_diag: f32,
    pub fb_offdiag: f32,
    pub ortho_loss: f32,
    pub ortho_offdiag: f32,
    pub actor_loss: f32,
    pub q: f32,
}

type Inner<B> = <B as AutodiffBackend>::InnerBackend;

/// The training agent.
pub struct FbAgent<B: AutodiffBackend> {
    pub cfg: FbConfig,
    pub model: FbModel<B>,
    pub f_target: ForwardMap<Inner<B>>,
    pub b_target: BackwardMap<Inner<B>>,
    pub fb_optim: OptimizerAdaptor<Adam, FbNets<B>, B>,
    pub actor_optim: OptimizerAdaptor<Adam, Actor<B>, B>,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub goal_dim: usize,
    pub device: B::Device,
    /// Whether [`FbAgent::step`] reads its metrics back to the host (eight reads, each waiting for the device's
    /// queue to drain). The training loop turns it on at log steps only ([`crate::agents::Agent::read_metrics`]);
    /// with it off the step returns zeros and makes no host read.
    pub read_metrics: bool,
    /// Constant masks `[N, N]`: the identity and its complement.
    eye: Tensor<B, 2>,
    off: Tensor<B, 2>,
}

impl<B: AutodiffBackend> FbAgent<B> {
    pub fn new(
        cfg: FbConfig,
        obs_dim: usize,
        act_dim: usize,
        goal_dim: usize,
        seed: u64,
        device: &B::Device,
    ) -> Self {
        Self::with_inputs(cfg, Inputs::Flat, obs_dim, act_dim, goal_dim, seed, device)
    }

    pub fn with_inputs(
        cfg: FbConfig,
        inputs: Inputs,
        obs_dim: usize,
        act_dim: usize,
        goal_dim: usize,
        seed: u64,
        device: &B::Device,
    ) -> Self {
        B::seed(device, seed);
        let model = FbModel::with_inputs(obs_dim, act_dim, goal_dim, &cfg.archi, inputs, device);
        let valid = model.nets.valid();
        let dims = crate::agents::Dims {
            obs: obs_dim,
            act: act_dim,
            goal: goal_dim,
        };
        Self::assemble(cfg, model, (valid.f, valid.b), dims, device)
    }

    /// Builds an agent from its parts (a checkpoint's modules), with fresh optimisers.
    pub fn assemble(
        cfg: FbConfig,
        model: FbModel<B>,
        (f_target, b_target): (ForwardMap<Inner<B>>, BackwardMap<Inner<B>>),
        dims: crate::agents::Dims,
        device: &B::Device,
    ) -> Self {
        let (obs_dim, act_dim, goal_dim) = (dims.obs, dims.act, dims.goal);
        let n = cfg.batch_size;
        let eye = Tensor::<B, 2>::eye(n, device);
        let off = eye.clone().neg().add_scalar(1.0);
        // the reference's train mode: dropout in every training pass, the targets' included (algorithms §9 item 21)
        let train = model
            .inputs
            .transformer()
            .is_some_and(|t| t.train_mode_dropout);
        FbAgent {
            cfg,
            model: model.train_mode(train),
            f_target: f_target.train_mode(train),
            b_target: b_target.train_mode(train),
            fb_optim: adam(&cfg.adam()),
            actor_optim: adam(&cfg.adam()),
            obs_dim,
            act_dim,
            goal_dim,
            device: device.clone(),
            read_metrics: true,
            eye,
            off,
        }
    }

    /// The FB measure loss and the orthonormality loss (algorithms §2.3, §2.4) for one batch, on the autodiff graph.
    /// Returns (total, metrics-so-far, z used).
    pub fn fb_loss(
        &mut self,
        batch: &StepInputs,
        noise: &StepNoise,
    ) -> (Tensor<B, 1>, FbMetrics, Tensor<B, 2>) {
        let next = self.next_rows(batch);
        let schedule = self.schedule(noise);
        self.fb_loss_on(batch, &next, noise, &schedule)
    }

    /// The memory's schedule for an update drawn with `noise` (its power steps, targets and dropout).
    fn schedule(&self, noise: &StepNoise) -> Schedule {
        Schedule::new(self.model.inputs.transformer(), noise.dropout_seed)
    }

    /// The batch's next-state rows on the device (one upload per field), for the loss and the actor loss.
    fn next_rows(&self, batch: &StepInputs) -> NextRows<Inner<B>> {
        let dims = (self.obs_dim, self.act_dim);
        NextRows::upload(batch, self.model.inputs, dims, &self.device)
    }

    /// [`FbAgent::fb_loss`] with the next-state rows already uploaded, under the memory's `schedule` (which
    /// may refresh a network's weights before its pass: hence `&mut self`).
    fn fb_loss_on(
        &mut self,
        batch: &StepInputs,
        next: &NextRows<Inner<B>>,
        noise: &StepNoise,
        schedule: &Schedule,
    ) -> (Tensor<B, 1>, FbMetrics, Tensor<B, 2>) {
        let (n, d, dev) = (batch.discount.len(), self.cfg.archi.z_dim, &self.device);
        let (od, ad, inputs) = (self.obs_dim, self.act_dim, self.model.inputs);
        let (sd, gd) = (inputs.sa_dim(od, ad), inputs.b_dim(self.goal_dim, ad));
        assert_eq!(n, self.cfg.batch_size, "batch of the wrong size");
        let obs = tensor2::<B>(&batch.obs, n, od, dev); // [N, obs]
        let sa = tensor2::<B>(&batch.sa, n, sd, dev); // [N, sa_dim]
        let (next_obs, next_pi, prefix) =
            (next.obs.clone(), next.pi.clone(), next.sa_prefix.clone());
        let next_goal = tensor2::<B>(&batch.next_goal, n, gd, dev); // [N, b_dim]

        // z: the sphere prior, with masked rows replaced by B (online, no grad) of another batch state g_{P(i)}
        let perm: Tensor<Inner<B>, 1, Int> = crate::nn::upload(
            TensorData::new(
                noise.perm.iter().map(|&i| i as i64).collect::<Vec<_>>(),
                [n],
            ),
            dev,
        );
        let goal = tensor2::<Inner<B>>(&batch.goal, n, gd, dev).select(0, perm); // [N, b_dim]
        let t_perm: Vec<usize> = at(&batch.t)
            .map(|t| noise.perm.iter().map(|&i| t[i]).collect())
            .unwrap_or_default();
        let next_t = batch.next_t();
        schedule.before_pass(&mut self.model.nets.b);
        let b_mix = self
            .model
            .nets
            .b
            .valid()
            .forward(Windows::at(goal, at(&t_perm))); // [N, d]
        let mask: Tensor<Inner<B>, 2, Bool> = crate::nn::upload(
            TensorData::new(
                noise
                    .mix
                    .iter()
                    .flat_map(|&m| std::iter::repeat_n(m, d))
                    .collect::<Vec<_>>(),
                [n, d],
            ),
            dev,
        );
        let z_inner = tensor2::<Inner<B>>(&noise.z_prior, n, d, dev).mask_where(mask, b_mix); // [N, d]

        // target: M̄ = min_k F̄_k(s', a', z) B̄(g')ᵀ with a' ~ π(s', z) smoothed, all without a graph
        schedule.before_pass(&mut self.model.actor);
        schedule.before_pass(&mut self.f_target);
        schedule.before_pass(&mut self.b_target);
        let at_next = |x| Windows::at(x, at(&next_t));
        let a_next = self.model.actor.valid().noisy(
            at_next(next_pi),
            next_obs.clone(),
            z_inner.clone(),
            tensor2(&noise.target_noise, n, ad, dev),
            self.cfg.actor_noise_clip,
        ); // [N, act]
        let next_sa = Tensor::cat(vec![prefix, a_next], 1); // [N, sa_dim]
        let (tf1, tf2) = self
            .f_target
            .forward(at_next(next_sa), next_obs, z_inner.clone()); // [N, d] each
        let tb = self.b_target.forward(at_next(next_goal.clone().inner())); // [N, d]
        let m_bar = tf1
            .matmul(tb.clone().transpose())
            .min_pair(tf2.matmul(tb.transpose())); // [N, N]
        let gamma: Vec<f32> = batch
            .discount
            .iter()
            .map(|&x| x * self.cfg.discount as f32)
            .collect();
        let target = m_bar * tensor2::<Inner<B>>(&gamma, n, 1, dev); // [N, N], row i scaled by γ_i
        let target = Tensor::<B, 2>::from_inner(target);

        // online
        schedule.before_pass(&mut self.model.nets.f);
        schedule.before_pass(&mut self.model.nets.b);
        let z = Tensor::<B, 2>::from_inner(z_inner);
        let nets = &self.model.nets;
        let (f1, f2) = nets
            .f
            .forward(Windows::at(sa, at(&batch.t)), obs, z.clone()); // [N, d] each
        let b_next = nets.b.forward(Windows::at(next_goal, at(&next_t))); // [N, d]
        let pairs = (n * (n - 1)) as f64;
        let mut fb = Tensor::<B, 1>::zeros([1], dev);
        let (mut diag_sum, mut off_sum) = (0.0f32, 0.0f32);
        for f in [f1, f2] {
            let m = f.matmul(b_next.clone().transpose()); // [N, N]
            let off = (m.clone() - target.clone())
                .powi_scalar(2)
                .mul(self.off.clone())
                .sum()
                .div_scalar(pairs)
                .mul_scalar(0.5); // [1]
            let diag = m.mul(self.eye.clone()).sum().div_scalar(n as f64); // [1]
            if self.read_metrics {
                off_sum += scalar(off.clone());
                diag_sum += scalar(diag.clone());
            }
            fb = fb + off - diag;
        }
        let c = b_next.clone().matmul(b_next.transpose()); // [N, N]
        let ortho_off = c
            .clone()
            .powi_scalar(2)
            .mul(self.off.clone())
            .sum()
            .div_scalar(pairs); // [1]
        let ortho_diag = c.mul(self.eye.clone()).sum().div_scalar(n as f64); // [1]
        let ortho = ortho_off.clone() - ortho_diag.mul_scalar(2.0);
        let metrics = if self.read_metrics {
            FbMetrics {
                fb_loss: scalar(fb.clone()),
                fb_diag: diag_sum,
                fb_offdiag: off_sum,
                ortho_loss: scalar(ortho.clone()),
                ortho_offdiag: scalar(ortho_off),
                ..Default::default()
            }
        } else {
            FbMetrics::default()
        };
        (fb + ortho.mul_scalar(self.cfg.ortho_coef), metrics, z)
    }

    /// The actor loss (algorithms §2.6) through this agent's F.
    pub fn actor_loss(
        &self,
        batch: &StepInputs,
        noise: &StepNoise,
        z: Tensor<B, 2>,
    ) -> Tensor<B, 1> {
        self.actor_loss_on(batch, &self.next_rows(batch), noise, z)
    }

    /// [`FbAgent::actor_loss`] with the next-state rows already uploaded.
    fn actor_loss_on(
        &self,
        batch: &StepInputs,
        next: &NextRows<Inner<B>>,
        noise: &StepNoise,
        z: Tensor<B, 2>,
    ) -> Tensor<B, 1> {
        let (f, actor) = (&self.model.nets.f, &self.model.actor);
        let clip = self.cfg.actor_noise_clip;
        actor_loss(f, actor, self.act_dim, batch, next, noise, z, clip)
    }

    /// One training step (algorithms §2.7): FB loss and step on F ∪ B; the actor loss with the updated F and a step on the
    /// actor alone; Polyak updates of the targets.
    pub fn update(&mut self, batch: &FlatBatch, noise: &StepNoise) -> FbMetrics {
        assert_eq!(
            self.model.inputs,
            Inputs::Flat,
            "FB-stack and FB-M update on windows: use step"
        );
        self.step(&StepInputs::flat(batch, self.obs_dim, self.act_dim), noise)
    }

    /// [`FbAgent::update`] on prepared network inputs (FB, FB-stack or FB-M's windows). The memory's
    /// `schedule` says when a transformer's weights take a power step and how the targets follow; for any
    /// other memory its calls do nothing.
    pub fn step(&mut self, batch: &StepInputs, noise: &StepNoise) -> FbMetrics {
        let lr = self.cfg.lr;
        let schedule = self.schedule(noise);
        schedule.per_update(&mut self.model);
        schedule.seed_burn_dropout::<B>(&self.device);
        let next = self.next_rows(batch);
        let (loss, mut metrics, z) = self.fb_loss_on(batch, &next, noise, &schedule);
        let grads = GradientsParams::from_grads(loss.backward(), &self.model.nets);
        let nets = self.model.nets.clone();
        self.model.nets = self.fb_optim.step(lr, nets, grads);

        schedule.before_pass(&mut self.model.actor);
        schedule.before_pass(&mut self.model.nets.f);
        let actor_loss = self.actor_loss_on(batch, &next, noise, z);
        if self.read_metrics {
            metrics.actor_loss = scalar(actor_loss.clone());
            metrics.q = -metrics.actor_loss;
        }
        // F receives gradients from this loss too; only the actor's are kept
        let grads = GradientsParams::from_grads(actor_loss.backward(), &self.model.actor);
        let actor = self.model.actor.clone();
        self.model.actor = self.actor_optim.step(lr, actor, grads);

        let (nets, tau) = (&self.model.nets, self.cfg.tau);
        self.f_target = schedule.follow(self.f_target.clone(), &nets.f, tau);
        self.b_target = schedule.follow(self.b_target.clone(), &nets.b, tau);
        metrics
    }
}
