//! The ExORL DeepMind-Control environments on MuJoCo 3.17: walker, cheetah and quadruped with their twelve
//! tasks, reward relabelling from stored physics, occlusion wrappers and changed dynamics.
//!
//! This layer knows MuJoCo and nothing of tensors: observations are `f32` slices, physics states `f64` slices.

pub mod cheetah;
pub mod occlusion;
pub mod physics;
pub mod quadruped;
pub mod tolerance;
pub mod walker;

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use mujoco_rs::prelude::MjModel;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

pub use occlusion::{Occluded, Occlusion};
pub use physics::{Physics, mujoco_version};

/// Control steps in every episode of every task (`time_limit / control_timestep`).
pub const EPISODE_STEPS: usize = 1000;

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("unknown domain '{0}': expected one of walker, cheetah, quadruped")]
    UnknownDomain(String),
    #[error("unknown task '{0}': expected one of {names}", names = Task::all().map(|t| t.name()).collect::<Vec<_>>().join(", "))]
    UnknownTask(String),
    #[error(
        "a physics state must have {expected} entries (qpos | qvel | act) for this domain, got {got}"
    )]
    StateLength { expected: usize, got: usize },
    #[error("an action must have {expected} entries for this domain, got {got}")]
    ActionLength { expected: usize, got: usize },
    #[error("non-finite input: {0}")]
    NonFinite(String),
    #[error(
        "the DMC model files are missing from {0}: run `scripts/setup.sh` (or set FBM_MUJOCO_DIR to its output folder)"
    )]
    MissingAssets(PathBuf),
    #[error("MuJoCo model error: {0}")]
    Model(String),
}

/// One of the three ExORL locomotion domains.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Domain {
    Walker,
    Cheetah,
    Quadruped,
}

impl Domain {
    pub const ALL: [Domain; 3] = [Domain::Walker, Domain::Cheetah, Domain::Quadruped];

    pub fn name(self) -> &'static str {
        match self {
            Domain::Walker => "walker",
            Domain::Cheetah => "cheetah",
            Domain::Quadruped => "quadruped",
        }
    }
    /// The task names of this domain, in registry order.
    pub fn task_names(self) -> &'static [&'static str] {
        match self {
            Domain::Walker => walker::TASKS,
            Domain::Cheetah => cheetah::TASKS,
            Domain::Quadruped => quadruped::TASKS,
        }
    }
    pub fn tasks(self) -> impl Iterator<Item = Task> {
        (0..self.task_names().len()).map(move |index| Task {
            domain: self,
            index,
        })
    }
    pub fn obs_dim(self) -> usize {
        match self {
            Domain::Walker => walker::OBS_DIM,
            Domain::Cheetah => cheetah::OBS_DIM,
            Domain::Quadruped => quadruped::OBS_DIM,
        }
    }
    /// The observation entries that are velocities, which the `occluded` observation model removes
    /// (algorithms §6): walker's joint velocities (it keeps orientations and height), cheetah's velocities
    /// (it keeps positions), quadruped's torso velocity and IMU (it keeps the egocentric state, the torso's
    /// upright and force/torque).
    pub fn velocities(self) -> &'static [std::ops::Range<usize>] {
        match self {
            Domain::Walker => walker::VELOCITIES,
            Domain::Cheetah => cheetah::VELOCITIES,
            Domain::Quadruped => quadruped::VELOCITIES,
        }
    }
    pub fn act_dim(self) -> usize {
        match self {
            Domain::Walker | Domain::Cheetah => 6,
            Domain::Quadruped => 12,
        }
    }
    /// `nq + nv + na`.
    pub fn state_dim(self) -> usize {
        match self {
            Domain::Walker | Domain::Cheetah => 18,
            Domain::Quadruped => 57,
        }
    }
    /// Physics sub-steps per control step (`round(control_timestep / timestep)`).
    pub fn n_sub_steps(self) -> usize {
        match self {
            Domain::Walker => 10,
            Domain::Cheetah => 1,
            Domain::Quadruped => 4,
        }
    }
    fn xml_name(self) -> &'static str {
        match self {
            Domain::Walker => "walker.xml",
            Domain::Cheetah => "cheetah.xml",
            Domain::Quadruped => "quadruped.xml",
        }
    }
}

impl fmt::Display for Domain {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Domain {
    type Err = EnvError;
    fn from_str(s: &str) -> Result<Self, EnvError> {
        Domain::ALL
            .into_iter()
            .find(|d| d.name() == s)
            .ok_or_else(|| EnvError::UnknownDomain(s.to_string()))
    }
}

/// A task: a domain and one of its reward functions. Named `domain_task` (e.g. `cheetah_walk_backward`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Task {
    pub domain: Domain,
    /// Index into `domain.task_names()`.
    pub index: usize,
}

