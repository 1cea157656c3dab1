//! The transformer memory on the fused engine, mirroring `nn::memory::transformer` (algorithms §5.8): the
//! per-step preprocessor, `Linear(p→D)` plus the sinusoidal embedding of each step's position, one pre-norm
//! NormFormer layer read at the window's last position, the final LayerNorm and `Linear(D→out)` (→ ReLU),
//! each with its backward pass written out.
//!
//! Training pools the last position only, so the attention is one query (the newest step) against the
//! window's L keys: no mask is needed, since every key is at or before it. σ-reparameterised linears
//! ([`SigmaLinear`]) use `W_eff = γ/σ̂ · W` with σ̂ = v̂ᵀ W û (û, v̂ the stored power-iteration vectors,
//! normalised, without gradients), so with G = ∂L/∂W_eff:
//! - ∂L/∂W = (γ/σ̂)·G − (γ/σ̂²)·⟨G, W⟩·v̂ ûᵀ and ∂L/∂γ = ⟨G, W⟩/σ̂;
//! - [`SigmaLinear::power_step`] is the Burn model's power iteration on the buffer, `v ← unit(W û)`,
//!   `u ← unit(Wᵀ v)` (W stored `[in, out]`).
//!
//! Dropout (after the embedding and on the feed-forward branch) takes its masks from the caller
//! ([`DropoutMasks`], entries 0 or 1/(1 − p)); without masks the layer is deterministic, as Burn's is off
//! its autodiff backend or with p = 0.

use crate::nn::fused::kernels::{Product, matmul};
use burn::prelude::*;

use super::pass::InputGrad;
use crate::nn::fused::layers::{LayerNorm, Linear, LnCache, ParamIndex, Spans};
use crate::nn::fused::layers::{relu_backward, relu_forward};
use crate::nn::fused::mlp::{Mlp, MlpCache};
use crate::nn::memory::transformer as burn_tf;

/// LeakyReLU's negative slope in the feed-forward block.
const LEAKY_SLOPE: f32 = 0.01;

/// `x / max(‖x‖, 1e-12)`, as the Burn model's `unit`.
fn unit(x: &[f32]) -> Vec<f32> {
    let norm = x.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
    x.iter().map(|v| v / norm).collect()
}

/// A σ-reparameterised linear `y = x (γ/σ̂) W (+ b)`, W `[in, out]`.
#[derive(Clone, Debug)]
pub struct SigmaLinear {
    pub w: usize,
    pub b: Option<usize>,
    pub gamma: usize,
    /// û `[out]` and v̂ `[in]`, the power iteration's vectors.
    pub u: usize,
    pub v: usize,
    pub i: usize,
    pub o: usize,
}

/// What a σ-linear's backward pass reads besides its input: σ̂ and the effective weight.
pub struct SigmaCache {
    sigma: f32,
    w_eff: Vec<f32>,
}

impl Spans for SigmaLinear {
    fn spans(&self, out: &mut Vec<(usize, usize)>) {
        out.push((self.w, self.i * self.o));
        if let Some(b) = self.b {
            out.push((b, self.o));
        }
        out.extend([(self.gamma, 1), (self.u, self.o), (self.v, self.i)]);
    }
    fn shift(&mut self, by: usize) {
        self.w -= by;
        if let Some(b) = &mut self.b {
            *b -= by;
        }
        self.gamma -= by;
        self.u -= by;
        self.v -= by;
    }
}

impl SigmaLinear {
    pub fn from_burn<B: Backend>(l: &burn_tf::SigmaLinear<B>, ix: &ParamIndex) -> Self {
        let [i, o] = l.weight.val().dims();
        SigmaLinear {
            w: ix.offset(&l.weight),
            b: l.bias.as_ref().map(|b| ix.offset(b)),
            gamma: ix.offset(&l.gamma),
            u: ix.offset(&l.u),
            v: ix.offset(&l.v),
            i,
            o,
        }
    }

