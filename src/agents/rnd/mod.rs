//! RND on a DDPG base, the exploration agent that collects reward-free data (URLB's `rnd` agent on states,
//! environments spec §9). It is not a zero-shot method, so it is not in the method registry: the collection
//! run (`crate::collect::rnd`) drives it through [`Explorer`].
//!
//! One update ([`Explorer::update`], top to bottom on each engine):
//! 1. RND: the predictor regresses the frozen random target on batch-normalised, clamped observations s_t;
//! 2. the intrinsic reward of each sampled s_t: its prediction error after that step over the running standard
//!    deviation of the errors (Chan's parallel update);
//! 3. the twin critic on `r_int + γⁿ min(Q1', Q2')(s_{t+n}, clip(μ(s_{t+n}) + clip(σε)))`, target critic;
//! 4. the actor on `-min(Q1, Q2)(s_t, a)`, `a = μ(s_t) + clip(σε)` clamped with a straight-through gradient;
//! 5. the target critic's Polyak step.
//!
//! The networks live in Burn ([`RndAgent`], any backend) and on the fused CPU engine (`fused::FusedRnd`); both
//! take the same batch and the same noise, drawn on the CPU from the step's stream. Each engine keeps the
//! running statistics of step 2 itself: the fused engine on the host in float64 ([`intrinsic_reward`]), Burn
//! on the device in float32 (the reference's torch buffers), so that a Burn update never waits for the host;
//! [`Explorer::stats`] reads them for a checkpoint.

pub mod fused;

use std::path::Path;

use burn::module::{AutodiffModule, Module, ModuleMapper, Param};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::optim::adaptor::OptimizerAdaptor;
use burn::optim::{Adam, GradientsParams, Optimizer};
use burn::prelude::*;
use burn::tensor::activation::{relu, tanh};
use burn::tensor::backend::AutodiffBackend;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::agents::records::{load_module, load_optim, save_module, save_optim};
use crate::agents::{AgentError, Metrics};
use crate::nn::{AdamSettings, Mlp, adam, materialize, polyak, tensor2, to_vec};

type Inner<B> = <B as AutodiffBackend>::InnerBackend;

/// The agent's hyper-parameters; the defaults are URLB's (spec §9), the ExORL scale.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RndConfig {
    /// Width of the actor's, the critic's and RND's hidden layers (URLB 1024).
    pub hidden: usize,
    /// RND's output width (URLB 512).
    pub rnd_rep_dim: usize,
    /// Transitions per update (URLB 1024).
    pub batch: usize,
    /// Adam's learning rate for the actor, the critic and the predictor (1e-4).
    pub lr: f64,
    /// Discount γ (0.99).
    pub gamma: f64,
    /// n of the n-step targets (3): the critic bootstraps at s_{t+n} with γⁿ.
    pub nstep: usize,
    /// Polyak rate of the target critic after every update (0.01).
    pub critic_tau: f64,
    /// σ of the exploration and target-smoothing noise (0.2, fixed).
    pub stddev: f32,
    /// Clip of σε in the updates (0.3); acting is unclipped.
    pub stddev_clip: f32,
    /// Scale of the intrinsic reward (1.0).
    pub rnd_scale: f32,
    /// Env steps of uniform random actions before the first update (4000).
    pub seed_steps: usize,
    /// An update every this many env steps (2).
    pub update_every: usize,
    /// Replay capacity in transitions (1M); the oldest whole episodes leave first.
    pub buffer_transitions: usize,
}

impl Default for RndConfig {
    fn default() -> Self {
        RndConfig {
            hidden: 1024,
            rnd_rep_dim: 512,
            batch: 1024,
            lr: 1e-4,
            gamma: 0.99,
            nstep: 3,
            critic_tau: 0.01,
            stddev: 0.2,
            stddev_clip: 0.3,
            rnd_scale: 1.0,
            seed_steps: 4000,
            update_every: 2,
            buffer_transitions: 1_000_000,
        }
    }
}

