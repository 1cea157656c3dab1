//! The networks of FB (algorithms §1–§2): MLP trunks, preprocessors, the forward map F with two heads, the
//! backward map B normalised to √d, and the deterministic actor with its smoothing noise.

use burn::module::Module;
use burn::prelude::*;
use burn::tensor::activation::tanh;
use serde::{Deserialize, Serialize};

use crate::data::sampler::{Padding, WindowSpec};
use crate::nn::memory::{
    Encoder, GruEncoder, PowerIterated, S4dEncoder, TransformerConfig, TransformerEncoder, Windows,
};

/// The transformer memory, as the `map_transformers` methods see it.
type Tf<B> = TransformerEncoder<B>;
pub use crate::nn::{Mlp, MlpOptions, normalize_sqrt_d};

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

/// A preprocessor (algorithms §1.2) of depth 1: `Linear(in→p) → LN → Tanh → Linear(p→p) → ReLU`. FB-stack's MLP
/// encoder (algorithms §3) is depth 3: two more `Linear(p→p) → ReLU` (its second encoder layer and its postprocessor).
fn preprocessor<B: Backend>(input: usize, p: usize, depth: usize, device: &B::Device) -> Mlp<B> {
    Mlp::new(input, p, depth, p, MlpOptions::PREPROCESSOR, device)
}

/// What the networks see of the past (algorithms §2 and §3). `Flat` is FB: F's (s, a) preprocessor reads
/// `[o, a]`, the actor's s preprocessor reads `o`, B reads `g`. `Stack` is FB-stack: they read windows of the
/// `l` (F, π) or `l_b` (B) most recent pairs flattened time-major (`data::sampler::stack_pairs`): F the
/// aligned pairs `(o_k, a_k)`, the actor the staggered pairs `(o_k, a_{k-1})`, B `(g_k, a_k)`, through depth-3
/// encoders (B keeps its FB trunk). `Memory` is FB-M: the same windows (of the components that have memory;
/// the others read the current step as FB does) through a memory model (algorithms §5.3). The (s, z) preprocessors read
/// the last observation only.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Inputs {
    Flat,
    Stack(StackConfig),
    Memory(MemoryConfig),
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

/// FB-M's memory model (`agent.memory.model`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MemoryModel {
    /// Enc_GRU (algorithms §5.3).
    Gru,
    /// One diagonal S4 layer (algorithms §5.9): H = the preprocessor width, `s4d_modes` complex modes per channel.
    S4d,
    /// One NormFormer transformer layer (algorithms §5.8) over the steps and their positions (`[agent.memory.transformer]`).
    Transformer,
}

impl MemoryModel {
    pub const ALL: [MemoryModel; 3] =
        [MemoryModel::Gru, MemoryModel::S4d, MemoryModel::Transformer];

    /// The config's name (`agent.memory.model`).
    pub fn name(self) -> &'static str {
        match self {
            MemoryModel::Gru => "gru",
            MemoryModel::S4d => "s4d",
            MemoryModel::Transformer => "transformer",
        }
    }
}

impl std::str::FromStr for MemoryModel {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        MemoryModel::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                format!("unknown memory model '{s}': this fbm has gru, s4d, transformer")
            })
    }
}

/// Which components have memory (`agent.memory.on`, the paper's memory-location ablation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MemoryOn {
    /// F, B and the actor.
    All,
    /// F and the actor; B reads the current state as FB's does.
    FPi,
    /// B alone; F and the actor read the current step as FB's do.
    B,
}

/// How the actor's memory runs during rollouts (`agent.memory.eval`, algorithms §5.7).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MemoryEval {
    /// The recurrent state carried over the whole episode from zeros at reset (the paper).
    Carried,
    /// A sliding window of the last L steps re-encoded from h0 = 0 at every step, padded like training.
    Window,
}

