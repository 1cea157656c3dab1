//! What the actor-critic zero-shot methods (FB and its variants, HILP) share in a training step: the
//! batch's rows as the networks read them ([`StepInputs`], from transitions or the algorithms §5.2 windows), the
//! update's random draws ([`StepNoise`]: the z prior, z mixing, policy smoothing), and the actor loss
//! through an F (FB's F or HILP's ψ).

use burn::prelude::*;
use burn::tensor::backend::AutodiffBackend;
use rand::Rng;
use rand::rngs::StdRng;
use rand_distr::StandardNormal;

use super::nets::{Actor, ForwardMap, Inputs};
use crate::data::sampler::{TransitionBatch, WindowBatch, stack_pairs};
use crate::nn::fused::kernels::concat_rows;
use crate::nn::memory::Windows;
use crate::nn::tensor2;

/// `n` samples of the z prior: uniform on the sphere of radius √d. `[n·d]` row-major.
pub fn sample_z_prior(n: usize, d: usize, rng: &mut StdRng) -> Vec<f32> {
    let mut z: Vec<f32> = (0..n * d)
        .map(|_| rng.sample::<f64, _>(StandardNormal) as f32)
        .collect();
    for row in z.chunks_exact_mut(d) {
        let norm = row.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
        row.iter_mut().for_each(|x| *x *= (d as f32).sqrt() / norm);
    }
    z
}

/// One training batch, row-major on the CPU (see `data::sampler`).
#[derive(Clone, Debug, Default)]
pub struct FlatBatch {
    /// `[N, obs]` F/π view of s.
    pub obs: Vec<f32>,
    /// `[N, act]` a.
    pub action: Vec<f32>,
    /// `[N, obs]` F/π view of s'.
    pub next_obs: Vec<f32>,
    /// `[N, g]` B view of s (the z-mixing source).
    pub goal: Vec<f32>,
    /// `[N, g]` B view of s' (the measure's target states).
    pub next_goal: Vec<f32>,
    /// `[N]` dataset discount (1 in ExORL); γ_i = discount · discount_i.
    pub discount: Vec<f32>,
}

impl FlatBatch {
    /// A synthetic batch of uniform values in [-1, 1) (benchmarks and tests), drawn in the order obs, action,
    /// next_obs, goal, next_goal; discounts 1.
    pub fn random(
        n: usize,
        obs_dim: usize,
        act_dim: usize,
        goal_dim: usize,
        rng: &mut StdRng,
    ) -> Self {
        let mut v = |k: usize| {
            (0..k)
                .map(|_| rng.random_range(-1.0f32..1.0))
                .collect::<Vec<_>>()
        };
        FlatBatch {
            obs: v(n * obs_dim),
            action: v(n * act_dim),
            next_obs: v(n * obs_dim),
            goal: v(n * goal_dim),
            next_goal: v(n * goal_dim),
            discount: vec![1.0; n],
        }
    }
}

/// The last step of each window: `[n, l, dim] -> [n, dim]`.
pub(crate) fn last_step(hist: &[f32], l: usize, dim: usize) -> Vec<f32> {
    hist.chunks_exact(l * dim)
        .flat_map(|w| w[(l - 1) * dim..].iter().copied())
        .collect()
}

/// What the networks read for one batch, row-major (widths from [`Inputs`]).
#[derive(Clone, Debug, Default)]
pub struct StepInputs {
    /// `[N, obs]` the last F/π-view observation of s (F's (s, z) preprocessor).
    pub obs: Vec<f32>,
    /// `[N, sa_dim]` F's (s, a) input at s.
    pub sa: Vec<f32>,
    /// `[N, obs]` the last observation of s'.
    pub next_obs: Vec<f32>,
    /// `[N, sa_dim - act]` F's (s', a') input without its final action, which the actor supplies.
    pub next_sa_prefix: Vec<f32>,
    /// `[N, pi_dim]` the actor's input at s'.
    pub next_pi: Vec<f32>,
    /// `[N, b_dim]` B's input at s (the z-mixing source) and at s' (the measure's targets).
    pub goal: Vec<f32>,
    pub next_goal: Vec<f32>,
    /// `[N]` dataset discount.
    pub discount: Vec<f32>,
    /// `[N]` the time index t of s in its episode, the newest step of the windows at s (s' windows end at
    /// t + 1): the transformer's positions. Empty for flat inputs.
    pub t: Vec<usize>,
}

/// The newest time indices of windows, when the inputs carry them.
pub(crate) fn at(t: &[usize]) -> Option<&[usize]> {
    (!t.is_empty()).then_some(t)
}

