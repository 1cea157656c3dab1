//! The one piece of glue between an actor-critic method's folder and the agent interface: a folder
//! implements [`ActorCritic`] (its batch, how a batch becomes its networks' inputs, its step on Burn and on
//! the fused engine, its files, its inference model), and [`Agent`] and [`FusedPair`] follow from it here,
//! once for every method, so that `build` and `load` hand the agent to `agents::on_engine` as it is.

use std::path::Path;

use rand::rngs::StdRng;

use super::step::StepNoise;
use crate::agents::{Agent, AgentError, Batch, BatchSpec, FusedPair, Metrics, ZeroShot};

/// What an actor-critic agent (Burn) provides to train on either engine.
pub trait ActorCritic {
    /// Its networks' rows of one batch (`StepInputs`, `HilpInputs`).
    type Inputs;
    /// Its fused CPU engine.
    type Engine;
    /// What to sample for a step.
    fn batch_spec(&self) -> BatchSpec;
    /// The network inputs of a sampled batch and the step's random draws (drawn after the batch).
    fn prepare(&self, batch: &Batch, rng: &mut StdRng) -> (Self::Inputs, StepNoise);
    /// One update on Burn. Its metrics are read back only while `read_metrics` is on.
    fn burn_step(&mut self, x: &Self::Inputs, noise: &StepNoise) -> Metrics;
    /// One update on the fused engine (its metrics are on the host anyway).
    fn engine_step(engine: &mut Self::Engine, x: &Self::Inputs, noise: &StepNoise) -> Metrics;
    /// Whether the next Burn updates read their metrics back (see [`Agent::read_metrics`]).
    fn set_read_metrics(&mut self, on: bool);
    /// Whether they do now.
    fn reads_metrics(&self) -> bool;
    /// The engine holding exactly this agent's state.
    fn to_engine(&self) -> Self::Engine;
    /// Writes the engine's state into this agent.
    fn take_from(&mut self, engine: &Self::Engine);
    /// The checkpoint files (see [`Agent::save`]).
    fn save_files(&self, dir: &Path) -> Result<(), AgentError>;
    /// The inference model of the current state.
    fn zero_shot_model(&self) -> Box<dyn ZeroShot>;
}

impl<A: ActorCritic> Agent for A {
    fn batch_spec(&self) -> BatchSpec {
        ActorCritic::batch_spec(self)
    }
    fn step(&mut self, batch: &Batch, rng: &mut StdRng) -> Metrics {
        let (inputs, noise) = self.prepare(batch, rng);
        let metrics = self.burn_step(&inputs, &noise);
        crate::agents::asked_metrics(self.reads_metrics(), || metrics)
    }
    fn read_metrics(&mut self, on: bool) {
        self.set_read_metrics(on);
    }
    fn save(&mut self, dir: &Path) -> Result<(), AgentError> {
        self.save_files(dir)
    }
    fn zero_shot(&mut self) -> Box<dyn ZeroShot> {
        self.zero_shot_model()
    }
}

impl<A: ActorCritic> FusedPair for A {
    type Engine = <A as ActorCritic>::Engine;
    fn to_engine(&self) -> Self::Engine {
        ActorCritic::to_engine(self)
    }
    fn step_on(&self, engine: &mut Self::Engine, batch: &Batch, rng: &mut StdRng) -> Metrics {
        let (inputs, noise) = self.prepare(batch, rng);
        A::engine_step(engine, &inputs, &noise)
    }
    fn take_from(&mut self, engine: &Self::Engine) {
        ActorCritic::take_from(self, engine);
    }
}
