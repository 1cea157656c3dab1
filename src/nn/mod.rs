//! Building blocks shared by the agents, in Burn: MLP trunks, the √d normalisation, parameter
//! materialisation, Polyak averaging, Adam with explicit settings, and tensor conversions. The `fused`
//! submodule is the same set of layers written by hand for the CPU; `linalg` small float64 solves (HILP's
//! pseudo-inverse and least squares). Knows tensors, never files.

pub mod fused;
pub mod linalg;
pub mod memory;

use burn::module::{AutodiffModule, Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::optim::adaptor::OptimizerAdaptor;
use burn::optim::{Adam, AdamConfig};
use burn::prelude::*;
use burn::tensor::TensorData;
use burn::tensor::activation::{relu, tanh};
use burn::tensor::backend::AutodiffBackend;
use serde::{Deserialize, Serialize};

/// `normalize_sqrt_d`: `√d · x / max(‖x‖₂, 1e-12)` row-wise. `[N, d] -> [N, d]`.
pub fn normalize_sqrt_d<B: Backend>(x: Tensor<B, 2>) -> Tensor<B, 2> {
    let d = x.dims()[1] as f64;
    let norm = x.clone().powi_scalar(2).sum_dim(1).sqrt().clamp_min(1e-12); // [N, 1]
    x.div(norm).mul_scalar(d.sqrt())
}

/// An MLP trunk (algorithms §1.1): `Linear → LN → Tanh` (or `Linear → ReLU` without LN), `n - 1` blocks of
/// `Linear → ReLU`, a final `Linear`, and an optional final ReLU. Weights and biases U(±1/√fan_in) (PyTorch's
/// default, which is Burn's `LinearConfig` default too).
#[derive(Module, Debug)]
pub struct Mlp<B: Backend> {
    layers: Vec<Linear<B>>,
    ln: Option<LayerNorm<B>>,
    #[module(skip)]
    relu_out: bool,
}

/// An [`Mlp`]'s first-layer normalisation and output activation, by name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MlpOptions {
    /// `Linear → LayerNorm → Tanh` first (else `Linear → ReLU`).
    pub layer_norm: bool,
    /// A ReLU after the last linear.
    pub relu_out: bool,
}

impl MlpOptions {
    /// A preprocessor (algorithms §1.2): LayerNorm first, ReLU at the end.
    pub const PREPROCESSOR: MlpOptions = MlpOptions {
        layer_norm: true,
        relu_out: true,
    };
    /// LayerNorm first, a linear output (B's and φ's trunk).
    pub const LAYER_NORM: MlpOptions = MlpOptions {
        layer_norm: true,
        relu_out: false,
    };
    /// ReLU hidden layers and a linear output (F's and the actor's heads).
    pub const PLAIN: MlpOptions = MlpOptions {
        layer_norm: false,
        relu_out: false,
    };
}

impl<B: Backend> Mlp<B> {
    /// `input → hidden` (`n_hidden` hidden layers) `→ output`, shaped by `options`.
    pub fn new(
        input: usize,
        hidden: usize,
        n_hidden: usize,
        output: usize,
        options: MlpOptions,
        device: &B::Device,
    ) -> Self {
        let MlpOptions {
            layer_norm: ln,
            relu_out,
        } = options;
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

impl<B: Backend> Mlp<B> {
    /// The Linears in order, the LayerNorm after the first (if any) and whether the output has a ReLU: what
    /// the fused engine reads to build the same trunk.
    pub fn parts(&self) -> (&[Linear<B>], Option<&LayerNorm<B>>, bool) {
        (&self.layers, self.ln.as_ref(), self.relu_out)
    }
}

/// Adam's settings (PyTorch's defaults but ε set explicitly: Burn's default 1e-5 would differ).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdamSettings {
    pub lr: f64,
    pub beta_1: f32,
    pub beta_2: f32,
    pub epsilon: f32,
    /// Element-wise gradient clamp to ±v before each step (`None`: off).
    pub grad_clip: Option<f32>,
}

/// Burn's Adam with these settings (the learning rate is passed at each step).
pub fn adam<B: AutodiffBackend, M: AutodiffModule<B>>(
    s: &AdamSettings,
) -> OptimizerAdaptor<Adam, M, B> {
    let mut c = AdamConfig::new()
        .with_epsilon(s.epsilon)
        .with_beta_1(s.beta_1)
        .with_beta_2(s.beta_2);
    if let Some(v) = s.grad_clip {
        c = c.with_grad_clipping(Some(
            burn::optim::grad_clipping::GradientClippingConfig::Value(v),
        ));
    }
    c.init()
}

/// Initialises every lazily-initialised parameter now. Burn initialises a parameter at its first use, and a
/// clone of a not-yet-initialised module initialises *independently* (other random values), so targets
/// copied with `valid()`, checkpoints and records of a fresh model would otherwise not hold its weights.
struct Materialize;
impl<B: Backend> ModuleVisitor<B> for Materialize {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let _ = param.val();
    }
}

pub fn materialize<B: Backend, M: Module<B>>(module: &M) {
    module.visit(&mut Materialize);
}

