//! The transformer memory of the paper's memory-model ablation (algorithms §5.8, AMAGO's layer): a per-step
//! preprocessor `Linear(in→p) → LN → Tanh → Linear(p→p) → ReLU`, `Linear(p→D)` plus the fixed sinusoidal
//! embedding of each step's position, dropout, one pre-norm NormFormer layer, a final LayerNorm(D) and
//! `Linear(D→out)` (→ ReLU where asked) at the last position.
//!
//! The layer, with D = `dim`, heads of `D / heads` channels and d_ff = `ff`:
//! - x ← x + LN2(Attn(LN1(x))): a fused qkv projection `D→3D` without bias (q, k, v in that order along 3D,
//!   head h on channels `h·dh..(h+1)·dh` of each), causal softmax attention scaled by 1/√dh, each head's
//!   output times a learnable scale (init 1), then `D→D`;
//! - x ← x + Dropout(FF2(LN4(LeakyReLU(FF1(LN3(x)))))), FF1 `D→ff`, FF2 `ff→D`, LeakyReLU slope 0.01.
//!
//! Every qkv, output and feed-forward linear is σ-reparameterised: `W_eff = γ / σ̂(W) · W` with a learnable
//! scalar γ (init 1) and `σ̂ = uᵀ W v` from unit vectors u, v that a power-iteration step refreshes
//! ([`TransformerEncoder::power_step`]); u and v are parameters without gradients, so they are checkpointed.
//! [`Power`] says when training steps them: before every forward pass of every network, the targets' own
//! u and v left out of Polyak averaging (the reference), or once per update with u and v averaged.
//!
//! Positions: a window whose newest step has time index t (its index in the episode) puts step i of L at
//! `t − (L − 1) + i`, the absolute timestep (padded steps before the episode's start get negative positions,
//! the same in training and in evaluation's sliding window); `window` puts step i at i whatever the time
//! (order within the window only). The reference's offset indices (algorithms §5.8: every window of a
//! training sample at `j + i` with j one past the newest step of s, evaluation at the env step) are not
//! offered: algorithms §9 item 17 calls them a quirk, and no option here reproduces them.
//! Pooling reads the last position only, so training computes the attention of that one query against the
//! window's L keys; [`TransformerEncoder::forward_all`] computes every position under the causal mask.
//! Dropout (p = `dropout`) is Burn's, active only on an autodiff backend (forwards followed by `backward()`),
//! unless a training copy asks for it in every pass ([`TransformerEncoder::train_mode`]: the reference's
//! train mode, targets and passes without gradients included).

use burn::module::{Module, Param};
use burn::nn::{
    Dropout, DropoutConfig, Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig,
};
use burn::prelude::*;
use burn::tensor::activation::{leaky_relu, relu, softmax};
use burn::tensor::{Distribution, TensorData};
use serde::{Deserialize, Serialize};

use crate::nn::{Mlp, MlpOptions};

/// Where a window's steps sit in time (`agent.memory.transformer.positions`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Positions {
    /// Step i of a window ending at time t is at `t − (L − 1) + i` (the cleaner choice, algorithms §5.8).
    Absolute,
    /// Step i of every window is at position i: the order within the window, no time index (an fbm
    /// option beyond the references, to test what the time index does; README, "memory models").
    Window,
}

/// How training runs the σ-reparameterisation's power iteration (`agent.memory.transformer.power`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Power {
    /// The reference's (algorithms §5.8, §9 item 21): every network, online and target, runs one power step
    /// before each of its forward passes in a training update; u and v are buffers of their own network,
    /// so Polyak averaging leaves the targets' u and v alone.
    EveryForward,
    /// fbm's earlier choice: one power step of the online networks per update, before the losses; u and v
    /// are Polyak-averaged into the targets with the weights.
    PerUpdate,
}

