//! The networks of FB (algorithms §1–§2): MLP trunks, preprocessors, the forward map F with two heads, the
//! backward map B normalised to √d, and the deterministic actor with its smoothing noise.

use burn::module::Module;
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::{relu, tanh};
use serde::{Deserialize, Serialize};

/// `normalize_sqrt_d`: `√d · x / max(‖x‖₂, 1e-12)` row-wise. `[N, d] -> [N, d]`.
pub fn normalize_sqrt_d<B: Backend>(x: Tensor<B, 2>) -> Tensor<B, 2> {
    let d = x.dims()[1] as f64;
    let norm = x.clone().powi_scalar(2).sum_dim(1).sqrt().clamp_min(1e-12); // [N, 1]
    x.div(norm).mul_scalar(d.sqrt())
}

/// An MLP trunk (§1.1): `Linear → LN → Tanh` (or `Linear → ReLU` without LN), `n - 1` blocks of
/// `Linear → ReLU`, a final `Linear`, and an optional final ReLU. Weights and biases U(±1/√fan_in) (PyTorch's
/// default, which is Burn's `LinearConfig` default too).
#[derive(Module, Debug)]
pub struct Mlp<B: Backend> {
    layers: Vec<Linear<B>>,
    ln: Option<LayerNorm<B>>,
    #[module(skip)]
    relu_out: bool,
}

impl<B: Backend> Mlp<B> {
    pub fn new(
        input: usize,
        hidden: usize,
        n_hidden: usize,
        output: usize,
        ln: bool,
        relu_out: bool,
        device: &B::Device,
    ) -> Self {
        assert!(n_hidden >= 1);
        let mut layers = vec![LinearConfig::new(input, hidden).init(device)];
        for _ in 1..n_hidden {
            layers.push(LinearConfig::new(hidden, hidden).init(device));
        }
        layers.push(LinearConfig::new(hidden, output).init(device));
        let ln = ln.then(|| LayerNormConfig::new(hidden).init(device));
        Mlp {
            layers,
            ln,
            relu_out,
        }
    }

    /// # Shapes
    /// `[N, input] -> [N, output]`
    pub fn forward(&self, x: Tensor<B, 2>) -> Tensor<B, 2> {
        let n = self.layers.len();
        let mut h = self.layers[0].forward(x); // [N, hidden]
        h = match &self.ln {
            Some(ln) => tanh(ln.forward(h)),
            None => relu(h),
        };
        for layer in &self.layers[1..n - 1] {
            h = relu(layer.forward(h)); // [N, hidden]
        }
        let out = self.layers[n - 1].forward(h); // [N, output]
        if self.relu_out { relu(out) } else { out }
    }
}

/// Widths of the networks; the defaults are the paper's (F (1024, 1024), B (512, 512), preprocessors
/// (512, 512), d = 50).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Archi {
    /// Latent (task) dimension d.
    pub z_dim: usize,
    /// Hidden and output width of every preprocessor.
    pub preprocessor_dim: usize,
    /// Hidden width of each F head.
    pub forward_hidden: usize,
    /// Hidden width of B.
    pub backward_hidden: usize,
    /// Hidden width of the actor head.
    pub actor_hidden: usize,
}

impl Default for Archi {
    fn default() -> Self {
        Archi {
            z_dim: 50,
            preprocessor_dim: 512,
            forward_hidden: 1024,
            backward_hidden: 512,
            actor_hidden: 1024,
        }
    }
}

/// A preprocessor (§1.2): `Linear(in→p) → LN → Tanh → Linear(p→p) → ReLU`.
fn preprocessor<B: Backend>(input: usize, p: usize, device: &B::Device) -> Mlp<B> {
    Mlp::new(input, p, 1, p, true, true, device)
}

/// F(s, a, z) → (F1, F2): shared (s,a) and (s,z) preprocessors, two heads `Linear(2p→h) → ReLU → Linear(h→d)`.
#[derive(Module, Debug)]
pub struct ForwardMap<B: Backend> {
    sa: Mlp<B>,
    sz: Mlp<B>,
    head1: Mlp<B>,
    head2: Mlp<B>,
}