impl StepInputs {
    /// The s' windows' newest time indices `t + 1` (empty for flat inputs).
    pub fn next_t(&self) -> Vec<usize> {
        self.t.iter().map(|t| t + 1).collect()
    }

    /// FB: `sa = [o, a]`, `next_sa_prefix = o'`, `next_pi = o'`, B reads g.
    pub fn flat(b: &FlatBatch, obs_dim: usize, act_dim: usize) -> Self {
        let parts = [&b.obs, &b.action, &b.next_obs, &b.goal, &b.next_goal];
        Self::flat_parts(parts, b.discount.clone(), obs_dim, act_dim)
    }

    /// FB from sampled transitions (dataset discounts 1, as in ExORL).
    pub fn transitions(t: &TransitionBatch, obs_dim: usize, act_dim: usize) -> Self {
        let parts = [&t.obs, &t.action, &t.next_obs, &t.goal, &t.next_goal];
        Self::flat_parts(parts, vec![1.0; t.next_rows.len()], obs_dim, act_dim)
    }

    /// `[obs, action, next_obs, goal, next_goal]` rows as FB reads them.
    fn flat_parts(
        [obs, action, next_obs, goal, next_goal]: [&Vec<f32>; 5],
        discount: Vec<f32>,
        obs_dim: usize,
        act_dim: usize,
    ) -> Self {
        StepInputs {
            obs: obs.clone(),
            sa: concat_rows(obs, obs_dim, action, act_dim),
            next_obs: next_obs.clone(),
            next_sa_prefix: next_obs.clone(),
            next_pi: next_obs.clone(),
            goal: goal.clone(),
            next_goal: next_goal.clone(),
            discount,
            t: Vec::new(),
        }
    }

    /// FB-stack and FB-M (algorithms §3, §5.4) from the algorithms §5.2 windows: F reads `(o_k, a_k)` ending at s; at s'
    /// F reads `(o_{t-L+2}, a_{t-L+2}) … (o_t, a_t), (o_{t+1}, a')`, the actor `(o_{k+1}, a_k)` ending at
    /// `(o_{t+1}, a_t)`; B reads `(g_k, a_k)` windows ending at s and at s'. A component without windows
    /// (`inputs.f_steps()` or `b_steps()` is `None`; the sampler then drew windows of one) reads the last step
    /// as FB does. Goals are `goal_dim` wide (the observation width for datasets' views).
    pub fn windows(
        w: &WindowBatch,
        inputs: Inputs,
        obs_dim: usize,
        act_dim: usize,
        goal_dim: usize,
    ) -> Self {
        let n = w.positions.len();
        let (od, ad, gd) = (obs_dim, act_dim, goal_dim);
        let spec = inputs.window().expect("inputs that read windows");
        let (l, l_b) = (spec.l, spec.l_b);
        let obs = last_step(&w.obs_hist, l, od);
        let next_obs = last_step(&w.next_obs_hist, l, od);
        let (sa, next_sa_prefix, next_pi) = match inputs.f_steps() {
            Some(_) => {
                let next_full = stack_pairs(&w.next_obs_hist, &w.next_act_hist, n, l, od, ad);
                let row = l * (od + ad);
                (
                    stack_pairs(&w.obs_hist, &w.act_hist, n, l, od, ad),
                    next_full
                        .chunks_exact(row)
                        .flat_map(|r| r[..row - ad].iter().copied())
                        .collect(),
                    stack_pairs(&w.next_obs_hist, &w.act_hist, n, l, od, ad),
                )
            }
            None => (
                concat_rows(&obs, od, &last_step(&w.act_hist, l, ad), ad),
                next_obs.clone(),
                next_obs.clone(),
            ),
        };
        let (goal, next_goal) = match inputs.b_steps() {
            Some(_) => (
                stack_pairs(&w.goal_hist, &w.goal_act_hist, n, l_b, gd, ad),
                stack_pairs(&w.next_goal_hist, &w.next_goal_act_hist, n, l_b, gd, ad),
            ),
            None => (
                last_step(&w.goal_hist, l_b, gd),
                last_step(&w.next_goal_hist, l_b, gd),
            ),
        };
        StepInputs {
            obs,
            sa,
            next_obs,
            next_sa_prefix,
            next_pi,
            goal,
            next_goal,
            discount: vec![1.0; n],
            t: w.positions.iter().map(|j| j - 1).collect(),
        }
    }
}

/// The random draws of one update, made on the CPU so that every backend sees the same numbers.
#[derive(Clone, Debug)]
pub struct StepNoise {
    /// `[N·d]` sphere prior.
    pub z_prior: Vec<f32>,
    /// `[N]` which rows take B of another batch state.
    pub mix: Vec<bool>,
    /// `[N]` the permutation giving that other state.
    pub perm: Vec<usize>,
    /// `[N·act]` σ ε for the target action and for the actor-loss action.
    pub target_noise: Vec<f32>,
    pub actor_noise: Vec<f32>,
    /// The seed of Burn's generator for this update's dropout masks (the transformer memory; drawn after the
    /// other draws only when the model has dropout, so that other models' streams are unchanged).
    pub dropout_seed: Option<u64>,
}

