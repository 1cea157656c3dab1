//! Memory models: encoders of a window of per-step vectors, `[N, L·in] -> [N, out]` (the window flattened
//! time-major, oldest step first), with a step mode that carries a state between calls for evaluation.
//!
//! Kinds (algorithms §2, §3, §5): an MLP over the flattened window (FB is a window of one step, FB-stack's
//! stacked encoder a window of L), `Enc_GRU` (FB-M, [`gru`]) and S4d ([`s4d`], the memory-model ablation).
//! A new memory model (the transformer) is one file here and one variant of [`Encoder`]; agents use only
//! this interface.

pub mod gru;
pub mod s4d;

use burn::module::Module;
use burn::prelude::*;

pub use gru::{Gru, GruEncoder};
pub use s4d::{S4d, S4dEncoder};

use crate::nn::Mlp;

/// A memory encoder's per-step preprocessor over every step of flattened windows.
/// # Shapes
/// x `[N, L·step_dim]` -> `[N, L, p]`
pub(crate) fn preprocess_steps<B: Backend>(
    pre: &Mlp<B>,
    x: Tensor<B, 2>,
    step_dim: usize,
) -> Tensor<B, 3> {
    let [n, w] = x.dims();
    let l = w / step_dim;
    assert_eq!(l * step_dim, w, "a window of whole steps");
    let e = pre.forward(x.reshape([n * l, step_dim])); // [N·L, p]
    let p = e.dims()[1];
    e.reshape([n, l, p])
}

/// An encoder of windows.
#[derive(Module, Debug)]
pub enum Encoder<B: Backend> {
    /// An MLP over the whole flattened window (no state between steps: evaluation slides a window).
    Mlp(Mlp<B>),
    /// Enc_GRU: the final hidden state of a GRU over the preprocessed steps.
    Gru(GruEncoder<B>),
    /// S4d (§5.9): one diagonal S4 layer over the preprocessed steps, its last position.
    S4d(S4dEncoder<B>),
}

/// What the step mode carries between calls: the GRU's hidden state `[N, H]`, or S4d's complex state
/// `[N, 2·H·M]` (real parts, then imaginary).
pub type EncoderState<B> = Tensor<B, 2>;

impl<B: Backend> Encoder<B> {
    /// # Shapes
    /// x `[N, L·in]` -> `[N, out]`
    pub fn forward(&self, x: Tensor<B, 2>) -> Tensor<B, 2> {
        match self {
            Encoder::Mlp(m) => m.forward(x),
            Encoder::Gru(g) => g.forward(x),
            Encoder::S4d(s) => s.forward(x),
        }
    }

    /// Whether the step mode exists (a state carried over the episode); otherwise evaluation slides a window.
    pub fn recurrent(&self) -> bool {
        matches!(self, Encoder::Gru(_) | Encoder::S4d(_))
    }

    /// The state before an episode's first step (`None` for window encoders).
    pub fn start(&self, n: usize, device: &B::Device) -> Option<EncoderState<B>> {
        match self {
            Encoder::Mlp(_) => None,
            Encoder::Gru(g) => Some(Tensor::zeros([n, g.gru.hidden_dim()], device)),
            Encoder::S4d(s) => Some(Tensor::zeros([n, s.state_dim()], device)),
        }
    }

    /// One step of the carried-state mode: `x_t [N, in]` and the state -> (new state, `[N, out]`).
    pub fn step(
        &self,
        x_t: Tensor<B, 2>,
        state: EncoderState<B>,
    ) -> (EncoderState<B>, Tensor<B, 2>) {
        match self {
            Encoder::Mlp(_) => panic!("an MLP encoder has no step mode: slide a window"),
            Encoder::Gru(g) => g.step(x_t, state),
            Encoder::S4d(s) => s.step(x_t, state),
        }
    }
}
