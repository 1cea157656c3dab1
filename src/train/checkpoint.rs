//! Checkpoints: a directory holding the resolved config, `state.json` (step, method, dimensions, Burn
//! version) and whatever the agent writes of itself (`Agent::save`: weights, targets, optimiser states).
//! Random streams are derived from `(seed, step)`, so no RNG state needs storing for an exact resume.
//!
//! A checkpoint replaces the previous one atomically (`atomic::replace_dir`): until the new directory is
//! complete the old one stays, as `latest` or `latest.previous`, and [`resolve`] finds whichever is there.

use std::path::{Path, PathBuf};

use burn::prelude::Backend;
use burn::tensor::backend::AutodiffBackend;
use serde::{Deserialize, Serialize};

use super::config::TrainConfig;
use crate::agents::{Agent, AgentError, Dims, Engine, Method, ZeroShot};

pub const BURN_VERSION: &str = "0.21.0";

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointState {
    pub step: u64,
    pub method: String,
    pub burn: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub goal_dim: usize,
    pub format: u32,
}

impl CheckpointState {
    pub fn dims(&self) -> Dims {
        Dims {
            obs: self.obs_dim,
            act: self.act_dim,
            goal: self.goal_dim,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {msg}")]
    Invalid { path: PathBuf, msg: String },
    #[error(transparent)]
    Agent(#[from] AgentError),
}

fn invalid(path: &Path, msg: impl Into<String>) -> CheckpointError {
    CheckpointError::Invalid {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

/// Writes a checkpoint of `agent` at `step` into `dir`, replacing any there atomically.
pub fn save(
    agent: &mut dyn Agent,
    cfg: &TrainConfig,
    dims: Dims,
    step: u64,
    dir: &Path,
) -> Result<(), CheckpointError> {
    crate::atomic::replace_dir(
        dir,
        |tmp| -> Result<(), CheckpointError> {
            agent.save(tmp)?;
            let state = CheckpointState {
                step,
                method: cfg.run.method.name().into(),
                burn: BURN_VERSION.into(),
                obs_dim: dims.obs,
                act_dim: dims.act,
                goal_dim: dims.goal,
                format: 1,
            };
            let write = |name: &str, text: String| {
                std::fs::write(tmp.join(name), text)
                    .map_err(|e| invalid(&tmp.join(name), e.to_string()))
            };
            write(
                "state.json",
                serde_json::to_string_pretty(&state).expect("serialises"),
            )?;
            write("config.toml", cfg.to_toml())
        },
        |p, e| invalid(p, e.to_string()),
    )
}

/// Finds the checkpoint directory: `DIR` itself, or `DIR/checkpoints/latest` for a run directory (or the
/// `.previous` copy that a checkpoint interrupted while replacing it left).
pub fn resolve(dir: &Path) -> Result<PathBuf, CheckpointError> {
    let latest = dir.join("checkpoints/latest");
    for c in [
        dir.to_path_buf(),
        crate::atomic::previous_dir(dir),
        latest.clone(),
        crate::atomic::previous_dir(&latest),
    ] {
        if c.join("state.json").is_file() {
            return Ok(c);
        }
    }
    Err(invalid(
        dir,
        "no checkpoint here (expected state.json, or checkpoints/latest/ of a run directory)",
    ))
}

/// Reads and checks `state.json` and `config.toml` of a checkpoint.
pub fn read_state(dir: &Path) -> Result<(CheckpointState, TrainConfig), CheckpointError> {
    let p = dir.join("state.json");
    let text = std::fs::read_to_string(&p).map_err(|e| invalid(&p, e.to_string()))?;
    let state: CheckpointState = serde_json::from_str(&text)
        .map_err(|e| invalid(&p, format!("corrupt checkpoint state: {e}")))?;
    if state.burn != BURN_VERSION {
        return Err(invalid(
            &p,
            format!(
                "written by Burn {}, this fbm uses Burn {BURN_VERSION}: retrain or use a matching fbm",
                state.burn
            ),
        ));
    }
    if state.method.parse::<Method>().is_err() {
        return Err(invalid(
            &p,
            format!(
                "a checkpoint of agent '{}', which this fbm cannot load",
                state.method
            ),
        ));
    }
    let c = dir.join("config.toml");
    let cfg = TrainConfig::load(&c, &[]).map_err(|e| invalid(&c, e.to_string()))?;
    Ok((state, cfg))
}

/// Loads the inference side alone.
pub fn load_zero_shot<B: Backend>(
    dir: &Path,
    device: &B::Device,
) -> Result<(Box<dyn ZeroShot>, CheckpointState, TrainConfig), CheckpointError> {
    let (state, cfg) = read_state(dir)?;
    let zs =
        crate::agents::load_zero_shot::<B>(cfg.run.method, &cfg.agent, state.dims(), dir, device)?;
    Ok((zs, state, cfg))
}

/// Loads a whole training agent (weights, targets, optimiser states) onto `engine`.
pub fn load_agent<B: AutodiffBackend>(
    dir: &Path,
    engine: Engine,
    device: &B::Device,
) -> Result<(Box<dyn Agent>, CheckpointState, TrainConfig), CheckpointError> {
    let (state, cfg) = read_state(dir)?;
    let agent = crate::agents::load_agent::<B>(
        cfg.run.method,
        &cfg.agent,
        state.dims(),
        engine,
        dir,
        device,
    )?;
    Ok((agent, state, cfg))
}