impl StepNoise {
    /// The draws for a z-mixing ratio and a policy noise σ (FB's and HILP's steps draw the same way).
    pub fn sample(
        n: usize,
        d: usize,
        act_dim: usize,
        z_mix_ratio: f64,
        actor_noise_std: f64,
        rng: &mut StdRng,
    ) -> Self {
        let z_prior = sample_z_prior(n, d, rng);
        let mix = (0..n).map(|_| rng.random::<f64>() < z_mix_ratio).collect();
        let mut perm: Vec<usize> = (0..n).collect();
        for i in (1..n).rev() {
            perm.swap(i, rng.random_range(0..=i));
        }
        let mut noise = |k: usize| -> Vec<f32> {
            (0..k)
                .map(|_| (actor_noise_std * rng.sample::<f64, _>(StandardNormal)) as f32)
                .collect()
        };
        let target_noise = noise(n * act_dim);
        let actor_noise = noise(n * act_dim);
        StepNoise {
            z_prior,
            mix,
            perm,
            target_noise,
            actor_noise,
            dropout_seed: None,
        }
    }
}

/// A batch's next-state rows on the device, uploaded once per update: the target's smoothed action and F
/// read them, and the actor loss reads them again ([`actor_loss`]). On the backend without a graph (a
/// Burn step's `Inner`); the actor loss lifts them as leaves.
pub struct NextRows<B: Backend> {
    /// The next observation s' `[N, obs]` (F's and the actor's (o, z) branch).
    pub obs: Tensor<B, 2>,
    /// The actor's input at s' `[N, pi_dim]` (a window under memory).
    pub pi: Tensor<B, 2>,
    /// F's (s, a) input at s' without the newest action `[N, sa_dim − act]`.
    pub sa_prefix: Tensor<B, 2>,
}

impl<B: Backend> NextRows<B> {
    /// One upload per field. `(od, ad)` are the data's widths.
    pub fn upload(
        batch: &StepInputs,
        inputs: Inputs,
        (od, ad): (usize, usize),
        dev: &B::Device,
    ) -> Self {
        let n = batch.discount.len();
        let (sd, pd) = (inputs.sa_dim(od, ad), inputs.pi_dim(od, ad));
        NextRows {
            obs: tensor2(&batch.next_obs, n, od, dev),
            pi: tensor2(&batch.next_pi, n, pd, dev),
            sa_prefix: tensor2(&batch.next_sa_prefix, n, sd - ad, dev),
        }
    }
}

/// The actor loss (algorithms §2.6): `-mean_i min_k F_k(s'_i, a_i, z_i) · z_i` with `a_i` the smoothed action on the
/// next observation (bfms-with-memory trains the actor on s'). HILP's actor loss is the same with ψ as F
/// (algorithms §4.6). `next` holds the batch's next-state rows, already on the device; `act_dim` is the data's.
#[allow(clippy::too_many_arguments)]
pub fn actor_loss<B: AutodiffBackend>(
    f: &ForwardMap<B>,
    actor: &Actor<B>,
    act_dim: usize,
    batch: &StepInputs,
    next: &NextRows<B::InnerBackend>,
    noise: &StepNoise,
    z: Tensor<B, 2>,
    clip: f64,
) -> Tensor<B, 1> {
    let (n, dev) = (batch.discount.len(), &z.device());
    let next_obs = Tensor::<B, 2>::from_inner(next.obs.clone()); // [N, obs]
    let next_pi = Tensor::<B, 2>::from_inner(next.pi.clone()); // [N, pi_dim]
    let prefix = Tensor::<B, 2>::from_inner(next.sa_prefix.clone()); // [N, sa_dim - act]
    let z = z.detach();
    let next_t = batch.next_t();
    let a = actor.noisy(
        Windows::at(next_pi, at(&next_t)),
        next_obs.clone(),
        z.clone(),
        tensor2(&noise.actor_noise, n, act_dim, dev),
        clip,
    ); // [N, act]
    let sa = Tensor::cat(vec![prefix, a], 1); // [N, sa_dim]
    let (f1, f2) = f.forward(Windows::at(sa, at(&next_t)), next_obs, z.clone()); // [N, d] each
    let q = (f1 * z.clone()).sum_dim(1).min_pair((f2 * z).sum_dim(1)); // [N, 1]
    q.mean().neg()
}
