//! Behaviour foundation models and the one interface that the training loop, checkpoints, evaluation,
//! progress display and metrics use without naming any agent.
//!
//! - [`Agent`]: the training side. It says which batch it needs ([`BatchSpec`]), takes one update step on
//!   it and reports named [`Metrics`], saves its whole state into a folder it is given, and hands out its
//!   inference side.
//! - [`ZeroShot`]: the inference side (Meta Motivo's split): infer z from labelled samples, and a per-episode
//!   [`Policy`] (`reset`, `act`) that holds whatever the agent needs of the past (FB-stack's sliding window,
//!   FB-M's recurrent state).
//! - The method registry ([`registry`]): one row per method and the typed `[agent]` section; the one place
//!   that maps a method name to its agent. Adding an agent is a folder here plus its `mod` line, a
//!   [`Method`] variant and a registry row (a new family: an [`AgentConfig`] variant and the registry's arms
//!   that the compiler's exhaustiveness checks then ask for; `docs/architecture.md`, "Adding an agent").
//!
//! Agents know tensors and batches; they never read datasets or simulators. An agent writes its own files
//! only into the folder that [`Agent::save`] is given.

pub mod core;
pub mod fb;
pub mod hilp;
pub mod records;
pub mod registry;
pub mod rnd;

use std::path::Path;

use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};

use crate::data::sampler::{
    HilpBatch, HilpGoalSpec, HilpWindowBatch, Padding, TransitionBatch, WindowBatch, WindowSpec,
};

pub use crate::rollout::Policy;
pub use registry::{
    AgentConfig, Entry, Family, Method, REGISTRY, Reads, build_agent, check_engine, load_agent,
    load_zero_shot,
};

/// Named scalars of one update, namespaced `component/quantity` (`fb/loss`, `ortho/loss`, `actor/loss`), so
/// that agents' columns cannot clash. The order is the agent's: the training CSV keeps it.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Metrics(pub Vec<(&'static str, f32)>);

impl Metrics {
    pub fn push(&mut self, name: &'static str, value: f32) {
        self.0.push((name, value));
    }
    pub fn get(&self, name: &str) -> Option<f32> {
        self.0.iter().find(|(n, _)| *n == name).map(|(_, v)| *v)
    }
    pub fn names(&self) -> impl Iterator<Item = &'static str> + '_ {
        self.0.iter().map(|(n, _)| *n)
    }
    /// The first metric that is NaN or infinite.
    pub fn non_finite(&self) -> Option<(&'static str, f32)> {
        self.0.iter().copied().find(|(_, v)| !v.is_finite())
    }
}

/// The data dimensions an agent is built for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Dims {
    pub obs: usize,
    pub act: usize,
    /// Width of B's (or φ's) goal observations.
    pub goal: usize,
}

/// The batch an agent needs at every step; the training loop samples it (seeded by (seed, step)).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum BatchSpec {
    /// `batch` transitions `(s, a, s')` with the B view of s and s' (`data::sampler::plan_transitions`).
    Transitions { batch: usize },
    /// `batch` windows of algorithms §5.2 with F/π length `window.l` and B length `window.l_b`.
    Windows { batch: usize, window: WindowSpec },
    /// `batch` transitions, each with a HILP goal g⁺ drawn as `goals` says (`data::sampler::plan_hilp_goals`).
    Hilp { batch: usize, goals: HilpGoalSpec },
    /// `batch` windows as `Windows`, each with B's window ending at a HILP goal g⁺
    /// (`data::sampler::plan_hilp_windows`).
    HilpWindows {
        batch: usize,
        goals: HilpGoalSpec,
        window: WindowSpec,
    },
}

/// A sampled batch, as [`BatchSpec`] asked.
#[derive(Clone, Debug)]
pub enum Batch {
    Transitions(TransitionBatch),
    Windows(WindowBatch),
    Hilp(HilpBatch),
    HilpWindows(HilpWindowBatch),
}

/// Which training engine steps an agent: Burn's autodiff (on the chosen backend) or the hand-written CPU
/// layers of `nn::fused`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Engine {
    Burn,
    Fused,
}

/// The training side of an agent.
pub trait Agent {
    /// What to sample for [`Agent::step`].
    fn batch_spec(&self) -> BatchSpec;
    /// One update on `batch`; the step's own random draws (z samples, policy noise) come from `rng`, which
    /// the loop derives from (seed, step) after sampling the batch with it.
    fn step(&mut self, batch: &Batch, rng: &mut StdRng) -> Metrics;
    /// Whether the next steps return their metrics. Off, a Burn agent skips reading its losses back to the
    /// host (each read waits for the device's queue to drain) and returns empty metrics; the training loop
    /// asks for them at log steps only. The fused engine computes them on the host anyway.
    fn read_metrics(&mut self, _on: bool) {}
    /// Writes the whole training state (weights, targets, optimiser states) into `dir`, which exists and is
    /// empty; `load_agent` (below) reads it back.
    fn save(&mut self, dir: &Path) -> Result<(), AgentError>;
    /// The inference side, on the current weights.
    fn zero_shot(&mut self) -> Box<dyn ZeroShot>;
}

/// An update's metrics as [`Agent::read_metrics`] asked for them: all of them, or none (a Burn agent that
/// was not asked has not read them back from the device).
pub(crate) fn asked_metrics(read: bool, named: impl FnOnce() -> Metrics) -> Metrics {
    if read { named() } else { Metrics::default() }
}

