//! Rolling policies out in the environments: whole episodes, several in parallel, each with its own seeds.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;

use crate::env::{Dynamics, EPISODE_STEPS, Env, EnvError, Environment, Occluded, Occlusion, Task};

/// Per-episode returns of every task of the domain (relabelled online from the same trajectory) and of the
/// task the episode was run for.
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

/// Runs `episodes` episodes of a uniform random policy on `task` in parallel, with progress ticks after each.
pub fn random_policy_returns(
    task: Task,
    episodes: usize,
    seed: u64,
    occlusion: Occlusion,
    dynamics: Dynamics,
    on_episode: &(dyn Fn() + Sync),
) -> Result<Vec<EpisodeReturns>, EnvError> {
    (0..episodes)
        .into_par_iter()
        .map(|episode| {
            let (reset_seed, occlusion_seed, policy_seed) = episode_seeds(seed, episode);
            let mut env = Occluded::new(
                Env::new(task, reset_seed, dynamics)?,
                occlusion,
                occlusion_seed,
            );
            let mut policy = StdRng::seed_from_u64(policy_seed);
            let mut obs = vec![0.0f32; env.obs_dim()];
            let mut action = vec![0.0f32; env.act_dim()];
            let n_tasks = task.domain.task_names().len();
            let mut per_task = vec![0.0; n_tasks];
            env.reset(&mut obs)?;
            for _ in 0..EPISODE_STEPS {
                action
                    .iter_mut()
                    .for_each(|a| *a = policy.random_range(-1.0..=1.0));
                let info = env.step(&action, &mut obs)?;
                let sim = env.simulator();
                for (i, r) in per_task.iter_mut().enumerate() {
                    *r += sim.reward(i);
                }
                if info.last {
                    break;
                }
            }
            on_episode();
            Ok(EpisodeReturns { episode, per_task })
        })
        .collect()
}
