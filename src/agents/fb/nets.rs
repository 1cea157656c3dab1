//! The networks of FB (algorithms §1–§2): MLP trunks, preprocessors, the forward map F with two heads, the
//! backward map B normalised to √d, and the deterministic actor with its smoothing noise.

use burn::module::Module;
use burn::prelude::*;
use burn::tensor::activation::tanh;
use serde::{Deserialize, Serialize};

use crate::data::sampler::{Padding, WindowSpec};
pub use crate::nn::{Mlp, normalize_sqrt_d};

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

impl Archi {
    /// The paper's widths (algorithms §7).
    pub const PAPER: Archi = Archi {
        z_dim: 50,
        preprocessor_dim: 512,
        forward_hidden: 1024,
        backward_hidden: 512,
        actor_hidden: 1024,
    };
}

impl Default for Archi {
    fn default() -> Self {
        Archi::PAPER
    }
}

/// A preprocessor (§1.2) of depth 1: `Linear(in→p) → LN → Tanh → Linear(p→p) → ReLU`. FB-stack's MLP
/// encoder (§3) is depth 3: two more `Linear(p→p) → ReLU` (its second encoder layer and its postprocessor).
fn preprocessor<B: Backend>(input: usize, p: usize, depth: usize, device: &B::Device) -> Mlp<B> {
    Mlp::new(input, p, depth, p, true, true, device)
}

/// What the networks see of the past (algorithms §2 and §3). `Flat` is FB: F's (s, a) preprocessor reads
/// `[o, a]`, the actor's s preprocessor reads `o`, B reads `g`. `Stack` is FB-stack: they read windows of the
/// `l` (F, π) or `l_b` (B) most recent pairs flattened time-major (`data::sampler::stack_pairs`): F the
/// aligned pairs `(o_k, a_k)`, the actor the staggered pairs `(o_k, a_{k-1})`, B `(g_k, a_k)`, through depth-3
/// encoders (B keeps its FB trunk). The (s, z) preprocessors read the last observation only.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Inputs {
    Flat,
    Stack(StackConfig),
}

/// FB-stack's windows (algorithms §3; config section `[agent.stack]`, read when `run.method = "fb_stack"`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StackConfig {
    /// Pairs in F's and the actor's windows (the paper's frame stacking: 4).
    pub l: usize,
    /// Pairs in B's windows (not stated by the reference; 4 like F).
    pub l_b: usize,
    /// Entries before the episode start: `zeros` (the paper) or `repeat_first`; evaluation pads the same way.
    pub padding: Padding,
    /// The reference's ReLU on B's output before the √d normalisation (off: it confines B to the positive
    /// orthant; algorithms §9 item 8).
    pub b_relu: bool,
}

impl StackConfig {
    /// The sampler's windows for these lengths and padding.
    pub fn window(self) -> WindowSpec {
        WindowSpec {
            l: self.l,
            l_b: self.l_b,
            padding: self.padding,
        }
    }
}

impl Default for StackConfig {
    fn default() -> Self {
        StackConfig {
            l: 4,
            l_b: 4,
            padding: Padding::Zeros,
            b_relu: false,
        }
    }
}

impl Inputs {
    /// Width of F's (s, a) input.
    pub fn sa_dim(self, obs: usize, act: usize) -> usize {
        match self {
            Inputs::Flat => obs + act,
            Inputs::Stack(s) => s.l * (obs + act),
        }
    }
    /// Width of the actor's s-encoder input.
    pub fn pi_dim(self, obs: usize, act: usize) -> usize {
        match self {
            Inputs::Flat => obs,
            Inputs::Stack(s) => s.l * (obs + act),
        }
    }
    /// Width of B's input.
    pub fn b_dim(self, goal: usize, act: usize) -> usize {
        match self {
            Inputs::Flat => goal,
            Inputs::Stack(s) => s.l_b * (goal + act),
        }
    }
    /// Depth of F's (s, a) encoder and of the actor's s encoder.
    pub fn depth(self) -> usize {
        match self {
            Inputs::Flat => 1,
            Inputs::Stack(_) => 3,
        }
    }
    /// Whether B ends in a ReLU before the √d normalisation.
    pub fn b_relu(self) -> bool {
        matches!(self, Inputs::Stack(s) if s.b_relu)
    }
}

/// F(s, a, z) → (F1, F2): shared (s,a) and (s,z) preprocessors, two heads `Linear(2p→h) → ReLU → Linear(h→d)`.
#[derive(Module, Debug)]
pub struct ForwardMap<B: Backend> {
    pub sa: Mlp<B>,
    pub sz: Mlp<B>,
    pub head1: Mlp<B>,
    pub head2: Mlp<B>,
}