impl RndConfig {
    /// The first value that cannot run, as a sentence naming the key.
    pub fn check(&self) -> Result<(), String> {
        let positive = [
            ("hidden", self.hidden),
            ("rnd_rep_dim", self.rnd_rep_dim),
            ("nstep", self.nstep),
            ("update_every", self.update_every),
        ];
        if let Some((k, _)) = positive.iter().find(|(_, v)| *v == 0) {
            return Err(format!("rnd.{k} must be at least 1"));
        }
        if self.batch < 2 {
            return Err(
                "rnd.batch must be at least 2 (RND's batch normalisation needs a variance)".into(),
            );
        }
        if self.nstep >= crate::env::EPISODE_STEPS {
            return Err("rnd.nstep must be shorter than an episode (1000 steps)".into());
        }
        if self.buffer_transitions < crate::env::EPISODE_STEPS {
            return Err("rnd.buffer_transitions must hold at least one episode (1000)".into());
        }
        let unit = [("gamma", self.gamma), ("critic_tau", self.critic_tau)];
        if let Some((k, _)) = unit.iter().find(|(_, v)| !(*v > 0.0 && *v <= 1.0)) {
            return Err(format!("rnd.{k} must be in (0, 1]"));
        }
        if !(self.lr > 0.0 && self.stddev >= 0.0 && self.stddev_clip >= 0.0 && self.rnd_scale > 0.0)
        {
            return Err("rnd.lr and rnd.rnd_scale must be positive, rnd.stddev and rnd.stddev_clip non-negative".into());
        }
        Ok(())
    }

    /// Adam 1e-4 with ε 1e-8 (PyTorch's), no clipping.
    pub fn adam(&self) -> AdamSettings {
        AdamSettings {
            lr: self.lr,
            beta_1: 0.9,
            beta_2: 0.999,
            epsilon: 1e-8,
            grad_clip: None,
        }
    }

    /// γⁿ, the discount of the n-step target.
    pub fn discount(&self) -> f32 {
        self.gamma.powi(self.nstep as i32) as f32
    }
}

// ------------------------------------------------------------------------------------------------ networks

/// An orthogonal weight for a Burn `Linear(i, o)` (`[i, o]`): PyTorch's `orthogonal_` of its `[o, i]`
/// weight, transposed; the draws from `rng`, so the same seed initialises every backend alike.
fn orthogonal_weight<B: Backend>(
    i: usize,
    o: usize,
    rng: &mut StdRng,
    device: &B::Device,
) -> Tensor<B, 2> {
    let w = crate::nn::linalg::orthogonal(o, i, || rng.sample::<f64, _>(StandardNormal)); // [o, i]
    let wt: Vec<f32> = (0..i * o).map(|k| w[(k % o) * i + k / o] as f32).collect(); // [i, o]
    Tensor::from_data(burn::tensor::TensorData::new(wt, [i, o]), device)
}

/// `Linear(i, o)` with an orthogonal weight and a zero bias (URLB's `weight_init`).
fn orthogonal_linear<B: Backend>(
    i: usize,
    o: usize,
    rng: &mut StdRng,
    device: &B::Device,
) -> Linear<B> {
    let mut l = LinearConfig::new(i, o).init(device);
    l.weight = Param::from_tensor(orthogonal_weight(i, o, rng, device));
    l.bias = Some(Param::from_tensor(Tensor::zeros([o], device)));
    l
}

/// Every rank-2 parameter orthogonal and every rank-1 parameter zero: URLB's `weight_init` for a module of
/// Linears only (a LayerNorm's γ would be zeroed).
struct OrthogonalInit<'a>(&'a mut StdRng);
impl<B: Backend> ModuleMapper<B> for OrthogonalInit<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<B, D>>) -> Param<Tensor<B, D>> {
        let (id, t, mapper) = param.consume();
        let (shape, dev) = (t.shape(), t.device());
        let value: Tensor<B, D> = if D == 2 {
            let [i, o] = [shape.dims::<D>()[0], shape.dims::<D>()[1]];
            orthogonal_weight::<B>(i, o, self.0, &dev).reshape(shape)
        } else {
            Tensor::zeros(shape, &dev)
        };
        Param::from_mapped_value(id, value.require_grad(), mapper)
    }
}

