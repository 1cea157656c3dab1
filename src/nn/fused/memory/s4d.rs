//! The S4d memory on the fused engine, mirroring `nn::memory::s4d` (algorithms §5.9): the per-step
//! preprocessor, one diagonal S4 layer read at the window's last position through its convolution kernel,
//! GELU, `Linear(H→2H)` + GLU, and `Linear(H→out)` (→ ReLU), each with its backward pass written out.
//!
//! The kernel and its backward pass run in f64 over the `[H, M]` modes (H·M·L terms: small beside the
//! products); the chain rule through the zero-order hold is written in complex arithmetic. With
//! z = Δ·A, Ā = e^z, B̄ = (e^z − 1)/A and lag k, K_k = 2·Re Σ_m C B̄ e^{kz}, so
//! - ∂K_k/∂C = 2·Re(B̄ e^{kz}) for Re C and −2·Im(B̄ e^{kz}) for Im C,
//! - ∂/∂A of C B̄ e^{kz} is C·((Δ e^z − B̄)/A + k Δ B̄)·e^{kz}, with ∂A/∂log_a_real = Re A and ∂A/∂a_imag = i,
//! - ∂/∂Δ of C B̄ e^{kz} is C·(e^z + k A B̄)·e^{kz}, with ∂Δ/∂log Δ = Δ.
//!
//! GELU is the exact `x·Φ(x)` (erf from `libm`, as Burn's ndarray backend computes it) with its exact
//! derivative `Φ(x) + x·φ(x)`; the Burn model writes GELU out through erf for the same reason (Burn 0.21's
//! own `gelu` back-propagates the tanh approximation's derivative).

use burn::prelude::*;

use super::pass::{InputGrad, Keep};
use crate::nn::fused::kernels::cols;
use crate::nn::fused::layers::{Linear, ParamIndex, Spans, relu_backward, relu_forward};
use crate::nn::fused::mlp::{Mlp, MlpCache};
use crate::nn::memory as burn_memory;

/// A complex number in f64: just what the zero-order hold needs.
#[derive(Clone, Copy, Debug)]
struct Complex {
    re: f64,
    im: f64,
}

impl Complex {
    const ONE: Complex = Complex { re: 1.0, im: 0.0 };

    fn new(re: f64, im: f64) -> Self {
        Complex { re, im }
    }
    fn add(self, o: Complex) -> Complex {
        Complex::new(self.re + o.re, self.im + o.im)
    }
    fn sub(self, o: Complex) -> Complex {
        Complex::new(self.re - o.re, self.im - o.im)
    }
    fn mul(self, o: Complex) -> Complex {
        Complex::new(
            self.re * o.re - self.im * o.im,
            self.re * o.im + self.im * o.re,
        )
    }
    fn scale(self, s: f64) -> Complex {
        Complex::new(self.re * s, self.im * s)
    }
    fn div(self, o: Complex) -> Complex {
        let norm = o.re * o.re + o.im * o.im;
        Complex::new(
            (self.re * o.re + self.im * o.im) / norm,
            (self.im * o.re - self.re * o.im) / norm,
        )
    }
    fn exp(self) -> Complex {
        let mag = self.re.exp();
        Complex::new(mag * self.im.cos(), mag * self.im.sin())
    }
}

/// One mode's discretisation: A, Δ, C, Ā = e^{ΔA} and B̄ = (Ā − 1)/A.
struct Mode {
    a: Complex,
    dt: f64,
    c: Complex,
    abar: Complex,
    bbar: Complex,
}

/// The diagonal S4 layer's parameters: offsets of `[H]` (log Δ, D) and `[H, M]` (log(−Re A), Im A, Re C,
/// Im C) arrays.
#[derive(Clone, Debug)]
pub struct S4d {
    pub log_dt: usize,
    pub log_a_real: usize,
    pub a_imag: usize,
    pub c_real: usize,
    pub c_imag: usize,
    pub d: usize,
    /// Channels H.
    pub h: usize,
    /// Complex modes per channel M.
    pub m: usize,
}

impl Spans for S4d {
    fn spans(&self, out: &mut Vec<(usize, usize)>) {
        let hm = self.h * self.m;
        out.extend([
            (self.log_dt, self.h),
            (self.log_a_real, hm),
            (self.a_imag, hm),
            (self.c_real, hm),
            (self.c_imag, hm),
            (self.d, self.h),
        ]);
    }
    fn shift(&mut self, by: usize) {
        for o in [
            &mut self.log_dt,
            &mut self.log_a_real,
            &mut self.a_imag,
            &mut self.c_real,
            &mut self.c_imag,
            &mut self.d,
        ] {
            *o -= by;
        }
    }
}

