//! The fused engine's MLP: a sequence of [`layers`](super::layers) (Linear, LayerNorm, Tanh, ReLU) mirroring
//! `nn::Mlp`, with the cache its backward pass reads and a backward pass over a subset of the batch's rows.

use burn::prelude::*;

use super::layers::{
    LayerNorm, Linear, LnCache, ParamIndex, Spans, relu_backward, relu_forward, tanh_backward,
    tanh_forward,
};

#[derive(Clone, Debug)]
pub enum Layer {
    Linear(Linear),
    LayerNorm(LayerNorm),
    Tanh,
    Relu,
}

/// A sequence of layers. Tanh and ReLU run in place and their backward passes read their output, so each is
/// followed by a Linear (whose cached input it is) or ends the stack.
#[derive(Clone, Debug)]
pub struct Mlp {
    pub layers: Vec<Layer>,
}

/// What an MLP's backward pass needs, per layer: a Linear's input, LayerNorm's statistics.
pub struct MlpCache {
    saved: Vec<Saved>,
    pub out: Vec<f32>,
}

enum Saved {
    Input(Vec<f32>),
    Ln(LnCache),
    Nothing,
}

/// Rows `rows` of a row-major array of `n` rows.
fn gather(x: &[f32], rows: &[usize], n: usize) -> Vec<f32> {
    let w = x.len() / n;
    let mut out = Vec::with_capacity(rows.len() * w);
    for &r in rows {
        out.extend_from_slice(&x[r * w..(r + 1) * w]);
    }
    out
}

impl MlpCache {
    /// The cache of the same forward pass over rows `rows` alone (of `n`): a backward pass over a subset of
    /// the batch, where the other rows' output gradients are zero.
    pub fn gather_rows(&self, rows: &[usize], n: usize) -> MlpCache {
        let saved = self
            .saved
            .iter()
            .map(|s| match s {
                Saved::Input(x) => Saved::Input(gather(x, rows, n)),
                Saved::Ln(c) => Saved::Ln(LnCache {
                    xhat: gather(&c.xhat, rows, n),
                    rstd: gather(&c.rstd, rows, n),
                }),
                Saved::Nothing => Saved::Nothing,
            })
            .collect();
        MlpCache {
            saved,
            out: gather(&self.out, rows, n),
        }
    }
}

impl Spans for Mlp {
    fn spans(&self, out: &mut Vec<(usize, usize)>) {
        for l in &self.layers {
            match l {
                Layer::Linear(l) => l.spans(out),
                Layer::LayerNorm(l) => l.spans(out),
                Layer::Tanh | Layer::Relu => {}
            }
        }
    }
    fn shift(&mut self, by: usize) {
        for l in &mut self.layers {
            match l {
                Layer::Linear(l) => l.shift(by),
                Layer::LayerNorm(l) => l.shift(by),
                Layer::Tanh | Layer::Relu => {}
            }
        }
    }
}

impl Mlp {
    pub fn new(layers: Vec<Layer>) -> Self {
        for (k, l) in layers.iter().enumerate() {
            if matches!(l, Layer::Tanh | Layer::Relu) {
                assert!(
                    k + 1 == layers.len() || matches!(layers[k + 1], Layer::Linear(_)),
                    "an activation must be followed by a Linear or end the MLP"
                );
            }
        }
        Mlp { layers }
    }

    /// The trunk of `nn::Mlp`: `Linear → LayerNorm → Tanh` (or `Linear → ReLU` without LN), `Linear → ReLU`
    /// blocks, a final `Linear`, an optional final ReLU; offsets from `ix`.
    pub fn from_burn<B: Backend>(m: &crate::nn::Mlp<B>, ix: &ParamIndex) -> Self {
        let (lins, ln, relu_out) = m.parts();
        let last = lins.len() - 1;
        let mut layers = Vec::new();
        for (k, l) in lins.iter().enumerate() {
            layers.push(Layer::Linear(Linear::from_burn(l, ix)));
            if k == 0 && ln.is_some() {
                layers.push(Layer::LayerNorm(LayerNorm::from_burn(ln.unwrap(), ix)));
                layers.push(Layer::Tanh);
            } else if k < last || relu_out {
                layers.push(Layer::Relu);
            }
        }
        Mlp::new(layers)
    }

    pub fn forward(&self, p: &[f32], x: Vec<f32>, n: usize) -> MlpCache {
        let mut saved = Vec::with_capacity(self.layers.len());
        let mut h = x;
        for (k, layer) in self.layers.iter().enumerate() {
            match layer {
                Layer::Linear(l) => {
                    let y = l.forward(p, &h, n);
                    saved.push(Saved::Input(h));
                    h = y;
                }
                Layer::LayerNorm(ln) => {
                    let tanh = self.tanh_follows(k);
                    saved.push(Saved::Ln(ln.forward_then(p, &mut h, n, tanh)));
                }
                // applied with the LayerNorm before it
                Layer::Tanh if k > 0 && self.tanh_follows(k - 1) => saved.push(Saved::Nothing),
                Layer::Tanh => {
                    tanh_forward(&mut h);
                    saved.push(Saved::Nothing);
                }
                Layer::Relu => {
                    relu_forward(&mut h);
                    saved.push(Saved::Nothing);
                }
            }
        }
        MlpCache { saved, out: h }
    }

    /// The output alone.
    pub fn output(&self, p: &[f32], x: Vec<f32>, n: usize) -> Vec<f32> {
        self.forward(p, x, n).out
    }

    /// Whether layer `k` is a LayerNorm followed by a Tanh (run as one pass).
    fn tanh_follows(&self, k: usize) -> bool {
        matches!(self.layers[k], Layer::LayerNorm(_))
            && matches!(self.layers.get(k + 1), Some(Layer::Tanh))
    }

    /// The output of layer `k` in the forward pass that made `c`.
    fn output_of<'c>(&self, c: &'c MlpCache, k: usize) -> &'c [f32] {
        match c.saved.get(k + 1) {
            None => &c.out,
            Some(Saved::Input(x)) => x,
            Some(_) => unreachable!("checked in Mlp::new"),
        }
    }

    /// Back-propagates `d` (the output gradient): parameter gradients into `g` when given; returns the input
    /// gradient when `want_dx`.
    pub fn backward(
        &self,
        p: &[f32],
        mut g: Option<&mut [f32]>,
        c: &MlpCache,
        mut d: Vec<f32>,
        n: usize,
        want_dx: bool,
    ) -> Option<Vec<f32>> {
        for k in (0..self.layers.len()).rev() {
            match (&self.layers[k], &c.saved[k]) {
                (Layer::Linear(l), Saved::Input(x)) => {
                    let dx = k > 0 || want_dx;
                    match l.backward(p, g.as_deref_mut(), x, &d, n, dx) {
                        Some(v) => d = v,
                        None => return None,
                    }
                }
                (Layer::LayerNorm(ln), Saved::Ln(lc)) => {
                    let y = self.tanh_follows(k).then(|| self.output_of(c, k + 1));
                    ln.backward_after(p, g.as_deref_mut(), lc, &mut d, n, y)
                }
                // back-propagated with the LayerNorm before it
                (Layer::Tanh, _) if k > 0 && self.tanh_follows(k - 1) => {}
                (Layer::Tanh, _) => tanh_backward(&mut d, self.output_of(c, k)),
                (Layer::Relu, _) => relu_backward(&mut d, self.output_of(c, k)),
                _ => unreachable!("a cache of another MLP"),
            }
        }
        Some(d)
    }
}
