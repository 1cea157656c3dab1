//! `fbm train` configuration: TOML with documented fields, unknown keys rejected, `--set a.b=v` overrides.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::backend::Compute;
use crate::collect::Collector;
use crate::env::{Domain, Dynamics, Occlusion, Task};

use crate::agents::AgentConfig;
pub use crate::agents::Method;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSection {
    /// The method, a row of `agents::REGISTRY`: `fb`, `mdp` (the oracle on true states), `fb_stack`, `fbm`,
    /// `hilp` or `hilp_m`; its own hyper-parameters are the `[agent]` section.
    pub method: Method,
    /// Seed of initialisation, sampling, noise and evaluation.
    #[serde(default)]
    pub seed: u64,
    /// Gradient steps.
    pub steps: u64,
    /// Backend: `ndarray`, `flex` or `wgpu` (Burn's autodiff there; compiled in by the cargo feature of the
    /// same name), or `fused` (the hand-written CPU engine `nn::fused`, with ndarray for evaluation; the
    /// fastest on a CPU).
    #[serde(default)]
    pub backend: Compute,
    /// Also write `checkpoints/latest` every this many minutes of wall time (besides every evaluation and
    /// the end), so that a killed run resumes with little lost; 0 turns the timer off.
    #[serde(default = "default_checkpoint_minutes")]
    pub checkpoint_minutes: f64,
    /// Write a train.csv row every this many steps.
    #[serde(default = "default_log_every")]
    pub log_every: u64,
    /// Label of the setting in reports (default: the occlusion's name, or `dynamics`).
    #[serde(default)]
    pub setting: Option<String>,
}

fn default_log_every() -> u64 {
    1000
}

fn default_checkpoint_minutes() -> f64 {
    10.0
}

