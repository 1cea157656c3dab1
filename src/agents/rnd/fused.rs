//! The RND agent's update on the fused CPU engine, composed from `nn::fused` layers (Linear, LayerNorm, tanh,
//! ReLU, BatchNorm) over flat buffers laid out as the Burn modules of [`RndAgent`], which it is built from
//! and exports into losslessly (parameters and Adam moments) before every save.

use std::path::Path;

use burn::module::AutodiffModule;
use burn::optim::Optimizer;
use burn::tensor::backend::AutodiffBackend;

use super::{
    BN_EPS, Explorer, RndActor, RndAgent, RndBatch, RndConfig, RndCritic, RndMetrics, RndNoise,
    RunningMeanStd, intrinsic_reward, smoothed_action,
};
use crate::agents::AgentError;
use crate::nn::adam;
use crate::nn::fused::burn_io::{adam_from_burn, adam_to_burn, parameters, scatter};
use crate::nn::fused::kernels::{add_into, cols, concat_rows};
use crate::nn::fused::layers::{BatchNorm, LayerNorm, Linear, ParamIndex};
use crate::nn::fused::mlp::{Layer, Mlp, MlpCache};
use crate::nn::fused::optim::{Adam, polyak};

/// The critic's trunk and heads over one buffer (the online critic's or the target's).
struct CriticNet {
    trunk: Mlp,
    q1: Mlp,
    q2: Mlp,
}

struct CriticCache {
    trunk: MlpCache,
    q1: MlpCache,
    q2: MlpCache,
}

impl CriticNet {
    fn from_burn<B: burn::prelude::Backend>(c: &RndCritic<B>, ix: &ParamIndex) -> Self {
        let head = |hidden: &burn::nn::Linear<B>, out: &burn::nn::Linear<B>| {
            Mlp::new(vec![
                Layer::Linear(Linear::from_burn(hidden, ix)),
                Layer::Relu,
                Layer::Linear(Linear::from_burn(out, ix)),
            ])
        };
        CriticNet {
            trunk: Mlp::new(vec![
                Layer::Linear(Linear::from_burn(&c.trunk, ix)),
                Layer::LayerNorm(LayerNorm::from_burn(&c.ln, ix)),
                Layer::Tanh,
            ]),
            q1: head(&c.q1_hidden, &c.q1_out),
            q2: head(&c.q2_hidden, &c.q2_out),
        }
    }

    /// `[s, a]` rows `[n, obs + act]` -> the cache, Q1 and Q2 in `q1.out`, `q2.out`.
    fn forward(&self, p: &[f32], x: Vec<f32>, n: usize) -> CriticCache {
        let trunk = self.trunk.forward(p, x, n);
        let q1 = self.q1.forward(p, trunk.out.clone(), n);
        let q2 = self.q2.forward(p, trunk.out.clone(), n);
        CriticCache { trunk, q1, q2 }
    }

    /// From dQ1, dQ2 `[n]`: parameter gradients into `g` when given; the input gradient when `want_dx`.
    #[allow(clippy::too_many_arguments)]
    fn backward(
        &self,
        p: &[f32],
        mut g: Option<&mut [f32]>,
        c: &CriticCache,
        dq1: Vec<f32>,
        dq2: Vec<f32>,
        n: usize,
        want_dx: bool,
    ) -> Option<Vec<f32>> {
        let mut dh = self.q1.backward(p, g.as_deref_mut(), &c.q1, dq1, n, true)?;
        let dh2 = self.q2.backward(p, g.as_deref_mut(), &c.q2, dq2, n, true)?;
        add_into(&mut dh, &dh2);
        self.trunk.backward(p, g, &c.trunk, dh, n, want_dx)
    }
}

/// RND's input: BatchNorm (no affine) then the clamp to [-5, 5].
fn rnd_input(obs: &[f32], od: usize, n: usize) -> Vec<f32> {
    let bn = BatchNorm {
        dim: od,
        eps: BN_EPS,
    };
    let (mut x, _) = bn.forward(obs, n);
    x.iter_mut().for_each(|v| *v = v.clamp(-5.0, 5.0));
    x
}

/// Row means of the squared difference `[n, k] -> [n]`.
fn row_mse(a: &[f32], b: &[f32], k: usize) -> Vec<f32> {
    a.chunks_exact(k)
        .zip(b.chunks_exact(k))
        .map(|(x, y)| x.iter().zip(y).map(|(u, v)| (u - v) * (u - v)).sum::<f32>() / k as f32)
        .collect()
}

/// The RND agent on the fused engine.
pub struct FusedRnd<B: AutodiffBackend> {
    cfg: RndConfig,
    od: usize,
    ad: usize,
    actor: Mlp,
    actor_p: Vec<f32>,
    actor_g: Vec<f32>,
    actor_adam: Adam,
    critic: CriticNet,
    critic_p: Vec<f32>,
    critic_g: Vec<f32>,
    critic_adam: Adam,
    critic_target_p: Vec<f32>,
    /// The predictor and the frozen target share a layout.
    rnd: Mlp,
    predictor_p: Vec<f32>,
    predictor_g: Vec<f32>,
    predictor_adam: Adam,
    rnd_target_p: Vec<f32>,
    /// The intrinsic reward's running statistics (float64, on the host).
    stats: RunningMeanStd,
    /// The Burn agent it was built from, brought up to date before each save.
    twin: RndAgent<B>,
    actor_ix: ParamIndex,
    critic_ix: ParamIndex,
    predictor_ix: ParamIndex,
}

