//! Random collection (`fbm collect --domain D --episodes N`): uniform random actions through the rollout
//! runner (whole episodes in parallel), deterministic under a seed and free of the thread count; and
//! [`StateLog`], the visited physics states of any rollout in the dataset layout (`fbm prompt --states-out`).

use super::Collector;
use crate::data::{DataError, Dataset, DatasetMeta};
use crate::env::{Domain, Dynamics, EPISODE_STEPS, Env, Environment, Task, mujoco_version};
use crate::rollout::{RandomPolicy, episode_seeds};
use rayon::prelude::*;

struct Episode {
    obs: Vec<f32>,
    actions: Vec<f32>,
    physics: Vec<f64>,
}

/// Random-policy episode `e`, run by the rollout runner and recorded row by row: row 0 the reset (with the
/// dummy zero action), row t the action taken at o_{t-1} and what followed.
fn random_episode(
    domain: Domain,
    seed: u64,
    e: usize,
    dynamics: Dynamics,
) -> Result<Episode, DataError> {
    let (reset_seed, _, policy_seed) = episode_seeds(seed, e);
    let env = Env::new(Task { domain, index: 0 }, reset_seed, dynamics)?;
    let rows = EPISODE_STEPS + 1;
    let (od, ad) = (domain.obs_dim(), domain.act_dim());
    let ep = std::cell::RefCell::new(Episode {
        obs: Vec::with_capacity(rows * od),
        actions: vec![0.0; ad], // row 0: the dummy zero action
        physics: Vec::with_capacity(rows * domain.state_dim()),
    });
    let record = |ep: &mut Episode, env: &Env, obs: &[f32]| {
        ep.obs.extend_from_slice(obs);
        env.simulator().physics().write_state(&mut ep.physics);
    };
    let mut policy = RandomPolicy::new([policy_seed], ad);
    crate::rollout::run(
        &mut [env],
        &mut policy,
        |envs, obs| record(&mut ep.borrow_mut(), &envs[0], obs),
        |s| {
            let mut ep = ep.borrow_mut();
            ep.actions.extend_from_slice(s.actions);
            record(&mut ep, &s.envs[0], s.obs);
        },
    )?;
    Ok(ep.into_inner())
}

/// Collects `episodes` episodes of 1000 steps. Episode `e` draws from seeds derived from `(seed, e)`, so the
/// result does not depend on the thread count. `on_episode` ticks after each episode.
pub fn collect(
    domain: Domain,
    collector: Collector,
    episodes: usize,
    seed: u64,
    dynamics: Dynamics,
    on_episode: &(dyn Fn() + Sync),
) -> Result<Dataset, DataError> {
    if collector == Collector::Rnd {
        return Err(DataError::invalid(
            "--agent rnd",
            "this function collects random data; RND collection is `collect::rnd::collect_rnd` (`fbm collect --agent rnd`)",
        ));
    }
    // a random policy gains nothing from lockstep: whole episodes in parallel keep each simulator's data in
    // its core's cache (lockstep groups of 64 measured 25-35% slower)
    let eps: Vec<Episode> = (0..episodes)
        .into_par_iter()
        .map(|e| {
            let ep = random_episode(domain, seed, e, dynamics);
            on_episode();
            ep
        })
        .collect::<Result<_, _>>()?;
    let meta = DatasetMeta::new(
        domain,
        collector.name(),
        Some(seed),
        dynamics,
        mujoco_version(),
    );
    let mut ds = Dataset::new(meta);
    for e in &eps {
        ds.push_episode(&e.obs, &e.actions, &e.physics);
    }
    Ok(ds)
}

/// A rollout's visited states in the dataset layout (`fbm prompt --states-out`): per episode, row 0 the reset
/// with the dummy zero action, row t the action taken and the true observation and physics state that
/// followed (as collection records them; the occluded observations the agent saw are not stored).
pub struct StateLog {
    episodes: Vec<Episode>,
}

impl StateLog {
    pub fn new() -> StateLog {
        StateLog {
            episodes: Vec::new(),
        }
    }

    fn record(ep: &mut Episode, sim: &crate::env::Simulator) {
        ep.obs.extend_from_slice(&sim.observation());
        sim.physics().write_state(&mut ep.physics);
    }

    /// The recorded episodes as a dataset of `domain` (collector `prompt`).
    pub fn into_dataset(self, domain: Domain, seed: u64, dynamics: Dynamics) -> Dataset {
        let meta = DatasetMeta::new(domain, "prompt", Some(seed), dynamics, mujoco_version());
        let mut ds = Dataset::new(meta);
        for e in &self.episodes {
            ds.push_episode(&e.obs, &e.actions, &e.physics);
        }
        ds
    }
}

impl Default for StateLog {
    fn default() -> Self {
        StateLog::new()
    }
}

impl<E: crate::env::Environment> crate::rollout::Watcher<E> for StateLog {
    fn first(&mut self, envs: &[E], _obs: &[f32]) {
        self.episodes = envs
            .iter()
            .map(|env| {
                let sim = env.simulator();
                let mut ep = Episode {
                    obs: Vec::new(),
                    actions: vec![0.0; sim.domain().act_dim()],
                    physics: Vec::new(),
                };
                StateLog::record(&mut ep, sim);
                ep
            })
            .collect();
    }
    fn step(&mut self, s: &crate::rollout::Step<E>) {
        let ad = s.actions.len() / s.envs.len().max(1);
        for (i, (ep, env)) in self.episodes.iter_mut().zip(s.envs).enumerate() {
            ep.actions
                .extend_from_slice(&s.actions[i * ad..(i + 1) * ad]);
            StateLog::record(ep, env.simulator());
        }
    }
}
