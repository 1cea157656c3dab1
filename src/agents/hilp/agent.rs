//! HILP and HILP-M behind the agent interface: their `[agent]` section, construction, the step on a sampled
//! batch (Burn's autodiff or the fused CPU engine), their checkpoint files, and their inference side (z by
//! least squares on φ, FB's actor policy: flat, or the memory's state carried over the episode).

use std::path::Path;

use burn::module::AutodiffModule;
use burn::prelude::Backend;
use burn::tensor::backend::AutodiffBackend;
use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};

use super::fused::FusedHilp;
use super::{
    HilpAgent, HilpConfig, HilpInputs, HilpMetrics, HilpNets, Phi, PhiNets, centred, infer_z,
};
use crate::agents::core::agent::ActorCritic;
use crate::agents::core::nets::{Actor, ForwardMap, Inputs, MemoryModel};
use crate::agents::core::policy::ActorPolicy;
use crate::agents::core::step::StepNoise;
use crate::agents::records::{load_module, load_optim, save_module, save_optim};
use crate::agents::registry::Reads;
use crate::agents::{
    Agent, AgentError, Batch, BatchSpec, Dims, Engine, LabelInput, Method, Metrics, Policy,
    ZeroShot, on_engine,
};
use crate::nn::{tensor2, to_vec};

/// `[agent]` of HILP and HILP-M as `method` reads it: [`HilpConfig`] with unknown keys rejected and
/// defaults filled in, `memory` set for HILP-M alone (HILP drops another method's `[agent.memory]`), then
/// checked.
pub fn parse_config(method: Method, section: &toml::Table) -> Result<HilpConfig, String> {
    let mut cfg: HilpConfig = toml::Value::Table(section.clone())
        .try_into()
        .map_err(|e: toml::de::Error| format!("[agent]: {}", e.message()))?;
    cfg.memory = (method.entry().reads == Reads::Memory).then(|| cfg.memory.unwrap_or_default());
    if let Some(m) = cfg.memory {
        if m.l == 0 || m.l_b == 0 || m.gru_dim == 0 {
            return Err(
                "agent.memory.l, agent.memory.l_b and agent.memory.gru_dim must be at least 1"
                    .into(),
            );
        }
        if m.model != MemoryModel::Gru {
            return Err(format!(
                "agent.memory.model = {:?}: HILP-M has the GRU memory only",
                m.model
            ));
        }
        if m.actor_obs_z {
            return Err(
                "agent.memory.actor_obs_z is FB-M's (o, z) memory of the actor; HILP-M's actor has none: remove it"
                    .into(),
            );
        }
        if m.b_relu {
            return Err(
                "agent.memory.b_relu is FB-M's ReLU before B's normalisation; HILP-M's φ has none: remove it"
                    .into(),
            );
        }
    }
    if cfg.batch_size < 2 {
        return Err("agent.batch_size must be at least 2".into());
    }
    let g = cfg.goals;
    let probability = |p: f64| (0.0..=1.0).contains(&p);
    if !(probability(g.p_cur) && probability(g.p_rand) && g.p_cur + g.p_rand <= 1.0) {
        return Err(
            "agent.goals.p_cur and agent.goals.p_rand must be probabilities with p_cur + p_rand ≤ 1"
                .into(),
        );
    }
    if !(0.0..1.0).contains(&g.future) {
        return Err("agent.goals.future must be in [0, 1)".into());
    }
    if !(0.0..=1.0).contains(&cfg.expectile) {
        return Err("agent.expectile must be in [0, 1]".into());
    }
    Ok(cfg)
}

/// What the networks read: HILP-M's memory, or flat transitions, as the resolved config says.
pub fn inputs(cfg: &HilpConfig) -> Inputs {
    match cfg.memory {
        Some(m) => Inputs::Memory(m),
        None => Inputs::Flat,
    }
}

pub fn build<B: AutodiffBackend>(
    cfg: &HilpConfig,
    dims: Dims,
    engine: Engine,
    seed: u64,
    device: &B::Device,
) -> Result<Box<dyn Agent>, AgentError> {
    let agent = HilpAgent::<B>::with_inputs(
        *cfg,
        inputs(cfg),
        dims.obs,
        dims.act,
        dims.goal,
        seed,
        device,
    );
    Ok(on_engine(agent, engine))
}

impl HilpMetrics {
    /// The named metrics of the interface.
    pub fn named(&self) -> Metrics {
        Metrics(vec![
            ("hilp/phi_loss", self.phi_loss),
            ("hilp/phi_v", self.phi_v),
            ("hilp/phi_adv", self.phi_adv),
            ("sf/loss", self.sf_loss),
            ("actor/loss", self.actor_loss),
            ("actor/q", self.q),
        ])
    }
}

impl<B: AutodiffBackend> HilpAgent<B> {
    fn dims(&self) -> Dims {
        Dims {
            obs: self.obs_dim,
            act: self.act_dim,
            goal: self.goal_dim,
        }
    }
}

