//! Checkpoints: a directory holding the resolved config, `state.json` (step, method, dimensions, Burn
//! version) and whatever the agent writes of itself (`Agent::save`: weights, targets, optimiser states).
//! Random streams are derived from `(seed, step)`, so no RNG state needs storing for an exact resume.
//!
//! A checkpoint replaces the previous one atomically (`atomic::replace_dir`): until the new directory is
//! complete the old one stays, as `latest` or `latest.previous`, and [`resolve`] finds whichever is there.
//!
//! Integrity (format 2): `state.json`, written last, holds a manifest with the size and CRC32 of every other
//! file of the checkpoint and a CRC32 of its own fields. [`read_state`], which every loader goes through,
//! verifies both, so a damaged checkpoint is refused before any weight is read; a resume whose `latest` is
//! damaged falls back to the newest intact checkpoint of the run ([`resolve_intact`]). Format-1 checkpoints
//! (before manifests) still load, with a notice.

use std::path::{Path, PathBuf};

use burn::prelude::Backend;
use burn::tensor::backend::AutodiffBackend;
use serde::{Deserialize, Serialize};

use super::config::TrainConfig;
use crate::agents::{Agent, AgentError, Dims, Engine, Method, ZeroShot};

pub const BURN_VERSION: &str = "0.21.0";
/// `state.json` layout: 1 before manifests, 2 with them.
pub const FORMAT: u32 = 2;

/// One file of a checkpoint's manifest (its path relative to the checkpoint directory).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FileEntry {
    pub name: String,
    pub bytes: u64,
    pub crc32: u32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointState {
    pub step: u64,
    pub method: String,
    pub burn: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub goal_dim: usize,
    pub format: u32,
    /// Every other file of the checkpoint (format 2).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub files: Vec<FileEntry>,
    /// CRC32 of this state's compact JSON without this field (format 2).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state_crc32: Option<u32>,
}

impl CheckpointState {
    pub fn dims(&self) -> Dims {
        Dims {
            obs: self.obs_dim,
            act: self.act_dim,
            goal: self.goal_dim,
        }
    }

    /// This state with `state_crc32` set to match its fields (what [`save`] writes).
    pub fn sealed(mut self) -> Self {
        self.state_crc32 = Some(self.own_crc32());
        self
    }

    /// The CRC32 that `state_crc32` holds: over the compact JSON of every other field.
    fn own_crc32(&self) -> u32 {
        let mut bare = self.clone();
        bare.state_crc32 = None;
        crc32fast::hash(serde_json::to_string(&bare).expect("serialises").as_bytes())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {msg}")]
    Invalid { path: PathBuf, msg: String },
    /// Bytes of the checkpoint differ from what its manifest recorded (or the manifest itself is damaged).
    #[error(
        "{path}: damaged checkpoint ({msg}); it is not loaded: use an intact one (a run keeps checkpoints/step_N) or retrain"
    )]
    Damaged { path: PathBuf, msg: String },
    #[error(transparent)]
    Agent(#[from] AgentError),
}

fn damaged(dir: &Path, msg: impl Into<String>) -> CheckpointError {
    CheckpointError::Damaged {
        path: dir.to_path_buf(),
        msg: msg.into(),
    }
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
            let write = |name: &str, text: String| {
                std::fs::write(tmp.join(name), text)
                    .map_err(|e| invalid(&tmp.join(name), e.to_string()))
            };
            write("config.toml", cfg.to_toml())?;
            let state = CheckpointState {
                step,
                method: cfg.run.method.name().into(),
                burn: BURN_VERSION.into(),
                obs_dim: dims.obs,
                act_dim: dims.act,
                goal_dim: dims.goal,
                format: FORMAT,
                files: manifest(tmp)?,
                state_crc32: None,
            }
            .sealed();
            // last: a checkpoint without its state.json is not a checkpoint
            write(
                "state.json",
                serde_json::to_string_pretty(&state).expect("serialises"),
            )
        },
        |p, e| invalid(p, e.to_string()),
    )
}

