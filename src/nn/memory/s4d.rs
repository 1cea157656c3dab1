//! The S4d memory of the paper's memory-model ablation (algorithms §5.9): a per-step preprocessor
//! `Linear(in→p) → LN → Tanh → Linear(p→p) → ReLU`, one diagonal S4 layer over the p = H channels (M complex
//! modes each), GELU, `Linear(H→2H)` + GLU, and `Linear(H→out)` (→ ReLU where asked) on the last position.
//!
//! The layer, per channel h and mode m: A = −exp(log_a_real) + i·a_imag ("diag-lin": A_m = −0.5 + iπm),
//! B = 1, C complex, Δ = exp(log_dt), zero-order hold Ā = exp(ΔA), B̄ = (Ā − 1)/A · B. Training reads a window
//! through its convolution kernel K_l = 2·Re(Σ_m C_m B̄_m Ā_m^l), l < L, and needs only the last position:
//! y = Σ_l K_l ⊙ u_{L−1−l} + D ⊙ u_{L−1}. The step mode carries the complex state s ← Ā ⊙ s + B̄ u_t,
//! y = 2·Re(Σ_m C_m s_m) + D ⊙ u_t, which equals the convolution over the whole prefix.

use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::Distribution;
use burn::tensor::activation::{glu, relu};

use crate::nn::{Mlp, MlpOptions};

/// One diagonal S4 layer: H channels of M complex modes.
#[derive(Module, Debug)]
pub struct S4d<B: Backend> {
    /// log Δ per channel `[H]`, U[ln 1e-3, ln 1e-1].
    pub log_dt: Param<Tensor<B, 1>>,
    /// Re A = −exp(log_a_real), `[H, M]` (init ln 0.5).
    pub log_a_real: Param<Tensor<B, 2>>,
    /// Im A, `[H, M]` (init πm).
    pub a_imag: Param<Tensor<B, 2>>,
    /// C's real and imaginary parts, `[H, M]`, each N(0, ½) (a standard complex normal).
    pub c_real: Param<Tensor<B, 2>>,
    pub c_imag: Param<Tensor<B, 2>>,
    /// The skip term D per channel `[H]`, N(0, 1).
    pub d: Param<Tensor<B, 1>>,
}

/// The discretised layer: Ā and W = C·B̄, real and imaginary parts `[H, M]`.
struct Discrete<B: Backend> {
    dta_re: Tensor<B, 2>,
    dta_im: Tensor<B, 2>,
    bbar_re: Tensor<B, 2>,
    bbar_im: Tensor<B, 2>,
    w_re: Tensor<B, 2>,
    w_im: Tensor<B, 2>,
}

impl<B: Backend> S4d<B> {
    pub fn new(channels: usize, modes: usize, device: &B::Device) -> Self {
        let h = channels;
        let param1 = |t: Tensor<B, 1>| Param::from_tensor(t);
        let param2 = |t: Tensor<B, 2>| Param::from_tensor(t);
        let imag: Vec<f32> = (0..h)
            .flat_map(|_| (0..modes).map(|m| std::f32::consts::PI * m as f32))
            .collect();
        let half = std::f64::consts::FRAC_1_SQRT_2;
        S4d {
            log_dt: param1(Tensor::random(
                [h],
                Distribution::Uniform(1e-3f64.ln(), 1e-1f64.ln()),
                device,
            )),
            log_a_real: param2(Tensor::full([h, modes], 0.5f32.ln(), device)),
            a_imag: param2(Tensor::from_data(
                burn::tensor::TensorData::new(imag, [h, modes]),
                device,
            )),
            c_real: param2(Tensor::random(
                [h, modes],
                Distribution::Normal(0.0, half),
                device,
            )),
            c_imag: param2(Tensor::random(
                [h, modes],
                Distribution::Normal(0.0, half),
                device,
            )),
            d: param1(Tensor::random([h], Distribution::Normal(0.0, 1.0), device)),
        }
    }

    pub fn channels(&self) -> usize {
        self.d.dims()[0]
    }

    pub fn modes(&self) -> usize {
        self.a_imag.dims()[1]
    }