/// The actor (spec §9): `Linear → LayerNorm → tanh → Linear → ReLU → Linear → tanh`, giving μ(s).
#[derive(Module, Debug)]
pub struct RndActor<B: Backend> {
    pub l1: Linear<B>,
    pub ln: LayerNorm<B>,
    pub l2: Linear<B>,
    pub l3: Linear<B>,
}

impl<B: Backend> RndActor<B> {
    pub fn new(
        obs: usize,
        act: usize,
        hidden: usize,
        rng: &mut StdRng,
        device: &B::Device,
    ) -> Self {
        RndActor {
            l1: orthogonal_linear(obs, hidden, rng, device),
            ln: LayerNormConfig::new(hidden).init(device),
            l2: orthogonal_linear(hidden, hidden, rng, device),
            l3: orthogonal_linear(hidden, act, rng, device),
        }
    }

    /// `[N, obs] -> [N, act]` in (-1, 1).
    pub fn forward(&self, obs: Tensor<B, 2>) -> Tensor<B, 2> {
        let h = tanh(self.ln.forward(self.l1.forward(obs))); // [N, hidden]
        let h = relu(self.l2.forward(h)); // [N, hidden]
        tanh(self.l3.forward(h)) // [N, act]
    }
}

/// The twin critic (spec §9): a shared `Linear → LayerNorm → tanh` trunk on `[s, a]`, then two heads
/// `Linear → ReLU → Linear`.
#[derive(Module, Debug)]
pub struct RndCritic<B: Backend> {
    pub trunk: Linear<B>,
    pub ln: LayerNorm<B>,
    pub q1_hidden: Linear<B>,
    pub q1_out: Linear<B>,
    pub q2_hidden: Linear<B>,
    pub q2_out: Linear<B>,
}

impl<B: Backend> RndCritic<B> {
    pub fn new(
        obs: usize,
        act: usize,
        hidden: usize,
        rng: &mut StdRng,
        device: &B::Device,
    ) -> Self {
        RndCritic {
            trunk: orthogonal_linear(obs + act, hidden, rng, device),
            ln: LayerNormConfig::new(hidden).init(device),
            q1_hidden: orthogonal_linear(hidden, hidden, rng, device),
            q1_out: orthogonal_linear(hidden, 1, rng, device),
            q2_hidden: orthogonal_linear(hidden, hidden, rng, device),
            q2_out: orthogonal_linear(hidden, 1, rng, device),
        }
    }

    /// `([N, obs], [N, act]) -> (Q1 [N, 1], Q2 [N, 1])`.
    pub fn forward(&self, obs: Tensor<B, 2>, action: Tensor<B, 2>) -> (Tensor<B, 2>, Tensor<B, 2>) {
        let h = tanh(
            self.ln
                .forward(self.trunk.forward(Tensor::cat(vec![obs, action], 1))),
        ); // [N, hidden]
        let q1 = self.q1_out.forward(relu(self.q1_hidden.forward(h.clone())));
        let q2 = self.q2_out.forward(relu(self.q2_hidden.forward(h)));
        (q1, q2)
    }
}

/// RND's predictor or its frozen target: `obs → hidden → ReLU → hidden → ReLU → rep`, orthogonal weights.
pub fn rnd_mlp<B: Backend>(
    obs: usize,
    cfg: &RndConfig,
    rng: &mut StdRng,
    device: &B::Device,
) -> Mlp<B> {
    let m = Mlp::new(obs, cfg.hidden, 2, cfg.rnd_rep_dim, false, false, device);
    m.map(&mut OrthogonalInit(rng))
}

/// `BatchNorm1d(affine=False)` in training mode (batch mean, biased batch variance, ε 1e-5), then a clamp
/// to [-5, 5]: RND's input. `[N, obs] -> [N, obs]`.
pub fn rnd_input<B: Backend>(obs: Tensor<B, 2>) -> Tensor<B, 2> {
    let mean = obs.clone().mean_dim(0); // [1, obs]
    let centred = obs - mean;
    let var = centred.clone().powi_scalar(2).mean_dim(0); // [1, obs]
    (centred / var.add_scalar(BN_EPS).sqrt()).clamp(-5.0, 5.0)
}