impl S4d {
    pub fn from_burn<B: Backend>(s: &burn_memory::S4d<B>, ix: &ParamIndex) -> Self {
        S4d {
            log_dt: ix.offset(&s.log_dt),
            log_a_real: ix.offset(&s.log_a_real),
            a_imag: ix.offset(&s.a_imag),
            c_real: ix.offset(&s.c_real),
            c_imag: ix.offset(&s.c_imag),
            d: ix.offset(&s.d),
            h: s.channels(),
            m: s.modes(),
        }
    }

    /// Channel h's mode k (of M).
    fn mode(&self, p: &[f32], h: usize, k: usize) -> Mode {
        let at = h * self.m + k;
        let dt = (p[self.log_dt + h] as f64).exp();
        let a = Complex::new(
            -(p[self.log_a_real + at] as f64).exp(),
            p[self.a_imag + at] as f64,
        );
        let abar = a.scale(dt).exp();
        Mode {
            a,
            dt,
            c: Complex::new(p[self.c_real + at] as f64, p[self.c_imag + at] as f64),
            abar,
            bbar: abar.sub(Complex::ONE).div(a),
        }
    }

    /// The convolution kernel, newest lag last (as `nn::memory::S4d::kernel_reversed`): row j holds
    /// K_{L−1−j}.
    /// # Shapes
    /// -> `[L, H]`
    pub fn kernel_reversed(&self, p: &[f32], l: usize) -> Vec<f32> {
        let mut k_rev = vec![0.0f32; l * self.h];
        for h in 0..self.h {
            let mut sums = vec![0.0f64; l];
            for k in 0..self.m {
                let mode = self.mode(p, h, k);
                let w = mode.c.mul(mode.bbar);
                let mut power = Complex::ONE; // Ā^lag
                for sum in sums.iter_mut() {
                    *sum += 2.0 * w.mul(power).re;
                    power = power.mul(mode.abar);
                }
            }
            for (lag, sum) in sums.iter().enumerate() {
                k_rev[(l - 1 - lag) * self.h + h] = *sum as f32;
            }
        }
        k_rev
    }

    /// From the gradient of the reversed kernel `dk_rev [L, H]`: the gradients of log Δ, log(−Re A), Im A,
    /// Re C and Im C, added into `g`.
    pub fn kernel_backward(&self, p: &[f32], g: &mut [f32], dk_rev: &[f32], l: usize) {
        assert_eq!(dk_rev.len(), l * self.h, "a kernel gradient [L, H]");
        for h in 0..self.h {
            let mut d_dt = 0.0f64;
            for k in 0..self.m {
                let mode = self.mode(p, h, k);
                let Mode {
                    a,
                    dt,
                    c,
                    abar,
                    bbar,
                } = mode;
                // ∂B̄/∂A = (Δ Ā − B̄)/A
                let dbbar_da = abar.scale(dt).sub(bbar).div(a);
                let (mut d_c_re, mut d_c_im, mut d_a, mut d_delta) = (
                    0.0f64,
                    0.0f64,
                    Complex::new(0.0, 0.0),
                    Complex::new(0.0, 0.0),
                );
                let mut power = Complex::ONE;
                for lag in 0..l {
                    let gk = dk_rev[(l - 1 - lag) * self.h + h] as f64;
                    let bbar_power = bbar.mul(power);
                    d_c_re += 2.0 * gk * bbar_power.re;
                    d_c_im -= 2.0 * gk * bbar_power.im;
                    // ∂/∂A and ∂/∂Δ of C B̄ Ā^lag, weighted by the lag's gradient
                    let lagf = lag as f64;
                    let da = c.mul(dbbar_da.add(bbar.scale(lagf * dt)).mul(power));
                    let ddelta = c.mul(abar.add(a.mul(bbar).scale(lagf)).mul(power));
                    d_a = d_a.add(da.scale(2.0 * gk));
                    d_delta = d_delta.add(ddelta.scale(2.0 * gk));
                    power = power.mul(abar);
                }
                let at = h * self.m + k;
                // Re(∂ · dA/dp): dA/d log_a_real = Re A (real), dA/d a_imag = i
                g[self.log_a_real + at] += (d_a.re * a.re) as f32;
                g[self.a_imag + at] -= d_a.im as f32;
                g[self.c_real + at] += d_c_re as f32;
                g[self.c_imag + at] += d_c_im as f32;
                d_dt += d_delta.re * dt;
            }
            g[self.log_dt + h] += d_dt as f32;
        }
    }
}

/// GELU(x) = x·Φ(x), exactly.
fn gelu(x: f32) -> f32 {
    let x = x as f64;
    (0.5 * x * (1.0 + libm::erf(x * std::f64::consts::FRAC_1_SQRT_2))) as f32
}