/// The transformer's sizes (`[agent.memory.transformer]`); the defaults are the paper's.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TransformerConfig {
    /// Model width D (the paper: 32).
    pub dim: usize,
    /// Attention heads (the paper: 4, of D / 4 = 8 channels).
    pub heads: usize,
    /// Feed-forward width d_ff (256).
    pub ff: usize,
    /// Dropout after the embedding and on the feed-forward branch, in training only (0.05).
    pub dropout: f64,
    pub positions: Positions,
    pub power: Power,
    /// Dropout in every forward pass of a training update, the target networks' and the passes without a
    /// gradient (z mixing's B, the target action) included: the reference's train mode (algorithms §9 item 21).
    /// `false`: only in the passes that back-propagate, as fbm did before.
    pub train_mode_dropout: bool,
}

impl Default for TransformerConfig {
    fn default() -> Self {
        TransformerConfig {
            dim: 32,
            heads: 4,
            ff: 256,
            dropout: 0.05,
            positions: Positions::Absolute,
            power: Power::EveryForward,
            train_mode_dropout: true,
        }
    }
}

impl TransformerConfig {
    /// Why these sizes cannot build a layer, if they cannot.
    pub fn check(&self) -> Result<(), String> {
        if self.dim == 0 || self.heads == 0 || self.ff == 0 || !self.dim.is_multiple_of(self.heads)
        {
            return Err(format!(
                "agent.memory.transformer: dim ({}) must be a positive multiple of heads ({}), and ff ({}) at least 1",
                self.dim, self.heads, self.ff
            ));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(format!(
                "agent.memory.transformer.dropout must be in [0, 1), not {}",
                self.dropout
            ));
        }
        Ok(())
    }
}

/// `u / ‖u‖` of a vector.
fn unit<B: Backend>(u: Tensor<B, 1>) -> Tensor<B, 1> {
    let norm = u.clone().powi_scalar(2).sum().sqrt().clamp_min(1e-12);
    u / norm
}

/// A σ-reparameterised linear: `y = x (γ / σ̂) W + b` with W stored `[in, out]` as Burn's `Linear` keeps it.
#[derive(Module, Debug)]
pub struct SigmaLinear<B: Backend> {
    /// `[in, out]`, U(±1/√in).
    pub weight: Param<Tensor<B, 2>>,
    /// `[out]`, U(±1/√in).
    pub bias: Option<Param<Tensor<B, 1>>>,
    /// γ `[1]`, init 1.
    pub gamma: Param<Tensor<B, 1>>,
    /// The power iteration's left vector u `[out]` and right vector v `[in]` (no gradient).
    pub u: Param<Tensor<B, 1>>,
    pub v: Param<Tensor<B, 1>>,
}

impl<B: Backend> SigmaLinear<B> {
    pub fn new(input: usize, output: usize, bias: bool, device: &B::Device) -> Self {
        let k = 1.0 / (input as f64).sqrt();
        let linear = LinearConfig::new(input, output)
            .with_bias(bias)
            .with_initializer(Initializer::Uniform { min: -k, max: k })
            .init::<B>(device);
        let fixed = |n: usize| {
            Param::from_tensor(unit(Tensor::random(
                [n],
                Distribution::Normal(0.0, 1.0),
                device,
            )))
            .set_require_grad(false)
        };
        SigmaLinear {
            weight: linear.weight,
            bias: linear.bias,
            gamma: Param::from_tensor(Tensor::ones([1], device)),
            u: fixed(output),
            v: fixed(input),
        }
    }

    /// σ̂ = uᵀ W v with u and v normalised (a gradient flows into W, none into u and v). -> `[1, 1]`
    pub fn sigma(&self) -> Tensor<B, 2> {
        let [i, o] = self.weight.dims();
        let u = unit(self.u.val().detach()).reshape([o, 1]);
        let v = unit(self.v.val().detach()).reshape([1, i]);
        v.matmul(self.weight.val()).matmul(u) // [1, 1]
    }

    /// The effective weight `γ / σ̂ · W`, `[in, out]`.
    pub fn effective_weight(&self) -> Tensor<B, 2> {
        let scale = self.gamma.val().reshape([1, 1]) / self.sigma(); // [1, 1]
        self.weight.val() * scale
    }

    /// # Shapes
    /// `[N, in] -> [N, out]`
    pub fn forward(&self, x: Tensor<B, 2>) -> Tensor<B, 2> {
        let y = x.matmul(self.effective_weight());
        match &self.bias {
            Some(b) => {
                let o = b.dims()[0];
                y + b.val().reshape([1, o])
            }
            None => y,
        }
    }

