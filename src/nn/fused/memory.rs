//! The fused engine's memory models, mirroring `nn::memory`: an [`Encoder`] of windows `[n, L·in] -> [n,
//! out]` (an MLP over the flattened window, or Enc_GRU), with the GRU's backward pass through time written
//! out (truncated BPTT over the whole window, h0 = 0).

use burn::prelude::*;
use rayon::prelude::*;

use super::kernels::{ROWS, cols, fast_tanh, matmul};
use super::layers::{Linear, Mlp, MlpCache, ParamIndex, relu_backward, relu_forward};
use crate::nn::memory as burn_memory;

/// Which input gradient an encoder's backward pass returns.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InputGrad {
    None,
    /// `[n, L·in]`, the whole window.
    All,
    /// `[n, s]`: the window's last `s` columns alone, inside its newest step (the actor loss's action, which
    /// enters there only; the GRU's recursion then stops after one step).
    LastStep(usize),
}

/// Time spent in the GRU's forward and backward passes (all threads' wall time, as seconds), read by
/// `fbm bench fb` to say where an FB-M step goes.
pub mod profile {
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::time::Instant;

    static FORWARD_NS: AtomicU64 = AtomicU64::new(0);
    static BACKWARD_NS: AtomicU64 = AtomicU64::new(0);

    pub(super) fn forward(since: Instant) {
        FORWARD_NS.fetch_add(since.elapsed().as_nanos() as u64, Ordering::Relaxed);
    }
    pub(super) fn backward(since: Instant) {
        BACKWARD_NS.fetch_add(since.elapsed().as_nanos() as u64, Ordering::Relaxed);
    }
    /// (forward, backward) seconds since the last call.
    pub fn take() -> (f64, f64) {
        (
            FORWARD_NS.swap(0, Ordering::Relaxed) as f64 * 1e-9,
            BACKWARD_NS.swap(0, Ordering::Relaxed) as f64 * 1e-9,
        )
    }
}

#[inline]
fn sigmoid(x: f32) -> f32 {
    0.5 + 0.5 * fast_tanh(0.5 * x)
}

// ------------------------------------------------------------------------------------------------ GRU

/// PyTorch's GRU (gates r, z, n along 3H; `b_hn` inside `r ⊙ (W_hn h + b_hn)`), weights `[in, 3H]` and
/// `[H, 3H]` as Burn stores them.
#[derive(Clone, Debug)]
pub struct Gru {
    pub input: Linear,
    pub hidden: Linear,
    pub h: usize,
}

/// Per step, time-major `[L·n, ·]`: what BPTT reads.
pub struct GruCache {
    /// The input, time-major `[L·n, in]`.
    x: Vec<f32>,
    /// `h_{t-1}`, `[L·n, H]` (zeros at t = 0).
    h_prev: Vec<f32>,
    r: Vec<f32>,
    z: Vec<f32>,
    /// The candidate n.
    c: Vec<f32>,
    /// `W_hn h_{t-1} + b_hn`.
    ghn: Vec<f32>,
    /// The final hidden state `[n, H]`.
    pub h_last: Vec<f32>,
    l: usize,
}

/// `$name` = `$generic` compiled for AVX-512, or AVX2 + FMA, where the CPU has them (the build targets
/// baseline x86-64; the gate loop measured 7.5 ns per element as built, 3.0 on AVX-512), else as built.
macro_rules! multiversion {
    ($name:ident => $generic:ident ($($arg:ident: $ty:ty),*)) => {
        #[allow(clippy::too_many_arguments)]
        fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[allow(clippy::too_many_arguments)]
                #[target_feature(enable = "avx512f")]
                unsafe fn avx512($($arg: $ty),*) { $generic($($arg),*) }
                #[allow(clippy::too_many_arguments)]
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) { $generic($($arg),*) }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has the features `avx512` is compiled for
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: as above
                    return unsafe { avx2($($arg),*) };
                }
            }
            $generic($($arg),*)
        }
    };
}