    /// ΔA, B̄ = (exp(ΔA) − 1)/A and W = C·B̄.
    fn discretise(&self) -> Discrete<B> {
        let [h, _] = self.a_imag.dims();
        let dt = self.log_dt.val().exp().reshape([h, 1]); // [H, 1]
        let a_re = self.log_a_real.val().exp().neg(); // [H, M]
        let a_im = self.a_imag.val();
        let dta_re = a_re.clone() * dt.clone();
        let dta_im = a_im.clone() * dt;
        let mag = dta_re.clone().exp();
        // Ā − 1, divided by A: (x + iy)(a − ib)/|A|²
        let x = mag.clone() * dta_im.clone().cos() - 1.0;
        let y = mag * dta_im.clone().sin();
        let norm = a_re.clone().powi_scalar(2) + a_im.clone().powi_scalar(2);
        let bbar_re = (x.clone() * a_re.clone() + y.clone() * a_im.clone()) / norm.clone();
        let bbar_im = (y * a_re - x * a_im) / norm;
        let (c_re, c_im) = (self.c_real.val(), self.c_imag.val());
        let w_re = c_re.clone() * bbar_re.clone() - c_im.clone() * bbar_im.clone();
        let w_im = c_re * bbar_im.clone() + c_im * bbar_re.clone();
        Discrete {
            dta_re,
            dta_im,
            bbar_re,
            bbar_im,
            w_re,
            w_im,
        }
    }

    /// The convolution kernel, newest lag last: row j holds K_{L−1−j}, so that `Σ_j K[j] ⊙ u_j` is the output at
    /// the window's last position.
    /// # Shapes
    /// -> `[L, H]`
    pub fn kernel_reversed(&self, l: usize, device: &B::Device) -> Tensor<B, 2> {
        let disc = self.discretise();
        let [h, m] = disc.w_re.dims();
        let lags: Vec<f32> = (0..l).rev().map(|k| k as f32).collect();
        let lag = Tensor::<B, 1>::from_data(burn::tensor::TensorData::new(lags, [l]), device)
            .reshape([l, 1, 1]); // [L, 1, 1]
        let re = disc.dta_re.reshape([1, h, m]);
        let im = disc.dta_im.reshape([1, h, m]);
        let decay = (lag.clone() * re).exp(); // [L, H, M]
        let angle = lag * im; // [L, H, M]
        let w_re = disc.w_re.reshape([1, h, m]);
        let w_im = disc.w_im.reshape([1, h, m]);
        let k = decay * (w_re * angle.clone().cos() - w_im * angle.sin()); // [L, H, M]
        k.sum_dim(2).reshape([l, h]) * 2.0
    }

    /// The output at the last position of a window.
    /// # Shapes
    /// u `[N, L, H]` -> `[N, H]`
    pub fn forward_last(&self, u: Tensor<B, 3>) -> Tensor<B, 2> {
        let [n, l, h] = u.dims();
        let k = self.kernel_reversed(l, &u.device()).reshape([1, l, h]);
        let conv = (u.clone() * k).sum_dim(1).reshape([n, h]);
        let last = u.slice([0..n, l - 1..l, 0..h]).reshape([n, h]);
        conv + last * self.d.val().reshape([1, h])
    }

