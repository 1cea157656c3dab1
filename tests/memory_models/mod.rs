//! The memory models of `nn::memory` (one file per model, as there): each against its outside reference
//! (PyTorch's GRU, a direct computation of S4d's recurrence and convolution, the transformer written out) and
//! its fused engine's hand-written backward against Burn's autodiff.

mod gru;
mod s4d;
mod transformer;