multiversion!(gate_forward => gate_forward_rows(
    hd: usize, gi: &[f32], gh: &[f32], h: &mut [f32], r: &mut [f32], z: &mut [f32], cand: &mut [f32],
    ghn: &mut [f32]
));
multiversion!(gate_backward => gate_backward_rows(
    hd: usize, dh: &mut [f32], dgi: &mut [f32], dgh: &mut [f32], h_prev: &[f32], r: &[f32], z: &[f32],
    cand: &[f32], ghn: &[f32]
));

/// [`gate_forward_row`] over every row of a chunk.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn gate_forward_rows(
    hd: usize,
    gi: &[f32],
    gh: &[f32],
    h: &mut [f32],
    r: &mut [f32],
    z: &mut [f32],
    cand: &mut [f32],
    ghn: &mut [f32],
) {
    for row in 0..h.len() / hd {
        let (a, b) = (row * hd..(row + 1) * hd, row * 3 * hd..(row + 1) * 3 * hd);
        gate_forward_row(
            &gi[b.clone()],
            &gh[b],
            &mut h[a.clone()],
            &mut r[a.clone()],
            &mut z[a.clone()],
            &mut cand[a.clone()],
            &mut ghn[a],
        );
    }
}

/// [`gate_backward_row`] over every row of a chunk.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn gate_backward_rows(
    hd: usize,
    dh: &mut [f32],
    dgi: &mut [f32],
    dgh: &mut [f32],
    h_prev: &[f32],
    r: &[f32],
    z: &[f32],
    cand: &[f32],
    ghn: &[f32],
) {
    for row in 0..dh.len() / hd {
        let (a, b) = (row * hd..(row + 1) * hd, row * 3 * hd..(row + 1) * 3 * hd);
        gate_backward_row(
            &mut dh[a.clone()],
            &mut dgi[b.clone()],
            &mut dgh[b],
            &h_prev[a.clone()],
            &r[a.clone()],
            &z[a.clone()],
            &cand[a.clone()],
            &ghn[a],
        );
    }
}

/// One row of the gates, forward: from `gi = x W_ih + b_ih` and `gh = h W_hh + b_hh` (`[3H]` each, r | z | n)
/// and `h` (`[H]`, overwritten with h'), keeping r, z, n and `gh`'s n block. Slices of exact lengths, so the
/// loop vectorises.
#[inline(always)]
fn gate_forward_row(
    gi: &[f32],
    gh: &[f32],
    h: &mut [f32],
    r: &mut [f32],
    z: &mut [f32],
    cand: &mut [f32],
    ghn: &mut [f32],
) {
    let hd = h.len();
    let (gi_r, gi_z, gi_n) = (&gi[..hd], &gi[hd..2 * hd], &gi[2 * hd..3 * hd]);
    let (gh_r, gh_z, gh_n) = (&gh[..hd], &gh[hd..2 * hd], &gh[2 * hd..3 * hd]);
    let (r, z, cand, ghn) = (&mut r[..hd], &mut z[..hd], &mut cand[..hd], &mut ghn[..hd]);
    for j in 0..hd {
        let rv = sigmoid(gi_r[j] + gh_r[j]);
        let zv = sigmoid(gi_z[j] + gh_z[j]);
        let nv = fast_tanh(gi_n[j] + rv * gh_n[j]);
        r[j] = rv;
        z[j] = zv;
        cand[j] = nv;
        ghn[j] = gh_n[j];
        h[j] = nv + zv * (h[j] - nv);
    }
}

