//! What the actor-critic zero-shot methods share (FB, the oracle, FB-stack, FB-M, HILP, HILP-M): the
//! networks over `nn::memory` encoders ([`nets`]: F, B, the actor, their inputs), a training step's inputs,
//! random draws and actor loss ([`step`]), the same networks on the fused engine ([`fused`]) and the
//! actor's evaluation policy ([`policy`]), and the glue that makes a method an `Agent` on either engine
//! ([`agent`]: a folder implements `ActorCritic`). A method's folder keeps its own losses and step, and
//! imports these; no method folder imports another.

pub mod agent;
pub mod fused;
pub mod nets;
pub mod policy;
pub mod step;
