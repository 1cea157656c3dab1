//! Memory models: encoders of a window of per-step vectors, `[N, L·in] -> [N, out]` (the window flattened
//! time-major, oldest step first), with a step mode that carries a state between calls for evaluation.
//!
//! Kinds (algorithms §2, §3, §5): an MLP over the flattened window (FB is a window of one step, FB-stack's
//! stacked encoder a window of L), `Enc_GRU` (FB-M, [`gru`]), and for the memory-model ablation S4d ([`s4d`])
//! and the transformer ([`transformer`]). A new memory model is one file here and one variant of
//! [`Encoder`]; agents use only this interface.
//!
//! Windows carry their newest step's time index (`t_last`, its index in the episode) for the encoders that
//! read positions (the transformer); the others ignore it.

pub mod gru;
pub mod s4d;
pub mod schedule;
pub mod transformer;

use burn::module::Module;
use burn::prelude::*;

pub use gru::{Gru, GruEncoder};
pub use s4d::{S4d, S4dEncoder};
pub use schedule::{Pass, PowerIterated, Schedule};
pub use transformer::{Positions, Power, TransformerConfig, TransformerEncoder};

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
    /// S4d (algorithms §5.9): one diagonal S4 layer over the preprocessed steps, its last position.
    S4d(S4dEncoder<B>),
    /// The transformer (algorithms §5.8): one NormFormer layer over the preprocessed steps and their positions, its
    /// last position (no step mode: evaluation slides a window).
    Transformer(TransformerEncoder<B>),
}

/// What the step mode carries between calls: the GRU's hidden state `[N, H]`, or S4d's complex state
/// `[N, 2·H·M]` (real parts, then imaginary).
pub type EncoderState<B> = Tensor<B, 2>;

/// A batch of windows `[N, L·in]` and, for the encoders that read positions, each window's newest time index
/// `t_last [N]`. A plain tensor is a batch of windows without positions.
pub struct Windows<'a, B: Backend> {
    pub x: Tensor<B, 2>,
    pub t_last: Option<&'a [usize]>,
}

impl<'a, B: Backend> Windows<'a, B> {
    /// Windows whose newest steps have time indices `t_last` (`None`: positions not known or not read).
    pub fn at(x: Tensor<B, 2>, t_last: Option<&'a [usize]>) -> Self {
        Windows { x, t_last }
    }
}

impl<B: Backend> From<Tensor<B, 2>> for Windows<'_, B> {
    fn from(x: Tensor<B, 2>) -> Self {
        Windows { x, t_last: None }
    }
}

impl<B: Backend> Encoder<B> {
    /// # Shapes
    /// x `[N, L·in]` (with `t_last [N]` for the transformer) -> `[N, out]`
    pub fn forward<'a>(&self, x: impl Into<Windows<'a, B>>) -> Tensor<B, 2> {
        let Windows { x, t_last } = x.into();
        match self {
            Encoder::Mlp(m) => m.forward(x),
            Encoder::Gru(g) => g.forward(x),
            Encoder::S4d(s) => s.forward(x),
            Encoder::Transformer(t) => t.forward(
                x,
                t_last.expect(
                    "the transformer memory reads each window's time index: pass Windows::at(x, t_last)",
                ),
            ),
        }
    }

    /// Whether the step mode exists (a state carried over the episode); otherwise evaluation slides a window.
    pub fn recurrent(&self) -> bool {
        matches!(self, Encoder::Gru(_) | Encoder::S4d(_))
    }

    /// Whether [`Encoder::forward`] needs `t_last`.
    pub fn reads_positions(&self) -> bool {
        matches!(self, Encoder::Transformer(_))
    }

    /// `f` applied to the transformer; the identity for the other kinds.
    pub fn map_transformer(
        self,
        f: &impl Fn(TransformerEncoder<B>) -> TransformerEncoder<B>,
    ) -> Self {
        match self {
            Encoder::Transformer(t) => Encoder::Transformer(f(t)),
            other => other,
        }
    }

    /// One refresh of σ-reparameterised weights (the transformer's power iteration); the identity for the
    /// other kinds.
    pub fn power_step(self) -> Self {
        self.map_transformer(&TransformerEncoder::power_step)
    }

    /// The state before an episode's first step (`None` for window encoders).
    pub fn start(&self, n: usize, device: &B::Device) -> Option<EncoderState<B>> {
        match self {
            Encoder::Mlp(_) | Encoder::Transformer(_) => None,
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
            Encoder::Mlp(_) | Encoder::Transformer(_) => {
                panic!("a window encoder has no step mode: slide a window")
            }
            Encoder::Gru(g) => g.step(x_t, state),
            Encoder::S4d(s) => s.step(x_t, state),
        }
    }
}
