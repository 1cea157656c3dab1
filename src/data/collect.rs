//! Collecting reward-free datasets in the simulator through the rollout runner (whole episodes in parallel),
//! deterministic under a seed and free of the thread count.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{DataError, Dataset, DatasetMeta};
use crate::env::{Domain, Dynamics, EPISODE_STEPS, Env, Environment, Task, mujoco_version};
use crate::rollout::{RandomPolicy, episode_seeds};

/// The behaviour policy that collects the data.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Collector {
    /// Uniform random actions in [-1, 1].
    Random,
    /// RND on DDPG (URLB defaults, spec §9): arrives with the agents, which it needs.
    Rnd,
}

impl std::str::FromStr for Collector {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "random" => Ok(Collector::Random),
            "rnd" => Ok(Collector::Rnd),
            _ => Err(format!("unknown collector '{s}': expected random or rnd")),
        }
    }
}

impl Collector {
    pub fn name(self) -> &'static str {
        match self {
            Collector::Random => "random",
            Collector::Rnd => "rnd",
        }
    }
}

struct Episode {
    obs: Vec<f32>,
    actions: Vec<f32>,
    physics: Vec<f64>,
}

/// Random-policy episodes `group` (indices), run in lockstep by the rollout runner and recorded row by row:
/// row 0 the reset (with the dummy zero action), row t the action taken at o_{t-1} and what followed.
fn random_episodes(
    domain: Domain,
    seed: u64,
    group: &[usize],
    dynamics: Dynamics,
) -> Result<Vec<Episode>, DataError> {
    // building a simulator parses the model: in parallel too
    let mut envs = group
        .par_iter()
        .map(|&e| {
            Env::new(
                Task { domain, index: 0 },
                episode_seeds(seed, e).0,
                dynamics,
            )
        })
        .collect::<Result<Vec<_>, _>>()?;
    let policy_seeds = group.iter().map(|&e| episode_seeds(seed, e).2);
    let rows = EPISODE_STEPS + 1;
    let (od, ad) = (domain.obs_dim(), domain.act_dim());
    let mut eps: Vec<Episode> = group
        .iter()
        .map(|_| Episode {
            obs: Vec::with_capacity(rows * od),
            actions: vec![0.0; ad], // row 0: the dummy zero action
            physics: Vec::with_capacity(rows * domain.state_dim()),
        })
        .collect();
    let mut policy = RandomPolicy::new(policy_seeds, ad);
    let record = |eps: &mut Vec<Episode>, envs: &[Env], obs: &[f32]| {
        for ((ep, env), o) in eps.iter_mut().zip(envs).zip(obs.chunks_exact(od)) {
            ep.obs.extend_from_slice(o);
            env.simulator().physics().write_state(&mut ep.physics);
        }
    };
    let eps_cell = std::cell::RefCell::new(&mut eps);
    crate::rollout::run(
        &mut envs,
        &mut policy,
        |envs, obs| record(&mut eps_cell.borrow_mut(), envs, obs),
        |s| {
            let mut eps = eps_cell.borrow_mut();
            for (ep, a) in eps.iter_mut().zip(s.actions.chunks_exact(ad)) {
                ep.actions.extend_from_slice(a);
            }
            record(&mut eps, s.envs, s.obs);
        },
    )?;
    Ok(eps)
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
            "the RND collector needs the network stack and arrives with the agents issue; use --agent random",
        ));
    }
    // a random policy gains nothing from lockstep: whole episodes in parallel keep each simulator's data in
    // its core's cache (lockstep groups of 64 measured 25-35% slower)
    let eps: Vec<Episode> = (0..episodes)
        .into_par_iter()
        .map(|e| {
            let ep = random_episodes(domain, seed, &[e], dynamics).map(|mut v| v.remove(0));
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
