//! `fbm rollout` and `fbm env`.

use std::path::PathBuf;

use anyhow::Result;
use clap::Subcommand;

use fbm::env::{Domain, Dynamics, Occlusion, Task, mujoco_version};
use fbm::report::stats::{iqm, mean};

use super::progress;

#[derive(clap::Args, Debug)]
pub(crate) struct RolloutArgs {
    /// Domain to roll out: walker, cheetah or quadruped.
    #[arg(long, default_value = "walker")]
    domain: Domain,
    /// Number of 1000-step episodes (run in parallel over the available cores).
    #[arg(long, value_parser = super::positive, default_value_t = 10)]
    episodes: usize,
    /// Seed of the reset, occlusion and policy streams.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Observation occlusion: none, noisy[:std] (default std 0.2) or flickering[:p] (default p 0.2).
    #[arg(long, default_value = "none")]
    occlusion: Occlusion,
    /// Changed dynamics: `mass=K,damping=K[,set_const=false]` or a bare K for both.
    #[arg(long, default_value = "1.0")]
    dynamics: Dynamics,
    /// Print the table as JSON on stdout instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Subcommand, Debug)]
pub(crate) enum EnvCommand {
    /// Impose a physics state, apply normalised actions, print observation, physics and every task's reward per
    /// step. Input: `{"domain": "walker", "physics": [..], "actions": [[..], ..]}`.
    Replay {
        /// JSON input file.
        #[arg(long)]
        input: PathBuf,
    },
    /// Relabel stored physics states with every task's reward and the observation there. Input:
    /// `{"domain": "quadruped", "states": [[..], ..]}`.
    Relabel {
        /// JSON input file.
        #[arg(long)]
        input: PathBuf,
    },
    /// List the registered tasks with their dimensions and the linked MuJoCo version.
    Tasks,
}

pub(crate) fn rollout(a: RolloutArgs) -> Result<()> {
    anyhow::ensure!(a.episodes > 0, "--episodes must be at least 1");
    let task = Task {
        domain: a.domain,
        index: 0,
    };
    let bar = progress(a.episodes as u64, &format!("{} random policy", a.domain));
    let episodes = fbm::rollout::random_policy_returns(
        task,
        a.episodes,
        a.seed,
        a.occlusion,
        a.dynamics,
        &|| bar.inc(1),
    )?;
    bar.finish_and_clear();
    let rows: Vec<(String, f64, f64)> = a
        .domain
        .tasks()
        .map(|t| {
            let r: Vec<f64> = episodes.iter().map(|e| e.per_task[t.index]).collect();
            (t.name(), mean(&r), iqm(&r))
        })
        .collect();
    if a.json {
        let v: Vec<_> = rows
            .iter()
            .map(|(t, m, i)| serde_json::json!({"task": t, "mean": m, "iqm": i}))
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({"episodes": a.episodes, "returns": v})
            )?
        );
    } else {
        println!(
            "random policy, {} episodes, occlusion {}, {}",
            a.episodes, a.occlusion, a.dynamics
        );
        println!("{:<26} {:>10} {:>10}", "task", "mean", "IQM");
        for (t, m, i) in rows {
            println!("{t:<26} {m:>10.2} {i:>10.2}");
        }
    }
    Ok(())
}

pub(crate) fn env_command(c: EnvCommand) -> Result<()> {
    match c {
        EnvCommand::Replay { input } => {
            println!("{}", serde_json::to_string(&fbm::inspect::replay(&input)?)?)
        }
        EnvCommand::Relabel { input } => println!(
            "{}",
            serde_json::to_string(&fbm::inspect::relabel(&input)?)?
        ),
        EnvCommand::Tasks => {
            println!("MuJoCo {}", mujoco_version());
            println!(
                "{:<26} {:>4} {:>4} {:>6} {:>6}",
                "task", "obs", "act", "state", "substeps"
            );
            for t in Task::all() {
                let d = t.domain;
                println!(
                    "{:<26} {:>4} {:>4} {:>6} {:>6}",
                    t.name(),
                    d.obs_dim(),
                    d.act_dim(),
                    d.state_dim(),
                    d.n_sub_steps()
                );
            }
        }
    }
    Ok(())
}