/// HILP's place in the interface: `Agent` and `FusedPair` follow from this (`agents::core::agent`).
impl<B: AutodiffBackend> ActorCritic for HilpAgent<B> {
    type Inputs = HilpInputs;
    type Engine = FusedHilp;
    fn batch_spec(&self) -> BatchSpec {
        let (batch, goals) = (self.cfg.batch_size, self.cfg.goals);
        match self.inputs.window() {
            None => BatchSpec::Hilp { batch, goals },
            Some(window) => BatchSpec::HilpWindows {
                batch,
                goals,
                window,
            },
        }
    }
    /// The network inputs of a sampled batch and the step's random draws (drawn after the batch).
    fn prepare(&self, batch: &Batch, rng: &mut StdRng) -> (HilpInputs, StepNoise) {
        let (od, ad, gd) = (self.obs_dim, self.act_dim, self.goal_dim);
        let inputs = match (batch, self.inputs) {
            (Batch::Hilp(b), Inputs::Flat) => HilpInputs::new(b, od, ad),
            (Batch::HilpWindows(w), inputs @ Inputs::Memory(_)) => {
                HilpInputs::windows(w, inputs, od, ad, gd)
            }
            _ => panic!("a batch of another kind than batch_spec asked for"),
        };
        let c = &self.cfg;
        let noise = StepNoise::sample(
            c.batch_size,
            c.archi.z_dim,
            self.act_dim,
            c.z_mix_ratio,
            c.actor_noise_std,
            rng,
        );
        (inputs, noise)
    }
    fn burn_step(&mut self, x: &HilpInputs, noise: &StepNoise) -> Metrics {
        HilpAgent::step(self, x, noise).named()
    }
    fn engine_step(engine: &mut FusedHilp, x: &HilpInputs, noise: &StepNoise) -> Metrics {
        engine.step(x, noise).named()
    }
    fn set_read_metrics(&mut self, on: bool) {
        self.read_metrics = on;
    }
    fn reads_metrics(&self) -> bool {
        self.read_metrics
    }
    fn to_engine(&self) -> FusedHilp {
        FusedHilp::from_agent(self)
    }
    fn take_from(&mut self, engine: &FusedHilp) {
        engine.export_into(self);
    }
    fn save_files(&self, dir: &Path) -> Result<(), AgentError> {
        save_files(self, dir)
    }
    fn zero_shot_model(&self) -> Box<dyn ZeroShot> {
        Box::new(HilpZeroShot {
            phi: self.phi.phi1.valid(),
            actor: self.actor.valid(),
            running_mean: self.running_mean.clone(),
            z_dim: self.cfg.archi.z_dim,
            inputs: self.inputs,
            dims: self.dims(),
            device: self.device.clone(),
        })
    }
}

// ------------------------------------------------------------------------------------------------ inference

/// HILP's inference side: φ_1 and φ̄ for task inference, the actor for acting.
pub struct HilpZeroShot<B: Backend> {
    pub phi: Phi<B>,
    pub actor: Actor<B>,
    pub running_mean: Vec<f32>,
    pub z_dim: usize,
    /// Flat (HILP) or HILP-M's memory.
    pub inputs: Inputs,
    pub dims: Dims,
    pub device: B::Device,
}

impl<B: Backend> HilpZeroShot<B> {
    /// The centred features φ_1(g) − φ̄ of goals (HILP-M: B's windows ending there), in chunks.
    /// `[K·g] -> [K·d]`.
    pub fn features(&self, goals: &[f32]) -> Vec<f32> {
        let g = self.inputs.b_dim(self.dims.goal, self.dims.act);
        let mut out = Vec::with_capacity(goals.len() / g * self.z_dim);
        for chunk in goals.chunks(4096 * g) {
            let phi = self
                .phi
                .forward(tensor2(chunk, chunk.len() / g, g, &self.device));
            out.extend(centred(&to_vec(phi), &self.running_mean));
        }
        out
    }
}

impl<B: Backend> ZeroShot for HilpZeroShot<B> {
    fn z_dim(&self) -> usize {
        self.z_dim
    }
    fn label_input(&self) -> LabelInput {
        self.inputs.label_input()
    }
    fn infer_z(&self, labels: &[f32], _t_last: &[usize], rewards: &[f32]) -> Vec<f32> {
        infer_z(&self.features(labels), rewards, self.z_dim)
    }
    fn infer_goal_z(&self, label: &[f32], _t_last: usize) -> Vec<f32> {
        let phi: Vec<f64> = self.features(label).iter().map(|&x| x as f64).collect();
        assert_eq!(phi.len(), self.z_dim, "one goal");
        crate::nn::linalg::to_sqrt_d(&phi)
    }
    fn policy(&self, z: Vec<f32>) -> Box<dyn Policy + '_> {
        Box::new(ActorPolicy::new(
            &self.actor,
            self.inputs,
            self.z_dim,
            self.dims,
            &self.device,
            z,
        ))
    }
}

// ------------------------------------------------------------------------------------------ checkpoint files