    /// One power-iteration step: `v ← unit(Wᵀ u)`, `u ← unit(W v)` on the current weight (no graph).
    pub fn power_step(mut self) -> Self {
        let [i, o] = self.weight.dims();
        let w = self.weight.val().detach(); // [in, out] = Wᵀ
        let u = unit(self.u.val().detach()).reshape([o, 1]);
        let v = unit(w.clone().matmul(u).reshape([i])); // Wᵀ u
        let u = unit(v.clone().reshape([1, i]).matmul(w).reshape([o])); // W v
        self.v = self.v.map(|_| v.set_require_grad(false));
        self.u = self.u.map(|_| u.set_require_grad(false));
        self
    }
}

/// The fixed sinusoidal embedding of (possibly negative) positions: channel 2k is `sin(p / 10000^(2k/D))`,
/// channel 2k + 1 its cosine.
/// # Shapes
/// positions `[n]` -> `[n, D]`
pub fn sinusoidal<B: Backend>(positions: &[f32], dim: usize, device: &B::Device) -> Tensor<B, 2> {
    let n = positions.len();
    let half = dim.div_ceil(2);
    let freq: Vec<f32> = (0..half)
        .map(|k| (-(2.0 * k as f64 / dim as f64) * 10000f64.ln()).exp() as f32)
        .collect();
    let p =
        Tensor::<B, 1>::from_data(TensorData::new(positions.to_vec(), [n]), device).reshape([n, 1]);
    let f = Tensor::<B, 1>::from_data(TensorData::new(freq, [half]), device).reshape([1, half]);
    let angle = p * f; // [n, half]
    let pe = Tensor::stack::<3>(vec![angle.clone().sin(), angle.cos()], 2); // [n, half, 2]
    pe.reshape([n, 2 * half]).slice([0..n, 0..dim])
}

/// The positions of each window's L steps, `[N·L]` row-major, from each window's newest time index.
pub fn window_positions(t_last: &[usize], l: usize, positions: Positions) -> Vec<f32> {
    t_last
        .iter()
        .flat_map(|&t| {
            (0..l).map(move |i| match positions {
                Positions::Absolute => t as f32 - (l - 1) as f32 + i as f32,
                Positions::Window => i as f32,
            })
        })
        .collect()
}

/// Dropout as Burn's (each entry kept with probability 1 − p, then scaled by 1/(1 − p)), on any backend when
/// `train` is set (a training pass off the autodiff graph), otherwise Burn's own (autodiff backends only).
fn dropout<B: Backend, const D: usize>(d: &Dropout, train: bool, x: Tensor<B, D>) -> Tensor<B, D> {
    if !train || d.prob == 0.0 {
        return d.forward(x);
    }
    let keep = x.random_like(Distribution::Bernoulli(1.0 - d.prob));
    x * keep * (1.0 / (1.0 - d.prob))
}

/// The NormFormer layer of algorithms §5.8.
#[derive(Module, Debug)]
pub struct NormFormerLayer<B: Backend> {
    pub ln1: LayerNorm<B>,
    /// `D→3D`, no bias.
    pub qkv: SigmaLinear<B>,
    /// Each head's output scale `[heads]`, init 1.
    pub head_scale: Param<Tensor<B, 1>>,
    /// `D→D`.
    pub out: SigmaLinear<B>,
    pub ln2: LayerNorm<B>,
    pub ln3: LayerNorm<B>,
    /// `D→ff`.
    pub ff1: SigmaLinear<B>,
    /// LayerNorm(ff) after the activation.
    pub ln4: LayerNorm<B>,
    /// `ff→D`.
    pub ff2: SigmaLinear<B>,
    pub dropout: Dropout,
    #[module(skip)]
    pub heads: usize,
    /// Dropout in every forward pass, on any backend (a training copy; [`TransformerEncoder::train_mode`]).
    #[module(skip)]
    pub train: bool,
}

