//! Collecting reward-free datasets in the simulator, episodes in parallel, deterministic under a seed.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{DataError, Dataset, DatasetMeta};
use crate::env::{Domain, Dynamics, EPISODE_STEPS, Env, Environment, Task, mujoco_version};
use crate::rollout::episode_seeds;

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

fn random_episode(
    domain: Domain,
    seed: u64,
    e: usize,
    dynamics: Dynamics,
) -> Result<Episode, DataError> {
    let (reset_seed, _, policy_seed) = episode_seeds(seed, e);
    let mut env = Env::new(Task { domain, index: 0 }, reset_seed, dynamics)?;
    let mut policy = StdRng::seed_from_u64(policy_seed);
    let rows = EPISODE_STEPS + 1;
    let (od, ad) = (domain.obs_dim(), domain.act_dim());
    let mut ep = Episode {
        obs: vec![0.0; rows * od],
        actions: vec![0.0; rows * ad], // row 0: the dummy zero action
        physics: Vec::with_capacity(rows * domain.state_dim()),
    };
    env.reset(&mut ep.obs[..od])?;
    env.simulator().physics().write_state(&mut ep.physics);
    for t in 1..rows {
        let a = &mut ep.actions[t * ad..(t + 1) * ad];
        a.iter_mut()
            .for_each(|x| *x = policy.random_range(-1.0..=1.0));
        env.step(a, &mut ep.obs[t * od..(t + 1) * od])?;
        env.simulator().physics().write_state(&mut ep.physics);
    }
    Ok(ep)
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
    let eps: Vec<Episode> = (0..episodes)
        .into_par_iter()
        .map(|e| {
            let r = random_episode(domain, seed, e, dynamics);
            on_episode();
            r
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
