//! `fbm env replay` and `fbm env relabel`: JSON in, JSON out. They let a user inspect the simulator and are the
//! parity harness against dm_control (`scripts/make_golden.py` writes inputs and expected outputs).

use std::path::Path;

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::env::{Domain, Dynamics, Simulator};

/// Input of `fbm env replay`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplayInput {
    pub domain: String,
    /// Physics state `qpos | qvel | act` imposed before the first action (relabelling semantics).
    pub physics: Vec<f64>,
    /// Normalised actions in [-1, 1], one per control step.
    pub actions: Vec<Vec<f32>>,
}

#[derive(Debug, Serialize)]
pub struct ReplayStep {
    pub observation: Vec<f32>,
    pub physics: Vec<f64>,
    /// Every task of the domain, keyed by its task name.
    pub rewards: Map<String, Value>,
}

#[derive(Debug, Serialize)]
pub struct ReplayOutput {
    pub steps: Vec<ReplayStep>,
}

/// Input of `fbm env relabel`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RelabelInput {
    pub domain: String,
    pub states: Vec<Vec<f64>>,
}

#[derive(Debug, Serialize)]
pub struct RelabelOutput {
    pub rewards: Vec<Map<String, Value>>,
    pub observations: Vec<Vec<f32>>,
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("{} is not a valid input file", path.display()))
}

fn reward_map(sim: &Simulator) -> Map<String, Value> {
    let names = sim.domain().task_names();
    names
        .iter()
        .zip(sim.rewards())
        .map(|(n, r)| (n.to_string(), Value::from(r)))
        .collect()
}

fn simulator(domain: &str, path: &Path) -> Result<Simulator> {
    let domain: Domain = domain
        .parse()
        .with_context(|| format!("in {}", path.display()))?;
    Ok(Simulator::new(domain, Dynamics::default())?)
}

/// Imposes the state, applies the actions, and records observation, physics and all rewards after each.
pub fn replay(path: &Path) -> Result<ReplayOutput> {
    let input: ReplayInput = read_json(path)?;
    let mut sim = simulator(&input.domain, path)?;
    sim.set_state(&input.physics)
        .with_context(|| format!("{}: field 'physics'", path.display()))?;
    let mut steps = Vec::with_capacity(input.actions.len());
    for (t, a) in input.actions.iter().enumerate() {
        if let Some(x) = a.iter().find(|x| !x.is_finite()) {
            bail!(
                "{}: action {t} holds a non-finite value {x}",
                path.display()
            );
        }
        sim.step(a)
            .with_context(|| format!("{}: action {t}", path.display()))?;
        steps.push(ReplayStep {
            observation: sim.observation(),
            physics: sim.state(),
            rewards: reward_map(&sim),
        });
    }
    Ok(ReplayOutput { steps })
}

/// Relabels every stored state with every task's reward (environments §7) and returns the observation there too.
pub fn relabel(path: &Path) -> Result<RelabelOutput> {
    let input: RelabelInput = read_json(path)?;
    let mut sim = simulator(&input.domain, path)?;
    let mut out = RelabelOutput {
        rewards: Vec::new(),
        observations: Vec::new(),
    };
    for (i, s) in input.states.iter().enumerate() {
        sim.set_state(s)
            .with_context(|| format!("{}: state {i}", path.display()))?;
        out.rewards.push(reward_map(&sim));
        out.observations.push(sim.observation());
    }
    Ok(out)
}