impl<B: Backend> NormFormerLayer<B> {
    pub fn new(cfg: &TransformerConfig, device: &B::Device) -> Self {
        let (d, ff) = (cfg.dim, cfg.ff);
        NormFormerLayer {
            ln1: LayerNormConfig::new(d).init(device),
            qkv: SigmaLinear::new(d, 3 * d, false, device),
            head_scale: Param::from_tensor(Tensor::ones([cfg.heads], device)),
            out: SigmaLinear::new(d, d, true, device),
            ln2: LayerNormConfig::new(d).init(device),
            ln3: LayerNormConfig::new(d).init(device),
            ff1: SigmaLinear::new(d, ff, true, device),
            ln4: LayerNormConfig::new(ff).init(device),
            ff2: SigmaLinear::new(ff, d, true, device),
            dropout: DropoutConfig::new(cfg.dropout).init(),
            heads: cfg.heads,
            train: false,
        }
    }

    /// The attention of `q_len` queries (the window's last `q_len` positions) over all L keys, causal.
    /// # Shapes
    /// h = LN1(x) `[N, L, D]` -> `[N, q_len, D]` (after the output projection)
    fn attention(&self, h: Tensor<B, 3>, q_len: usize) -> Tensor<B, 3> {
        let [n, l, d] = h.dims();
        let (heads, dh) = (self.heads, d / self.heads);
        let qkv = self
            .qkv
            .forward(h.reshape([n * l, d]))
            .reshape([n, l, 3 * d]);
        let split = |k: usize, from: usize| {
            qkv.clone()
                .slice([0..n, from..l, k * d..(k + 1) * d])
                .reshape([n, l - from, heads, dh])
                .swap_dims(1, 2) // [N, heads, ·, dh]
        };
        let q = split(0, l - q_len); // [N, heads, q_len, dh]
        let (k, v) = (split(1, 0), split(2, 0)); // [N, heads, L, dh]
        let mut scores = q.matmul(k.swap_dims(2, 3)) / (dh as f64).sqrt(); // [N, heads, q_len, L]
        if q_len > 1 {
            // query i (at position l - q_len + i) sees keys ≤ its position
            let first = l - q_len;
            let mask: Vec<bool> = (0..q_len)
                .flat_map(|i| (0..l).map(move |j| j > first + i))
                .collect();
            let mask = Tensor::<B, 2, Bool>::from_data(
                TensorData::new(mask, [q_len, l]),
                &scores.device(),
            )
            .reshape([1, 1, q_len, l])
            .expand([n, heads, q_len, l]);
            scores = scores.mask_fill(mask, f32::NEG_INFINITY);
        }
        let weights = softmax(scores, 3);
        let scale = self.head_scale.val().reshape([1, heads, 1, 1]);
        let att = weights.matmul(v) * scale; // [N, heads, q_len, dh]
        let att = att.swap_dims(1, 2).reshape([n * q_len, d]);
        self.out.forward(att).reshape([n, q_len, d])
    }

    /// The layer's output at the last `q_len` positions.
    /// # Shapes
    /// x `[N, L, D]` -> `[N, q_len, D]`
    pub fn forward(&self, x: Tensor<B, 3>, q_len: usize) -> Tensor<B, 3> {
        let [n, l, d] = x.dims();
        let att = self.attention(self.ln1.forward(x.clone()), q_len);
        let x = x.slice([0..n, l - q_len..l, 0..d]) + self.ln2.forward(att); // [N, q, D]
        let h = self.ln3.forward(x.clone()).reshape([n * q_len, d]);
        let h = self.ln4.forward(leaky_relu(self.ff1.forward(h), 0.01)); // [N·q, ff]
        let ff = self.ff2.forward(h).reshape([n, q_len, d]);
        x + dropout(&self.dropout, self.train, ff)
    }

    pub fn power_step(mut self) -> Self {
        self.qkv = self.qkv.power_step();
        self.out = self.out.power_step();
        self.ff1 = self.ff1.power_step();
        self.ff2 = self.ff2.power_step();
        self
    }
}

