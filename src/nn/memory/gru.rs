//! The GRU memory of FB-M (algorithms §5.3): `Enc_GRU(in)` = a per-step preprocessor
//! `Linear(in→p) → LN → Tanh → Linear(p→p) → ReLU`, a one-layer GRU (p → H, h0 = 0) whose final hidden state
//! goes through `Linear(H→out)` (→ ReLU where asked).
//!
//! The GRU is PyTorch's: gates r, z, n in that order along `3H`, `n = tanh(W_in x + b_in + r ⊙ (W_hn h + b_hn))`,
//! `h' = (1 - z) ⊙ n + z ⊙ h`, every weight and bias U(±1/√H). It runs as one input projection for all L
//! steps (`[N·L, p] × [p, 3H]`) and one `[N, H] × [H, 3H]` product per step, not Burn's per-gate `Gru`.

use burn::module::{Module, Param};
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::TensorData;
use burn::tensor::activation::{relu, sigmoid, tanh};

use crate::nn::{Mlp, MlpOptions};

/// A one-layer GRU with PyTorch's gate equations and layout (weights stored transposed, `[in, 3H]`, as
/// Burn's `Linear` keeps them).
#[derive(Module, Debug)]
pub struct Gru<B: Backend> {
    /// `x W_ih + b_ih`, `[in, 3H]`: PyTorch's `weight_ih_l0` transposed and `bias_ih_l0`.
    pub input: Linear<B>,
    /// `h W_hh + b_hh`, `[H, 3H]`: `weight_hh_l0` transposed and `bias_hh_l0`.
    pub hidden: Linear<B>,
}

impl<B: Backend> Gru<B> {
    /// PyTorch's initialisation: every weight and bias U(±1/√H).
    pub fn new(input: usize, hidden: usize, device: &B::Device) -> Self {
        let k = 1.0 / (hidden as f64).sqrt();
        let init = Initializer::Uniform { min: -k, max: k };
        Gru {
            input: LinearConfig::new(input, 3 * hidden)
                .with_initializer(init.clone())
                .init(device),
            hidden: LinearConfig::new(hidden, 3 * hidden)
                .with_initializer(init)
                .init(device),
        }
    }

    /// The weights of a `torch.nn.GRU(input, hidden, 1)`: `weight_ih [3H, in]`, `weight_hh [3H, H]`,
    /// `bias_ih [3H]`, `bias_hh [3H]`, row-major as PyTorch stores them.
    pub fn from_pytorch(
        weight_ih: &[f32],
        weight_hh: &[f32],
        bias_ih: &[f32],
        bias_hh: &[f32],
        input: usize,
        hidden: usize,
        device: &B::Device,
    ) -> Self {
        let h3 = 3 * hidden;
        assert_eq!(weight_ih.len(), h3 * input, "weight_ih is [3H, in]");
        assert_eq!(weight_hh.len(), h3 * hidden, "weight_hh is [3H, H]");
        assert_eq!((bias_ih.len(), bias_hh.len()), (h3, h3), "biases are [3H]");
        let linear = |w: &[f32], b: &[f32], fan_in: usize| Linear {
            weight: Param::from_tensor(
                Tensor::<B, 2>::from_data(TensorData::new(w.to_vec(), [h3, fan_in]), device)
                    .transpose(),
            ),
            bias: Some(Param::from_tensor(Tensor::from_data(
                TensorData::new(b.to_vec(), [h3]),
                device,
            ))),
        };
        Gru {
            input: linear(weight_ih, bias_ih, input),
            hidden: linear(weight_hh, bias_hh, hidden),
        }
    }

    pub fn hidden_dim(&self) -> usize {
        self.hidden.weight.dims()[0]
    }