/// PyTorch's BatchNorm ε.
pub const BN_EPS: f64 = 1e-5;

/// The clamp of sampled actions, inside (-1, 1) (URLB's `TruncatedNormal._clamp`).
pub const ACTION_BOUND: f32 = 1.0 - 1e-6;

/// `clamp(x)` in the forward pass with the identity's gradient (straight through).
fn clamp_straight_through<B: AutodiffBackend>(x: Tensor<B, 2>) -> Tensor<B, 2> {
    let clamped = x.clone().clamp(-ACTION_BOUND, ACTION_BOUND).detach();
    x.clone() - x.detach() + clamped
}

// ------------------------------------------------------------------------------------------------ the step

/// One update's transitions, row-major: `obs` s_t `[N·obs]`, `action` a_t `[N·act]`, `next_obs` s_{t+n}.
#[derive(Clone, Debug, Default)]
pub struct RndBatch {
    pub n: usize,
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub next_obs: Vec<f32>,
}

/// One update's draws: `clip(σε)` `[N·act]` for the target action at s_{t+n} and for the actor loss's action.
#[derive(Clone, Debug)]
pub struct RndNoise {
    pub next_action: Vec<f32>,
    pub actor_action: Vec<f32>,
}

impl RndNoise {
    pub fn draw(n: usize, act: usize, cfg: &RndConfig, rng: &mut StdRng) -> Self {
        let next_action = sigma_noise(n * act, cfg.stddev, cfg.stddev_clip, rng);
        let actor_action = sigma_noise(n * act, cfg.stddev, cfg.stddev_clip, rng);
        RndNoise {
            next_action,
            actor_action,
        }
    }
}

/// `k` draws of `clamp(σε, -clip, clip)`, ε standard normal.
fn sigma_noise(k: usize, stddev: f32, clip: f32, rng: &mut StdRng) -> Vec<f32> {
    (0..k)
        .map(|_| (stddev * rng.sample::<f32, _>(StandardNormal)).clamp(-clip, clip))
        .collect()
}

/// `clamp(μ + noise)` inside (-1, 1), element-wise: every sampled action, on both engines.
pub fn smoothed_action(mu: &[f32], noise: &[f32]) -> Vec<f32> {
    mu.iter()
        .zip(noise)
        .map(|(m, e)| (m + e).clamp(-ACTION_BOUND, ACTION_BOUND))
        .collect()
}

/// The running mean and variance of the prediction errors (URLB's `RMS`: M = 0, S = 1, n = 1e-4 at the start;
/// each batch merged with Chan's parallel update from its mean and unbiased variance). Float64 here, as the
/// fused engine keeps them; a Burn engine runs the same update on the device in float32.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunningMeanStd {
    pub mean: f64,
    pub var: f64,
    pub count: f64,
}

impl Default for RunningMeanStd {
    fn default() -> Self {
        RunningMeanStd {
            mean: 0.0,
            var: 1.0,
            count: 1e-4,
        }
    }
}

impl RunningMeanStd {
    /// Merges a batch of values; returns the updated variance.
    pub fn update(&mut self, x: &[f32]) -> f64 {
        let n = x.len() as f64;
        let batch_mean = x.iter().map(|&v| v as f64).sum::<f64>() / n;
        let batch_var = x
            .iter()
            .map(|&v| (v as f64 - batch_mean).powi(2))
            .sum::<f64>()
            / (n - 1.0);
        let delta = batch_mean - self.mean;
        let total = self.count + n;
        let m2 = self.var * self.count + batch_var * n + delta * delta * self.count * n / total;
        self.mean += delta * n / total;
        self.var = m2 / total;
        self.count = total;
        self.var
    }
}

/// What one update reports (named `rnd/…` in the metrics).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RndMetrics {
    pub rnd_loss: f32,
    pub intrinsic_reward: f32,
    pub reward_std: f32,
    pub critic_loss: f32,
    pub q1: f32,
    pub actor_loss: f32,
}

