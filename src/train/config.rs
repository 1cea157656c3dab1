//! `fbm train` configuration: TOML with documented fields, unknown keys rejected, `--set a.b=v` overrides.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::agents::fb::FbConfig;
use crate::agents::nets::Inputs;
use crate::backend::BackendKind;
use crate::data::collect::Collector;
use crate::env::{Domain, Dynamics, Occlusion, Task};

/// Which agent and which observations.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// FB on the (occluded) observations.
    Fb,
    /// The oracle: FB trained and evaluated on the true states (no occlusion anywhere).
    Mdp,
    /// FB on windows of the most recent observation-action pairs (`[agent.stack]`, algorithms §3).
    FbStack,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Fb => "fb",
            Method::Mdp => "mdp",
            Method::FbStack => "fb_stack",
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSection {
    /// Agent: `fb`, `mdp` (the oracle on true states) or `fb_stack`.
    pub method: Method,
    /// Seed of initialisation, sampling, noise and evaluation.
    #[serde(default)]
    pub seed: u64,
    /// Gradient steps.
    pub steps: u64,
    /// Backend: `ndarray`, `flex` or `wgpu` (compiled in by the cargo feature of the same name), or `fused`
    /// (the hand-written CPU training step, `agents::fused`, with ndarray for evaluation; the fastest on a CPU).
    #[serde(default)]
    pub backend: BackendKind,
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

/// How to make a missing dataset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CollectSpec {
    /// Behaviour policy: `random` (or `rnd`, with the agents issue).
    pub agent: Collector,
    /// 1000-step episodes.
    pub episodes: usize,
    /// Collection seed.
    #[serde(default)]
    pub seed: u64,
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
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub run: RunSection,
    pub env: EnvSection,
    pub data: DataSection,
    /// FB hyper-parameters (defaults: the paper's).
    #[serde(default)]
    pub agent: FbConfig,
    pub eval: EvalSection,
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
    let parts: Vec<&str> = key.trim().split('.').collect();
    let mut table = root;
    for p in &parts[..parts.len() - 1] {
        table = table
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .ok_or_else(|| format!("--set '{assignment}': '{p}' is not a section"))?;
    }
    table.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

impl TrainConfig {
    /// Reads, overrides and validates a config file.
    pub fn load(path: &Path, overrides: &[String]) -> Result<TrainConfig, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| invalid(path, format!("cannot read the config: {e}")))?;
        Self::parse(&text, path, overrides)
    }

    pub fn parse(
        text: &str,
        path: &Path,
        overrides: &[String],
    ) -> Result<TrainConfig, ConfigError> {
        let mut table: toml::Table =
            toml::from_str(text).map_err(|e| invalid(path, format!("not valid TOML: {e}")))?;
        for o in overrides {
            apply_override(&mut table, o).map_err(|m| invalid(path, m))?;
        }
        let cfg: TrainConfig = toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| invalid(path, e.message().to_string()))?;
        cfg.validate(path)?;
        Ok(cfg)
    }

    pub fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let s = self.agent.stack;
        if self.run.method == Method::FbStack && (s.l == 0 || s.l_b == 0) {
            return Err(invalid(
                path,
                "agent.stack.l and agent.stack.l_b must be at least 1",
            ));
        }
        if self.data.datasets.is_empty() {
            return Err(invalid(
                path,
                "[data] datasets is empty: name at least one dataset",
            ));
        }
        if self.agent.batch_size < 2 {
            return Err(invalid(path, "agent.batch_size must be at least 2"));
        }
        if self.eval.episodes == 0 || self.eval.labels == 0 {
            return Err(invalid(
                path,
                "eval.episodes and eval.labels must be positive",
            ));
        }
        self.tasks().map_err(|m| invalid(path, m))?;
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

    /// What the networks read: FB-stack's windows or flat transitions.
    pub fn inputs(&self) -> Inputs {
        match self.run.method {
            Method::FbStack => Inputs::Stack(self.agent.stack),
            _ => Inputs::Flat,
        }
    }

    /// The occlusions actually used: the oracle sees true states everywhere.
    pub fn views(&self) -> (Occlusion, Occlusion) {
        match self.run.method {
            Method::Mdp => (Occlusion::None, Occlusion::None),
            _ => (self.env.occlusion_f, self.env.occlusion_b),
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
