//! Running policies in environments: the one rollout runner behind collection, zero-shot evaluation and
//! `fbm rollout`. Episodes run in lockstep, so that a network policy serves all of them with one forward pass
//! per step, and every environment steps in parallel; each episode draws from its own seeds.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;

use crate::env::{
    Dynamics, EPISODE_STEPS, Env, EnvError, Environment, Occluded, Occlusion, StepInfo, Task,
};

/// A policy over a batch of episodes stepped together; it keeps what it needs of their past (nothing for a
/// random or memory-free policy, a sliding window or a recurrent state for others).
pub trait Policy {
    /// Forget the past: the next [`Policy::act`] sees the first observations of new episodes.
    fn reset(&mut self);
    /// Actions `[n · act]` in [-1, 1] for the current observations `[n · obs]`, remembering both.
    fn act(&mut self, obs: &[f32]) -> Vec<f32>;
}

/// Uniform random actions in [-1, 1], each episode from its own stream.
pub struct RandomPolicy {
    rngs: Vec<StdRng>,
    act_dim: usize,
}

impl RandomPolicy {
    pub fn new(seeds: impl IntoIterator<Item = u64>, act_dim: usize) -> Self {
        RandomPolicy {
            rngs: seeds.into_iter().map(StdRng::seed_from_u64).collect(),
            act_dim,
        }
    }
}

impl Policy for RandomPolicy {
    fn reset(&mut self) {}
    fn act(&mut self, _obs: &[f32]) -> Vec<f32> {
        let mut a = vec![0.0f32; self.rngs.len() * self.act_dim];
        for (rng, row) in self.rngs.iter_mut().zip(a.chunks_exact_mut(self.act_dim)) {
            row.iter_mut()
                .for_each(|x| *x = rng.random_range(-1.0..=1.0));
        }
        a
    }
}

/// What the runner shows an observer after every step `t` (1-based) of every episode: the environments, the
/// actions just taken, the observations they led to, and the step results.
pub struct Step<'a, E> {
    pub t: usize,
    pub envs: &'a [E],
    pub actions: &'a [f32],
    pub obs: &'a [f32],
    pub info: &'a [StepInfo],
}

/// Something that watches a rollout besides the scoring (a frame recorder, a state logger): it sees the
/// environments and first observations after the reset, then every step.
pub trait Watcher<E> {
    fn first(&mut self, _envs: &[E], _obs: &[f32]) {}
    fn step(&mut self, _step: &Step<E>) {}
}

/// Resets `envs`, then steps them in lockstep with `policy` for a whole episode (1000 steps); `first` sees
/// the environments and first observations after the reset, `observe` each step. Returns every episode's
/// task return.
pub fn run<E: Environment + Send>(
    envs: &mut [E],
    policy: &mut dyn Policy,
    mut first: impl FnMut(&[E], &[f32]),
    mut observe: impl FnMut(Step<E>),
) -> Result<Vec<f64>, EnvError> {
    let n = envs.len();
    let Some(e0) = envs.first() else {
        return Ok(Vec::new());
    };
    let (od, ad) = (e0.obs_dim(), e0.act_dim());
    let mut obs = vec![0.0f32; n * od];
    envs.par_iter_mut()
        .zip(obs.par_chunks_mut(od))
        .try_for_each(|(env, o)| env.reset(o))?;
    first(envs, &obs);
    policy.reset();
    let mut returns = vec![0.0f64; n];
    let mut info = vec![StepInfo::default(); n];
    for t in 1..=EPISODE_STEPS {
        let actions = policy.act(&obs); // [n · act]
        assert_eq!(
            actions.len(),
            n * ad,
            "the policy returned actions of the wrong size"
        );
        let step = |(((env, o), a), i): (((&mut E, &mut [f32]), &[f32]), &mut StepInfo)| {
            *i = env.step(a, o)?;
            Ok::<(), EnvError>(())
        };
        if n == 1 {
            // one episode (callers that parallelise over episodes): no fork-join per step
            step((((&mut envs[0], &mut obs[..]), &actions[..]), &mut info[0]))?;
        } else {
            envs.par_iter_mut()
                .zip(obs.par_chunks_mut(od))
                .zip(actions.par_chunks(ad))
                .zip(info.par_iter_mut())
                .try_for_each(step)?;
        }
        for (r, i) in returns.iter_mut().zip(&info) {
            *r += i.reward;
        }
        observe(Step {
            t,
            envs,
            actions: &actions,
            obs: &obs,
            info: &info,
        });
        if info.iter().all(|i| i.last) {
            break;
        }
    }
    Ok(returns)
}

/// Per-episode returns of every task of the domain (relabelled online from the same trajectory).
#[derive(Clone, Debug)]
pub struct EpisodeReturns {
    pub episode: usize,
    /// One return per task of the domain, in registry order.
    pub per_task: Vec<f64>,
}

/// Derives independent seeds for the reset stream, the occlusion and the policy of one episode.
pub fn episode_seeds(seed: u64, episode: usize) -> (u64, u64, u64) {
    let mut r = StdRng::seed_from_u64(seed ^ (episode as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    (r.random(), r.random(), r.random())
}

/// Runs `episodes` episodes of a uniform random policy on `task`, with a progress tick after each.
pub fn random_policy_returns(
    task: Task,
    episodes: usize,
    seed: u64,
    occlusion: Occlusion,
    dynamics: Dynamics,
    on_episode: &(dyn Fn() + Sync),
) -> Result<Vec<EpisodeReturns>, EnvError> {
    let n_tasks = task.domain.task_names().len();
    // a random policy gains nothing from lockstep: whole episodes in parallel keep each simulator's data in
    // its core's cache
    (0..episodes)
        .into_par_iter()
        .map(|episode| {
            let (reset_seed, occlusion_seed, policy_seed) = episode_seeds(seed, episode);
            let env = Occluded::new(
                Env::new(task, reset_seed, dynamics)?,
                occlusion,
                occlusion_seed,
            );
            let mut policy = RandomPolicy::new([policy_seed], task.domain.act_dim());
            let mut per_task = vec![0.0; n_tasks];
            run(
                &mut [env],
                &mut policy,
                |_, _| {},
                |s| {
                    let sim = s.envs[0].simulator();
                    for (i, x) in per_task.iter_mut().enumerate() {
                        *x += sim.reward(i);
                    }
                },
            )?;
            on_episode();
            Ok(EpisodeReturns { episode, per_task })
        })
        .collect()
}
