//! FB, the oracle, FB-stack and FB-M behind the agent interface: their `[agent]` section, construction, the
//! training step on a sampled batch (Burn's autodiff or the fused CPU engine), and their checkpoint files.

use std::path::Path;

use burn::module::AutodiffModule;
use burn::prelude::Backend;
use burn::tensor::backend::AutodiffBackend;
use rand::rngs::StdRng;

use super::fused::FusedFb;
use super::policy::FbZeroShot;
use super::{FbAgent, FbConfig, FbMetrics, FbModel, StepInputs, StepNoise};
use crate::agents::core::agent::ActorCritic;
use crate::agents::core::nets::{BackwardMap, ForwardMap, Inputs, MemoryModel, MemoryOn};
use crate::agents::records::{load_module, load_optim, save_module, save_optim};
use crate::agents::registry::Reads;
use crate::agents::{
    Agent, AgentError, Batch, BatchSpec, Dims, Engine, Method, Metrics, ZeroShot, on_engine,
};

/// `[agent]` of FB, the oracle, FB-stack and FB-M as `method` reads it: [`FbConfig`] with unknown keys
/// rejected and defaults filled in, `stack` set for FB-stack alone and `memory` for FB-M alone (another
/// method's section, as a sweep's shared base config gives, is dropped), then checked.
pub fn parse_config(method: Method, section: &toml::Table) -> Result<FbConfig, String> {
    let mut cfg: FbConfig = toml::Value::Table(section.clone())
        .try_into()
        .map_err(|e: toml::de::Error| format!("[agent]: {}", e.message()))?;
    let reads = method.entry().reads;
    cfg.stack = (reads == Reads::Stack).then(|| cfg.stack.unwrap_or_default());
    cfg.memory = (reads == Reads::Memory).then(|| cfg.memory.unwrap_or_default());
    if let Some(s) = cfg.stack
        && (s.l == 0 || s.l_b == 0)
    {
        return Err("agent.stack.l and agent.stack.l_b must be at least 1".into());
    }
    if let Some(m) = cfg.memory {
        if m.l == 0 || m.l_b == 0 || m.gru_dim == 0 || m.s4d_modes == 0 {
            return Err(
                "agent.memory.l, agent.memory.l_b, agent.memory.gru_dim and agent.memory.s4d_modes must be at least 1"
                    .into(),
            );
        }
        if m.model == MemoryModel::Transformer {
            m.transformer.check()?;
        }
        if m.actor_obs_z && m.on == MemoryOn::B {
            return Err(
                "agent.memory.actor_obs_z is the actor's (o, z) memory: it needs agent.memory.on = \"all\" or \"f_pi\", where the actor has memory"
                    .into(),
            );
        }
    }
    if cfg.batch_size < 2 {
        return Err("agent.batch_size must be at least 2".into());
    }
    Ok(cfg)
}

/// What the networks read: FB-stack's windows, FB-M's memory, or flat transitions (FB and the oracle), as
/// the resolved config says ([`parse_config`] sets at most one of the two).
pub fn inputs(cfg: &FbConfig) -> Inputs {
    match (cfg.stack, cfg.memory) {
        (Some(s), _) => Inputs::Stack(s),
        (None, Some(m)) => Inputs::Memory(m),
        (None, None) => Inputs::Flat,
    }
}

/// The fused engine has every memory model (GRU, S4d, transformer) but not the actor's (o, z) memory (the
/// registry's `check_engine` asks before it builds or loads an agent).
pub fn engine_supports(cfg: &FbConfig, engine: Engine) -> Result<(), String> {
    if engine == Engine::Fused && cfg.memory.is_some_and(|m| m.actor_obs_z) {
        return Err(
            "the fused engine has no (o, z) memory for the actor (agent.memory.actor_obs_z): train it with run.backend = \"ndarray\" or \"wgpu\" (--backend)"
                .into(),
        );
    }
    Ok(())
}