/// FB-M's memory (algorithms §5; config section `[agent.memory]`, read when `run.method = "fbm"`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MemoryConfig {
    pub model: MemoryModel,
    pub on: MemoryOn,
    /// Steps in F's and the actor's windows (the paper: 32).
    pub l: usize,
    /// Steps in B's windows (the paper's L = 32; the reference README's 8 is an option).
    pub l_b: usize,
    /// Entries before the episode start: `zeros` (the paper) or `repeat_first`.
    pub padding: Padding,
    /// The reference's ReLU on recurrent B's output before the √d normalisation (off; algorithms §9 item 8).
    pub b_relu: bool,
    /// Hidden width H of each GRU (the paper: 512).
    pub gru_dim: usize,
    /// Complex modes per channel of S4d (the paper's state size 32 = 16 modes).
    pub s4d_modes: usize,
    /// The transformer's sizes and positions (`[agent.memory.transformer]`).
    pub transformer: TransformerConfig,
    /// The actor's memory in rollouts (`carried` needs a step mode: the transformer always slides a window).
    pub eval: MemoryEval,
    /// The reference's `actor_obs_z_encoder` (off, the paper's default): the actor's (o, z) branch is a
    /// second memory of the same model over the window of `(o_k, a_{k-1}, z)` instead of
    /// `Preprocessor(o_last, z)`, so that what the memory remembers meets z before the head (Burn only).
    pub actor_obs_z: bool,
}

impl Default for MemoryConfig {
    fn default() -> Self {
        MemoryConfig {
            model: MemoryModel::Gru,
            on: MemoryOn::All,
            l: 32,
            l_b: 32,
            padding: Padding::Zeros,
            b_relu: false,
            gru_dim: 512,
            s4d_modes: 16,
            transformer: TransformerConfig::default(),
            eval: MemoryEval::Carried,
            actor_obs_z: false,
        }
    }
}

impl Inputs {
    /// The transformer memory's settings, when the networks have one.
    pub fn transformer(self) -> Option<TransformerConfig> {
        match self {
            Inputs::Memory(m) if m.model == MemoryModel::Transformer => Some(m.transformer),
            _ => None,
        }
    }
    /// Steps in F's and the actor's windows, when they read windows (`None`: the current step only).
    pub fn f_steps(self) -> Option<usize> {
        match self {
            Inputs::Flat => None,
            Inputs::Stack(s) => Some(s.l),
            Inputs::Memory(m) => (m.on != MemoryOn::B).then_some(m.l),
        }
    }
    /// Steps in B's windows, when it reads windows.
    pub fn b_steps(self) -> Option<usize> {
        match self {
            Inputs::Flat => None,
            Inputs::Stack(s) => Some(s.l_b),
            Inputs::Memory(m) => (m.on != MemoryOn::FPi).then_some(m.l_b),
        }
    }
    /// The sampler's windows (`None`: transitions). A component without windows reads the last step of a
    /// window of one.
    pub fn window(self) -> Option<WindowSpec> {
        let padding = match self {
            Inputs::Flat => return None,
            Inputs::Stack(s) => s.padding,
            Inputs::Memory(m) => m.padding,
        };
        Some(WindowSpec {
            l: self.f_steps().unwrap_or(1),
            l_b: self.b_steps().unwrap_or(1),
            padding,
        })
    }
    /// Width of F's (s, a) input.
    pub fn sa_dim(self, obs: usize, act: usize) -> usize {
        self.f_steps().unwrap_or(1) * (obs + act)
    }
    /// Width of the actor's s-encoder input.
    pub fn pi_dim(self, obs: usize, act: usize) -> usize {
        self.f_steps().map_or(obs, |l| l * (obs + act))
    }
    /// Width of B's input.
    pub fn b_dim(self, goal: usize, act: usize) -> usize {
        self.b_steps().map_or(goal, |l| l * (goal + act))
    }
    /// What task inference reads at a labelled state: B's (or φ's) windows ending there when it has
    /// windows, else the state.
    pub fn label_input(self) -> crate::agents::LabelInput {
        match (self.b_steps(), self.window()) {
            (Some(l_b), Some(w)) => crate::agents::LabelInput::Windows {
                l_b,
                padding: w.padding,
            },
            _ => crate::agents::LabelInput::State,
        }
    }
    /// Whether B ends in a ReLU before the √d normalisation.
    pub fn b_relu(self) -> bool {
        match self {
            Inputs::Flat => false,
            Inputs::Stack(s) => s.b_relu,
            Inputs::Memory(m) => m.b_relu && self.b_steps().is_some(),
        }
    }
    /// The memory of F and the actor, when they have one.
    fn f_memory(self) -> Option<MemoryConfig> {
        match self {
            Inputs::Memory(m) if self.f_steps().is_some() => Some(m),
            _ => None,
        }
    }