/// The manifest of every file under `dir` (recursively; names relative, `/`-separated, sorted).
fn manifest(dir: &Path) -> Result<Vec<FileEntry>, CheckpointError> {
    fn walk(root: &Path, dir: &Path, out: &mut Vec<FileEntry>) -> Result<(), CheckpointError> {
        let entries = std::fs::read_dir(dir).map_err(|e| invalid(dir, e.to_string()))?;
        for e in entries {
            let path = e.map_err(|e| invalid(dir, e.to_string()))?.path();
            if path.is_dir() {
                walk(root, &path, out)?;
                continue;
            }
            let name = path.strip_prefix(root).expect("under root");
            let name = name
                .components()
                .map(|c| c.as_os_str().to_string_lossy())
                .collect::<Vec<_>>()
                .join("/");
            if name == "state.json" {
                continue;
            }
            let bytes = std::fs::read(&path).map_err(|e| invalid(&path, e.to_string()))?;
            out.push(FileEntry {
                name,
                bytes: bytes.len() as u64,
                crc32: crc32fast::hash(&bytes),
            });
        }
        Ok(())
    }
    let mut out = Vec::new();
    walk(dir, dir, &mut out)?;
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

/// Reads `state.json` and verifies the checkpoint against its manifest: the state's own checksum, then
/// every listed file's size and CRC32. A format-1 checkpoint (no manifest) passes with a notice.
pub fn verify(dir: &Path) -> Result<CheckpointState, CheckpointError> {
    let p = dir.join("state.json");
    let text = std::fs::read_to_string(&p).map_err(|e| match e.kind() {
        std::io::ErrorKind::InvalidData => damaged(dir, "state.json is not valid UTF-8"),
        _ => invalid(&p, e.to_string()),
    })?;
    let state: CheckpointState = serde_json::from_str(&text)
        .map_err(|e| damaged(dir, format!("state.json is unreadable ({e})")))?;
    match state.format {
        1 if state.files.is_empty() && state.state_crc32.is_none() => {
            eprintln!(
                "note: checkpoint {} has no manifest (written before fbm stored one), so damage to it cannot be detected",
                dir.display()
            );
            return Ok(state);
        }
        1 => {
            return Err(damaged(
                dir,
                "state.json says format 1 but holds a manifest",
            ));
        }
        FORMAT => {}
        f => {
            return Err(invalid(
                &p,
                format!("checkpoint format {f}, but this fbm reads formats 1 and {FORMAT}"),
            ));
        }
    }
    if state.state_crc32 != Some(state.own_crc32()) {
        return Err(damaged(dir, "state.json does not match its checksum"));
    }
    for f in &state.files {
        let path = dir.join(&f.name);
        let bytes = std::fs::read(&path)
            .map_err(|e| damaged(dir, format!("{} cannot be read ({e})", f.name)))?;
        if bytes.len() as u64 != f.bytes {
            return Err(damaged(
                dir,
                format!(
                    "{} is {} bytes, its manifest says {}",
                    f.name,
                    bytes.len(),
                    f.bytes
                ),
            ));
        }
        if crc32fast::hash(&bytes) != f.crc32 {
            return Err(damaged(
                dir,
                format!("{} does not match its checksum", f.name),
            ));
        }
    }
    Ok(state)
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

/// The checkpoint to resume a run from, with its state and config ([`read_state`]): [`resolve`]'s, when it
/// verifies; when it is damaged and `dir` is a run directory, the intact checkpoint of the run with the highest
/// step (`latest`, `step_N`, and their `.previous` copies), with a warning that names both.
pub fn resolve_intact(
    dir: &Path,
) -> Result<(PathBuf, CheckpointState, TrainConfig), CheckpointError> {
    let first = resolve(dir)?;
    let reason = match read_state(&first) {
        Ok((state, cfg)) => return Ok((first, state, cfg)),
        Err(CheckpointError::Damaged { msg, .. }) => msg,
        Err(e) => return Err(e),
    };
    let folder = dir.join("checkpoints");
    let mut best: Option<(PathBuf, CheckpointState, TrainConfig)> = None;
    for e in std::fs::read_dir(&folder).into_iter().flatten().flatten() {
        let c = e.path();
        if c == first || !c.join("state.json").is_file() {
            continue;
        }
        if let Ok((state, cfg)) = read_state(&c)
            && best.as_ref().is_none_or(|(_, s, _)| state.step > s.step)
        {
            best = Some((c, state, cfg));
        }
    }
    match best {
        Some((c, state, cfg)) => {
            eprintln!(
                "warning: {} is damaged ({reason}); resuming from {} (step {}), the newest intact checkpoint of the run",
                first.display(),
                c.display(),
                state.step
            );
            Ok((c, state, cfg))
        }
        None => Err(damaged(
            &first,
            format!(
                "{reason}, and no other checkpoint under {} is intact",
                folder.display()
            ),
        )),
    }
}

/// Verifies a checkpoint ([`verify`]) and reads its `state.json` and `config.toml`.
pub fn read_state(dir: &Path) -> Result<(CheckpointState, TrainConfig), CheckpointError> {
    let p = dir.join("state.json");
    let state = verify(dir)?;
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
    let zs = crate::agents::load_zero_shot::<B>(&cfg.agent, state.dims(), dir, device)?;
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