/// One row of the gates, backward: from `dh` (`[H]`, the gradient of h', overwritten with its direct part
/// `dh ⊙ z` towards h), the pre-activation gradients of `gi` and `gh` (`[3H]` each).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn gate_backward_row(
    dh: &mut [f32],
    dgi: &mut [f32],
    dgh: &mut [f32],
    h_prev: &[f32],
    r: &[f32],
    z: &[f32],
    cand: &[f32],
    ghn: &[f32],
) {
    let hd = dh.len();
    let (dgi_r, rest) = dgi[..3 * hd].split_at_mut(hd);
    let (dgi_z, dgi_n) = rest.split_at_mut(hd);
    let (dgh_r, rest) = dgh[..3 * hd].split_at_mut(hd);
    let (dgh_z, dgh_n) = rest.split_at_mut(hd);
    let (h_prev, r, z, cand, ghn) = (&h_prev[..hd], &r[..hd], &z[..hd], &cand[..hd], &ghn[..hd]);
    for j in 0..hd {
        let d = dh[j];
        let (rv, zv, nv) = (r[j], z[j], cand[j]);
        let da_n = d * (1.0 - zv) * (1.0 - nv * nv);
        let da_z = d * (h_prev[j] - nv) * zv * (1.0 - zv);
        let da_r = da_n * ghn[j] * rv * (1.0 - rv);
        dgi_r[j] = da_r;
        dgi_z[j] = da_z;
        dgi_n[j] = da_n;
        dgh_r[j] = da_r;
        dgh_z[j] = da_z;
        dgh_n[j] = da_n * rv;
        dh[j] = d * zv;
    }
}

impl Gru {
    pub fn from_burn<B: Backend>(g: &burn_memory::Gru<B>, ix: &ParamIndex) -> Self {
        Gru {
            input: Linear::from_burn(&g.input, ix),
            hidden: Linear::from_burn(&g.hidden, ix),
            h: g.hidden_dim(),
        }
    }

    /// `x` time-major `[L·n, in]` -> the cache (with the final state).
    pub fn forward(&self, p: &[f32], x: Vec<f32>, n: usize, l: usize) -> GruCache {
        let start = std::time::Instant::now();
        let hd = self.h;
        let gi = self.input.forward(p, &x, l * n); // [L·n, 3H]
        let size = l * n * hd;
        let mut c = GruCache {
            x,
            h_prev: vec![0.0; size],
            r: vec![0.0; size],
            z: vec![0.0; size],
            c: vec![0.0; size],
            ghn: vec![0.0; size],
            h_last: vec![0.0; n * hd],
            l,
        };
        let mut h = vec![0.0f32; n * hd];
        for t in 0..l {
            let block = t * n * hd..(t + 1) * n * hd;
            c.h_prev[block.clone()].copy_from_slice(&h);
            let gh = self.hidden.forward(p, &h, n); // [n, 3H]
            let gi_t = &gi[t * n * 3 * hd..(t + 1) * n * 3 * hd];
            h.par_chunks_mut(ROWS * hd)
                .zip(gi_t.par_chunks(ROWS * 3 * hd))
                .zip(gh.par_chunks(ROWS * 3 * hd))
                .zip(c.r[block.clone()].par_chunks_mut(ROWS * hd))
                .zip(c.z[block.clone()].par_chunks_mut(ROWS * hd))
                .zip(c.c[block.clone()].par_chunks_mut(ROWS * hd))
                .zip(c.ghn[block.clone()].par_chunks_mut(ROWS * hd))
                .for_each(|((((((h, gi), gh), r), z), cand), ghn)| {
                    gate_forward(hd, gi, gh, h, r, z, cand, ghn)
                });
        }
        c.h_last = h;
        profile::forward(start);
        c
    }