    /// One step of the recurrence: the state `[N, 2·H·M]` (real parts, then imaginary, each `[N, H, M]` flat)
    /// and the output at this step.
    /// # Shapes
    /// u_t `[N, H]`, state `[N, 2·H·M]` -> (`[N, 2·H·M]`, `[N, H]`)
    pub fn step(&self, u_t: Tensor<B, 2>, state: Tensor<B, 2>) -> (Tensor<B, 2>, Tensor<B, 2>) {
        let disc = self.discretise();
        let [h, m] = disc.w_re.dims();
        let n = u_t.dims()[0];
        let s_re = state.clone().slice([0..n, 0..h * m]).reshape([n, h, m]);
        let s_im = state.slice([0..n, h * m..2 * h * m]).reshape([n, h, m]);
        let mag = disc.dta_re.exp();
        let abar_re = (mag.clone() * disc.dta_im.clone().cos()).reshape([1, h, m]);
        let abar_im = (mag * disc.dta_im.sin()).reshape([1, h, m]);
        let u = u_t.clone().reshape([n, h, 1]);
        let new_re = abar_re.clone() * s_re.clone() - abar_im.clone() * s_im.clone()
            + disc.bbar_re.reshape([1, h, m]) * u.clone();
        let new_im = abar_re * s_im + abar_im * s_re + disc.bbar_im.reshape([1, h, m]) * u;
        // 2·Re(C s) = 2·(c_re s_re − c_im s_im)
        let c_re = self.c_real.val().reshape([1, h, m]);
        let c_im = self.c_imag.val().reshape([1, h, m]);
        let y = (c_re * new_re.clone() - c_im * new_im.clone())
            .sum_dim(2)
            .reshape([n, h])
            * 2.0
            + u_t * self.d.val().reshape([1, h]);
        let state = Tensor::cat(
            vec![new_re.reshape([n, h * m]), new_im.reshape([n, h * m])],
            1,
        );
        (state, y)
    }
}

/// `Enc_S4d(in; out)` of algorithms §5.9 over windows flattened time-major.
#[derive(Module, Debug)]
pub struct S4dEncoder<B: Backend> {
    /// The per-step preprocessor `Linear(in→p) → LN → Tanh → Linear(p→p) → ReLU`.
    pub pre: Mlp<B>,
    pub s4: S4d<B>,
    /// `Linear(H→2H)` before the GLU.
    pub mix: Linear<B>,
    /// `Linear(H→out)` on the last position.
    pub post: Linear<B>,
    #[module(skip)]
    pub step_dim: usize,
    #[module(skip)]
    pub relu_out: bool,
}

impl<B: Backend> S4dEncoder<B> {
    /// `p` is both the preprocessor width and the S4 layer's channels H; `modes` = M (the paper's state size
    /// 32 is 16 complex modes).
    pub fn new(
        step_dim: usize,
        p: usize,
        modes: usize,
        out: usize,
        relu_out: bool,
        device: &B::Device,
    ) -> Self {
        S4dEncoder {
            pre: Mlp::new(step_dim, p, 1, p, MlpOptions::PREPROCESSOR, device),
            s4: S4d::new(p, modes, device),
            mix: LinearConfig::new(p, 2 * p).init(device),
            post: LinearConfig::new(p, out).init(device),
            step_dim,
            relu_out,
        }
    }

    /// The state size of the step mode, per row.
    pub fn state_dim(&self) -> usize {
        2 * self.s4.channels() * self.s4.modes()
    }

    /// GELU, `Linear(H→2H)` + GLU, and the post-layer. GELU is written out as `x·(1 + erf(x/√2))/2`, so
    /// that autodiff takes its exact derivative (Burn 0.21's `gelu` back-propagates the tanh approximation's
    /// derivative); the fused engine's S4d does the same.
    fn head(&self, y: Tensor<B, 2>) -> Tensor<B, 2> {
        let gelu = y.clone() * ((y * std::f64::consts::FRAC_1_SQRT_2).erf() + 1.0) * 0.5;
        let g = glu(self.mix.forward(gelu), 1);
        let out = self.post.forward(g);
        if self.relu_out { relu(out) } else { out }
    }

    /// # Shapes
    /// x `[N, L·in]` (oldest step first) -> `[N, out]`
    pub fn forward(&self, x: Tensor<B, 2>) -> Tensor<B, 2> {
        let steps = super::preprocess_steps(&self.pre, x, self.step_dim); // [N, L, H]
        self.head(self.s4.forward_last(steps))
    }

    /// One step of the carried-state mode.
    /// # Shapes
    /// x_t `[N, in]`, state `[N, 2·H·M]` -> (`[N, 2·H·M]`, `[N, out]`)
    pub fn step(&self, x_t: Tensor<B, 2>, state: Tensor<B, 2>) -> (Tensor<B, 2>, Tensor<B, 2>) {
        let (state, y) = self.s4.step(self.pre.forward(x_t), state);
        (state, self.head(y))
    }
}
