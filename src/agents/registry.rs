//! The method registry: the one place that maps `run.method` to an agent. Every function here matches on
//! [`Method`] without a catch-all arm, so a new method is a compile error in exactly these matches until its
//! agent is filled in.

use std::fmt;
use std::path::Path;
use std::str::FromStr;

use burn::prelude::Backend;
use burn::tensor::backend::AutodiffBackend;
use serde::{Deserialize, Serialize};

use super::{Agent, AgentError, Dims, Engine, ZeroShot, fb};

/// Which agent and which observations (`run.method`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// FB on the (occluded) observations (algorithms §2).
    Fb,
    /// The oracle: FB trained and evaluated on the true states (no occlusion anywhere).
    Mdp,
    /// FB on windows of the most recent observation-action pairs (`[agent.stack]`, algorithms §3).
    FbStack,
}

impl Method {
    pub const ALL: [Method; 3] = [Method::Fb, Method::Mdp, Method::FbStack];

    pub fn name(self) -> &'static str {
        match self {
            Method::Fb => "fb",
            Method::Mdp => "mdp",
            Method::FbStack => "fb_stack",
        }
    }

    /// Whether the method sees the true states everywhere (an oracle), whatever the occlusion.
    pub fn oracle(self) -> bool {
        match self {
            Method::Mdp => true,
            Method::Fb | Method::FbStack => false,
        }
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Method::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Method::ALL.iter().map(|m| m.name()).collect();
                format!("unknown method '{s}': this fbm has {}", names.join(", "))
            })
    }
}

/// The method's own `[agent]` section, checked (unknown keys are errors) and resolved (every default
/// written out, so a run directory's config says everything).
pub fn resolve_config(method: Method, section: &toml::Table) -> Result<toml::Table, String> {
    match method {
        Method::Fb | Method::Mdp | Method::FbStack => fb::agent::resolve_config(method, section),
    }
}

/// A freshly initialised training agent (seeded by `seed`).
pub fn build<B: AutodiffBackend>(
    method: Method,
    section: &toml::Table,
    dims: Dims,
    engine: Engine,
    seed: u64,
    device: &B::Device,
) -> Result<Box<dyn Agent>, AgentError> {
    match method {
        Method::Fb | Method::Mdp | Method::FbStack => {
            fb::agent::build::<B>(method, section, dims, engine, seed, device)
        }
    }
}

/// A training agent from the folder an [`Agent::save`] wrote.
pub fn load_agent<B: AutodiffBackend>(
    method: Method,
    section: &toml::Table,
    dims: Dims,
    engine: Engine,
    dir: &Path,
    device: &B::Device,
) -> Result<Box<dyn Agent>, AgentError> {
    match method {
        Method::Fb | Method::Mdp | Method::FbStack => {
            fb::agent::load::<B>(method, section, dims, engine, dir, device)
        }
    }
}

/// The inference side alone from the folder an [`Agent::save`] wrote (what `fbm eval` needs).
pub fn load_zero_shot<B: Backend>(
    method: Method,
    section: &toml::Table,
    dims: Dims,
    dir: &Path,
    device: &B::Device,
) -> Result<Box<dyn ZeroShot>, AgentError> {
    match method {
        Method::Fb | Method::Mdp | Method::FbStack => {
            fb::agent::load_zero_shot::<B>(method, section, dims, dir, device)
        }
    }
}
