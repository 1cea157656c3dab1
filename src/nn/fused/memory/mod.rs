//! The fused engine's memory models, mirroring `nn::memory`: an [`Encoder`] of windows `[n, L·in] -> [n,
//! out]` dispatching to its kind: an MLP over the flattened window, Enc_GRU ([`gru`]: its backward pass
//! through time), S4d ([`s4d`]: its convolution kernel's backward pass through the zero-order hold) or the
//! transformer ([`transformer`]: σ-reparameterised linears and the newest query's attention). What the kinds'
//! passes share is [`pass`]; each kind's file imports only it and the layers, never this dispatch.

pub mod gru;
pub mod pass;
pub mod s4d;
pub mod transformer;

pub use gru::{Gru, GruCache, GruEncoder, GruEncoderCache, Parts, profile};
pub use pass::{InputGrad, Keep, PassOptions, dropout_stream};

use burn::prelude::*;

use crate::nn::fused::kernels::cols;
use crate::nn::fused::layers::{ParamIndex, Spans};
use crate::nn::fused::mlp::{Mlp, MlpCache};
use crate::nn::memory as burn_memory;
use s4d::{S4dEncoder, S4dEncoderCache};
use transformer::{TransformerCache, TransformerEncoder};

// ------------------------------------------------------------------------------------------------ Encoder

/// `nn::memory::Encoder` on the fused engine.
#[derive(Clone, Debug)]
pub enum Encoder {
    Mlp(Mlp),
    Gru(GruEncoder),
    S4d(S4dEncoder),
    Transformer(Box<TransformerEncoder>),
}

pub enum EncoderCache {
    Mlp(MlpCache),
    Gru(GruEncoderCache),
    S4d(S4dEncoderCache),
    Transformer(Box<TransformerCache>),
}

impl EncoderCache {
    pub fn out(&self) -> &[f32] {
        match self {
            EncoderCache::Mlp(c) => &c.out,
            EncoderCache::Gru(c) => &c.out,
            EncoderCache::S4d(c) => &c.out,
            EncoderCache::Transformer(c) => &c.out_rows,
        }
    }
}

impl Spans for Encoder {
    fn spans(&self, out: &mut Vec<(usize, usize)>) {
        match self {
            Encoder::Mlp(m) => m.spans(out),
            Encoder::Gru(e) => e.spans(out),
            Encoder::S4d(e) => e.spans(out),
            Encoder::Transformer(e) => e.spans(out),
        }
    }
    fn shift(&mut self, by: usize) {
        match self {
            Encoder::Mlp(m) => m.shift(by),
            Encoder::Gru(e) => e.shift(by),
            Encoder::S4d(e) => e.shift(by),
            Encoder::Transformer(e) => e.shift(by),
        }
    }
}

impl Encoder {
    pub fn from_burn<B: Backend>(e: &burn_memory::Encoder<B>, ix: &ParamIndex) -> Self {
        match e {
            burn_memory::Encoder::Mlp(m) => Encoder::Mlp(Mlp::from_burn(m, ix)),
            burn_memory::Encoder::Gru(g) => Encoder::Gru(GruEncoder::from_burn(g, ix)),
            burn_memory::Encoder::S4d(s) => Encoder::S4d(S4dEncoder::from_burn(s, ix)),
            burn_memory::Encoder::Transformer(t) => {
                Encoder::Transformer(Box::new(TransformerEncoder::from_burn(t, ix)))
            }
        }
    }

    /// `x [n, L·in] -> [n, out]` with what the backward pass needs.
    pub fn forward(&self, p: &[f32], x: Vec<f32>, n: usize) -> EncoderCache {
        self.forward_keeping(p, x, n, Keep::All)
    }

    /// [`Encoder::forward`] keeping what `keep` asks for (an MLP keeps everything: its window is one input).
    pub fn forward_keeping(&self, p: &[f32], x: Vec<f32>, n: usize, keep: Keep) -> EncoderCache {
        self.forward_in(p, x, n, keep, PassOptions::NONE)
    }

    /// [`Encoder::forward_keeping`] with the windows' time indices and dropout (the transformer reads them;
    /// it keeps everything).
    pub fn forward_in(
        &self,
        p: &[f32],
        x: Vec<f32>,
        n: usize,
        keep: Keep,
        win: PassOptions,
    ) -> EncoderCache {
        match self {
            Encoder::Mlp(m) => EncoderCache::Mlp(m.forward(p, x, n)),
            Encoder::Gru(e) => EncoderCache::Gru(e.forward_keeping(p, x, n, keep)),
            Encoder::S4d(e) => EncoderCache::S4d(e.forward_keeping(p, x, n, keep)),
            Encoder::Transformer(e) => {
                let t_last = win.t_last.expect(
                    "the transformer memory reads each window's time index: pass PassOptions::t_last",
                );
                let l = x.len() / (n * e.step);
                let masks = win.dropout.and_then(|seed| e.dropout_masks(seed, n, l));
                EncoderCache::Transformer(Box::new(e.forward(p, x, t_last, n, masks)))
            }
        }
    }

    pub fn output(&self, p: &[f32], x: Vec<f32>, n: usize) -> Vec<f32> {
        self.output_in(p, x, n, PassOptions::NONE)
    }

    /// The output alone, with the windows' time indices and, for the transformer's training passes off the
    /// graph (the reference's train mode: targets, z from B), their dropout.
    pub fn output_in(&self, p: &[f32], x: Vec<f32>, n: usize, win: PassOptions) -> Vec<f32> {
        match self {
            Encoder::Mlp(m) => m.output(p, x, n),
            Encoder::Gru(e) => e.forward_keeping(p, x, n, Keep::Nothing).out,
            Encoder::S4d(e) => e.forward_keeping(p, x, n, Keep::Nothing).out,
            Encoder::Transformer(_) => match self.forward_in(p, x, n, Keep::Nothing, win) {
                EncoderCache::Transformer(c) => c.out_rows,
                _ => unreachable!(),
            },
        }
    }

    /// One power-iteration step of σ-reparameterised weights (the transformer's), on the encoder's slice of
    /// the buffer; nothing for the other kinds.
    pub fn power_step(&self, p: &mut [f32]) {
        if let Encoder::Transformer(e) = self {
            e.power_step(p);
        }
    }

    /// From the output gradient `dy`: parameter gradients into `g` when given; the input gradient `want`s.
    pub fn backward(
        &self,
        p: &[f32],
        g: Option<&mut [f32]>,
        c: &EncoderCache,
        dy: Vec<f32>,
        n: usize,
        want: InputGrad,
    ) -> Option<Vec<f32>> {
        match (self, c) {
            (Encoder::Mlp(m), EncoderCache::Mlp(c)) => {
                let dx = m.backward(p, g, c, dy, n, want != InputGrad::None)?;
                Some(match want {
                    InputGrad::LastStep(s) => {
                        let w = dx.len() / n;
                        cols(&dx, w, w - s, s)
                    }
                    _ => dx,
                })
            }
            (Encoder::Gru(e), EncoderCache::Gru(c)) => e.backward(p, g, c, dy, n, want),
            (Encoder::S4d(e), EncoderCache::S4d(c)) => e.backward(p, g, c, dy, n, want),
            (Encoder::Transformer(e), EncoderCache::Transformer(c)) => {
                e.backward(p, g, c, dy, n, want)
            }
            _ => unreachable!("a cache of another encoder"),
        }
    }
}