/// How to make a missing dataset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CollectSpec {
    /// Behaviour policy: `random`, or `rnd` (URLB's RND on DDPG, `fbm collect --agent rnd`).
    pub agent: Collector,
    /// 1000-step episodes.
    pub episodes: usize,
    /// Collection seed.
    #[serde(default)]
    pub seed: u64,
    /// `rnd` only: a collection config (`configs/collect/*.toml`) for the agent's sizes and engine; its
    /// domain, steps, seed, dynamics and output are this entry's. URLB's sizes on the fused engine when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub config: Option<PathBuf>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetSpec {
    /// Dataset file (native store), relative to the working directory.
    pub path: PathBuf,
    /// When the file is missing, collect it like this first.
    #[serde(default)]
    pub collect: Option<CollectSpec>,
    /// Dynamics to collect under (changed-dynamics experiments); nominal by default.
    #[serde(default)]
    pub dynamics: Option<Dynamics>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvSection {
    /// walker, cheetah or quadruped.
    pub domain: Domain,
    /// Occlusion of the F/π view (training data and evaluation observations): `none`, `noisy:0.2`, `flickering:0.2`.
    #[serde(default)]
    pub occlusion_f: Occlusion,
    /// Occlusion of the B view (training goals and z-inference goals).
    #[serde(default)]
    pub occlusion_b: Occlusion,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataSection {
    /// One or more datasets, trained on as their union (e.g. mass/damping 0.5× and 1.5×).
    pub datasets: Vec<DatasetSpec>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalSection {
    /// Evaluate every this many steps (and at the end); 0 evaluates only at the end.
    pub every: u64,
    /// Rollouts of 1000 steps per task.
    #[serde(default = "default_episodes")]
    pub episodes: usize,
    /// Labelled samples K for zero-shot task inference, drawn fresh at each evaluation.
    #[serde(default = "default_labels")]
    pub labels: usize,
    /// Tasks (`walker_run`, ...); default: every task of the domain.
    #[serde(default)]
    pub tasks: Vec<String>,
    /// Dynamics to evaluate under (each reported as its own setting); default: nominal only.
    #[serde(default)]
    pub dynamics: Vec<Dynamics>,
}

fn default_episodes() -> usize {
    10
}
fn default_labels() -> usize {
    10_000
}

/// The whole configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RawTrainConfig")]
pub struct TrainConfig {
    pub run: RunSection,
    pub env: EnvSection,
    pub data: DataSection,
    /// The method's own hyper-parameters (defaults: the paper's), parsed once for `run.method` by the
    /// registry (`agents::AgentConfig`): only the keys the method reads.
    pub agent: AgentConfig,
    pub eval: EvalSection,
}

/// A config as written, before `[agent]` is parsed for its method.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTrainConfig {
    run: RunSection,
    env: EnvSection,
    data: DataSection,
    #[serde(default)]
    agent: toml::Table,
    eval: EvalSection,
}

impl TryFrom<RawTrainConfig> for TrainConfig {
    type Error = String;
    fn try_from(raw: RawTrainConfig) -> Result<TrainConfig, String> {
        Ok(TrainConfig {
            agent: AgentConfig::parse(raw.run.method, &raw.agent)?,
            run: raw.run,
            env: raw.env,
            data: raw.data,
            eval: raw.eval,
        })
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: {msg}")]
    Invalid { path: PathBuf, msg: String },
}

fn invalid(path: &Path, msg: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

/// Reads a config file and the chain of files it `extends` (a path relative to the file): the base's tables
/// first, this file's keys merged over them (tables key by key, any other value replaced).
fn read_with_bases(path: &Path, seen: &mut Vec<PathBuf>) -> Result<toml::Table, ConfigError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| invalid(path, format!("cannot read the config: {e}")))?;
    let mut table: toml::Table =
        toml::from_str(&text).map_err(|e| invalid(path, format!("not valid TOML: {e}")))?;
    let Some(base) = table.remove("extends") else {
        return Ok(table);
    };
    let base = base
        .as_str()
        .ok_or_else(|| invalid(path, "`extends` must be a path (a string)"))?;
    let base_path = path.parent().unwrap_or(Path::new("")).join(base);
    let canon = base_path.canonicalize().unwrap_or(base_path.clone());
    if seen.contains(&canon) {
        return Err(invalid(
            path,
            format!("`extends` loops back to {}", base_path.display()),
        ));
    }
    seen.push(canon);
    if !base_path.is_file() {
        return Err(invalid(
            path,
            format!("extends {}, which does not exist", base_path.display()),
        ));
    }
    let mut merged = read_with_bases(&base_path, seen)?;
    merge(&mut merged, table);
    Ok(merged)
}

/// `over`'s keys into `base`: tables merged key by key, anything else (values, arrays) replaced.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// Applies `a.b.c=value` to a TOML table; the value is read as TOML (`1e-4`, `true`, `"x"`, `[1, 2]`), or as
/// a string when it is not valid TOML.
pub fn apply_override(root: &mut toml::Table, assignment: &str) -> Result<(), String> {
    let (key, value) = assignment
        .split_once('=')
        .ok_or_else(|| format!("--set '{assignment}': expected section.key=value"))?;
    let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
        .ok()
        .and_then(|t| t.get("v").cloned())
        .unwrap_or_else(|| toml::Value::String(value.to_string()));
    set_dotted(root, key, value).map_err(|m| format!("--set '{assignment}': {m}"))
}

/// Sets the dotted key `a.b.c` of a TOML table to `value`, creating the sections on the way.
pub fn set_dotted(root: &mut toml::Table, key: &str, value: toml::Value) -> Result<(), String> {
    let parts: Vec<&str> = key.trim().split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(format!("'{key}' is not a section.key name"));
    }
    let mut table = root;
    for p in &parts[..parts.len() - 1] {
        table = table
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .ok_or_else(|| format!("'{p}' is not a section"))?;
    }
    table.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

impl TrainConfig {
    /// Reads, overrides and validates a config file.
    pub fn load(path: &Path, overrides: &[String]) -> Result<TrainConfig, ConfigError> {
        Self::load_with(path, &[], overrides)
    }

    /// As [`TrainConfig::load`], with typed `(section.key, value)` overrides applied before the `--set` ones
    /// (a sweep cell's axis values).
    pub fn load_with(
        path: &Path,
        values: &[(String, toml::Value)],
        overrides: &[String],
    ) -> Result<TrainConfig, ConfigError> {
        let mut table = read_with_bases(path, &mut Vec::new())?;
        for (k, v) in values {
            set_dotted(&mut table, k, v.clone()).map_err(|m| invalid(path, m))?;
        }
        Self::from_table(table, path, overrides)
    }

    pub fn parse(
        text: &str,
        path: &Path,
        overrides: &[String],
    ) -> Result<TrainConfig, ConfigError> {
        let table: toml::Table =
            toml::from_str(text).map_err(|e| invalid(path, format!("not valid TOML: {e}")))?;
        if table.contains_key("extends") {
            return Err(invalid(
                path,
                "`extends` is read from config files only (fbm train --config FILE)",
            ));
        }
        Self::from_table(table, path, overrides)
    }

    fn from_table(
        mut table: toml::Table,
        path: &Path,
        overrides: &[String],
    ) -> Result<TrainConfig, ConfigError> {
        let unset = (!overrides.is_empty()).then(|| table.clone());
        for o in overrides {
            apply_override(&mut table, o).map_err(|m| invalid(path, m))?;
        }
        let cfg: TrainConfig =
            toml::Value::Table(table)
                .try_into()
                .map_err(|e: toml::de::Error| {
                    // a file that reads without the overrides: the fault is in one of them, so name it
                    let file_ok = unset
                        .is_some_and(|t| toml::Value::Table(t).try_into::<TrainConfig>().is_ok());
                    match overrides {
                        [o] if file_ok => {
                            invalid(Path::new(&format!("--set {o}")), e.message().to_string())
                        }
                        _ if file_ok => invalid(
                            Path::new(&format!("--set ({})", overrides.join(", "))),
                            e.message().to_string(),
                        ),
                        _ => invalid(path, e.message().to_string()),
                    }
                })?;
        cfg.validate(path)?;
        Ok(cfg)
    }

    pub fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        if self.data.datasets.is_empty() {
            return Err(invalid(
                path,
                "[data] datasets is empty: name at least one dataset",
            ));
        }
        if !(self.run.checkpoint_minutes >= 0.0) {
            return Err(invalid(
                path,
                "run.checkpoint_minutes must be 0 (off) or positive",
            ));
        }
        if self.eval.episodes == 0 || self.eval.labels == 0 {
            return Err(invalid(
                path,
                "eval.episodes and eval.labels must be positive",
            ));
        }
        self.tasks().map_err(|m| invalid(path, m))?;
        crate::agents::check_engine(self.run.method, &self.agent, self.run.backend.engine)
            .map_err(|m| invalid(path, m))?;
        Ok(())
    }

    /// The evaluation tasks.
    pub fn tasks(&self) -> Result<Vec<Task>, String> {
        if self.eval.tasks.is_empty() {
            return Ok(self.env.domain.tasks().collect());
        }
        self.eval
            .tasks
            .iter()
            .map(|t| {
                let task: Task = t.parse().map_err(|e: crate::env::EnvError| e.to_string())?;
                if task.domain != self.env.domain {
                    return Err(format!("eval task {t} is not a {} task", self.env.domain));
                }
                Ok(task)
            })
            .collect()
    }

    /// The occlusions actually used: the oracle sees true states everywhere.
    pub fn views(&self) -> (Occlusion, Occlusion) {
        if self.run.method.oracle() {
            (Occlusion::None, Occlusion::None)
        } else {
            (self.env.occlusion_f, self.env.occlusion_b)
        }
    }

    /// Evaluation dynamics (nominal when none are given).
    pub fn eval_dynamics(&self) -> Vec<Dynamics> {
        if self.eval.dynamics.is_empty() {
            vec![Dynamics::default()]
        } else {
            self.eval.dynamics.clone()
        }
    }

    /// The setting label of reports for evaluation dynamics `d`.
    pub fn setting(&self, d: &Dynamics) -> String {
        if let Some(s) = &self.run.setting {
            return s.clone();
        }
        if !self.eval.dynamics.is_empty()
            || self
                .data
                .datasets
                .iter()
                .any(|s| s.dynamics.is_some_and(|x| !x.is_nominal()))
        {
            return format!("dynamics_{}x", d.mass);
        }
        let (f, b) = (self.env.occlusion_f, self.env.occlusion_b);
        match (f == Occlusion::None, b == Occlusion::None) {
            (true, true) => "none".into(),
            (false, false) if f.name() == b.name() => f.name().into(),
            (false, true) => format!("{}_f", f.name()),
            (true, false) => format!("{}_b", b.name()),
            _ => format!("{}_f_{}_b", f.name(), b.name()),
        }
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a config serialises")
    }
}

/// A resolved config's text as this fbm resolves it (`None` when it does not resolve): a config written by an
/// earlier fbm, whose `[agent]` kept the sections of other methods, reads to the text this one writes.
pub fn normalized(text: &str) -> Option<String> {
    TrainConfig::parse(text, Path::new("config.toml"), &[])
        .ok()
        .map(|c| c.to_toml())
}

/// Whether two resolved configs describe the same run: the same text, or the same once each is resolved
/// again by this fbm ([`normalized`]).
pub fn same_config(a: &str, b: &str) -> bool {
    a == b || normalized(a).is_some_and(|x| normalized(b).is_some_and(|y| x == y))
}