/// A Burn agent whose training step also runs on the fused CPU engine: the pair that [`FusedBeside`]
/// drives. The engine owns the state while training; the Burn agent is brought up to date from it
/// (losslessly) before it saves or serves evaluation.
pub trait FusedPair: Agent {
    type Engine;
    /// The engine holding exactly this agent's state.
    fn to_engine(&self) -> Self::Engine;
    /// One step on the engine, with the batch and the step's random draws prepared as [`Agent::step`] does.
    fn step_on(&self, engine: &mut Self::Engine, batch: &Batch, rng: &mut StdRng) -> Metrics;
    /// Writes the engine's state into this agent.
    fn take_from(&mut self, engine: &Self::Engine);
}

/// An agent trained on the fused CPU engine, with its Burn twin for checkpoints and evaluation.
pub struct FusedBeside<A: FusedPair> {
    pub engine: A::Engine,
    pub agent: A,
    /// Whether `agent` holds the engine's current state (an evaluation step saves twice and evaluates).
    in_sync: bool,
}

impl<A: FusedPair> FusedBeside<A> {
    pub fn new(agent: A) -> Self {
        FusedBeside {
            engine: agent.to_engine(),
            agent,
            in_sync: true,
        }
    }
    fn sync(&mut self) {
        if !self.in_sync {
            self.agent.take_from(&self.engine);
            self.in_sync = true;
        }
    }
}

impl<A: FusedPair> Agent for FusedBeside<A> {
    fn batch_spec(&self) -> BatchSpec {
        self.agent.batch_spec()
    }
    fn step(&mut self, batch: &Batch, rng: &mut StdRng) -> Metrics {
        self.in_sync = false;
        self.agent.step_on(&mut self.engine, batch, rng)
    }
    fn read_metrics(&mut self, on: bool) {
        self.agent.read_metrics(on);
    }
    fn save(&mut self, dir: &Path) -> Result<(), AgentError> {
        self.sync();
        self.agent.save(dir)
    }
    fn zero_shot(&mut self) -> Box<dyn ZeroShot> {
        self.sync();
        self.agent.zero_shot()
    }
}

/// A Burn agent, or it beside its fused engine.
pub fn on_engine<A: FusedPair + 'static>(agent: A, engine: Engine) -> Box<dyn Agent>
where
    A::Engine: 'static,
{
    match engine {
        Engine::Burn => Box::new(agent),
        Engine::Fused => Box::new(FusedBeside::new(agent)),
    }
}

/// What the task-inference network reads at a labelled state.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LabelInput {
    /// The B view of the state itself.
    State,
    /// The `l_b` most recent (B-view observation, action) pairs ending there, padded like training
    /// (`data::sampler::gather_goal_windows`), flattened time-major.
    Windows { l_b: usize, padding: Padding },
}

/// The inference side: zero-shot task inference and acting.
pub trait ZeroShot {
    fn z_dim(&self) -> usize;
    fn label_input(&self) -> LabelInput;
    /// z for a task from K labelled samples: `labels [K · width]` as [`ZeroShot::label_input`] says, the
    /// labelled states' time indices in their episodes `[K]` (the newest step of windows), their rewards
    /// `[K]` -> `[d]`.
    fn infer_z(&self, labels: &[f32], t_last: &[usize], rewards: &[f32]) -> Vec<f32>;
    /// z for reaching one goal (`fbm prompt --goal`): `label [width]` the goal's label input (as
    /// [`ZeroShot::label_input`] says; the newest step of a window has time index `t_last`) -> `[d]`. FB: B(g)
    /// normalised to √d as training normalises z; HILP: its centred feature φ(g) − φ̄ normalised to √d.
    fn infer_goal_z(&self, label: &[f32], t_last: usize) -> Vec<f32>;
    /// A policy for `z.len() / d` episodes stepped in lockstep, episode i acting for `z[i·d..(i+1)·d]`.
    fn policy(&self, z: Vec<f32>) -> Box<dyn Policy + '_>;
    /// The task vector before its normalisation (FB: `w_R = mean_k r_k B(g_k)`, whose √d-normalised
    /// direction is z), from the same inputs as [`ZeroShot::infer_z`]: with it the critic's values are in the
    /// reward's units. `None` for a model without one (HILP: its z is a regression, not a mean of features).
    fn task_vector(
        &self,
        _labels: &[f32],
        _t_last: &[usize],
        _rewards: &[f32],
    ) -> Option<Vec<f32>> {
        None
    }
    /// The actor's critic, `min_k F_k(o, a, z)ᵀ w` per row (the value the actor climbs, in w's units: the
    /// model's Q of the reward w came from), for rows of observations `obs [n·o]`, actions `[n·a]` and one
    /// z `[d]`, `w [d]`. `None` where F does not read the current step alone (FB-stack's and FB-M's F read
    /// windows or a memory) or there is no F (HILP).
    fn critic(&self, _obs: &[f32], _actions: &[f32], _z: &[f32], _w: &[f32]) -> Option<Vec<f32>> {
        None
    }
}

#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error("{path}: {msg}")]
    File {
        path: std::path::PathBuf,
        msg: String,
    },
    #[error("{0}")]
    Config(String),
}

impl AgentError {
    pub fn file(path: &Path, msg: impl Into<String>) -> Self {
        AgentError::File {
            path: path.to_path_buf(),
            msg: msg.into(),
        }
    }
}