impl RndMetrics {
    pub fn named(&self) -> Metrics {
        Metrics(vec![
            ("rnd/rnd_loss", self.rnd_loss),
            ("rnd/intrinsic_reward", self.intrinsic_reward),
            ("rnd/reward_std", self.reward_std),
            ("rnd/critic_loss", self.critic_loss),
            ("rnd/q1", self.q1),
            ("rnd/actor_loss", self.actor_loss),
        ])
    }
}

/// An engine that holds the RND agent's networks and the running statistics of its intrinsic reward (Burn's
/// [`RndAgent`] or the fused engine).
pub trait Explorer {
    /// The actions `clip(μ(s) + noise)` for observations `[n·obs]` and noise `[n·act]` (σε, unclipped).
    fn act(&mut self, obs: &[f32], noise: &[f32]) -> Vec<f32>;
    /// One RND-on-DDPG update (the module docs' steps 1–5). Where the metrics are not read
    /// ([`Explorer::read_metrics`]), a Burn engine reports them as 0 and reads nothing back.
    fn update(&mut self, batch: &RndBatch, noise: &RndNoise) -> RndMetrics;
    /// The intrinsic reward's running statistics after the last update (a Burn engine: one read).
    fn stats(&mut self) -> RunningMeanStd;
    /// Replaces them: a resumed collection's, from its checkpoint.
    fn set_stats(&mut self, stats: RunningMeanStd);
    /// The whole state but the statistics as Burn checkpoint files in `dir`.
    fn save(&mut self, dir: &Path) -> Result<(), AgentError>;
    /// Whether the next updates read their metrics back to the host (on at the start). Off, a Burn engine
    /// skips that read (it waits for the device's queue to drain) and reports them as 0; the collection
    /// loop asks for them in the update before each progress report. The fused engine has them on the host
    /// anyway.
    fn read_metrics(&mut self, _on: bool) {}
}

/// Step 2 on the host: merges the prediction errors `[n]` into `stats` and returns each row's intrinsic
/// reward `rnd_scale · e / (σ + 1e-8)` (σ the merged running deviation, in float64) and σ².
pub fn intrinsic_reward(
    stats: &mut RunningMeanStd,
    errors: &[f32],
    rnd_scale: f32,
) -> (Vec<f32>, f64) {
    let reward_var = stats.update(errors);
    let scale = rnd_scale as f64 / (reward_var.sqrt() + 1e-8);
    let reward = errors.iter().map(|&e| (e as f64 * scale) as f32).collect();
    (reward, reward_var)
}

/// The acting noise σε `[n·act]` (unclipped).
pub fn acting_noise(n: usize, act: usize, cfg: &RndConfig, rng: &mut StdRng) -> Vec<f32> {
    sigma_noise(n * act, cfg.stddev, f32::INFINITY, rng)
}

/// Uniform actions in [-1, 1] (the seed steps).
pub fn uniform_actions(n: usize, act: usize, rng: &mut StdRng) -> Vec<f32> {
    (0..n * act).map(|_| rng.random_range(-1.0..=1.0)).collect()
}

/// The agent on an engine: itself (Burn) or the fused CPU engine built from it.
pub fn on_engine<B: AutodiffBackend>(
    agent: RndAgent<B>,
    engine: crate::agents::Engine,
) -> Box<dyn Explorer> {
    match engine {
        crate::agents::Engine::Fused => Box::new(fused::FusedRnd::from_agent(agent)),
        crate::agents::Engine::Burn => Box::new(agent),
    }
}

// ------------------------------------------------------------------------------------------------ Burn

type AdamOf<M, B> = OptimizerAdaptor<Adam, M, B>;