    fn weight<'a>(&self, p: &'a [f32]) -> &'a [f32] {
        &p[self.w..self.w + self.i * self.o]
    }

    /// σ̂ = v̂ᵀ W û.
    fn sigma(&self, p: &[f32]) -> f32 {
        let (u, v) = (
            unit(&p[self.u..self.u + self.o]),
            unit(&p[self.v..self.v + self.i]),
        );
        let w = self.weight(p);
        (0..self.i)
            .map(|r| v[r] * (0..self.o).map(|c| w[r * self.o + c] * u[c]).sum::<f32>())
            .sum()
    }

    /// `[n, i] -> [n, o]` with the cache for the backward pass.
    pub fn forward(&self, p: &[f32], x: &[f32], n: usize) -> (Vec<f32>, SigmaCache) {
        let sigma = self.sigma(p);
        let scale = p[self.gamma] / sigma;
        let w_eff: Vec<f32> = self.weight(p).iter().map(|w| w * scale).collect();
        let mut y = match self.b {
            Some(b) => p[b..b + self.o].repeat(n),
            None => vec![0.0; n * self.o],
        };
        matmul(&mut y, x, &w_eff, Product::new(n, self.i, self.o).add());
        (y, SigmaCache { sigma, w_eff })
    }

    /// From `dy [n, o]` and the forward input `x`: the gradients of W (through σ̂ too), γ and b into `g`
    /// when given; returns `dx = dy W_effᵀ` when `want_dx`.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        p: &[f32],
        g: Option<&mut [f32]>,
        c: &SigmaCache,
        x: &[f32],
        dy: &[f32],
        n: usize,
        want_dx: bool,
    ) -> Option<Vec<f32>> {
        let (i, o) = (self.i, self.o);
        if let Some(g) = g {
            let mut g_eff = vec![0.0f32; i * o]; // ∂L/∂W_eff = xᵀ dy
            matmul(&mut g_eff, x, dy, Product::new(i, n, o).a_t());
            let w = self.weight(p);
            let gamma = p[self.gamma];
            let inner: f32 = g_eff.iter().zip(w).map(|(a, b)| a * b).sum();
            let (u, v) = (unit(&p[self.u..self.u + o]), unit(&p[self.v..self.v + i]));
            let scale = gamma / c.sigma;
            let through_sigma = gamma / (c.sigma * c.sigma) * inner;
            for r in 0..i {
                for col in 0..o {
                    g[self.w + r * o + col] +=
                        scale * g_eff[r * o + col] - through_sigma * v[r] * u[col];
                }
            }
            g[self.gamma] += inner / c.sigma;
            if let Some(b) = self.b {
                for row in dy.chunks_exact(o) {
                    for (gb, d) in g[b..b + o].iter_mut().zip(row) {
                        *gb += d;
                    }
                }
            }
        }
        want_dx.then(|| {
            let mut dx = vec![0.0f32; n * i];
            matmul(&mut dx, dy, &c.w_eff, Product::new(n, o, i).b_t());
            dx
        })
    }

    /// One power-iteration step on the buffer: `v ← unit(W û)`, `u ← unit(Wᵀ v)`.
    pub fn power_step(&self, p: &mut [f32]) {
        let (i, o) = (self.i, self.o);
        let u = unit(&p[self.u..self.u + o]);
        let w = self.weight(p);
        let v: Vec<f32> = (0..i)
            .map(|r| (0..o).map(|c| w[r * o + c] * u[c]).sum())
            .collect();
        let v = unit(&v);
        let u: Vec<f32> = (0..o)
            .map(|c| (0..i).map(|r| v[r] * w[r * o + c]).sum())
            .collect();
        let u = unit(&u);
        p[self.v..self.v + i].copy_from_slice(&v);
        p[self.u..self.u + o].copy_from_slice(&u);
    }
}

/// Dropout masks for one training forward pass: the embedding's `[n·L, D]` and the feed-forward branch's
/// `[n, D]`, each entry 0 or 1/(1 − p).
pub struct DropoutMasks {
    pub embed: Vec<f32>,
    pub ff: Vec<f32>,
}

/// `Enc_Transformer` on the fused engine.
#[derive(Clone, Debug)]
pub struct TransformerEncoder {
    pub pre: Mlp,
    pub embed: Linear,
    pub ln1: LayerNorm,
    pub qkv: SigmaLinear,
    /// Each head's output scale `[heads]`.
    pub head_scale: usize,
    pub out: SigmaLinear,
    pub ln2: LayerNorm,
    pub ln3: LayerNorm,
    pub ff1: SigmaLinear,
    pub ln4: LayerNorm,
    pub ff2: SigmaLinear,
    pub ln_out: LayerNorm,
    pub post: Linear,
    pub heads: usize,
    pub relu_out: bool,
    pub step: usize,
    pub positions: burn_tf::Positions,
    /// The dropout probability of the embedding and the feed-forward branch (both the layer's).
    pub dropout: f64,
}