    /// BPTT from `dh` (the gradient of the final state `[n, H]`): parameter gradients into `g` when given;
    /// returns the input gradient, time-major `[L·n, in]`, when `want_dx` (with `g` absent and
    /// `last_only`, only the newest step's `[n, in]`: the recursion stops there).
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        p: &[f32],
        g: Option<&mut [f32]>,
        c: &GruCache,
        mut dh: Vec<f32>,
        n: usize,
        want_dx: bool,
        last_only: bool,
    ) -> Option<Vec<f32>> {
        let start = std::time::Instant::now();
        let (hd, l) = (self.h, c.l);
        let last_only = last_only && g.is_none();
        let steps = if last_only { 1 } else { l };
        // rows of step t sit at block (t - (l - steps)) of these
        let mut dgi = vec![0.0f32; steps * n * 3 * hd];
        let mut dgh = vec![0.0f32; steps * n * 3 * hd];
        let w_hh = &p[self.hidden.w..self.hidden.w + hd * 3 * hd];
        for t in (l - steps..l).rev() {
            let s = t - (l - steps);
            let block = t * n * hd..(t + 1) * n * hd;
            let dgi_t = &mut dgi[s * n * 3 * hd..(s + 1) * n * 3 * hd];
            let dgh_t = &mut dgh[s * n * 3 * hd..(s + 1) * n * 3 * hd];
            // dh becomes dh ⊙ z (the direct path to h_{t-1}); the gate gradients fill dgi_t, dgh_t
            dh.par_chunks_mut(ROWS * hd)
                .zip(dgi_t.par_chunks_mut(ROWS * 3 * hd))
                .zip(dgh_t.par_chunks_mut(ROWS * 3 * hd))
                .zip(c.h_prev[block.clone()].par_chunks(ROWS * hd))
                .zip(c.r[block.clone()].par_chunks(ROWS * hd))
                .zip(c.z[block.clone()].par_chunks(ROWS * hd))
                .zip(c.c[block.clone()].par_chunks(ROWS * hd))
                .zip(c.ghn[block.clone()].par_chunks(ROWS * hd))
                .for_each(|(((((((dh, dgi), dgh), hp), r), z), cand), ghn)| {
                    gate_backward(hd, dh, dgi, dgh, hp, r, z, cand, ghn)
                });
            if t > l - steps {
                // dh_{t-1} = dh ⊙ z + dgh W_hhᵀ
                matmul(&mut dh, dgh_t, w_hh, n, 3 * hd, hd, false, true, true);
            }
        }
        let rows = steps * n;
        let x = &c.x[(l - steps) * n * self.input.i..];
        let dx = match g {
            Some(g) => {
                self.hidden
                    .backward(p, Some(&mut *g), &c.h_prev, &dgh, rows, false);
                self.input.backward(p, Some(g), x, &dgi, rows, want_dx)
            }
            None => self.input.backward(p, None, x, &dgi, rows, want_dx),
        };
        profile::backward(start);
        dx
    }
}

// ------------------------------------------------------------------------------------------------ Enc_GRU

/// Enc_GRU: per-step preprocessor, GRU, `Linear(H→out)` (→ ReLU) on the final state.
#[derive(Clone, Debug)]
pub struct GruEncoder {
    pub pre: Mlp,
    pub gru: Gru,
    pub post: Linear,
    pub relu_out: bool,
    pub step: usize,
}

pub struct GruEncoderCache {
    pre: MlpCache,
    gru: GruCache,
    pub out: Vec<f32>,
}

/// `[n, l, w]` (row i's steps together) to time-major `[l, n, w]`, or back when `back`.
fn transpose_steps(x: &[f32], n: usize, l: usize, w: usize, back: bool) -> Vec<f32> {
    let mut y = vec![0.0; x.len()];
    for i in 0..n {
        for t in 0..l {
            let (a, b) = ((i * l + t) * w, (t * n + i) * w);
            let (src, dst) = if back { (b, a) } else { (a, b) };
            y[dst..dst + w].copy_from_slice(&x[src..src + w]);
        }
    }
    y
}

impl GruEncoder {
    pub fn from_burn<B: Backend>(e: &burn_memory::GruEncoder<B>, ix: &ParamIndex) -> Self {
        GruEncoder {
            pre: Mlp::from_burn(&e.pre, ix),
            gru: Gru::from_burn(&e.gru, ix),
            post: Linear::from_burn(&e.post, ix),
            relu_out: e.relu_out,
            step: e.step_dim,
        }
    }