    /// F's (s, a) encoder (`pi = false`) or the actor's s encoder (`pi = true`), with output width p: FB's
    /// preprocessor, FB-stack's depth-3 MLP over the window, or FB-M's memory over the window's steps.
    fn s_encoder<B: Backend>(
        self,
        obs: usize,
        act: usize,
        p: usize,
        pi: bool,
        device: &B::Device,
    ) -> Encoder<B> {
        let width = if pi {
            self.pi_dim(obs, act)
        } else {
            self.sa_dim(obs, act)
        };
        match (self, self.f_memory()) {
            (_, Some(m)) => match m.model {
                MemoryModel::Gru => {
                    Encoder::Gru(GruEncoder::new(obs + act, p, m.gru_dim, p, true, device))
                }
                MemoryModel::S4d => {
                    Encoder::S4d(S4dEncoder::new(obs + act, p, m.s4d_modes, p, true, device))
                }
                MemoryModel::Transformer => Encoder::Transformer(TransformerEncoder::new(
                    obs + act,
                    p,
                    &m.transformer,
                    p,
                    true,
                    device,
                )),
            },
            (Inputs::Stack(_), _) => Encoder::Mlp(preprocessor(width, p, 3, device)),
            _ => Encoder::Mlp(preprocessor(width, p, 1, device)),
        }
    }

    /// B's trunk, to d before the √d normalisation.
    fn b_encoder<B: Backend>(
        self,
        goal: usize,
        act: usize,
        a: &Archi,
        device: &B::Device,
    ) -> Encoder<B> {
        let relu = self.b_relu();
        match self {
            Inputs::Memory(m) if self.b_steps().is_some() => match m.model {
                MemoryModel::Gru => Encoder::Gru(GruEncoder::new(
                    goal + act,
                    a.preprocessor_dim,
                    m.gru_dim,
                    a.z_dim,
                    relu,
                    device,
                )),
                MemoryModel::S4d => Encoder::S4d(S4dEncoder::new(
                    goal + act,
                    a.preprocessor_dim,
                    m.s4d_modes,
                    a.z_dim,
                    relu,
                    device,
                )),
                MemoryModel::Transformer => Encoder::Transformer(TransformerEncoder::new(
                    goal + act,
                    a.preprocessor_dim,
                    &m.transformer,
                    a.z_dim,
                    relu,
                    device,
                )),
            },
            _ => Encoder::Mlp(Mlp::new(
                self.b_dim(goal, act),
                a.backward_hidden,
                2,
                a.z_dim,
                MlpOptions {
                    layer_norm: true,
                    relu_out: relu,
                },
                device,
            )),
        }
    }
}

/// F(s, a, z) → (F1, F2): shared (s,a) and (s,z) preprocessors, two heads `Linear(2p→h) → ReLU → Linear(h→d)`.
#[derive(Module, Debug)]
pub struct ForwardMap<B: Backend> {
    pub sa: Encoder<B>,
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
            sa: inputs.s_encoder(obs_dim, act_dim, p, false, device),
            sz: preprocessor(obs_dim + a.z_dim, p, 1, device),
            head1: Mlp::new(
                2 * p,
                a.forward_hidden,
                1,
                a.z_dim,
                MlpOptions::PLAIN,
                device,
            ),
            head2: Mlp::new(
                2 * p,
                a.forward_hidden,
                1,
                a.z_dim,
                MlpOptions::PLAIN,
                device,
            ),
        }
    }

    /// # Shapes
    /// sa `[N, sa_dim]` (`[o, a]`, or FB-stack's and FB-M's windows, with their newest time indices for the
    /// transformer), obs `[N, obs]` (the last observation), z `[N, d]` -> (F1 `[N, d]`, F2 `[N, d]`)
    pub fn forward<'a>(
        &self,
        sa: impl Into<Windows<'a, B>>,
        obs: Tensor<B, 2>,
        z: Tensor<B, 2>,
    ) -> (Tensor<B, 2>, Tensor<B, 2>) {
        let e_sa = self.sa.forward(sa); // [N, p]
        let e_sz = self.sz.forward(Tensor::cat(vec![obs, z], 1)); // [N, p]
        let h = Tensor::cat(vec![e_sa, e_sz], 1); // [N, 2p]
        (self.head1.forward(h.clone()), self.head2.forward(h))
    }

    /// `f` applied to the memory's transformer (none without one).
    pub fn map_transformers(mut self, f: &impl Fn(Tf<B>) -> Tf<B>) -> Self {
        self.sa = self.sa.map_transformer(f);
        self
    }

    /// A copy whose transformer applies dropout in every forward pass (`on`: a training copy) or only on the
    /// autodiff graph.
    pub fn train_mode(self, on: bool) -> Self {
        self.map_transformers(&|t| t.train_mode(on))
    }
}

