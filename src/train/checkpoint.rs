//! Checkpoints: a directory holding the resolved config, the weights (model and targets), both optimiser
//! states and `state.json` (step, method, dimensions, Burn version). Random streams are derived from
//! `(seed, step)`, so no RNG state needs storing for an exact resume.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::Optimizer;
use burn::record::{FullPrecisionSettings, NamedMpkFileRecorder, Recorder};
use burn::tensor::backend::AutodiffBackend;
use serde::{Deserialize, Serialize};

use super::config::TrainConfig;
use crate::agents::fb::{FbAgent, FbModel};
use crate::agents::nets::{BackwardMap, ForwardMap};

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

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {msg}")]
    Invalid { path: PathBuf, msg: String },
}

fn invalid(path: &Path, msg: impl Into<String>) -> CheckpointError {
    CheckpointError::Invalid {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

fn recorder() -> NamedMpkFileRecorder<FullPrecisionSettings> {
    NamedMpkFileRecorder::new()
}

/// Writes a checkpoint into `dir` (through `dir.partial`, renamed at the end).
pub fn save<B: AutodiffBackend>(
    agent: &FbAgent<B>,
    cfg: &TrainConfig,
    step: u64,
    dir: &Path,
) -> Result<(), CheckpointError> {
    let tmp = dir.with_extension("partial");
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| invalid(&tmp, e.to_string()))?;
    let err = |e: burn::record::RecorderError| invalid(&tmp, format!("cannot write weights: {e}"));
    agent
        .model
        .clone()
        .save_file(tmp.join("model"), &recorder())
        .map_err(err)?;
    agent
        .f_target
        .clone()
        .save_file(tmp.join("f_target"), &recorder())
        .map_err(err)?;
    agent
        .b_target
        .clone()
        .save_file(tmp.join("b_target"), &recorder())
        .map_err(err)?;
    Recorder::<B>::record(
        &recorder(),
        agent.fb_optim.to_record(),
        tmp.join("fb_optim"),
    )
    .map_err(err)?;
    Recorder::<B>::record(
        &recorder(),
        agent.actor_optim.to_record(),
        tmp.join("actor_optim"),
    )
    .map_err(err)?;
    let state = CheckpointState {
        step,
        method: cfg.run.method.name().into(),
        burn: BURN_VERSION.into(),
        obs_dim: agent.obs_dim,
        act_dim: agent.act_dim,
        goal_dim: agent.goal_dim,
        format: 1,
    };
    std::fs::write(
        tmp.join("state.json"),
        serde_json::to_string_pretty(&state).unwrap(),
    )
    .map_err(|e| invalid(&tmp, e.to_string()))?;
    std::fs::write(tmp.join("config.toml"), cfg.to_toml())
        .map_err(|e| invalid(&tmp, e.to_string()))?;
    let _ = std::fs::remove_dir_all(dir);
    std::fs::rename(&tmp, dir).map_err(|e| invalid(dir, e.to_string()))
}

/// Finds the checkpoint directory: `DIR` itself, or `DIR/checkpoints/latest` for a run directory.
pub fn resolve(dir: &Path) -> Result<PathBuf, CheckpointError> {
    for c in [dir.to_path_buf(), dir.join("checkpoints/latest")] {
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
    if !["fb", "mdp", "fb_stack"].contains(&state.method.as_str()) {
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

/// Loads the inference model alone.
pub fn load_model<B: burn::prelude::Backend>(
    dir: &Path,
    device: &B::Device,
) -> Result<(FbModel<B>, CheckpointState, TrainConfig), CheckpointError> {
    let (state, cfg) = read_state(dir)?;
    let model = FbModel::<B>::with_inputs(state.obs_dim, state.act_dim, state.goal_dim, &cfg.agent.archi, cfg.inputs(), device)
        .load_file(dir.join("model"), &recorder(), device)
        .map_err(|e| invalid(&dir.join("model.mpk"), format!("cannot load the weights ({e}): the checkpoint is corrupt or of another architecture")))?;
    Ok((model, state, cfg))
}

/// Loads a whole training agent (weights, targets, optimiser states).
pub fn load_agent<B: AutodiffBackend>(
    dir: &Path,
    device: &B::Device,
) -> Result<(FbAgent<B>, CheckpointState, TrainConfig), CheckpointError> {
    let (model, state, cfg) = load_model::<B>(dir, device)?;
    let err = |what: &str, e: burn::record::RecorderError| {
        invalid(&dir.join(what), format!("cannot load ({e})"))
    };
    let a = &cfg.agent.archi;
    let f_target =
        ForwardMap::<B::InnerBackend>::new(state.obs_dim, state.act_dim, a, cfg.inputs(), device)
            .load_file(dir.join("f_target"), &recorder(), device)
            .map_err(|e| err("f_target.mpk", e))?;
    let b_target =
        BackwardMap::<B::InnerBackend>::new(state.goal_dim, state.act_dim, a, cfg.inputs(), device)
            .load_file(dir.join("b_target"), &recorder(), device)
            .map_err(|e| err("b_target.mpk", e))?;
    let mut agent = FbAgent::assemble(
        cfg.agent,
        model,
        f_target,
        b_target,
        state.obs_dim,
        state.act_dim,
        state.goal_dim,
        device,
    );
    let fb = Recorder::<B>::load(&recorder(), dir.join("fb_optim"), device)
        .map_err(|e| err("fb_optim.mpk", e))?;
    let actor = Recorder::<B>::load(&recorder(), dir.join("actor_optim"), device)
        .map_err(|e| err("actor_optim.mpk", e))?;
    agent.fb_optim = agent.fb_optim.load_record(fb);
    agent.actor_optim = agent.actor_optim.load_record(actor);
    Ok((agent, state, cfg))
}