impl Task {
    /// Every task of every domain, in registry order.
    pub fn all() -> impl Iterator<Item = Task> {
        Domain::ALL.into_iter().flat_map(Domain::tasks)
    }
    /// The task's own name within its domain (`walk_backward`).
    pub fn task_name(self) -> &'static str {
        self.domain.task_names()[self.index]
    }
    /// The registry name (`cheetah_walk_backward`).
    pub fn name(self) -> String {
        format!("{}_{}", self.domain.name(), self.task_name())
    }
}

impl fmt::Display for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}_{}", self.domain.name(), self.task_name())
    }
}

impl FromStr for Task {
    type Err = EnvError;
    /// Splits at the first underscore, as ExORL does (`name.split('_', 1)`).
    fn from_str(s: &str) -> Result<Self, EnvError> {
        let (d, t) = s
            .split_once('_')
            .ok_or_else(|| EnvError::UnknownTask(s.to_string()))?;
        let domain: Domain = d
            .parse()
            .map_err(|_| EnvError::UnknownTask(s.to_string()))?;
        let index = domain
            .task_names()
            .iter()
            .position(|n| *n == t)
            .ok_or_else(|| EnvError::UnknownTask(s.to_string()))?;
        Ok(Task { domain, index })
    }
}

/// Body-mass and dof-damping multipliers for changed-dynamics experiments (environments §10).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Dynamics {
    /// Multiplier of every `body_mass`.
    pub mass: f64,
    /// Multiplier of every `dof_damping`.
    pub damping: f64,
    /// Call `mj_setConst` after scaling so derived constants (subtree masses, invweight0) are consistent.
    /// `false` reproduces the published behaviour of Jeen et al. (stale constants).
    #[serde(default = "default_true")]
    pub set_const: bool,
}

fn default_true() -> bool {
    true
}

impl Default for Dynamics {
    fn default() -> Self {
        Dynamics {
            mass: 1.0,
            damping: 1.0,
            set_const: true,
        }
    }
}

impl Dynamics {
    pub fn is_nominal(&self) -> bool {
        self.mass == 1.0 && self.damping == 1.0
    }
}

/// `mass ×K damping ×K`, with ` (no mj_setConst)` where the derived constants are left stale.
impl std::fmt::Display for Dynamics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "mass ×{} damping ×{}", self.mass, self.damping)?;
        if !self.set_const {
            write!(f, " (no mj_setConst)")?;
        }
        Ok(())
    }
}

impl FromStr for Dynamics {
    type Err = String;
    /// Parses `mass=1.5,damping=1.5[,set_const=false]`; a bare number scales both.
    fn from_str(s: &str) -> Result<Self, String> {
        let mut d = Dynamics::default();
        if let Ok(k) = s.trim().parse::<f64>() {
            d.mass = k;
            d.damping = k;
        } else {
            for part in s.split(',') {
                let (k, v) = part
                    .split_once('=')
                    .ok_or_else(|| format!("expected key=value in '{part}'"))?;
                match k.trim() {
                    "mass" => d.mass = v.trim().parse().map_err(|_| format!("bad mass '{v}'"))?,
                    "damping" => {
                        d.damping = v.trim().parse().map_err(|_| format!("bad damping '{v}'"))?
                    }
                    "set_const" => {
                        d.set_const = v
                            .trim()
                            .parse()
                            .map_err(|_| format!("bad set_const '{v}'"))?
                    }
                    other => {
                        return Err(format!(
                            "unknown dynamics key '{other}' (expected mass, damping, set_const)"
                        ));
                    }
                }
            }
        }
        if !(d.mass > 0.0 && d.mass.is_finite() && d.damping >= 0.0 && d.damping.is_finite()) {
            return Err(format!(
                "multipliers must be finite, mass > 0 and damping ≥ 0 (got '{s}')"
            ));
        }
        Ok(d)
    }
}

/// Where the MuJoCo model files live: `$FBM_MUJOCO_DIR/models`, else the folder `scripts/setup.sh` fills.
pub fn model_dir() -> Result<PathBuf, EnvError> {
    let root = std::env::var_os("FBM_MUJOCO_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("FBM_DEFAULT_MUJOCO_DIR")));
    let dir = root.join("models");
    if !dir.join("common").is_dir() {
        return Err(EnvError::MissingAssets(dir));
    }
    Ok(dir)
}

/// Where the episode-start randomness comes from. The default is a seeded `StdRng`; tests replay the exact
/// draws dm_control made to check the reset protocol bit for bit.
pub trait ResetSampler {
    /// Uniform in `[lo, hi)` (numpy's `uniform`).
    fn uniform(&mut self, lo: f64, hi: f64) -> f64;
    /// Standard normal (numpy's `randn`).
    fn normal(&mut self) -> f64;
}

impl ResetSampler for StdRng {
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.random::<f64>()
    }
    fn normal(&mut self) -> f64 {
        self.sample(StandardNormal)
    }
}