/// Host rows for an inference model: `data [n·width]` and, for windows, each window's newest time index
/// (the transformer's positions; `None` for flat rows and for memories that read none).
#[derive(Clone, Copy, Debug)]
pub struct Rows<'a> {
    pub data: &'a [f32],
    pub width: usize,
    pub t_last: Option<&'a [usize]>,
}

impl<'a> Rows<'a> {
    /// Rows of `width` values, without positions.
    pub fn new(data: &'a [f32], width: usize) -> Self {
        assert_eq!(data.len() % width, 0, "whole rows of width {width}");
        Rows {
            data,
            width,
            t_last: None,
        }
    }

    /// The same rows with their windows' newest time indices `t_last [n]`.
    pub fn at(self, t_last: Option<&'a [usize]>) -> Self {
        if let Some(t) = t_last {
            assert_eq!(t.len(), self.n(), "one time index per row");
        }
        Rows { t_last, ..self }
    }

    pub fn n(&self) -> usize {
        self.data.len() / self.width
    }

    /// Consecutive groups of at most `rows` rows (with their time indices).
    pub fn chunks(self, rows: usize) -> impl Iterator<Item = Rows<'a>> {
        let (width, t_last) = (self.width, self.t_last);
        self.data
            .chunks(rows * width)
            .enumerate()
            .map(move |(i, data)| {
                let t = t_last.map(|t| &t[i * rows..i * rows + data.len() / width]);
                Rows::new(data, width).at(t)
            })
    }

    /// The rows on a device, as windows for the networks.
    pub fn tensor<B: Backend>(&self, device: &B::Device) -> Windows<'a, B> {
        Windows::at(
            crate::nn::tensor2::<B>(self.data, self.n(), self.width, device),
            self.t_last,
        )
    }
}

/// B(g): `Linear(g→h) → LN → Tanh → Linear(h→h) → ReLU → Linear(h→d)` (FB-stack optionally adds the
/// reference's ReLU here, off by default), then `normalize_sqrt_d`.
#[derive(Module, Debug)]
pub struct BackwardMap<B: Backend> {
    pub enc: Encoder<B>,
}

impl<B: Backend> BackwardMap<B> {
    pub fn new(
        goal_dim: usize,
        act_dim: usize,
        a: &Archi,
        inputs: Inputs,
        device: &B::Device,
    ) -> Self {
        BackwardMap {
            enc: inputs.b_encoder(goal_dim, act_dim, a, device),
        }
    }

    /// # Shapes
    /// goal `[N, b_dim]` (goal rows, or windows with their newest time indices for the transformer) ->
    /// `[N, d]`, every row of norm √d
    pub fn forward<'a>(&self, goal: impl Into<Windows<'a, B>>) -> Tensor<B, 2> {
        normalize_sqrt_d(self.enc.forward(goal))
    }

    /// `f` applied to the memory's transformer (none without one).
    pub fn map_transformers(mut self, f: &impl Fn(Tf<B>) -> Tf<B>) -> Self {
        self.enc = self.enc.map_transformer(f);
        self
    }

    /// See [`ForwardMap::train_mode`].
    pub fn train_mode(self, on: bool) -> Self {
        self.map_transformers(&|t| t.train_mode(on))
    }
}