    pub fn forward(&self, p: &[f32], x: Vec<f32>, n: usize) -> GruEncoderCache {
        let l = x.len() / (n * self.step);
        assert_eq!(l * n * self.step, x.len(), "a window of whole steps");
        let pre = self.pre.forward(p, x, n * l); // [n·L, p], row i's steps together
        let width = pre.out.len() / (n * l);
        let x_tm = transpose_steps(&pre.out, n, l, width, false);
        let gru = self.gru.forward(p, x_tm, n, l);
        let mut out = self.post.forward(p, &gru.h_last, n);
        if self.relu_out {
            relu_forward(&mut out);
        }
        GruEncoderCache { pre, gru, out }
    }

    pub fn backward(
        &self,
        p: &[f32],
        mut g: Option<&mut [f32]>,
        c: &GruEncoderCache,
        mut dy: Vec<f32>,
        n: usize,
        want: InputGrad,
    ) -> Option<Vec<f32>> {
        let l = c.gru.l;
        if self.relu_out {
            relu_backward(&mut dy, &c.out);
        }
        let dh = self
            .post
            .backward(p, g.as_deref_mut(), &c.gru.h_last, &dy, n, true)
            .unwrap();
        let last_only = matches!(want, InputGrad::LastStep(_));
        let want_x = g.is_some() || want != InputGrad::None;
        let dx = self
            .gru
            .backward(p, g.as_deref_mut(), &c.gru, dh, n, want_x, last_only)?;
        let width = self.gru.input.i;
        // the preprocessor's output gradient, rows in its own order (row i's steps together)
        let d_pre = if dx.len() == n * width {
            // the newest step alone: the other steps' rows get zero gradient
            let mut d = vec![0.0; n * l * width];
            for i in 0..n {
                let at = (i * l + l - 1) * width;
                d[at..at + width].copy_from_slice(&dx[i * width..(i + 1) * width]);
            }
            d
        } else {
            transpose_steps(&dx, n, l, width, true)
        };
        let want_dx = want != InputGrad::None;
        let dx = self.pre.backward(p, g, &c.pre, d_pre, n * l, want_dx)?; // [n·L, step]
        Some(match want {
            InputGrad::LastStep(s) => {
                cols(&dx, l * self.step, (l - 1) * self.step + self.step - s, s)
            }
            _ => dx,
        })
    }
}

// ------------------------------------------------------------------------------------------------ Encoder

/// `nn::memory::Encoder` on the fused engine.
#[derive(Clone, Debug)]
pub enum Encoder {
    Mlp(Mlp),
    Gru(GruEncoder),
}

pub enum EncoderCache {
    Mlp(MlpCache),
    Gru(GruEncoderCache),
}

impl EncoderCache {
    pub fn out(&self) -> &[f32] {
        match self {
            EncoderCache::Mlp(c) => &c.out,
            EncoderCache::Gru(c) => &c.out,
        }
    }
}

impl Encoder {
    pub fn from_burn<B: Backend>(e: &burn_memory::Encoder<B>, ix: &ParamIndex) -> Self {
        match e {
            burn_memory::Encoder::Mlp(m) => Encoder::Mlp(Mlp::from_burn(m, ix)),
            burn_memory::Encoder::Gru(g) => Encoder::Gru(GruEncoder::from_burn(g, ix)),
            burn_memory::Encoder::S4d(_) | burn_memory::Encoder::Transformer(_) => unreachable!(
                "the fused engine has no S4d or transformer memory: refused when the agent is built"
            ),
        }
    }

    /// `x [n, L·in] -> [n, out]` with what the backward pass needs.
    pub fn forward(&self, p: &[f32], x: Vec<f32>, n: usize) -> EncoderCache {
        match self {
            Encoder::Mlp(m) => EncoderCache::Mlp(m.forward(p, x, n)),
            Encoder::Gru(e) => EncoderCache::Gru(e.forward(p, x, n)),
        }
    }

    pub fn output(&self, p: &[f32], x: Vec<f32>, n: usize) -> Vec<f32> {
        match self {
            Encoder::Mlp(m) => m.output(p, x, n),
            Encoder::Gru(e) => e.forward(p, x, n).out,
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
            _ => unreachable!("a cache of another encoder"),
        }
    }
}