    /// One step from the input projection `gi = x W_ih + b_ih` of this step.
    /// # Shapes
    /// gi `[N, 3H]`, h `[N, H]` -> `[N, H]`
    pub fn cell(&self, gi: Tensor<B, 2>, h: Tensor<B, 2>) -> Tensor<B, 2> {
        let [n, h3] = gi.dims();
        let hd = h3 / 3;
        let gh = self.hidden.forward(h.clone()); // [N, 3H]
        let gate = |t: &Tensor<B, 2>, k: usize| t.clone().slice([0..n, k * hd..(k + 1) * hd]);
        let r = sigmoid(gate(&gi, 0) + gate(&gh, 0)); // [N, H]
        let z = sigmoid(gate(&gi, 1) + gate(&gh, 1)); // [N, H]
        let c = tanh(gate(&gi, 2) + r * gate(&gh, 2)); // [N, H]
        c.clone() + z * (h - c) // (1 - z) ⊙ n + z ⊙ h
    }

    /// The final hidden state over a window, from `h0` (zeros when `None`).
    /// # Shapes
    /// x `[N, L, in]`, h0 `[N, H]` -> `[N, H]`
    pub fn forward(&self, x: Tensor<B, 3>, h0: Option<Tensor<B, 2>>) -> Tensor<B, 2> {
        let [n, l, i] = x.dims();
        let hd = self.hidden_dim();
        // time-major, so that each step's projection is one contiguous block
        let x = x.swap_dims(0, 1).reshape([l * n, i]); // [L·N, in]
        let gi = self.input.forward(x); // [L·N, 3H]
        let mut h = h0.unwrap_or_else(|| Tensor::zeros([n, hd], &gi.device()));
        for t in 0..l {
            let gi_t = gi.clone().slice([t * n..(t + 1) * n, 0..3 * hd]); // [N, 3H]
            h = self.cell(gi_t, h);
        }
        h
    }
}

/// `Enc_GRU(in; out)` of algorithms §5.3 over windows flattened time-major.
#[derive(Module, Debug)]
pub struct GruEncoder<B: Backend> {
    /// The per-step preprocessor `Linear(in→p) → LN → Tanh → Linear(p→p) → ReLU`.
    pub pre: Mlp<B>,
    pub gru: Gru<B>,
    /// `Linear(H→out)` on the final hidden state.
    pub post: Linear<B>,
    /// Width of one step's input.
    #[module(skip)]
    pub step_dim: usize,
    /// Whether `post` is followed by a ReLU (F and π; B only with the reference's ReLU).
    #[module(skip)]
    pub relu_out: bool,
}

impl<B: Backend> GruEncoder<B> {
    pub fn new(
        step_dim: usize,
        p: usize,
        hidden: usize,
        out: usize,
        relu_out: bool,
        device: &B::Device,
    ) -> Self {
        GruEncoder {
            pre: Mlp::new(step_dim, p, 1, p, MlpOptions::PREPROCESSOR, device),
            gru: Gru::new(p, hidden, device),
            post: LinearConfig::new(hidden, out).init(device),
            step_dim,
            relu_out,
        }
    }

    fn post(&self, h: Tensor<B, 2>) -> Tensor<B, 2> {
        let y = self.post.forward(h);
        if self.relu_out { relu(y) } else { y }
    }

    /// # Shapes
    /// x `[N, L·in]` (oldest step first) -> `[N, out]`
    pub fn forward(&self, x: Tensor<B, 2>) -> Tensor<B, 2> {
        let steps = super::preprocess_steps(&self.pre, x, self.step_dim); // [N, L, p]
        self.post(self.gru.forward(steps, None))
    }

    /// One step of the carried-state mode: the hidden state after `x_t` and the encoding there.
    /// # Shapes
    /// x_t `[N, in]`, h `[N, H]` -> (`[N, H]`, `[N, out]`)
    pub fn step(&self, x_t: Tensor<B, 2>, h: Tensor<B, 2>) -> (Tensor<B, 2>, Tensor<B, 2>) {
        let gi = self.gru.input.forward(self.pre.forward(x_t)); // [N, 3H]
        let h = self.gru.cell(gi, h);
        (h.clone(), self.post(h))
    }
}
