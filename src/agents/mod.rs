//! Behaviour foundation models in Burn. Knows tensors and networks, nothing of files or simulators.
//!
//! - [`nets`]: MLP trunks, preprocessors, F, B, the actor.
//! - [`fb`]: FB / FB-stack's losses and training step (`FbAgent`) and the inference model (`FbModel`).

pub mod fb;
pub mod nets;