enum DomainModel {
    Walker(walker::Walker),
    Cheetah(cheetah::Cheetah),
    Quadruped(quadruped::Quadruped),
}

/// One domain's physics with its observation, rewards of every task, reset protocol and action mapping.
/// Task-agnostic: rewards are asked for by task index, which is what relabelling needs.
pub struct Simulator {
    domain: Domain,
    model: DomainModel,
    physics: Physics,
    /// `ctrl = lo + (hi - lo)/2 · (a + 1)`, with lo and hi rounded to f32 as in ExORL's action wrappers.
    ctrl_lo: Vec<f64>,
    ctrl_half_range: Vec<f64>,
    dynamics: Dynamics,
}

impl Simulator {
    /// Loads the domain's model from [`model_dir`], applies the dynamics multipliers and resets once.
    pub fn new(domain: Domain, dynamics: Dynamics) -> Result<Self, EnvError> {
        Self::from_dir(domain, dynamics, &model_dir()?)
    }

    pub fn from_dir(domain: Domain, dynamics: Dynamics, dir: &Path) -> Result<Self, EnvError> {
        physics::install_log_handler();
        let path = dir.join(domain.xml_name());
        let model = match domain {
            Domain::Quadruped => quadruped::load_model(&path)?,
            _ => MjModel::from_xml(&path)
                .map_err(|e| EnvError::Model(format!("{}: {e}", path.display())))?,
        };
        let mut physics = Physics::new(model)?;
        if !dynamics.is_nominal() {
            physics.scale_dynamics(dynamics.mass, dynamics.damping, dynamics.set_const);
        }
        let model = match domain {
            Domain::Walker => DomainModel::Walker(walker::Walker::new(&physics)?),
            Domain::Cheetah => DomainModel::Cheetah(cheetah::Cheetah::new(&physics)?),
            Domain::Quadruped => DomainModel::Quadruped(quadruped::Quadruped::new(&physics)?),
        };
        if physics.state_dim() != domain.state_dim() || physics.nu() != domain.act_dim() {
            return Err(EnvError::Model(format!(
                "{}: unexpected state or action size",
                path.display()
            )));
        }
        let range = physics.ctrl_range();
        let lo: Vec<f64> = (0..physics.nu())
            .map(|i| range[2 * i] as f32 as f64)
            .collect();
        let hi: Vec<f64> = (0..physics.nu())
            .map(|i| range[2 * i + 1] as f32 as f64)
            .collect();
        // numpy: `(orig_max - orig_min)` is a float32 difference, then divided by the float64 `(1 - (-1))`.
        let half: Vec<f64> = lo
            .iter()
            .zip(&hi)
            .map(|(l, h)| (*h as f32 - *l as f32) as f64 / 2.0)
            .collect();
        let mut sim = Simulator {
            domain,
            model,
            physics,
            ctrl_lo: lo,
            ctrl_half_range: half,
            dynamics,
        };
        sim.physics.reset_data();
        sim.physics.forward_without_actuation();
        Ok(sim)
    }

    pub fn domain(&self) -> Domain {
        self.domain
    }
    pub fn dynamics(&self) -> Dynamics {
        self.dynamics
    }
    pub fn physics(&self) -> &Physics {
        &self.physics
    }
    pub fn physics_mut(&mut self) -> &mut Physics {
        &mut self.physics
    }

    /// dm_control's `Environment.reset()` (environments §1.2): reset and forward without actuation, the task's
    /// initialisation, and forward without actuation again.
    pub fn reset(&mut self, rng: &mut dyn ResetSampler) -> Result<(), EnvError> {
        let p = &mut self.physics;
        p.reset_data();
        p.forward_without_actuation();
        match &self.model {
            DomainModel::Walker(w) => w.initialize_episode(p, rng)?,
            DomainModel::Cheetah(c) => c.initialize_episode(p, rng)?,
            DomainModel::Quadruped(q) => q.initialize_episode(p, rng)?,
        }
        p.forward_without_actuation();
        Ok(())
    }

    /// One control step: map the normalised action to ctrl, then the legacy step over `n_sub_steps` (environments §1.3, §1.4).
    pub fn step(&mut self, action: &[f32]) -> Result<(), EnvError> {
        self.set_ctrl(action)?;
        self.physics.legacy_step(self.domain.n_sub_steps());
        Ok(())
    }