/// `Enc_Transformer(in; out)` of algorithms §5.8 over windows flattened time-major.
#[derive(Module, Debug)]
pub struct TransformerEncoder<B: Backend> {
    /// The per-step preprocessor `Linear(in→p) → LN → Tanh → Linear(p→p) → ReLU`.
    pub pre: Mlp<B>,
    /// `Linear(p→D)`.
    pub embed: Linear<B>,
    pub dropout: Dropout,
    pub layer: NormFormerLayer<B>,
    /// LayerNorm(D) after the layer.
    pub ln_out: LayerNorm<B>,
    /// `Linear(D→out)` on the last position.
    pub post: Linear<B>,
    #[module(skip)]
    pub step_dim: usize,
    #[module(skip)]
    pub relu_out: bool,
    #[module(skip)]
    pub positions: Positions,
    /// Dropout in every forward pass, on any backend (a training copy; [`TransformerEncoder::train_mode`]).
    #[module(skip)]
    pub train: bool,
}

impl<B: Backend> TransformerEncoder<B> {
    pub fn new(
        step_dim: usize,
        p: usize,
        cfg: &TransformerConfig,
        out: usize,
        relu_out: bool,
        device: &B::Device,
    ) -> Self {
        cfg.check()
            .expect("transformer sizes checked with the config");
        TransformerEncoder {
            pre: Mlp::new(step_dim, p, 1, p, MlpOptions::PREPROCESSOR, device),
            embed: LinearConfig::new(p, cfg.dim).init(device),
            dropout: DropoutConfig::new(cfg.dropout).init(),
            layer: NormFormerLayer::new(cfg, device),
            ln_out: LayerNormConfig::new(cfg.dim).init(device),
            post: LinearConfig::new(cfg.dim, out).init(device),
            step_dim,
            relu_out,
            positions: cfg.positions,
            train: false,
        }
    }

    pub fn dim(&self) -> usize {
        self.embed.weight.dims()[1]
    }

    /// The layer's input: the embedded steps plus their positions' embedding, after dropout.
    /// # Shapes
    /// x `[N, L·in]`, t_last `[N]` -> `[N, L, D]`
    pub fn embed(&self, x: Tensor<B, 2>, t_last: &[usize]) -> Tensor<B, 3> {
        let steps = super::preprocess_steps(&self.pre, x, self.step_dim); // [N, L, p]
        let [n, l, p] = steps.dims();
        assert_eq!(t_last.len(), n, "one time index per window");
        let d = self.dim();
        let e = self.embed.forward(steps.reshape([n * l, p])); // [N·L, D]
        let pos = window_positions(t_last, l, self.positions);
        let e = e + sinusoidal::<B>(&pos, d, &self.embed.weight.device());
        dropout(&self.dropout, self.train, e.reshape([n, l, d]))
    }

    fn head(&self, y: Tensor<B, 2>) -> Tensor<B, 2> {
        let out = self.post.forward(self.ln_out.forward(y));
        if self.relu_out { relu(out) } else { out }
    }

    /// The encoding at each window's last position (the pooling of algorithms §5.8).
    /// # Shapes
    /// x `[N, L·in]` (oldest step first), t_last `[N]` -> `[N, out]`
    pub fn forward(&self, x: Tensor<B, 2>, t_last: &[usize]) -> Tensor<B, 2> {
        let e = self.embed(x, t_last);
        let [n, _, d] = e.dims();
        self.head(self.layer.forward(e, 1).reshape([n, d]))
    }

    /// The encoding at every position under the causal mask (the last row is [`Self::forward`]).
    /// # Shapes
    /// x `[N, L·in]`, t_last `[N]` -> `[N, L, out]`
    pub fn forward_all(&self, x: Tensor<B, 2>, t_last: &[usize]) -> Tensor<B, 3> {
        let e = self.embed(x, t_last);
        let [n, l, d] = e.dims();
        let y = self.head(self.layer.forward(e, l).reshape([n * l, d]));
        let out = y.dims()[1];
        y.reshape([n, l, out])
    }

    pub fn power_step(mut self) -> Self {
        self.layer = self.layer.power_step();
        self
    }

    /// A copy whose every forward pass applies dropout, off the autodiff graph too (`on`), or only on it
    /// (Burn's rule: evaluation and inference copies).
    pub fn train_mode(mut self, on: bool) -> Self {
        self.train = on;
        self.layer.train = on;
        self
    }
}