/// What the backward pass reads; windows in batch order (row i's steps are rows `i·L .. (i+1)·L`).
pub struct TransformerCache {
    pre: MlpCache,
    /// The layer's input x₀ `[n·L, D]` (embedding + positions, after dropout) is not needed past LN1; the
    /// embedding's dropout mask is.
    embed_mask: Option<Vec<f32>>,
    ln1: LnCache,
    /// LN1(x₀) `[n·L, D]`, the qkv projection's input.
    h1: Vec<f32>,
    qkv: SigmaCache,
    /// q, k, v `[n·L, 3D]`.
    qkv_out: Vec<f32>,
    /// The attention weights `[n, heads, L]`.
    weights: Vec<f32>,
    /// The heads' outputs before their scales `[n, D]`.
    att_raw: Vec<f32>,
    /// After the scales, the output projection's input.
    att: Vec<f32>,
    out: SigmaCache,
    ln2: LnCache,
    ln3: LnCache,
    /// LN3(x₁) `[n, D]`.
    h3: Vec<f32>,
    ff1: SigmaCache,
    /// FF1's output before LeakyReLU `[n, ff]`.
    f1: Vec<f32>,
    ln4: LnCache,
    /// LN4(LeakyReLU(f1)) `[n, ff]`.
    h4: Vec<f32>,
    ff2: SigmaCache,
    ff_mask: Option<Vec<f32>>,
    ln_out: LnCache,
    /// LN_out(x₂) `[n, D]`, the post-layer's input.
    h_out: Vec<f32>,
    pub out_rows: Vec<f32>,
    l: usize,
}

impl Spans for TransformerEncoder {
    fn spans(&self, out: &mut Vec<(usize, usize)>) {
        self.pre.spans(out);
        self.embed.spans(out);
        self.ln1.spans(out);
        self.qkv.spans(out);
        out.push((self.head_scale, self.heads));
        self.out.spans(out);
        self.ln2.spans(out);
        self.ln3.spans(out);
        self.ff1.spans(out);
        self.ln4.spans(out);
        self.ff2.spans(out);
        self.ln_out.spans(out);
        self.post.spans(out);
    }
    fn shift(&mut self, by: usize) {
        self.pre.shift(by);
        self.embed.shift(by);
        self.ln1.shift(by);
        self.qkv.shift(by);
        self.head_scale -= by;
        self.out.shift(by);
        self.ln2.shift(by);
        self.ln3.shift(by);
        self.ff1.shift(by);
        self.ln4.shift(by);
        self.ff2.shift(by);
        self.ln_out.shift(by);
        self.post.shift(by);
    }
}

impl TransformerEncoder {
    pub fn from_burn<B: Backend>(e: &burn_tf::TransformerEncoder<B>, ix: &ParamIndex) -> Self {
        let layer = &e.layer;
        TransformerEncoder {
            pre: Mlp::from_burn(&e.pre, ix),
            embed: Linear::from_burn(&e.embed, ix),
            ln1: LayerNorm::from_burn(&layer.ln1, ix),
            qkv: SigmaLinear::from_burn(&layer.qkv, ix),
            head_scale: ix.offset(&layer.head_scale),
            out: SigmaLinear::from_burn(&layer.out, ix),
            ln2: LayerNorm::from_burn(&layer.ln2, ix),
            ln3: LayerNorm::from_burn(&layer.ln3, ix),
            ff1: SigmaLinear::from_burn(&layer.ff1, ix),
            ln4: LayerNorm::from_burn(&layer.ln4, ix),
            ff2: SigmaLinear::from_burn(&layer.ff2, ix),
            ln_out: LayerNorm::from_burn(&e.ln_out, ix),
            post: Linear::from_burn(&e.post, ix),
            heads: layer.heads,
            relu_out: e.relu_out,
            step: e.step_dim,
            positions: e.positions,
            dropout: layer.dropout.prob,
        }
    }