/// π(s, z) → μ = tanh(head(concat[pre_s(o), pre_sz(o, z)])); with `agent.memory.actor_obs_z`, pre_sz is
/// `sz_mem` over the window of `(o_k, a_{k-1}, z)` (and `sz` is unused).
#[derive(Module, Debug)]
pub struct Actor<B: Backend> {
    pub s: Encoder<B>,
    pub sz: Mlp<B>,
    pub head: Mlp<B>,
    pub sz_mem: Option<Encoder<B>>,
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
            s: inputs.s_encoder(obs_dim, act_dim, p, true, device),
            sz: preprocessor(obs_dim + a.z_dim, p, 1, device),
            head: Mlp::new(2 * p, a.actor_hidden, 1, act_dim, MlpOptions::PLAIN, device),
            sz_mem: inputs
                .f_memory()
                .filter(|m| m.actor_obs_z)
                .map(|_| inputs.s_encoder(obs_dim + a.z_dim, act_dim, p, true, device)),
        }
    }

    /// The deterministic action μ.
    /// # Shapes
    /// pi `[N, pi_dim]` (the observation, or FB-stack's staggered windows and FB-M's windows, with their
    /// newest time indices for the transformer), obs `[N, obs]` (the last observation), z `[N, d]` ->
    /// `[N, act]` in (-1, 1)
    pub fn mean<'a>(
        &self,
        pi: impl Into<Windows<'a, B>>,
        obs: Tensor<B, 2>,
        z: Tensor<B, 2>,
    ) -> Tensor<B, 2> {
        let Windows { x: pi, t_last } = pi.into();
        let e_sz = match &self.sz_mem {
            Some(enc) => {
                let step = obs.dims()[1] + self.act_dim(); // (o_k, a_{k-1})
                enc.forward(Windows::at(with_z_per_step(pi.clone(), step, z), t_last))
            }
            None => self.e_sz(obs, z),
        }; // [N, p]
        self.mean_from(self.s.forward(Windows::at(pi, t_last)), e_sz)
    }

    /// `f` applied to the memories' transformers (none without one).
    pub fn map_transformers(mut self, f: &impl Fn(Tf<B>) -> Tf<B>) -> Self {
        self.s = self.s.map_transformer(f);
        self.sz_mem = self.sz_mem.map(|e| e.map_transformer(f));
        self
    }

    /// See [`ForwardMap::train_mode`].
    pub fn train_mode(self, on: bool) -> Self {
        self.map_transformers(&|t| t.train_mode(on))
    }

    /// μ from the s encoder's output `e_s [N, p]` and the (o, z) branch's `e_sz [N, p]` (the carried-state
    /// mode computes them step by step).
    pub fn mean_from(&self, e_s: Tensor<B, 2>, e_sz: Tensor<B, 2>) -> Tensor<B, 2> {
        tanh(self.head.forward(Tensor::cat(vec![e_s, e_sz], 1))) // [N, act]
    }

    /// The (o, z) branch at the last observation, without `sz_mem`: `Preprocessor(o_last, z)` `[N, p]`.
    pub fn e_sz(&self, obs: Tensor<B, 2>, z: Tensor<B, 2>) -> Tensor<B, 2> {
        self.sz.forward(Tensor::cat(vec![obs, z], 1))
    }

    /// The action width (the head's output).
    pub fn act_dim(&self) -> usize {
        let (linears, _, _) = self.head.parts();
        linears.last().expect("the head has layers").weight.dims()[1]
    }

    /// The smoothed action of algorithms §1.3: `x = μ + clamp(σ ε, -c, c)`, clamped to ±(1 - 1e-6) with a straight-through
    /// gradient (`x + stopgrad(clamp(x) - x)`). `noise` is `σ ε` drawn by the caller, `[N, act]`.
    pub fn noisy<'a>(
        &self,
        pi: impl Into<Windows<'a, B>>,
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

/// A window of `L` steps `[N, L·step]` with z appended to every step: `[N, L·(step + d)]` (the actor's
/// (o, z) memory reads `(o_k, a_{k-1}, z)` per step).
pub fn with_z_per_step<B: Backend>(
    window: Tensor<B, 2>,
    step: usize,
    z: Tensor<B, 2>,
) -> Tensor<B, 2> {
    let [n, width] = window.dims();
    let (l, d) = (width / step, z.dims()[1]);
    assert_eq!(l * step, width, "a window of whole steps");
    let steps = window.reshape([n, l, step]);
    let zs = z.unsqueeze_dim::<3>(1).repeat_dim(1, l); // [N, L, d]
    Tensor::cat(vec![steps, zs], 2).reshape([n, l * (step + d)])
}

/// One power-iteration step of the memories' σ-reparameterised transformer weights (the identity without a
/// transformer).
impl<B: Backend> PowerIterated for ForwardMap<B> {
    fn power_step(self) -> Self {
        self.map_transformers(&Tf::power_step)
    }
}

impl<B: Backend> PowerIterated for BackwardMap<B> {
    fn power_step(self) -> Self {
        self.map_transformers(&Tf::power_step)
    }
}

impl<B: Backend> PowerIterated for Actor<B> {
    fn power_step(self) -> Self {
        self.map_transformers(&Tf::power_step)
    }
}