/// Collects every float parameter of a module, flattened, in visit order.
struct Collect<B: Backend>(Vec<Tensor<B, 1>>);
impl<B: Backend> ModuleVisitor<B> for Collect<B> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        self.0.push(param.val().flatten(0, D - 1));
    }
}

/// `θ_tgt ← τ θ + (1 - τ) θ_tgt` over the parameters, in the same visit order, for those whose flag is set;
/// the others keep the target's values.
struct Polyak<B: Backend> {
    online: std::vec::IntoIter<(Tensor<B, 1>, bool)>,
    tau: f64,
}
impl<B: Backend> ModuleMapper<B> for Polyak<B> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<B, D>>) -> Param<Tensor<B, D>> {
        let (online, averaged) = self
            .online
            .next()
            .expect("online and target modules differ");
        if !averaged {
            return param;
        }
        let (id, target, mapper): (ParamId, Tensor<B, D>, _) = param.consume();
        let online = online.reshape(target.shape());
        Param::from_mapped_value(
            id,
            target.mul_scalar(1.0 - self.tau) + online.mul_scalar(self.tau),
            mapper,
        )
    }
}

/// `target` with [`Polyak`] applied, given the online parameters in visit order and whether to average each.
fn polyak_with<B: Backend, M: Module<B>>(
    target: M,
    online: Vec<(Tensor<B, 1>, bool)>,
    tau: f64,
) -> M {
    let mut p = Polyak {
        online: online.into_iter(),
        tau,
    };
    let out = target.map(&mut p);
    assert!(
        p.online.next().is_none(),
        "online and target modules differ"
    );
    out
}

/// Every parameter of an autodiff module as its inner tensor, with whether it takes gradients.
struct CollectTrainable<B: AutodiffBackend>(Vec<(Tensor<B::InnerBackend, 1>, bool)>);
impl<B: AutodiffBackend> ModuleVisitor<B> for CollectTrainable<B> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let v = param.val();
        let trainable = v.is_require_grad();
        self.0.push((v.inner().flatten(0, D - 1), trainable));
    }
}

/// `θ_tgt ← τ θ + (1 - τ) θ_tgt` over the trainable parameters of the autodiff module `online`; the
/// target's others (the transformer's power-iteration vectors, each network's own buffers) keep their values.
pub fn polyak_trainable<B: AutodiffBackend, M: AutodiffModule<B>>(
    target: M::InnerModule,
    online: &M,
    tau: f64,
) -> M::InnerModule {
    let mut c = CollectTrainable::<B>(Vec::new());
    online.visit(&mut c);
    polyak_with(target, c.0, tau)
}

/// `θ_tgt ← τ θ + (1 - τ) θ_tgt` over every parameter.
pub fn polyak<B: Backend, M: Module<B>>(target: M, online: &M, tau: f64) -> M {
    let mut c = Collect(Vec::new());
    online.visit(&mut c);
    polyak_with(target, c.0.into_iter().map(|t| (t, true)).collect(), tau)
}

/// A row-major `[rows, cols]` tensor from CPU data.
pub fn tensor2<B: Backend>(
    v: &[f32],
    rows: usize,
    cols: usize,
    device: &B::Device,
) -> Tensor<B, 2> {
    assert_eq!(v.len(), rows * cols, "tensor data of the wrong size");
    upload(TensorData::new(v.to_vec(), [rows, cols]), device)
}

/// A tensor of any kind from host data: a counted upload ([`host_uploads`]).
pub fn upload<B: Backend, const D: usize, K: burn::tensor::BasicOps<B>>(
    data: TensorData,
    device: &B::Device,
) -> Tensor<B, D, K> {
    HOST_UPLOADS.with(|c| c.set(c.get() + 1));
    Tensor::from_data(data, device)
}

/// A tensor's values, row-major, on the CPU.
pub fn to_vec<B: Backend, const D: usize>(t: Tensor<B, D>) -> Vec<f32> {
    count_host_read();
    t.into_data()
        .convert::<f32>()
        .into_vec::<f32>()
        .expect("float tensor")
}

thread_local! {
    static HOST_READS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
    static HOST_UPLOADS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

/// How many host-to-device uploads ([`tensor2`], [`upload`]) this thread has made: an update uploads each
/// batch field once, whatever the batch size or window length (tests/train.rs).
pub fn host_uploads() -> usize {
    HOST_UPLOADS.with(|c| c.get())
}

fn count_host_read() {
    HOST_READS.with(|c| c.set(c.get() + 1));
}

/// How many device-to-host reads ([`to_vec`], [`scalar`]) this thread has made: each one waits for the
/// device's queue to drain, so a training update should make none between log steps (tests/train.rs).
pub fn host_reads() -> usize {
    HOST_READS.with(|c| c.get())
}

/// A one-element tensor's value on the host (a counted read, as [`to_vec`]).
pub fn scalar<B: Backend>(t: Tensor<B, 1>) -> f32 {
    use burn::tensor::ElementConversion;
    count_host_read();
    t.into_scalar().elem::<f32>()
}