/// The RND agent in Burn: actor, critic and target critic, RND's predictor and frozen target, three Adams.
pub struct RndAgent<B: AutodiffBackend> {
    pub cfg: RndConfig,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub actor: RndActor<B>,
    pub critic: RndCritic<B>,
    pub critic_target: RndCritic<Inner<B>>,
    pub predictor: Mlp<B>,
    pub rnd_target: Mlp<Inner<B>>,
    pub actor_optim: AdamOf<RndActor<B>, B>,
    pub critic_optim: AdamOf<RndCritic<B>, B>,
    pub predictor_optim: AdamOf<Mlp<B>, B>,
    pub device: B::Device,
    /// Whether an update reads its metrics back to the host (one read; [`Explorer::read_metrics`]).
    pub read_metrics: bool,
    /// The intrinsic reward's running statistics: on the host until the first update, then on the device.
    stats: Stats<Inner<B>>,
}

/// Where a Burn engine's running statistics are: as given (fresh, or set from a checkpoint) until the first
/// update uploads them, then `[mean, var, count]` on the device in float32.
#[derive(Clone, Debug)]
enum Stats<B: Backend> {
    Host(RunningMeanStd),
    Device(Tensor<B, 1>),
}

impl<B: AutodiffBackend> RndAgent<B> {
    /// A fresh agent, its weights drawn on the CPU from a stream seeded with `seed` (the same on every
    /// backend).
    pub fn new(
        cfg: RndConfig,
        obs_dim: usize,
        act_dim: usize,
        seed: u64,
        device: &B::Device,
    ) -> Self {
        let mut rng = StdRng::seed_from_u64(seed);
        let actor = RndActor::new(obs_dim, act_dim, cfg.hidden, &mut rng, device);
        let critic = RndCritic::new(obs_dim, act_dim, cfg.hidden, &mut rng, device);
        let predictor = rnd_mlp(obs_dim, &cfg, &mut rng, device);
        let rnd_target = rnd_mlp::<Inner<B>>(obs_dim, &cfg, &mut rng, device);
        materialize(&actor);
        materialize(&critic);
        materialize(&predictor);
        materialize(&rnd_target);
        let critic_target = critic.valid();
        let s = cfg.adam();
        RndAgent {
            actor_optim: adam(&s),
            critic_optim: adam(&s),
            predictor_optim: adam(&s),
            cfg,
            obs_dim,
            act_dim,
            actor,
            critic,
            critic_target,
            predictor,
            rnd_target,
            device: device.clone(),
            read_metrics: true,
            stats: Stats::Host(RunningMeanStd::default()),
        }
    }

    fn t(&self, v: &[f32], cols: usize) -> Tensor<B, 2> {
        tensor2(v, v.len() / cols, cols, &self.device)
    }

    /// The agent saved in `dir` by [`Explorer::save`], of this configuration and these dimensions.
    pub fn load(
        cfg: RndConfig,
        obs_dim: usize,
        act_dim: usize,
        dir: &Path,
        device: &B::Device,
    ) -> Result<Self, AgentError> {
        let fresh = Self::new(cfg, obs_dim, act_dim, 0, device);
        let actor = load_module(fresh.actor, dir, "actor", device)?;
        let critic = load_module(fresh.critic, dir, "critic", device)?;
        let critic_target = load_module(fresh.critic_target, dir, "critic_target", device)?;
        let predictor = load_module(fresh.predictor, dir, "predictor", device)?;
        let rnd_target = load_module(fresh.rnd_target, dir, "rnd_target", device)?;
        Ok(RndAgent {
            actor_optim: load_optim(fresh.actor_optim, dir, "actor_optim", device)?,
            critic_optim: load_optim(fresh.critic_optim, dir, "critic_optim", device)?,
            predictor_optim: load_optim(fresh.predictor_optim, dir, "predictor_optim", device)?,
            cfg: fresh.cfg,
            obs_dim,
            act_dim,
            actor,
            critic,
            critic_target,
            predictor,
            rnd_target,
            device: device.clone(),
            read_metrics: true,
            stats: Stats::Host(RunningMeanStd::default()),
        })
    }