/// GELU′(x) = Φ(x) + x·φ(x).
fn gelu_grad(x: f32) -> f32 {
    let x = x as f64;
    let cdf = 0.5 * (1.0 + libm::erf(x * std::f64::consts::FRAC_1_SQRT_2));
    let pdf = (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
    (cdf + x * pdf) as f32
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// `Enc_S4d`: per-step preprocessor, the S4 layer at the last position, GELU, `Linear(H→2H)` + GLU,
/// `Linear(H→out)` (→ ReLU).
#[derive(Clone, Debug)]
pub struct S4dEncoder {
    pub pre: Mlp,
    pub s4: S4d,
    pub mix: Linear,
    pub post: Linear,
    pub relu_out: bool,
    pub step: usize,
}

/// What the backward pass reads. Windows stay in batch order: row i's steps are rows `i·L .. (i+1)·L` of
/// the preprocessor's `[n·L, ·]`.
pub struct S4dEncoderCache {
    /// The preprocessor's cache over every step's rows (n·L) or the newest step's (n).
    pre: Option<MlpCache>,
    /// `[L, H]`, newest lag last.
    kernel: Vec<f32>,
    /// The S4 layer's output before GELU, `[n, H]`.
    y: Vec<f32>,
    /// GELU(y), the mixing layer's input.
    gelu_y: Vec<f32>,
    /// The mixing layer's output `[n, 2H]` (the GLU's halves).
    mix: Vec<f32>,
    /// The GLU's output `[n, H]`, the post-layer's input.
    glu: Vec<f32>,
    pub out: Vec<f32>,
    l: usize,
}

impl Spans for S4dEncoder {
    fn spans(&self, out: &mut Vec<(usize, usize)>) {
        self.pre.spans(out);
        self.s4.spans(out);
        self.mix.spans(out);
        self.post.spans(out);
    }
    fn shift(&mut self, by: usize) {
        self.pre.shift(by);
        self.s4.shift(by);
        self.mix.shift(by);
        self.post.shift(by);
    }
}

impl S4dEncoder {
    pub fn from_burn<B: Backend>(e: &burn_memory::S4dEncoder<B>, ix: &ParamIndex) -> Self {
        S4dEncoder {
            pre: Mlp::from_burn(&e.pre, ix),
            s4: S4d::from_burn(&e.s4, ix),
            mix: Linear::from_burn(&e.mix, ix),
            post: Linear::from_burn(&e.post, ix),
            relu_out: e.relu_out,
            step: e.step_dim,
        }
    }

    /// `x [n, L·step]` (row i's steps together) -> the output, keeping what `keep` asks for.
    pub fn forward_keeping(&self, p: &[f32], x: Vec<f32>, n: usize, keep: Keep) -> S4dEncoderCache {
        let (step, hd) = (self.step, self.s4.h);
        let l = x.len() / (n * step);
        assert!(l > 0 && l * n * step == x.len(), "a window of whole steps");
        // u `[n·L, H]`: the preprocessor's cache holds it when every step is kept
        let (pre, u) = match keep {
            Keep::All => (Some(self.pre.forward(p, x, n * l)), None),
            Keep::NewestStep => {
                let newest = self
                    .pre
                    .forward(p, cols(&x, l * step, (l - 1) * step, step), n);
                let mut u = self.pre.output(p, x, n * l);
                for i in 0..n {
                    let at = (i * l + l - 1) * hd;
                    u[at..at + hd].copy_from_slice(&newest.out[i * hd..(i + 1) * hd]);
                }
                (Some(newest), Some(u))
            }
            Keep::Nothing => (None, Some(self.pre.output(p, x, n * l))),
        };
        let u: &[f32] = match &u {
            Some(u) => u,
            None => &pre.as_ref().expect("kept").out,
        };
        let kernel = self.s4.kernel_reversed(p, l);
        let d = &p[self.s4.d..self.s4.d + hd];
        let mut y = vec![0.0f32; n * hd];
        for (i, y_i) in y.chunks_exact_mut(hd).enumerate() {
            let window = &u[i * l * hd..(i + 1) * l * hd];
            for (u_t, k_t) in window.chunks_exact(hd).zip(kernel.chunks_exact(hd)) {
                for h in 0..hd {
                    y_i[h] += k_t[h] * u_t[h];
                }
            }
            let u_last = &window[(l - 1) * hd..];
            for h in 0..hd {
                y_i[h] += d[h] * u_last[h];
            }
        }
        let gelu_y: Vec<f32> = y.iter().map(|&v| gelu(v)).collect();
        let mix = self.mix.forward(p, &gelu_y, n);
        let mut glu = vec![0.0f32; n * hd];
        for (g_i, m_i) in glu.chunks_exact_mut(hd).zip(mix.chunks_exact(2 * hd)) {
            for h in 0..hd {
                g_i[h] = m_i[h] * sigmoid(m_i[hd + h]);
            }
        }
        let mut out = self.post.forward(p, &glu, n);
        if self.relu_out {
            relu_forward(&mut out);
        }
        S4dEncoderCache {
            pre,
            kernel,
            y,
            gelu_y,
            mix,
            glu,
            out,
            l,
        }
    }

    /// From the output gradient `dy`: parameter gradients into `g` when given (the forward pass kept every
    /// step); the input gradient `want`s.
    pub fn backward(
        &self,
        p: &[f32],
        mut g: Option<&mut [f32]>,
        c: &S4dEncoderCache,
        mut dy: Vec<f32>,
        n: usize,
        want: InputGrad,
    ) -> Option<Vec<f32>> {
        let (step, hd, l) = (self.step, self.s4.h, c.l);
        if self.relu_out {
            relu_backward(&mut dy, &c.out);
        }
        let d_glu = self
            .post
            .backward(p, g.as_deref_mut(), &c.glu, &dy, n, true)
            .unwrap();
        let mut d_mix = vec![0.0f32; n * 2 * hd];
        for i in 0..n {
            let (m_i, dg_i) = (
                &c.mix[i * 2 * hd..(i + 1) * 2 * hd],
                &d_glu[i * hd..(i + 1) * hd],
            );
            let dm_i = &mut d_mix[i * 2 * hd..(i + 1) * 2 * hd];
            for h in 0..hd {
                let (a, s) = (m_i[h], sigmoid(m_i[hd + h]));
                dm_i[h] = dg_i[h] * s;
                dm_i[hd + h] = dg_i[h] * a * s * (1.0 - s);
            }
        }
        let mut d_y = self
            .mix
            .backward(p, g.as_deref_mut(), &c.gelu_y, &d_mix, n, true)
            .unwrap();
        for (dv, &v) in d_y.iter_mut().zip(&c.y) {
            *dv *= gelu_grad(v);
        }
        if g.is_none() && want == InputGrad::None {
            return None;
        }
        let pre = c
            .pre
            .as_ref()
            .expect("a backward pass through a forward pass that kept nothing");
        let rows = pre.out.len() / hd;
        let d = &p[self.s4.d..self.s4.d + hd];
        let d_u = if rows == n * l {
            let u = &pre.out;
            if let Some(g) = g.as_deref_mut() {
                let mut dk_rev = vec![0.0f32; l * hd];
                let mut d_d = vec![0.0f32; hd];
                for i in 0..n {
                    let dy_i = &d_y[i * hd..(i + 1) * hd];
                    let window = &u[i * l * hd..(i + 1) * l * hd];
                    for (u_t, dk_t) in window.chunks_exact(hd).zip(dk_rev.chunks_exact_mut(hd)) {
                        for h in 0..hd {
                            dk_t[h] += dy_i[h] * u_t[h];
                        }
                    }
                    let u_last = &window[(l - 1) * hd..];
                    for h in 0..hd {
                        d_d[h] += dy_i[h] * u_last[h];
                    }
                }
                self.s4.kernel_backward(p, g, &dk_rev, l);
                for (gd, v) in g[self.s4.d..self.s4.d + hd].iter_mut().zip(&d_d) {
                    *gd += v;
                }
            }
            let mut d_u = vec![0.0f32; n * l * hd];
            for i in 0..n {
                let dy_i = &d_y[i * hd..(i + 1) * hd];
                let window = &mut d_u[i * l * hd..(i + 1) * l * hd];
                for (du_t, k_t) in window.chunks_exact_mut(hd).zip(c.kernel.chunks_exact(hd)) {
                    for h in 0..hd {
                        du_t[h] = k_t[h] * dy_i[h];
                    }
                }
                let du_last = &mut window[(l - 1) * hd..];
                for h in 0..hd {
                    du_last[h] += d[h] * dy_i[h];
                }
            }
            d_u
        } else {
            assert!(
                g.is_none(),
                "parameter gradients through a forward pass that kept the newest step alone"
            );
            // the newest step's rows alone: its kernel row K_0 and the skip term
            let k_0 = &c.kernel[(l - 1) * hd..];
            let mut d_u = d_y;
            for du_i in d_u.chunks_exact_mut(hd) {
                for h in 0..hd {
                    du_i[h] *= k_0[h] + d[h];
                }
            }
            d_u
        };
        let dx = self
            .pre
            .backward(p, g, pre, d_u, rows, want != InputGrad::None)?;
        Some(match want {
            InputGrad::LastStep(s) if rows == n => cols(&dx, step, step - s, s),
            InputGrad::LastStep(s) => cols(&dx, l * step, l * step - s, s),
            _ => dx,
        })
    }
}