impl<B: AutodiffBackend> FusedRnd<B> {
    /// The engine holding `twin`'s state, its running statistics included.
    pub fn from_agent(mut twin: RndAgent<B>) -> Self {
        let stats = twin.stats();
        let actor = twin.actor.valid();
        let critic = twin.critic.valid();
        let predictor = twin.predictor.valid();
        let actor_ix = ParamIndex::of(&actor);
        let critic_ix = ParamIndex::of(&critic);
        let predictor_ix = ParamIndex::of(&predictor);
        let s = twin.cfg.adam();
        FusedRnd {
            cfg: twin.cfg.clone(),
            od: twin.obs_dim,
            ad: twin.act_dim,
            actor: Mlp::new(vec![
                Layer::Linear(Linear::from_burn(&actor.l1, &actor_ix)),
                Layer::LayerNorm(LayerNorm::from_burn(&actor.ln, &actor_ix)),
                Layer::Tanh,
                Layer::Linear(Linear::from_burn(&actor.l2, &actor_ix)),
                Layer::Relu,
                Layer::Linear(Linear::from_burn(&actor.l3, &actor_ix)),
                Layer::Tanh,
            ]),
            actor_p: parameters(&actor),
            actor_g: vec![0.0; actor_ix.len],
            actor_adam: adam_from_burn::<B, RndActor<B>>(
                &twin.actor_optim.to_record(),
                &actor_ix,
                s,
            ),
            critic: CriticNet::from_burn(&critic, &critic_ix),
            critic_p: parameters(&critic),
            critic_g: vec![0.0; critic_ix.len],
            critic_adam: adam_from_burn::<B, RndCritic<B>>(
                &twin.critic_optim.to_record(),
                &critic_ix,
                s,
            ),
            critic_target_p: parameters(&twin.critic_target),
            rnd: Mlp::from_burn(&predictor, &predictor_ix),
            predictor_p: parameters(&predictor),
            predictor_g: vec![0.0; predictor_ix.len],
            predictor_adam: adam_from_burn::<B, crate::nn::Mlp<B>>(
                &twin.predictor_optim.to_record(),
                &predictor_ix,
                s,
            ),
            rnd_target_p: parameters(&twin.rnd_target),
            stats,
            twin,
            actor_ix,
            critic_ix,
            predictor_ix,
        }
    }

    /// Step 1: one Adam step of the predictor on `obs`; returns the loss and each row's prediction error
    /// after the step.
    fn predictor_step(&mut self, obs: &[f32], n: usize) -> (f32, Vec<f32>) {
        let k = self.cfg.rnd_rep_dim;
        let x = rnd_input(obs, self.od, n); // [n, obs]
        let target_features = self.rnd.output(&self.rnd_target_p, x.clone(), n); // [n, rep]
        let cache = self.rnd.forward(&self.predictor_p, x.clone(), n);
        let rnd_loss = row_mse(&target_features, &cache.out, k).iter().sum::<f32>() / n as f32;
        // d/dpred of mean over n·k of (target - pred)²
        let scale = 2.0 / (n * k) as f32;
        let d_prediction: Vec<f32> = cache
            .out
            .iter()
            .zip(&target_features)
            .map(|(p, t)| scale * (p - t))
            .collect();
        self.rnd.backward(
            &self.predictor_p,
            Some(&mut self.predictor_g),
            &cache,
            d_prediction,
            n,
            false,
        );
        self.predictor_adam
            .step(&mut self.predictor_p, &mut self.predictor_g);
        let prediction = self.rnd.output(&self.predictor_p, x, n);
        (rnd_loss, row_mse(&target_features, &prediction, k))
    }

