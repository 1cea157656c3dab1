//! Behaviour foundation models in Burn. Knows tensors and networks, nothing of files or simulators.
//!
//! - [`nets`]: MLP trunks, preprocessors, F, B, the actor.
//! - [`fb`]: FB / FB-stack's losses and training step (`FbAgent`) and the inference model (`FbModel`).
//! - [`fused`]: the same training step written by hand for the CPU (`--backend fused`), convertible to and
//!   from an `FbAgent`.

pub mod fb;
pub mod fused;
pub mod nets;
