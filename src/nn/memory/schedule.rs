//! The memory's training-time schedule: what a memory asks of a training update besides its forward passes,
//! so that an agent's step reads as its method's update whatever the memory (algorithms §5.8, §9 item 21).
//!
//! Only the transformer asks anything; for every other memory (and for flat inputs) each point below is a
//! no-op. It asks for three things:
//!
//! - **Power iteration** of its σ-reparameterised weights: before every forward pass of every network,
//!   online and target ([`Power::EveryForward`], the reference), or once per update before the losses
//!   ([`Power::PerUpdate`], fbm's earlier choice). A step calls [`Schedule::before_pass`] in front of each
//!   network's pass and [`Schedule::per_update`] once at its start; the schedule runs the power step at the
//!   points its mode names.
//! - **How the targets follow the online networks**: under `EveryForward`, u and v are each network's own
//!   buffers, so Polyak averaging leaves the targets' alone ([`Schedule::follow`]).
//! - **Dropout**: each training pass draws its own masks from a named stream of the update's seed
//!   ([`Pass`]); the passes on the autodiff graph always, those off it (z mixing, the target) only in the
//!   reference's train mode ([`Schedule::dropout`]).

use burn::module::AutodiffModule;
use burn::prelude::Backend;
use burn::tensor::backend::AutodiffBackend;

use super::{Power, TransformerConfig};
use crate::nn::fused::memory::dropout_stream;
use crate::nn::{polyak, polyak_trainable};

/// A network whose memory may hold σ-reparameterised weights: one power-iteration step of them (the identity
/// for every memory but the transformer).
pub trait PowerIterated: Clone {
    fn power_step(self) -> Self;
}

/// One training forward pass of an FB update, named for its dropout stream.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pass {
    /// F(s, a, z) in the FB loss (on the graph).
    OnlineF,
    /// B(g') in the FB loss (on the graph).
    OnlineB,
    /// The actor's μ(s', z) in the actor loss (on the graph).
    ActorLoss,
    /// F(s', a, z) through which the actor loss flows (on the graph).
    ActorLossF,
    /// B of the permuted goals that replace the mixed rows' z (off the graph).
    MixB,
    /// The actor's target action a' ~ π(s', z) (off the graph).
    TargetActor,
    /// The target F̄(s', a', z) (off the graph).
    TargetF,
    /// The target B̄(g') (off the graph).
    TargetB,
}

impl Pass {
    /// The stream's number: fixed, since a run's masks (and so its numbers) depend on it.
    fn stream(self) -> u64 {
        match self {
            Pass::OnlineF => 1,
            Pass::OnlineB => 2,
            Pass::ActorLoss => 3,
            Pass::ActorLossF => 4,
            Pass::MixB => 5,
            Pass::TargetActor => 6,
            Pass::TargetF => 7,
            Pass::TargetB => 8,
        }
    }

    fn on_graph(self) -> bool {
        matches!(
            self,
            Pass::OnlineF | Pass::OnlineB | Pass::ActorLoss | Pass::ActorLossF
        )
    }
}

/// One update's schedule: the memory's transformer settings (none without one) and the update's dropout
/// seed.
#[derive(Clone, Copy, Debug)]
pub struct Schedule {
    power: Option<Power>,
    train_mode_dropout: bool,
    dropout_seed: Option<u64>,
}

impl Schedule {
    /// The schedule of a network set whose memory is `transformer` (`None`: any other memory, or none),
    /// for an update drawn with `dropout_seed`.
    pub fn new(transformer: Option<TransformerConfig>, dropout_seed: Option<u64>) -> Self {
        Schedule {
            power: transformer.map(|t| t.power),
            train_mode_dropout: transformer.is_some_and(|t| t.train_mode_dropout),
            dropout_seed,
        }
    }

    /// Whether the power iteration runs before every forward pass.
    fn every_pass(&self) -> bool {
        self.power == Some(Power::EveryForward)
    }

    /// Runs `power_step` once at the start of an update when the memory steps once per update.
    pub fn per_update_with(&self, power_step: impl FnOnce()) {
        if self.power == Some(Power::PerUpdate) {
            power_step();
        }
    }

    /// Runs `power_step` in front of a network's forward pass when the memory steps before every pass.
    pub fn before_pass_with(&self, power_step: impl FnOnce()) {
        if self.every_pass() {
            power_step();
        }
    }

    /// [`Schedule::per_update_with`] on a Burn module.
    pub fn per_update<M: PowerIterated>(&self, net: &mut M) {
        self.per_update_with(|| *net = net.clone().power_step());
    }

    /// [`Schedule::before_pass_with`] on a Burn module.
    pub fn before_pass<M: PowerIterated>(&self, net: &mut M) {
        self.before_pass_with(|| *net = net.clone().power_step());
    }

    /// The Polyak update `θ̄ ← τ θ + (1 - τ) θ̄` of a target from its online module; under
    /// [`Power::EveryForward`] over the trainable parameters only (the target keeps its own u and v).
    pub fn follow<B, M>(&self, target: M::InnerModule, online: &M, tau: f64) -> M::InnerModule
    where
        B: AutodiffBackend,
        M: AutodiffModule<B>,
    {
        if self.every_pass() {
            polyak_trainable(target, online, tau)
        } else {
            polyak(target, &online.valid(), tau)
        }
    }

    /// [`Schedule::follow`] on the fused engine's buffers: `frozen` are the `(offset, length)` ranges of u
    /// and v.
    pub fn follow_fused(
        &self,
        target: &mut [f32],
        online: &[f32],
        tau: f32,
        frozen: &[(usize, usize)],
    ) {
        if self.every_pass() {
            crate::nn::fused::optim::polyak_except(target, online, tau, frozen);
        } else {
            crate::nn::fused::optim::polyak(target, online, tau);
        }
    }

    /// The seed of a pass's dropout masks (the fused engine's): `None` when the update draws none or the pass
    /// is off the graph outside the train mode.
    pub fn dropout(&self, pass: Pass) -> Option<u64> {
        self.dropout_seed
            .filter(|_| pass.on_graph() || self.train_mode_dropout)
            .map(|seed| dropout_stream(seed, pass.stream()))
    }

    /// Seeds Burn's generator, from which the Burn modules draw their dropout masks, once per update (so that
    /// a resumed run draws the same masks).
    pub fn seed_burn_dropout<B: Backend>(&self, device: &B::Device) {
        if let Some(seed) = self.dropout_seed {
            B::seed(device, seed);
        }
    }

    /// Whether a pass can differ from an earlier pass of the same network on the same inputs: a power step
    /// runs before it, or it draws masks of its own.
    pub fn distinct(&self, pass: Pass) -> bool {
        self.every_pass() || self.dropout(pass).is_some()
    }
}