impl<B: Backend> ForwardMap<B> {
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        a: &Archi,
        inputs: Inputs,
        device: &B::Device,
    ) -> Self {
        let p = a.preprocessor_dim;
        ForwardMap {
            sa: preprocessor(inputs.sa_dim(obs_dim, act_dim), p, inputs.depth(), device),
            sz: preprocessor(obs_dim + a.z_dim, p, 1, device),
            head1: Mlp::new(2 * p, a.forward_hidden, 1, a.z_dim, false, false, device),
            head2: Mlp::new(2 * p, a.forward_hidden, 1, a.z_dim, false, false, device),
        }
    }

    /// # Shapes
    /// sa `[N, sa_dim]` (`[o, a]`, or FB-stack's window), obs `[N, obs]` (the last observation), z `[N, d]`
    /// -> (F1 `[N, d]`, F2 `[N, d]`)
    pub fn forward(
        &self,
        sa: Tensor<B, 2>,
        obs: Tensor<B, 2>,
        z: Tensor<B, 2>,
    ) -> (Tensor<B, 2>, Tensor<B, 2>) {
        let e_sa = self.sa.forward(sa); // [N, p]
        let e_sz = self.sz.forward(Tensor::cat(vec![obs, z], 1)); // [N, p]
        let h = Tensor::cat(vec![e_sa, e_sz], 1); // [N, 2p]
        (self.head1.forward(h.clone()), self.head2.forward(h))
    }
}

/// B(g): `Linear(g→h) → LN → Tanh → Linear(h→h) → ReLU → Linear(h→d)` (FB-stack optionally adds the
/// reference's ReLU here, off by default), then `normalize_sqrt_d`.
#[derive(Module, Debug)]
pub struct BackwardMap<B: Backend> {
    pub mlp: Mlp<B>,
}

impl<B: Backend> BackwardMap<B> {
    pub fn new(
        goal_dim: usize,
        act_dim: usize,
        a: &Archi,
        inputs: Inputs,
        device: &B::Device,
    ) -> Self {
        let relu = inputs.b_relu();
        BackwardMap {
            mlp: Mlp::new(
                inputs.b_dim(goal_dim, act_dim),
                a.backward_hidden,
                2,
                a.z_dim,
                true,
                relu,
                device,
            ),
        }
    }

    /// # Shapes
    /// goal `[N, b_dim]` -> `[N, d]`, every row of norm √d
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
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        a: &Archi,
        inputs: Inputs,
        device: &B::Device,
    ) -> Self {
        let p = a.preprocessor_dim;
        Actor {
            s: preprocessor(inputs.pi_dim(obs_dim, act_dim), p, inputs.depth(), device),
            sz: preprocessor(obs_dim + a.z_dim, p, 1, device),
            head: Mlp::new(2 * p, a.actor_hidden, 1, act_dim, false, false, device),
        }
    }

    /// The deterministic action μ.
    /// # Shapes
    /// pi `[N, pi_dim]` (the observation, or FB-stack's staggered window), obs `[N, obs]` (the last
    /// observation), z `[N, d]` -> `[N, act]` in (-1, 1)
    pub fn mean(&self, pi: Tensor<B, 2>, obs: Tensor<B, 2>, z: Tensor<B, 2>) -> Tensor<B, 2> {
        let e_s = self.s.forward(pi); // [N, p]
        let e_sz = self.sz.forward(Tensor::cat(vec![obs, z], 1)); // [N, p]
        tanh(self.head.forward(Tensor::cat(vec![e_s, e_sz], 1))) // [N, act]
    }

    /// The smoothed action of §1.3: `x = μ + clamp(σ ε, -c, c)`, clamped to ±(1 - 1e-6) with a straight-through
    /// gradient (`x + stopgrad(clamp(x) - x)`). `noise` is `σ ε` drawn by the caller, `[N, act]`.
    pub fn noisy(
        &self,
        pi: Tensor<B, 2>,
        obs: Tensor<B, 2>,
        z: Tensor<B, 2>,
        noise: Tensor<B, 2>,
        clip: f64,
    ) -> Tensor<B, 2> {
        let x = self.mean(pi, obs, z) + noise.clamp(-clip, clip); // [N, act]
        let clamped = x.clone().clamp(-1.0 + 1e-6, 1.0 - 1e-6);
        x.clone() + (clamped - x).detach()
    }
}