    /// Steps 3–5 with the intrinsic rewards `[n]`: (critic loss, mean Q1, actor loss).
    fn ddpg_update(
        &mut self,
        batch: &RndBatch,
        reward: &[f32],
        noise: &RndNoise,
    ) -> (f32, f32, f32) {
        let (n, od, ad) = (batch.n, self.od, self.ad);
        let discount = self.cfg.discount();
        // the critic: n-step target with the intrinsic reward, the online actor's smoothed next action
        let next_mu = self.actor.output(&self.actor_p, batch.next_obs.clone(), n);
        let next_action = smoothed_action(&next_mu, &noise.next_action);
        let next = self.critic.forward(
            &self.critic_target_p,
            concat_rows(&batch.next_obs, od, &next_action, ad),
            n,
        );
        let target_q: Vec<f32> = (0..n)
            .map(|i| reward[i] + discount * next.q1.out[i].min(next.q2.out[i]))
            .collect();
        let c = self.critic.forward(
            &self.critic_p,
            concat_rows(&batch.obs, od, &batch.action, ad),
            n,
        );
        let (q1, q2) = (&c.q1.out, &c.q2.out);
        let q1_mean = q1.iter().sum::<f32>() / n as f32;
        let critic_loss = (0..n)
            .map(|i| (q1[i] - target_q[i]).powi(2) + (q2[i] - target_q[i]).powi(2))
            .sum::<f32>()
            / n as f32;
        let dq1: Vec<f32> = (0..n)
            .map(|i| 2.0 * (q1[i] - target_q[i]) / n as f32)
            .collect();
        let dq2: Vec<f32> = (0..n)
            .map(|i| 2.0 * (q2[i] - target_q[i]) / n as f32)
            .collect();
        self.critic.backward(
            &self.critic_p,
            Some(&mut self.critic_g),
            &c,
            dq1,
            dq2,
            n,
            false,
        );
        self.critic_adam
            .step(&mut self.critic_p, &mut self.critic_g);

        // the actor: through the updated critic (no critic gradients), the clamp straight through
        let ac = self.actor.forward(&self.actor_p, batch.obs.clone(), n);
        let action = smoothed_action(&ac.out, &noise.actor_action);
        let c = self
            .critic
            .forward(&self.critic_p, concat_rows(&batch.obs, od, &action, ad), n);
        let (q1, q2) = (&c.q1.out, &c.q2.out);
        let actor_loss = -(0..n).map(|i| q1[i].min(q2[i])).sum::<f32>() / n as f32;
        // d(-mean min)/dQ: -1/n to the smaller head
        let dq1: Vec<f32> = (0..n)
            .map(|i| if q1[i] <= q2[i] { -1.0 / n as f32 } else { 0.0 })
            .collect();
        let dq2: Vec<f32> = (0..n)
            .map(|i| if q1[i] <= q2[i] { 0.0 } else { -1.0 / n as f32 })
            .collect();
        let dx = self
            .critic
            .backward(&self.critic_p, None, &c, dq1, dq2, n, true)
            .expect("asked for the input gradient");
        let d_mu = cols(&dx, od + ad, od, ad);
        self.actor
            .backward(&self.actor_p, Some(&mut self.actor_g), &ac, d_mu, n, false);
        self.actor_adam.step(&mut self.actor_p, &mut self.actor_g);

        polyak(
            &mut self.critic_target_p,
            &self.critic_p,
            self.cfg.critic_tau as f32,
        );
        (critic_loss, q1_mean, actor_loss)
    }

    /// The Burn agent holding this engine's current state.
    pub fn export(&mut self) -> &mut RndAgent<B> {
        let t = &mut self.twin;
        let dev = t.device.clone();
        let s = self.cfg.adam();
        t.actor = scatter(t.actor.clone(), &self.actor_p);
        t.critic = scatter(t.critic.clone(), &self.critic_p);
        t.critic_target = scatter(t.critic_target.clone(), &self.critic_target_p);
        t.predictor = scatter(t.predictor.clone(), &self.predictor_p);
        let o = std::mem::replace(&mut t.actor_optim, adam(&s));
        t.actor_optim = o.load_record(adam_to_burn::<B, RndActor<B>>(
            &self.actor_adam,
            &self.actor_ix,
            &dev,
        ));
        let o = std::mem::replace(&mut t.critic_optim, adam(&s));
        t.critic_optim = o.load_record(adam_to_burn::<B, RndCritic<B>>(
            &self.critic_adam,
            &self.critic_ix,
            &dev,
        ));
        let o = std::mem::replace(&mut t.predictor_optim, adam(&s));
        t.predictor_optim = o.load_record(adam_to_burn::<B, crate::nn::Mlp<B>>(
            &self.predictor_adam,
            &self.predictor_ix,
            &dev,
        ));
        t.set_stats(self.stats);
        t
    }
}

impl<B: AutodiffBackend> Explorer for FusedRnd<B> {
    fn act(&mut self, obs: &[f32], noise: &[f32]) -> Vec<f32> {
        let n = obs.len() / self.od;
        smoothed_action(&self.actor.output(&self.actor_p, obs.to_vec(), n), noise)
    }

    /// Steps 1–5: the predictor's step, the rewards over the running deviation (float64), the DDPG update.
    fn update(&mut self, batch: &RndBatch, noise: &RndNoise) -> RndMetrics {
        let (rnd_loss, prediction_error) = self.predictor_step(&batch.obs, batch.n);
        let (reward, reward_var) =
            intrinsic_reward(&mut self.stats, &prediction_error, self.cfg.rnd_scale);
        let (critic_loss, q1, actor_loss) = self.ddpg_update(batch, &reward, noise);
        RndMetrics {
            rnd_loss,
            intrinsic_reward: reward.iter().sum::<f32>() / batch.n as f32,
            reward_std: reward_var.sqrt() as f32,
            critic_loss,
            q1,
            actor_loss,
        }
    }

    fn stats(&mut self) -> RunningMeanStd {
        self.stats
    }

    fn set_stats(&mut self, stats: RunningMeanStd) {
        self.stats = stats;
    }

    fn save(&mut self, dir: &Path) -> Result<(), AgentError> {
        self.export().save(dir)
    }
}