    /// Step 1: one Adam step of the predictor on `obs`; returns the loss (a graph-free scalar) and each row's
    /// prediction error after the step `[N, 1]`.
    fn predictor_step(
        &mut self,
        obs: &[f32],
        n: usize,
    ) -> (Tensor<Inner<B>, 1>, Tensor<Inner<B>, 2>) {
        let x = rnd_input(tensor2::<Inner<B>>(obs, n, self.obs_dim, &self.device)); // [N, obs]
        let target_features = self.rnd_target.forward(x.clone()); // [N, rep]
        let prediction = self.predictor.forward(Tensor::from_inner(x.clone()));
        let rnd_loss = (Tensor::from_inner(target_features.clone()) - prediction)
            .powi_scalar(2)
            .mean();
        let loss_value = rnd_loss.clone().inner();
        let grads = GradientsParams::from_grads(rnd_loss.backward(), &self.predictor);
        self.predictor = self
            .predictor_optim
            .step(self.cfg.lr, self.predictor.clone(), grads);
        let prediction_error = (target_features - self.predictor.valid().forward(x))
            .powi_scalar(2)
            .mean_dim(1); // [N, 1]
        (loss_value, prediction_error)
    }

    /// Step 2 on the device: merges the errors `[N, 1]` into the statistics (Chan's parallel update, as
    /// [`RunningMeanStd::update`], in float32) and returns the rewards `rnd_scale · e / (σ + 1e-8)` `[N, 1]`
    /// and σ `[1]`.
    fn intrinsic_reward(
        &mut self,
        errors: Tensor<Inner<B>, 2>,
    ) -> (Tensor<Inner<B>, 2>, Tensor<Inner<B>, 1>) {
        let n = errors.dims()[0] as f64;
        let stats = match &self.stats {
            Stats::Device(t) => t.clone(),
            Stats::Host(h) => {
                Tensor::from_floats([h.mean as f32, h.var as f32, h.count as f32], &self.device)
            }
        };
        let (mean, var, count) = (
            stats.clone().slice([0..1]),
            stats.clone().slice([1..2]),
            stats.slice([2..3]),
        );
        let e = errors.clone().reshape([errors.dims()[0]]);
        let batch_mean = e.clone().mean(); // [1]
        let batch_var = (e - batch_mean.clone())
            .powi_scalar(2)
            .sum()
            .div_scalar(n - 1.0);
        let delta = batch_mean - mean.clone();
        let total = count.clone().add_scalar(n);
        let m2 = var * count.clone()
            + batch_var.mul_scalar(n)
            + delta.clone().powi_scalar(2) * count.mul_scalar(n) / total.clone();
        let mean = mean + delta.mul_scalar(n) / total.clone();
        let var = m2 / total.clone();
        let sigma = var.clone().sqrt();
        self.stats = Stats::Device(Tensor::cat(vec![mean, var, total], 0));
        let scale = sigma
            .clone()
            .add_scalar(1e-8)
            .recip()
            .mul_scalar(self.cfg.rnd_scale);
        (errors * scale.reshape([1, 1]), sigma)
    }

