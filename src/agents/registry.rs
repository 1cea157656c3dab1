//! The method registry: one row per method ([`REGISTRY`]: its name, whether it is an oracle, which `[agent]`
//! family it reads, what its networks read of the past, the engines that train it, where the paper puts it),
//! and the typed `[agent]` section ([`AgentConfig`], parsed once per config) that the agent families build,
//! load and serve from. Every `match` here is exhaustive: a new family is a compile error in exactly these
//! functions until its arms are written (`docs/architecture.md`, "Adding an agent").

use std::fmt;
use std::path::Path;
use std::str::FromStr;

use burn::prelude::Backend;
use burn::tensor::backend::AutodiffBackend;
use serde::{Deserialize, Serialize};

use super::fb::FbConfig;
use super::hilp::HilpConfig;
use super::{Agent, AgentError, Dims, Engine, ZeroShot, fb, hilp};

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
    /// FB-M: FB with memory models (`[agent.memory]`, algorithms §5), the paper's method.
    Fbm,
    /// HILP: Hilbert representations with successor features (algorithms §4).
    Hilp,
    /// HILP-M: HILP with FB-M's memory models on φ, ψ and π (`[agent.memory]`; beyond the reference, algorithms §5.10).
    HilpM,
}

/// The `[agent]` struct a method reads, and the agent folder that builds it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Family {
    /// `agents::fb`: [`FbConfig`].
    Fb,
    /// `agents::hilp`: [`HilpConfig`].
    Hilp,
}

/// What a method's networks read beyond the current step, which decides the `[agent]` sub-sections its
/// resolved config keeps: `[agent.stack]` for `Stack`, `[agent.memory]` for `Memory`, neither for `Flat`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Reads {
    /// The current transition.
    Flat,
    /// Flattened windows of the most recent steps (`[agent.stack]`).
    Stack,
    /// A memory model over windows (`[agent.memory]`).
    Memory,
}

/// One method's row.
#[derive(Clone, Copy, Debug)]
pub struct Entry {
    pub method: Method,
    /// `run.method`, sweep labels and report columns.
    pub name: &'static str,
    /// Sees the true states everywhere, whatever the occlusion.
    pub oracle: bool,
    pub family: Family,
    pub reads: Reads,
    /// The engines that train it (the fused engine refuses a few settings of its own: `check_engine`).
    pub engines: &'static [Engine],
    /// Its column in the paper's Tables 3 and 4, left to right (`None`: not a column of the paper).
    pub paper_column: Option<u8>,
}

const BOTH: &[Engine] = &[Engine::Fused, Engine::Burn];

/// Every method, in [`Method`]'s order.
pub const REGISTRY: [Entry; 6] = [
    Entry {
        method: Method::Fb,
        name: "fb",
        oracle: false,
        family: Family::Fb,
        reads: Reads::Flat,
        engines: BOTH,
        paper_column: Some(0),
    },
    Entry {
        method: Method::Mdp,
        name: "mdp",
        oracle: true,
        family: Family::Fb,
        reads: Reads::Flat,
        engines: BOTH,
        paper_column: Some(4),
    },
    Entry {
        method: Method::FbStack,
        name: "fb_stack",
        oracle: false,
        family: Family::Fb,
        reads: Reads::Stack,
        engines: BOTH,
        paper_column: Some(2),
    },
    Entry {
        method: Method::Fbm,
        name: "fbm",
        oracle: false,
        family: Family::Fb,
        reads: Reads::Memory,
        engines: BOTH,
        paper_column: Some(3),
    },
    Entry {
        method: Method::Hilp,
        name: "hilp",
        oracle: false,
        family: Family::Hilp,
        reads: Reads::Flat,
        engines: BOTH,
        paper_column: Some(1),
    },
    Entry {
        method: Method::HilpM,
        name: "hilp_m",
        oracle: false,
        family: Family::Hilp,
        reads: Reads::Memory,
        engines: BOTH,
        paper_column: None,
    },
];

impl Method {
    /// The method's row of [`REGISTRY`].
    pub fn entry(self) -> &'static Entry {
        REGISTRY
            .iter()
            .find(|e| e.method == self)
            .expect("every method has a registry row (tested)")
    }

    pub fn name(self) -> &'static str {
        self.entry().name
    }

    /// Whether the method sees the true states everywhere (an oracle), whatever the occlusion.
    pub fn oracle(self) -> bool {
        self.entry().oracle
    }

    /// The method named `name` in the registry (`fb`, `hilp`, …), if any.
    pub fn named(name: &str) -> Option<Method> {
        REGISTRY.iter().find(|e| e.name == name).map(|e| e.method)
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
        Method::named(s).ok_or_else(|| {
            let names: Vec<&str> = REGISTRY.iter().map(|e| e.name).collect();
            format!("unknown method '{s}': this fbm has {}", names.join(", "))
        })
    }
}

// ------------------------------------------------------------------------------------------ [agent]

/// A method's `[agent]` section, parsed once (unknown keys are errors) and resolved: every default written
/// out, and only the sub-sections the method reads ([`Reads`]). A section of another method's (a sweep's
/// shared base config gives every method `[agent.memory]`) is dropped, so the resolved config says exactly
/// what the run used. Serialised, it is the `[agent]` table of a run's `config.toml`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum AgentConfig {
    Fb(FbConfig),
    Hilp(HilpConfig),
}