    /// Masks for a training forward pass over `n` windows of `l` steps, drawn from `seed` (`None` without
    /// dropout): each entry kept with probability 1 − p and then scaled by 1/(1 − p), as Burn's dropout.
    pub fn dropout_masks(&self, seed: u64, n: usize, l: usize) -> Option<DropoutMasks> {
        use rand::{Rng, SeedableRng};
        let p = self.dropout;
        if p <= 0.0 {
            return None;
        }
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let keep = (1.0 / (1.0 - p)) as f32;
        let mut draw = |len: usize| -> Vec<f32> {
            (0..len)
                .map(|_| if rng.random::<f64>() < p { 0.0 } else { keep })
                .collect()
        };
        let d = self.dim();
        let embed = draw(n * l * d);
        let ff = draw(n * d);
        Some(DropoutMasks { embed, ff })
    }

    fn dim(&self) -> usize {
        self.embed.o
    }

    /// The power iteration of every σ-linear, once per training update.
    pub fn power_step(&self, p: &mut [f32]) {
        for l in [&self.qkv, &self.out, &self.ff1, &self.ff2] {
            l.power_step(p);
        }
    }

    /// `x [n, L·step]` (row i's steps together) with each window's newest time index -> the output at the
    /// last position, with everything the backward pass reads.
    pub fn forward(
        &self,
        p: &[f32],
        x: Vec<f32>,
        t_last: &[usize],
        n: usize,
        masks: Option<DropoutMasks>,
    ) -> TransformerCache {
        let (step, d, heads) = (self.step, self.dim(), self.heads);
        let l = x.len() / (n * step);
        assert!(l > 0 && l * n * step == x.len(), "a window of whole steps");
        assert_eq!(t_last.len(), n, "one time index per window");
        let dh = d / heads;
        let (embed_mask, ff_mask) = match masks {
            Some(m) => (Some(m.embed), Some(m.ff)),
            None => (None, None),
        };
        let pre = self.pre.forward(p, x, n * l);
        let mut x0 = self.embed.forward(p, &pre.out, n * l); // [n·L, D]
        let pos = burn_tf::window_positions(t_last, l, self.positions);
        for (row, &position) in x0.chunks_exact_mut(d).zip(&pos) {
            for (k, v) in row.iter_mut().enumerate() {
                *v += sinusoid(position, k, d);
            }
        }
        if let Some(mask) = &embed_mask {
            x0.iter_mut().zip(mask).for_each(|(v, m)| *v *= m);
        }
        let mut h1 = x0.clone();
        let ln1 = self.ln1.forward(p, &mut h1, n * l);
        let (qkv_out, qkv) = self.qkv.forward(p, &h1, n * l); // [n·L, 3D]

        // the newest step's query against the window's L keys, per head
        let scale_qk = 1.0 / (dh as f32).sqrt();
        let head_scale = &p[self.head_scale..self.head_scale + heads];
        let mut weights = vec![0.0f32; n * heads * l];
        let mut att_raw = vec![0.0f32; n * d];
        for i in 0..n {
            let q = &qkv_out[(i * l + l - 1) * 3 * d..][..d];
            for hd in 0..heads {
                let w = &mut weights[(i * heads + hd) * l..][..l];
                for (j, wj) in w.iter_mut().enumerate() {
                    let k = &qkv_out[(i * l + j) * 3 * d + d + hd * dh..][..dh];
                    *wj = q[hd * dh..(hd + 1) * dh]
                        .iter()
                        .zip(k)
                        .map(|(a, b)| a * b)
                        .sum::<f32>()
                        * scale_qk;
                }
                let max = w.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
                let mut sum = 0.0f32;
                for wj in w.iter_mut() {
                    *wj = (*wj - max).exp();
                    sum += *wj;
                }
                w.iter_mut().for_each(|wj| *wj /= sum);
                let a = &mut att_raw[i * d + hd * dh..][..dh];
                for (j, &wj) in w.iter().enumerate() {
                    let v = &qkv_out[(i * l + j) * 3 * d + 2 * d + hd * dh..][..dh];
                    a.iter_mut().zip(v).for_each(|(x, y)| *x += wj * y);
                }
            }
        }
        let mut att = att_raw.clone();
        for row in att.chunks_exact_mut(d) {
            for hd in 0..heads {
                row[hd * dh..(hd + 1) * dh]
                    .iter_mut()
                    .for_each(|v| *v *= head_scale[hd]);
            }
        }
        let (mut o, out) = self.out.forward(p, &att, n); // [n, D]
        let ln2 = self.ln2.forward(p, &mut o, n);
        let mut x1 = o; // x₁ = x₀ at the last position + LN2(o)
        for i in 0..n {
            let last = &x0[(i * l + l - 1) * d..][..d];
            x1[i * d..(i + 1) * d]
                .iter_mut()
                .zip(last)
                .for_each(|(a, b)| *a += b);
        }
        let mut h3 = x1.clone();
        let ln3 = self.ln3.forward(p, &mut h3, n);
        let (f1, ff1) = self.ff1.forward(p, &h3, n); // [n, ff]
        let mut h4: Vec<f32> = f1
            .iter()
            .map(|&v| if v >= 0.0 { v } else { LEAKY_SLOPE * v })
            .collect();
        let ln4 = self.ln4.forward(p, &mut h4, n);
        let (mut f2, ff2) = self.ff2.forward(p, &h4, n); // [n, D]
        if let Some(mask) = &ff_mask {
            f2.iter_mut().zip(mask).for_each(|(v, m)| *v *= m);
        }
        let mut h_out = x1;
        h_out.iter_mut().zip(&f2).for_each(|(a, b)| *a += b); // x₂
        let ln_out = self.ln_out.forward(p, &mut h_out, n);
        let mut out_rows = self.post.forward(p, &h_out, n);
        if self.relu_out {
            relu_forward(&mut out_rows);
        }
        TransformerCache {
            pre,
            embed_mask,
            ln1,
            h1,
            qkv,
            qkv_out,
            weights,
            att_raw,
            att,
            out,
            ln2,
            ln3,
            h3,
            ff1,
            f1,
            ln4,
            h4,
            ff2,
            ff_mask,
            ln_out,
            h_out,
            out_rows,
            l,
        }
    }