    /// Steps 3–5 with the intrinsic rewards `[N, 1]`: the critic, the actor, the target critic; returns the
    /// critic loss, mean Q1 and the actor loss as graph-free scalars.
    fn ddpg_update(
        &mut self,
        batch: &RndBatch,
        reward: Tensor<Inner<B>, 2>,
        noise: &RndNoise,
    ) -> [Tensor<Inner<B>, 1>; 3] {
        let (od, ad) = (self.obs_dim, self.act_dim);
        let cfg = &self.cfg;
        // the critic: n-step target with the intrinsic reward, the online actor's smoothed next action
        let next_obs = self.t(&batch.next_obs, od).inner();
        let next_mu = self.actor.valid().forward(next_obs.clone());
        let next_action =
            (next_mu + self.t(&noise.next_action, ad).inner()).clamp(-ACTION_BOUND, ACTION_BOUND);
        let (q1_next_target, q2_next_target) = self.critic_target.forward(next_obs, next_action);
        let target_q = reward
            + q1_next_target
                .min_pair(q2_next_target)
                .mul_scalar(cfg.discount());
        let target_q = Tensor::<B, 2>::from_inner(target_q); // [N, 1], no gradient
        let obs = self.t(&batch.obs, od);
        let (q1, q2) = self.critic.forward(obs.clone(), self.t(&batch.action, ad));
        let q1_mean = q1.clone().mean().inner();
        let critic_loss =
            (q1 - target_q.clone()).powi_scalar(2).mean() + (q2 - target_q).powi_scalar(2).mean();
        let critic_loss_value = critic_loss.clone().inner();
        let grads = GradientsParams::from_grads(critic_loss.backward(), &self.critic);
        self.critic = self.critic_optim.step(cfg.lr, self.critic.clone(), grads);

        // the actor: through the updated critic; the critic's gradients from this loss are dropped
        let mu = self.actor.forward(obs.clone());
        let action = clamp_straight_through(mu + self.t(&noise.actor_action, ad));
        let (q1_pi, q2_pi) = self.critic.forward(obs, action);
        let actor_loss = q1_pi.min_pair(q2_pi).mean().neg();
        let actor_loss_value = actor_loss.clone().inner();
        let grads = GradientsParams::from_grads(actor_loss.backward(), &self.actor);
        self.actor = self.actor_optim.step(cfg.lr, self.actor.clone(), grads);

        self.critic_target = polyak(
            self.critic_target.clone(),
            &self.critic.valid(),
            cfg.critic_tau,
        );
        [critic_loss_value, q1_mean, actor_loss_value]
    }
}

impl<B: AutodiffBackend> Explorer for RndAgent<B> {
    fn read_metrics(&mut self, on: bool) {
        self.read_metrics = on;
    }

    fn act(&mut self, obs: &[f32], noise: &[f32]) -> Vec<f32> {
        let mu = to_vec(self.actor.valid().forward(tensor2(
            obs,
            obs.len() / self.obs_dim,
            self.obs_dim,
            &self.device,
        )));
        smoothed_action(&mu, noise)
    }

    /// Steps 1–5 with every metric kept on the device until one read at the end (where read).
    fn update(&mut self, batch: &RndBatch, noise: &RndNoise) -> RndMetrics {
        let (rnd_loss, errors) = self.predictor_step(&batch.obs, batch.n);
        let (intrinsic_reward, sigma) = self.intrinsic_reward(errors);
        let mean_reward = intrinsic_reward.clone().mean();
        let [critic_loss, q1, actor_loss] = self.ddpg_update(batch, intrinsic_reward, noise);
        if !self.read_metrics {
            return RndMetrics::default();
        }
        let all = to_vec(Tensor::cat(
            vec![rnd_loss, mean_reward, sigma, critic_loss, q1, actor_loss],
            0,
        ));
        RndMetrics {
            rnd_loss: all[0],
            intrinsic_reward: all[1],
            reward_std: all[2],
            critic_loss: all[3],
            q1: all[4],
            actor_loss: all[5],
        }
    }

    fn stats(&mut self) -> RunningMeanStd {
        match &self.stats {
            Stats::Host(h) => *h,
            Stats::Device(t) => {
                let v = to_vec(t.clone());
                RunningMeanStd {
                    mean: v[0] as f64,
                    var: v[1] as f64,
                    count: v[2] as f64,
                }
            }
        }
    }

    fn set_stats(&mut self, stats: RunningMeanStd) {
        self.stats = Stats::Host(stats);
    }

    /// `actor`, `critic`, `critic_target`, `predictor`, `rnd_target` and the three optimisers' `.mpk` files.
    fn save(&mut self, dir: &Path) -> Result<(), AgentError> {
        save_module(&self.actor, dir, "actor")?;
        save_module(&self.critic, dir, "critic")?;
        save_module(&self.critic_target, dir, "critic_target")?;
        save_module(&self.predictor, dir, "predictor")?;
        save_module(&self.rnd_target, dir, "rnd_target")?;
        save_optim(&self.actor_optim, dir, "actor_optim")?;
        save_optim(&self.critic_optim, dir, "critic_optim")?;
        save_optim(&self.predictor_optim, dir, "predictor_optim")
    }
}