impl<B: Backend> ForwardMap<B> {
    pub fn new(obs_dim: usize, act_dim: usize, a: &Archi, device: &B::Device) -> Self {
        let p = a.preprocessor_dim;
        ForwardMap {
            sa: preprocessor(obs_dim + act_dim, p, device),
            sz: preprocessor(obs_dim + a.z_dim, p, device),
            head1: Mlp::new(2 * p, a.forward_hidden, 1, a.z_dim, false, false, device),
            head2: Mlp::new(2 * p, a.forward_hidden, 1, a.z_dim, false, false, device),
        }
    }

    /// # Shapes
    /// obs `[N, obs]`, action `[N, act]`, z `[N, d]` -> (F1 `[N, d]`, F2 `[N, d]`)
    pub fn forward(
        &self,
        obs: Tensor<B, 2>,
        action: Tensor<B, 2>,
        z: Tensor<B, 2>,
    ) -> (Tensor<B, 2>, Tensor<B, 2>) {
        let e_sa = self.sa.forward(Tensor::cat(vec![obs.clone(), action], 1)); // [N, p]
        let e_sz = self.sz.forward(Tensor::cat(vec![obs, z], 1)); // [N, p]
        let h = Tensor::cat(vec![e_sa, e_sz], 1); // [N, 2p]
        (self.head1.forward(h.clone()), self.head2.forward(h))
    }
}

/// B(g): `Linear(g→h) → LN → Tanh → Linear(h→h) → ReLU → Linear(h→d)`, then `normalize_sqrt_d`.
#[derive(Module, Debug)]
pub struct BackwardMap<B: Backend> {
    mlp: Mlp<B>,
}

impl<B: Backend> BackwardMap<B> {
    pub fn new(goal_dim: usize, a: &Archi, device: &B::Device) -> Self {
        BackwardMap {
            mlp: Mlp::new(goal_dim, a.backward_hidden, 2, a.z_dim, true, false, device),
        }
    }

    /// # Shapes
    /// goal `[N, g]` -> `[N, d]`, every row of norm √d
    pub fn forward(&self, goal: Tensor<B, 2>) -> Tensor<B, 2> {
        normalize_sqrt_d(self.mlp.forward(goal))
    }
}

/// π(s, z) → μ = tanh(head(concat[pre_s(o), pre_sz(o, z)])).
#[derive(Module, Debug)]
pub struct Actor<B: Backend> {
    pub s: Mlp<B>,
    pub sz: Mlp<B>,
    pub head: Mlp<B>,
}

impl<B: Backend> Actor<B> {
    pub fn new(obs_dim: usize, act_dim: usize, a: &Archi, device: &B::Device) -> Self {
        let p = a.preprocessor_dim;
        Actor {
            s: preprocessor(obs_dim, p, device),
            sz: preprocessor(obs_dim + a.z_dim, p, device),
            head: Mlp::new(2 * p, a.actor_hidden, 1, act_dim, false, false, device),
        }
    }

    /// The deterministic action μ.
    /// # Shapes
    /// obs `[N, obs]`, z `[N, d]` -> `[N, act]` in (-1, 1)
    pub fn mean(&self, obs: Tensor<B, 2>, z: Tensor<B, 2>) -> Tensor<B, 2> {
        let e_s = self.s.forward(obs.clone()); // [N, p]
        let e_sz = self.sz.forward(Tensor::cat(vec![obs, z], 1)); // [N, p]
        tanh(self.head.forward(Tensor::cat(vec![e_s, e_sz], 1))) // [N, act]
    }

    /// The smoothed action of §1.3: `x = μ + clamp(σ ε, -c, c)`, clamped to ±(1 - 1e-6) with a straight-through
    /// gradient (`x + stopgrad(clamp(x) - x)`). `noise` is `σ ε` drawn by the caller, `[N, act]`.
    pub fn noisy(
        &self,
        obs: Tensor<B, 2>,
        z: Tensor<B, 2>,
        noise: Tensor<B, 2>,
        clip: f64,
    ) -> Tensor<B, 2> {
        let x = self.mean(obs, z) + noise.clamp(-clip, clip); // [N, act]
        let clamped = x.clone().clamp(-1.0 + 1e-6, 1.0 - 1e-6);
        x.clone() + (clamped - x).detach()
    }
}