/// Written as the TOML table of its keys in alphabetical order (a `toml::Table`), with float32 fields
/// printed as float32s (`1e-8`, not `9.99999993922529e-9`).
impl Serialize for AgentConfig {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.to_table()
            .map_err(serde::ser::Error::custom)?
            .serialize(s)
    }
}

impl AgentConfig {
    /// Parses and checks `section` as `method` reads it.
    pub fn parse(method: Method, section: &toml::Table) -> Result<AgentConfig, String> {
        match method.entry().family {
            Family::Fb => fb::agent::parse_config(method, section).map(AgentConfig::Fb),
            Family::Hilp => hilp::agent::parse_config(method, section).map(AgentConfig::Hilp),
        }
    }

    /// The family's section, as the registry reads every family's.
    fn section(&self) -> &dyn AgentSection {
        match self {
            AgentConfig::Fb(c) => c,
            AgentConfig::Hilp(c) => c,
        }
    }

    /// The resolved `[agent]` table (through text, which keeps float32 values as written).
    pub fn to_table(&self) -> Result<toml::Table, String> {
        let text = self
            .section()
            .to_text()
            .map_err(|e| format!("[agent]: {e}"))?;
        toml::from_str(&text).map_err(|e| format!("[agent]: {e}"))
    }

    /// The latent dimension d.
    pub fn z_dim(&self) -> usize {
        self.section().z_dim()
    }

    /// FB's section (the FB family's methods).
    pub fn as_fb(&self) -> Option<&FbConfig> {
        if let AgentConfig::Fb(c) = self {
            Some(c)
        } else {
            None
        }
    }

    /// HILP's section (the HILP family's methods).
    pub fn as_hilp(&self) -> Option<&HilpConfig> {
        if let AgentConfig::Hilp(c) = self {
            Some(c)
        } else {
            None
        }
    }
}

/// What the registry reads of every family's `[agent]` struct.
pub trait AgentSection {
    /// The struct as TOML text.
    fn to_text(&self) -> Result<String, toml::ser::Error>;
    fn z_dim(&self) -> usize;
}

impl AgentSection for FbConfig {
    fn to_text(&self) -> Result<String, toml::ser::Error> {
        toml::to_string(self)
    }
    fn z_dim(&self) -> usize {
        self.archi.z_dim
    }
}

impl AgentSection for HilpConfig {
    fn to_text(&self) -> Result<String, toml::ser::Error> {
        toml::to_string(self)
    }
    fn z_dim(&self) -> usize {
        self.archi.z_dim
    }
}

/// Whether `engine` can train the method as configured (the fused engine lacks the actor's (o, z) memory):
/// checked with the config, before a run directory is made.
pub fn check_engine(method: Method, cfg: &AgentConfig, engine: Engine) -> Result<(), String> {
    if !method.entry().engines.contains(&engine) {
        return Err(format!("{method} has no {engine:?} engine"));
    }
    match cfg {
        AgentConfig::Fb(c) => fb::agent::engine_supports(c, engine),
        AgentConfig::Hilp(_) => Ok(()),
    }
}

/// A freshly initialised training agent (seeded by `seed`), once `check_engine` allows it.
pub fn build_agent<B: AutodiffBackend>(
    method: Method,
    cfg: &AgentConfig,
    dims: Dims,
    engine: Engine,
    seed: u64,
    device: &B::Device,
) -> Result<Box<dyn Agent>, AgentError> {
    check_engine(method, cfg, engine).map_err(AgentError::Config)?;
    match cfg {
        AgentConfig::Fb(c) => fb::agent::build::<B>(c, dims, engine, seed, device),
        AgentConfig::Hilp(c) => hilp::agent::build::<B>(c, dims, engine, seed, device),
    }
}

/// A training agent from the folder an [`Agent::save`] wrote, once `check_engine` allows it.
pub fn load_agent<B: AutodiffBackend>(
    method: Method,
    cfg: &AgentConfig,
    dims: Dims,
    engine: Engine,
    dir: &Path,
    device: &B::Device,
) -> Result<Box<dyn Agent>, AgentError> {
    check_engine(method, cfg, engine).map_err(AgentError::Config)?;
    match cfg {
        AgentConfig::Fb(c) => fb::agent::load::<B>(c, dims, engine, dir, device),
        AgentConfig::Hilp(c) => hilp::agent::load::<B>(c, dims, engine, dir, device),
    }
}

/// The inference side alone from the folder an [`Agent::save`] wrote (what `fbm eval` needs); the config's
/// family says which agent folder reads it.
pub fn load_zero_shot<B: Backend>(
    cfg: &AgentConfig,
    dims: Dims,
    dir: &Path,
    device: &B::Device,
) -> Result<Box<dyn ZeroShot>, AgentError> {
    match cfg {
        AgentConfig::Fb(c) => fb::agent::load_zero_shot::<B>(c, dims, dir, device),
        AgentConfig::Hilp(c) => hilp::agent::load_zero_shot::<B>(c, dims, dir, device),
    }
}