    /// Writes `ctrl` from a normalised action exactly as ExORL's wrapper stack does (environments §1.4).
    pub fn set_ctrl(&mut self, action: &[f32]) -> Result<(), EnvError> {
        if action.len() != self.ctrl_lo.len() {
            return Err(EnvError::ActionLength {
                expected: self.ctrl_lo.len(),
                got: action.len(),
            });
        }
        let ctrl = self.physics.ctrl_mut();
        for i in 0..ctrl.len() {
            // numpy computes in float64 and casts to float32 (the wrapped spec's dtype), then to float64.
            ctrl[i] = (self.ctrl_lo[i] + self.ctrl_half_range[i] * (action[i] as f64 + 1.0)) as f32
                as f64;
        }
        Ok(())
    }

    /// The flat float32 observation of the current state.
    pub fn observe(&self, out: &mut [f32]) {
        assert_eq!(
            out.len(),
            self.domain.obs_dim(),
            "observation buffer of the wrong size"
        );
        match &self.model {
            DomainModel::Walker(w) => w.observe(&self.physics, out),
            DomainModel::Cheetah(c) => c.observe(&self.physics, out),
            DomainModel::Quadruped(q) => q.observe(&self.physics, out),
        }
    }
    pub fn observation(&self) -> Vec<f32> {
        let mut v = vec![0.0; self.domain.obs_dim()];
        self.observe(&mut v);
        v
    }

    /// The reward of task `index` (into `domain.task_names()`) in the current state, float64.
    pub fn reward(&self, index: usize) -> f64 {
        match &self.model {
            DomainModel::Walker(w) => w.reward(&self.physics, index),
            DomainModel::Cheetah(c) => c.reward(&self.physics, index),
            DomainModel::Quadruped(q) => q.reward(&self.physics, index),
        }
    }
    /// The reward of every task of the domain, in registry order.
    pub fn rewards(&self) -> Vec<f64> {
        (0..self.domain.task_names().len())
            .map(|i| self.reward(i))
            .collect()
    }

    pub fn state(&self) -> Vec<f64> {
        self.physics.state()
    }
    /// Imposes a stored physics state with the relabelling semantics of environments §7.
    pub fn set_state(&mut self, state: &[f64]) -> Result<(), EnvError> {
        self.physics.set_state_reset_context(state)
    }
}

/// What a step or reset returns besides the observation.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepInfo {
    /// Task reward in [0, 1]; 0 on reset.
    pub reward: f64,
    /// True on the 1000th step.
    pub last: bool,
}

/// An episodic environment with float32 observations and normalised actions in [-1, 1].
pub trait Environment {
    fn obs_dim(&self) -> usize;
    fn act_dim(&self) -> usize;
    /// Starts an episode; writes the first observation.
    fn reset(&mut self, obs: &mut [f32]) -> Result<(), EnvError>;
    /// Applies `action`; writes the next observation.
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepInfo, EnvError>;
    /// The underlying simulator (true state, physics, relabelling).
    fn simulator(&self) -> &Simulator;
}

/// A task bound to a simulator, with a seeded reset stream and the 1000-step episode limit.
pub struct Env {
    sim: Simulator,
    task: Task,
    rng: StdRng,
    steps: usize,
}

impl Env {
    pub fn new(task: Task, seed: u64, dynamics: Dynamics) -> Result<Self, EnvError> {
        Ok(Env {
            sim: Simulator::new(task.domain, dynamics)?,
            task,
            rng: StdRng::seed_from_u64(seed),
            steps: 0,
        })
    }
    pub fn task(&self) -> Task {
        self.task
    }
    pub fn steps(&self) -> usize {
        self.steps
    }
}

impl Environment for Env {
    fn obs_dim(&self) -> usize {
        self.task.domain.obs_dim()
    }
    fn act_dim(&self) -> usize {
        self.task.domain.act_dim()
    }
    fn reset(&mut self, obs: &mut [f32]) -> Result<(), EnvError> {
        self.sim.reset(&mut self.rng)?;
        self.steps = 0;
        self.sim.observe(obs);
        Ok(())
    }
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepInfo, EnvError> {
        assert!(
            self.steps < EPISODE_STEPS,
            "step called after the episode ended; call reset first"
        );
        self.sim.step(action)?;
        self.steps += 1;
        self.sim.observe(obs);
        Ok(StepInfo {
            reward: self.sim.reward(self.task.index),
            last: self.steps >= EPISODE_STEPS,
        })
    }
    fn simulator(&self) -> &Simulator {
        &self.sim
    }
}
