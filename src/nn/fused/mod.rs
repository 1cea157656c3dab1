//! The fused CPU engine: the networks' layers written by hand for the CPU, each with a forward pass that
//! caches what its backward pass needs, and a backward pass written out. Agents compose these into their
//! training steps (`agents::fb::fused` is FB's) instead of building an autodiff graph.
//!
//! - [`kernels`]: the matrix product (`gemm`, AVX-512 kernels when the CPU has them, both cores) and tanh.
//! - [`layers`]: `Linear`, `LayerNorm`, `Tanh`, `ReLU`, the √d normalisation, batch norm; each layer's
//!   parameters are offsets into one flat buffer, found by visiting the Burn module it mirrors
//!   ([`layers::ParamIndex`]), so the architecture is never restated here.
//! - [`mlp`]: the `Mlp` built from those layers, mirroring `nn::Mlp`.
//! - [`memory`]: the memory models over windows, one file each as in `nn::memory` (an MLP over the flattened
//!   window, Enc_GRU with its BPTT, S4d with its convolution kernel's backward pass through the zero-order
//!   hold, the transformer with σ-reparameterised linears and the newest query's attention), the passes'
//!   shared types in `memory::pass` and the dispatch in `memory::Encoder`.
//! - [`optim`]: Adam over one buffer (its own settings, the element-wise clamp), Polyak averaging.
//! - [`burn_io`]: buffers to and from Burn modules and Burn's Adam records, losslessly.
//!
//! Why: on 2 cores Burn's generic path spent 3–5× PyTorch's time on the FB step (element-wise passes,
//! autodiff bookkeeping, an Adam step per parameter tensor, a GEMM without AVX-512). Here every parameter of
//! an optimiser lives in one contiguous buffer (Adam, the clamp and Polyak are single loops) and every
//! matrix product is one `gemm` call.

pub mod burn_io;
pub mod kernels;
pub mod layers;
pub mod memory;
pub mod mlp;
pub mod optim;
