//! The RND agent's update in Burn ([`RndAgent`], any backend): the networks of the parent module, three
//! Adams, and the running statistics of the intrinsic reward kept on the device between reads.

use std::path::Path;

use burn::module::AutodiffModule;
use burn::optim::adaptor::OptimizerAdaptor;
use burn::optim::{Adam, GradientsParams, Optimizer};
use burn::prelude::*;
use burn::tensor::backend::AutodiffBackend;
use rand::SeedableRng;
use rand::rngs::StdRng;

use super::{
    ACTION_BOUND, Explorer, RndActor, RndBatch, RndConfig, RndCritic, RndMetrics, RndNoise,
    RunningMeanStd, clamp_straight_through, rnd_input, rnd_mlp, smoothed_action,
};
use crate::agents::AgentError;
use crate::agents::records::{load_module, load_optim, save_module, save_optim};
use crate::nn::{Mlp, adam, materialize, polyak, tensor2, to_vec};

type Inner<B> = <B as AutodiffBackend>::InnerBackend;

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
            actor,
            critic,
            critic_target,
            predictor,
            rnd_target,
            // the configuration, dimensions, device, metric flag and fresh statistics as `new` made them
            ..fresh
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
