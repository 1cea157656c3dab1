//! RND on a DDPG base, the exploration agent that collects reward-free data (URLB's `rnd` agent on states,
//! environments §9). It is not a zero-shot method, so it is not in the method registry: the collection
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

pub mod agent;
pub mod fused;

pub use agent::RndAgent;

use std::path::Path;

use burn::module::{Module, ModuleMapper, Param};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::{relu, tanh};
use burn::tensor::backend::AutodiffBackend;
use rand::Rng;
use rand::rngs::StdRng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::agents::{AgentError, Metrics};
use crate::nn::{AdamSettings, Mlp, MlpOptions};

/// The agent's hyper-parameters; the defaults are URLB's (environments §9), the ExORL scale.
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

/// The actor (environments §9): `Linear → LayerNorm → tanh → Linear → ReLU → Linear → tanh`, giving μ(s).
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

/// The twin critic (environments §9): a shared `Linear → LayerNorm → tanh` trunk on `[s, a]`, then two heads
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
    let m = Mlp::new(
        obs,
        cfg.hidden,
        2,
        cfg.rnd_rep_dim,
        MlpOptions::PLAIN,
        device,
    );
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
