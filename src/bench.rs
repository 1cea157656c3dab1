//! Throughput benchmarks of the hot paths, run by `fbm bench` (single thread, one process, one run).

use std::time::Instant;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::env::{Domain, Dynamics, EPISODE_STEPS, Env, EnvError, Environment, Simulator, Task};

#[derive(Debug, Serialize)]
pub struct EnvBench {
    pub domain: String,
    /// Control steps per second of raw physics: `n_sub_steps` plain `mj_step` calls, random ctrl.
    pub raw_physics_steps_per_s: f64,
    /// Control steps per second of raw physics with dm_control's legacy call order (`mj_step2`,
    /// `mj_step × (n-1)`, `mj_step1`), the sequence `Env::step` runs; the floor of an exact env step.
    pub raw_legacy_steps_per_s: f64,
    /// Control steps per second of `Env::step` (action mapping, legacy step, observation, reward).
    pub env_steps_per_s: f64,
    /// `raw_legacy / env - 1`: the time fbm adds on top of the physics it must run.
    pub overhead: f64,
}

fn random_actions(n: usize, dim: usize, seed: u64) -> Vec<f32> {
    let mut r = StdRng::seed_from_u64(seed);
    (0..n * dim)
        .map(|_| r.random_range(-1.0f32..=1.0))
        .collect()
}

/// Times `steps` control steps of raw physics and of the full env step on the same trajectory (same resets,
/// same actions, same ctrl), interleaved in rounds so that machine noise hits both alike; the best round of
/// each is kept.
pub fn env_steps(domain: Domain, steps: usize, rounds: usize) -> Result<EnvBench, EnvError> {
    let task = Task { domain, index: 0 };
    let dim = domain.act_dim();
    let actions = random_actions(EPISODE_STEPS, dim, 7);
    let mut raw = Simulator::new(domain, Dynamics::default())?;
    let mut obs = vec![0.0f32; domain.obs_dim()];
    let (mut best_raw, mut best_legacy, mut best_env) =
        (f64::INFINITY, f64::INFINITY, f64::INFINITY);
    let reset_seed = 0;
    for _ in 0..rounds {
        // raw physics: ctrl written, then `n_sub_steps` plain mj_step calls (or the legacy sequence), with the
        // env's reset stream
        for legacy in [false, true] {
            let mut resets = StdRng::seed_from_u64(reset_seed);
            raw.reset(&mut resets)?;
            let t = Instant::now();
            for s in 0..steps {
                raw.set_ctrl(&actions[(s % EPISODE_STEPS) * dim..][..dim])?;
                if legacy {
                    raw.physics_mut().legacy_step(domain.n_sub_steps());
                } else {
                    raw.physics_mut().mj_step(domain.n_sub_steps());
                }
                if s % EPISODE_STEPS == EPISODE_STEPS - 1 {
                    raw.reset(&mut resets)?;
                }
            }
            let best = if legacy {
                &mut best_legacy
            } else {
                &mut best_raw
            };
            *best = best.min(t.elapsed().as_secs_f64());
        }
        // the full env step: legacy stepping, observation, reward
        let mut env = Env::new(task, reset_seed, Dynamics::default())?;
        env.reset(&mut obs)?;
        let t = Instant::now();
        let mut acc = 0.0;
        for s in 0..steps {
            let info = env.step(&actions[(s % EPISODE_STEPS) * dim..][..dim], &mut obs)?;
            acc += info.reward + obs[0] as f64;
            if info.last {
                env.reset(&mut obs)?;
            }
        }
        std::hint::black_box(acc);
        best_env = best_env.min(t.elapsed().as_secs_f64());
    }
    let raw_rate = steps as f64 / best_raw;
    let env_rate = steps as f64 / best_env;
    let legacy_rate = steps as f64 / best_legacy;
    Ok(EnvBench {
        domain: domain.name().into(),
        raw_physics_steps_per_s: raw_rate,
        raw_legacy_steps_per_s: legacy_rate,
        env_steps_per_s: env_rate,
        overhead: legacy_rate / env_rate - 1.0,
    })
}