pub fn build<B: AutodiffBackend>(
    cfg: &FbConfig,
    dims: Dims,
    engine: Engine,
    seed: u64,
    device: &B::Device,
) -> Result<Box<dyn Agent>, AgentError> {
    let agent = FbAgent::<B>::with_inputs(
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

impl FbMetrics {
    /// The named metrics of the interface.
    pub fn named(&self) -> Metrics {
        Metrics(vec![
            ("fb/loss", self.fb_loss),
            ("fb/diag", self.fb_diag),
            ("fb/offdiag", self.fb_offdiag),
            ("ortho/loss", self.ortho_loss),
            ("ortho/offdiag", self.ortho_offdiag),
            ("actor/loss", self.actor_loss),
            ("actor/q", self.q),
        ])
    }
}

/// FB's place in the interface: `Agent` and `FusedPair` follow from this (`agents::core::agent`).
impl<B: AutodiffBackend> ActorCritic for FbAgent<B> {
    type Inputs = StepInputs;
    type Engine = FusedFb;
    fn batch_spec(&self) -> BatchSpec {
        let batch = self.cfg.batch_size;
        match self.model.inputs.window() {
            None => BatchSpec::Transitions { batch },
            Some(window) => BatchSpec::Windows { batch, window },
        }
    }
    /// The network inputs of a sampled batch and the step's random draws (drawn after the batch).
    fn prepare(&self, batch: &Batch, rng: &mut StdRng) -> (StepInputs, StepNoise) {
        let (od, ad) = (self.obs_dim, self.act_dim);
        let inputs = match (batch, self.model.inputs) {
            (Batch::Transitions(t), Inputs::Flat) => StepInputs::transitions(t, od, ad),
            (Batch::Windows(w), inputs @ (Inputs::Stack(_) | Inputs::Memory(_))) => {
                StepInputs::windows(w, inputs, od, ad, self.goal_dim)
            }
            _ => panic!("a batch of another kind than batch_spec asked for"),
        };
        let mut noise = self
            .cfg
            .draw_noise(self.cfg.batch_size, self.cfg.archi.z_dim, ad, rng);
        if self.model.has_dropout() {
            noise.dropout_seed = Some(rand::Rng::random(rng));
        }
        (inputs, noise)
    }
    fn burn_step(&mut self, x: &StepInputs, noise: &StepNoise) -> Metrics {
        FbAgent::step(self, x, noise).named()
    }
    fn engine_step(engine: &mut FusedFb, x: &StepInputs, noise: &StepNoise) -> Metrics {
        engine.step(x, noise).named()
    }
    fn set_read_metrics(&mut self, on: bool) {
        self.read_metrics = on;
    }
    fn reads_metrics(&self) -> bool {
        self.read_metrics
    }
    fn to_engine(&self) -> FusedFb {
        FusedFb::from_agent(self)
    }
    fn take_from(&mut self, engine: &FusedFb) {
        engine.export_into(self);
    }
    fn save_files(&self, dir: &Path) -> Result<(), AgentError> {
        save_files(self, dir)
    }
    fn zero_shot_model(&self) -> Box<dyn ZeroShot> {
        Box::new(FbZeroShot {
            model: self.model.valid().train_mode(false),
            dims: Dims {
                obs: self.obs_dim,
                act: self.act_dim,
                goal: self.goal_dim,
            },
            device: self.device.clone(),
        })
    }
}

// ------------------------------------------------------------------------------------------ checkpoint files

/// `model.mpk` (F, B, actor), `f_target.mpk`, `b_target.mpk`, `fb_optim.mpk`, `actor_optim.mpk`.
fn save_files<B: AutodiffBackend>(agent: &FbAgent<B>, dir: &Path) -> Result<(), AgentError> {
    save_module(&agent.model, dir, "model")?;
    save_module(&agent.f_target, dir, "f_target")?;
    save_module(&agent.b_target, dir, "b_target")?;
    save_optim(&agent.fb_optim, dir, "fb_optim")?;
    save_optim(&agent.actor_optim, dir, "actor_optim")
}

fn load_model<B: Backend>(
    cfg: &FbConfig,
    dims: Dims,
    dir: &Path,
    device: &B::Device,
) -> Result<FbModel<B>, AgentError> {
    let fresh = FbModel::<B>::with_inputs(
        dims.obs,
        dims.act,
        dims.goal,
        &cfg.archi,
        inputs(cfg),
        device,
    );
    load_module(fresh, dir, "model", device)
}

pub fn load_zero_shot<B: Backend>(
    cfg: &FbConfig,
    dims: Dims,
    dir: &Path,
    device: &B::Device,
) -> Result<Box<dyn ZeroShot>, AgentError> {
    Ok(Box::new(FbZeroShot {
        model: load_model::<B>(cfg, dims, dir, device)?,
        dims,
        device: device.clone(),
    }))
}

/// The Burn training agent of a checkpoint (weights, targets, both Adam states).
pub fn load_fb_agent<B: AutodiffBackend>(
    cfg: &FbConfig,
    dims: Dims,
    dir: &Path,
    device: &B::Device,
) -> Result<FbAgent<B>, AgentError> {
    let cfg = *cfg;
    let model = load_model::<B>(&cfg, dims, dir, device)?;
    let (a, inp) = (&cfg.archi, inputs(&cfg));
    let f_target = ForwardMap::<B::InnerBackend>::new(dims.obs, dims.act, a, inp, device);
    let f_target = load_module(f_target, dir, "f_target", device)?;
    let b_target = BackwardMap::<B::InnerBackend>::new(dims.goal, dims.act, a, inp, device);
    let b_target = load_module(b_target, dir, "b_target", device)?;
    let mut agent = FbAgent::assemble(cfg, model, (f_target, b_target), dims, device);
    agent.fb_optim = load_optim(agent.fb_optim, dir, "fb_optim", device)?;
    agent.actor_optim = load_optim(agent.actor_optim, dir, "actor_optim", device)?;
    Ok(agent)
}

pub fn load<B: AutodiffBackend>(
    cfg: &FbConfig,
    dims: Dims,
    engine: Engine,
    dir: &Path,
    device: &B::Device,
) -> Result<Box<dyn Agent>, AgentError> {
    Ok(on_engine(
        load_fb_agent::<B>(cfg, dims, dir, device)?,
        engine,
    ))
}