    /// From the output gradient `dy`: parameter gradients into `g` when given; the input gradient `want`s.
    pub fn backward(
        &self,
        p: &[f32],
        mut g: Option<&mut [f32]>,
        c: &TransformerCache,
        mut dy: Vec<f32>,
        n: usize,
        want: InputGrad,
    ) -> Option<Vec<f32>> {
        let (step, d, heads, l) = (self.step, self.dim(), self.heads, c.l);
        let dh = d / heads;
        if self.relu_out {
            relu_backward(&mut dy, &c.out_rows);
        }
        let mut d_x2 = self
            .post
            .backward(p, g.as_deref_mut(), &c.h_out, &dy, n, true)
            .unwrap();
        self.ln_out
            .backward(p, g.as_deref_mut(), &c.ln_out, &mut d_x2, n);
        // x₂ = x₁ + mask ⊙ FF2(h4)
        let mut d_f2 = d_x2.clone();
        if let Some(mask) = &c.ff_mask {
            d_f2.iter_mut().zip(mask).for_each(|(v, m)| *v *= m);
        }
        let mut d_h4 = self
            .ff2
            .backward(p, g.as_deref_mut(), &c.ff2, &c.h4, &d_f2, n, true)
            .unwrap();
        self.ln4.backward(p, g.as_deref_mut(), &c.ln4, &mut d_h4, n);
        let d_f1: Vec<f32> = d_h4
            .iter()
            .zip(&c.f1)
            .map(|(dv, &v)| if v >= 0.0 { *dv } else { LEAKY_SLOPE * dv })
            .collect();
        let mut d_h3 = self
            .ff1
            .backward(p, g.as_deref_mut(), &c.ff1, &c.h3, &d_f1, n, true)
            .unwrap();
        self.ln3.backward(p, g.as_deref_mut(), &c.ln3, &mut d_h3, n);
        let mut d_x1 = d_x2;
        d_x1.iter_mut().zip(&d_h3).for_each(|(a, b)| *a += b);
        // x₁ = x₀[last] + LN2(out(att))
        let mut d_o = d_x1.clone();
        self.ln2.backward(p, g.as_deref_mut(), &c.ln2, &mut d_o, n);
        let d_att = self
            .out
            .backward(p, g.as_deref_mut(), &c.out, &c.att, &d_o, n, true)
            .unwrap();
        // the heads' scales, then softmax attention of the newest query
        let head_scale = &p[self.head_scale..self.head_scale + heads];
        let scale_qk = 1.0 / (dh as f32).sqrt();
        let mut d_scale = vec![0.0f32; heads];
        let mut d_qkv = vec![0.0f32; n * l * 3 * d];
        for i in 0..n {
            for hd in 0..heads {
                let span = i * d + hd * dh..i * d + (hd + 1) * dh;
                let (da, raw) = (&d_att[span.clone()], &c.att_raw[span]);
                d_scale[hd] += da.iter().zip(raw).map(|(a, b)| a * b).sum::<f32>();
                let d_raw: Vec<f32> = da.iter().map(|v| v * head_scale[hd]).collect();
                let w = &c.weights[(i * heads + hd) * l..][..l];
                // ∂/∂w_j = d_raw · v_j; v_j gets w_j d_raw
                let mut d_w = vec![0.0f32; l];
                for (j, dwj) in d_w.iter_mut().enumerate() {
                    let v_at = (i * l + j) * 3 * d + 2 * d + hd * dh;
                    let v = &c.qkv_out[v_at..v_at + dh];
                    *dwj = d_raw.iter().zip(v).map(|(a, b)| a * b).sum();
                    for (dv, r) in d_qkv[v_at..v_at + dh].iter_mut().zip(&d_raw) {
                        *dv += w[j] * r;
                    }
                }
                let mean: f32 = w.iter().zip(&d_w).map(|(a, b)| a * b).sum();
                let q_at = (i * l + l - 1) * 3 * d + hd * dh;
                for j in 0..l {
                    let d_score = w[j] * (d_w[j] - mean) * scale_qk;
                    let k_at = (i * l + j) * 3 * d + d + hd * dh;
                    for e in 0..dh {
                        d_qkv[q_at + e] += d_score * c.qkv_out[k_at + e];
                        d_qkv[k_at + e] += d_score * c.qkv_out[q_at + e];
                    }
                }
            }
        }
        if let Some(g) = g.as_deref_mut() {
            for (gs, v) in g[self.head_scale..self.head_scale + heads]
                .iter_mut()
                .zip(&d_scale)
            {
                *gs += v;
            }
        }
        let mut d_x0 = self
            .qkv
            .backward(p, g.as_deref_mut(), &c.qkv, &c.h1, &d_qkv, n * l, true)
            .unwrap();
        self.ln1
            .backward(p, g.as_deref_mut(), &c.ln1, &mut d_x0, n * l);
        for i in 0..n {
            let at = (i * l + l - 1) * d;
            d_x0[at..at + d]
                .iter_mut()
                .zip(&d_x1[i * d..(i + 1) * d])
                .for_each(|(a, b)| *a += b);
        }
        if let Some(mask) = &c.embed_mask {
            d_x0.iter_mut().zip(mask).for_each(|(v, m)| *v *= m);
        }
        let want_x = g.is_some() || want != InputGrad::None;
        if !want_x {
            return None;
        }
        let d_pre = self
            .embed
            .backward(p, g.as_deref_mut(), &c.pre.out, &d_x0, n * l, true)
            .unwrap();
        let dx = self
            .pre
            .backward(p, g, &c.pre, d_pre, n * l, want != InputGrad::None)?;
        Some(match want {
            InputGrad::LastStep(s) => {
                crate::nn::fused::kernels::cols(&dx, l * step, l * step - s, s)
            }
            _ => dx,
        })
    }
}

/// Channel k of the sinusoidal embedding of `position` (as `nn::memory::transformer::sinusoidal`): sin for
/// even k, cos for odd, at frequency `10000^(−2⌊k/2⌋/D)`.
fn sinusoid(position: f32, k: usize, dim: usize) -> f32 {
    let freq = (-(2.0 * (k / 2) as f64 / dim as f64) * 10000f64.ln()).exp() as f32;
    let angle = position * freq;
    if k.is_multiple_of(2) {
        angle.sin()
    } else {
        angle.cos()
    }
}