/// `hilp.json`: the state that is not a Burn module.
#[derive(Serialize, Deserialize)]
struct HilpState {
    running_mean: Vec<f32>,
}

/// `phi.mpk`, `phi_target.mpk`, `sf.mpk`, `sf_target.mpk`, `actor.mpk`, `phi_optim.mpk`, `sf_optim.mpk`,
/// `actor_optim.mpk` and `hilp.json` (the running mean φ̄).
fn save_files<B: AutodiffBackend>(agent: &HilpAgent<B>, dir: &Path) -> Result<(), AgentError> {
    save_module(&agent.phi, dir, "phi")?;
    save_module(&agent.phi_target, dir, "phi_target")?;
    save_module(&agent.sf, dir, "sf")?;
    save_module(&agent.sf_target, dir, "sf_target")?;
    save_module(&agent.actor, dir, "actor")?;
    save_optim(&agent.phi_optim, dir, "phi_optim")?;
    save_optim(&agent.sf_optim, dir, "sf_optim")?;
    save_optim(&agent.actor_optim, dir, "actor_optim")?;
    let state = HilpState {
        running_mean: agent.running_mean.clone(),
    };
    let json = serde_json::to_string(&state).expect("plain numbers");
    std::fs::write(dir.join("hilp.json"), json)
        .map_err(|e| AgentError::file(&dir.join("hilp.json"), format!("cannot write ({e})")))
}

fn load_state(dir: &Path, d: usize) -> Result<Vec<f32>, AgentError> {
    let path = dir.join("hilp.json");
    let text = std::fs::read_to_string(&path)
        .map_err(|e| AgentError::file(&path, format!("cannot read ({e})")))?;
    let state: HilpState = serde_json::from_str(&text)
        .map_err(|e| AgentError::file(&path, format!("is not HILP's state ({e})")))?;
    if state.running_mean.len() != d {
        return Err(AgentError::file(
            &path,
            format!(
                "holds a running mean of {} values for d = {d}: the checkpoint is of another architecture",
                state.running_mean.len()
            ),
        ));
    }
    Ok(state.running_mean)
}

pub fn load_zero_shot<B: Backend>(
    cfg: &HilpConfig,
    dims: Dims,
    dir: &Path,
    device: &B::Device,
) -> Result<Box<dyn ZeroShot>, AgentError> {
    let cfg = *cfg;
    let inputs = inputs(&cfg);
    let nets = HilpNets::<B>::new(&cfg, inputs, (dims.obs, dims.act, dims.goal), device);
    let phi = load_module(nets.phi, dir, "phi", device)?;
    Ok(Box::new(HilpZeroShot {
        phi: phi.phi1,
        actor: load_module(nets.actor, dir, "actor", device)?,
        running_mean: load_state(dir, cfg.archi.z_dim)?,
        z_dim: cfg.archi.z_dim,
        inputs,
        dims,
        device: device.clone(),
    }))
}

/// The Burn training agent of a checkpoint (weights, targets, the three Adam states, φ̄).
pub fn load_hilp_agent<B: AutodiffBackend>(
    cfg: &HilpConfig,
    dims: Dims,
    dir: &Path,
    device: &B::Device,
) -> Result<HilpAgent<B>, AgentError> {
    let cfg = *cfg;
    let inputs = inputs(&cfg);
    let widths = (dims.obs, dims.act, dims.goal);
    let fresh = HilpNets::<B>::new(&cfg, inputs, widths, device);
    let nets = HilpNets {
        phi: load_module(fresh.phi, dir, "phi", device)?,
        sf: load_module(fresh.sf, dir, "sf", device)?,
        actor: load_module(fresh.actor, dir, "actor", device)?,
    };
    let targets = HilpNets::<B::InnerBackend>::new(&cfg, inputs, widths, device);
    let phi_target: PhiNets<B::InnerBackend> = load_module(targets.phi, dir, "phi_target", device)?;
    let sf_target: ForwardMap<B::InnerBackend> = load_module(targets.sf, dir, "sf_target", device)?;
    let mean = load_state(dir, cfg.archi.z_dim)?;
    let mut agent = HilpAgent::assemble(
        cfg,
        inputs,
        nets,
        phi_target,
        sf_target,
        mean,
        (dims.obs, dims.act, dims.goal),
        device,
    );
    agent.phi_optim = load_optim(agent.phi_optim, dir, "phi_optim", device)?;
    agent.sf_optim = load_optim(agent.sf_optim, dir, "sf_optim", device)?;
    agent.actor_optim = load_optim(agent.actor_optim, dir, "actor_optim", device)?;
    Ok(agent)
}

pub fn load<B: AutodiffBackend>(
    cfg: &HilpConfig,
    dims: Dims,
    engine: Engine,
    dir: &Path,
    device: &B::Device,
) -> Result<Box<dyn Agent>, AgentError> {
    Ok(on_engine(
        load_hilp_agent::<B>(cfg, dims, dir, device)?,
        engine,
    ))
}
