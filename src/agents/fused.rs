//! A hand-written FB training step for the CPU (`--backend fused`): the same networks, losses, Adam and Polyak
//! update as [`FbAgent`](super::fb::FbAgent) (algorithms §2, §3), with the backward pass written out by hand.
//!
//! Why: on 2 cores Burn's generic path spent 3–5× PyTorch's time on the FB step (element-wise passes,
//! autodiff bookkeeping, an Adam step per parameter tensor, and a GEMM without AVX-512). Here every parameter
//! lives in one contiguous buffer per optimiser (so Adam, the gradient clamp and Polyak are single loops),
//! every matrix product is one `gemm` call (AVX-512 kernels, multi-threaded), activations are cached once in
//! the forward pass, and the actor loss back-propagates through F to the action without computing F's
//! weight gradients (they are discarded anyway).
//!
//! The buffers follow Burn's parameter visit order exactly, so an engine converts losslessly to and from an
//! `FbAgent` (weights, targets and both Adam states): checkpoints, evaluation and resume go through the Burn
//! agent, and `tests/fused.rs` checks one step of each against the other.

use burn::module::{AutodiffModule, Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::adaptor::OptimizerAdaptor;
use burn::optim::record::AdaptorRecord;
use burn::optim::{Adam, AdamState, Optimizer};
use burn::prelude::*;
use burn::tensor::TensorData;
use burn::tensor::backend::AutodiffBackend;
use gemm::{Parallelism, gemm};
use rayon::prelude::*;

use super::fb::{
    FbAgent, FbConfig, FbInputs, FbMetrics, FbNets, FbNoise, adam, concat_rows as cat,
};
use super::nets::Inputs;

// ------------------------------------------------------------------------------------------------ kernels

/// `c (+)= op(a) · op(b)`, all row-major: `op(a)` is `[m, k]` (stored `[k, m]` when `ta`), `op(b)` is
/// `[k, n]` (stored `[n, k]` when `tb`), `c` is `[m, n]`; `acc` adds to `c` instead of overwriting it.
#[allow(clippy::too_many_arguments)]
fn matmul(
    c: &mut [f32],
    a: &[f32],
    b: &[f32],
    m: usize,
    k: usize,
    n: usize,
    ta: bool,
    tb: bool,
    acc: bool,
) {
    assert!(
        c.len() == m * n && a.len() == m * k && b.len() == k * n,
        "matmul shapes"
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !acc {
            c.fill(0.0);
        }
        return;
    }
    let (a_rs, a_cs) = if ta { (1, m as isize) } else { (k as isize, 1) };
    let (b_rs, b_cs) = if tb { (1, k as isize) } else { (n as isize, 1) };
    // SAFETY: the slices hold exactly the strided extents above (checked lengths), and `c` does not alias.
    unsafe {
        gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            acc,
            a.as_ptr(),
            a_cs,
            a_rs,
            b.as_ptr(),
            b_cs,
            b_rs,
            1.0,
            1.0,
            false,
            false,
            false,
            Parallelism::Rayon(0),
        );
    }
}

/// tanh as a rational function of odd degree 13 over even degree 6 (the classic minimax form used by Eigen
/// and XNNPACK), clamped where tanh rounds to ±1 in f32; `tests/fused.rs` bounds its error against f64 tanh.
/// libm's `tanhf` was 15% of the step (about 3.4M calls per step at the paper's sizes); this vectorises.
#[inline]
pub fn fast_tanh(x: f32) -> f32 {
    let x = x.clamp(-7.905_311, 7.905_311);
    let x2 = x * x;
    let p = x2 * -2.760_768_5e-16 + 2.000_188e-13;
    let p = p * x2 + -8.604_672e-11;
    let p = p * x2 + 5.122_297e-8;
    let p = p * x2 + 1.485_722_4e-5;
    let p = p * x2 + 6.372_619_3e-4;
    let p = (p * x2 + 4.893_524_6e-3) * x;
    let q = x2 * 1.198_258_4e-6 + 1.185_347e-4;
    let q = q * x2 + 2.268_434_6e-3;
    let q = q * x2 + 4.893_525e-3;
    if x.abs() < 4e-4 { x } else { p / q }
}

/// Columns `from..from + w` of a `[n, cols]` matrix.
fn cols(x: &[f32], cols: usize, from: usize, w: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(x.len() / cols * w);
    for r in x.chunks_exact(cols) {
        out.extend_from_slice(&r[from..from + w]);
    }
    out
}

/// Rows per rayon task in the element-wise passes (both cores on the paper's batch, one task on tiny ones).
const ROWS: usize = 64;

// ------------------------------------------------------------------------------------------------ layout

/// Offsets of one `Linear` in a parameter buffer: weight `[i, o]` (Burn's layout: `y = x W + b`), bias `[o]`.
#[derive(Clone, Debug)]
struct Lin {
    w: usize,
    b: usize,
    i: usize,
    o: usize,
}

/// An MLP trunk as in `nets::Mlp`: `Linear → LN → Tanh` (or `→ ReLU`), `Linear → ReLU` blocks, a final
/// `Linear`, optional final ReLU. Burn visits the Linears' (weight, bias) in order, then LN's (gamma, beta).
#[derive(Clone, Debug)]
struct MlpS {
    lin: Vec<Lin>,
    ln: Option<(usize, usize)>,
    relu_out: bool,
}

struct Layout {
    len: usize,
    /// `(offset, shape)` of every parameter in visit order.
    params: Vec<(usize, Vec<usize>)>,
}

impl Layout {
    fn take(&mut self, shape: Vec<usize>) -> usize {
        let o = self.len;
        self.len += shape.iter().product::<usize>();
        self.params.push((o, shape));
        o
    }

    fn mlp(
        &mut self,
        input: usize,
        hidden: usize,
        n_hidden: usize,
        output: usize,
        ln: bool,
        relu_out: bool,
    ) -> MlpS {
        let mut dims = vec![input];
        dims.extend(std::iter::repeat_n(hidden, n_hidden));
        dims.push(output);
        let lin = dims
            .windows(2)
            .map(|d| {
                let w = self.take(vec![d[0], d[1]]);
                let b = self.take(vec![d[1]]);
                Lin {
                    w,
                    b,
                    i: d[0],
                    o: d[1],
                }
            })
            .collect();
        let ln = ln.then(|| (self.take(vec![hidden]), self.take(vec![hidden])));
        MlpS { lin, ln, relu_out }
    }
}

#[derive(Clone, Debug)]
struct FSpec {
    sa: MlpS,
    sz: MlpS,
    h1: MlpS,
    h2: MlpS,
    p: usize,
}

#[derive(Clone, Debug)]
struct ActorS {
    s: MlpS,
    sz: MlpS,
    head: MlpS,
    p: usize,
}

// ------------------------------------------------------------------------------------------------ MLP pass

const LN_EPS: f32 = 1e-5;

/// What an MLP's backward pass needs: each Linear's input, LayerNorm's normalised values and 1/σ, the output.
struct MlpCache {
    xs: Vec<Vec<f32>>,
    xhat: Vec<f32>,
    rstd: Vec<f32>,
    out: Vec<f32>,
}

fn linear(p: &[f32], l: &Lin, x: &[f32], n: usize) -> Vec<f32> {
    let mut y = Vec::with_capacity(n * l.o);
    let bias = &p[l.b..l.b + l.o];
    for _ in 0..n {
        y.extend_from_slice(bias);
    }
    matmul(
        &mut y,
        x,
        &p[l.w..l.w + l.i * l.o],
        n,
        l.i,
        l.o,
        false,
        false,
        true,
    );
    y
}

fn relu_inplace(v: &mut [f32]) {
    v.par_chunks_mut(ROWS * 256)
        .for_each(|c| c.iter_mut().for_each(|x| *x = x.max(0.0)));
}

/// Zeroes `d` where the activation output `a` is ≤ 0 (ReLU's gradient).
fn relu_mask(d: &mut [f32], a: &[f32]) {
    d.par_chunks_mut(ROWS * 256)
        .zip(a.par_chunks(ROWS * 256))
        .for_each(|(d, a)| {
            d.iter_mut().zip(a).for_each(|(d, a)| {
                if *a <= 0.0 {
                    *d = 0.0
                }
            })
        });
}

/// Column sums of a `[n, o]` matrix added to `out` `[o]`.
fn add_col_sums(out: &mut [f32], d: &[f32], o: usize) {
    for row in d.chunks_exact(o) {
        out.iter_mut().zip(row).for_each(|(a, b)| *a += b);
    }
}

fn mlp_forward(s: &MlpS, p: &[f32], x: Vec<f32>, n: usize) -> MlpCache {
    let last = s.lin.len() - 1;
    let mut xs = Vec::with_capacity(s.lin.len());
    let (mut xhat, mut rstd) = (Vec::new(), Vec::new());
    let mut h = x;
    for (k, l) in s.lin.iter().enumerate() {
        let mut y = linear(p, l, &h, n);
        xs.push(h);
        if k == 0 && s.ln.is_some() {
            let (g, b) = s.ln.unwrap();
            let (gamma, beta, o) = (&p[g..g + l.o], &p[b..b + l.o], l.o);
            xhat = vec![0.0; n * o];
            rstd = vec![0.0; n];
            y.par_chunks_mut(ROWS * o)
                .zip(xhat.par_chunks_mut(ROWS * o))
                .zip(rstd.par_chunks_mut(ROWS))
                .for_each(|((y, xhat), rstd)| {
                    for ((row, xh), rs) in y
                        .chunks_exact_mut(o)
                        .zip(xhat.chunks_exact_mut(o))
                        .zip(rstd.iter_mut())
                    {
                        let mean = row.iter().sum::<f32>() / o as f32;
                        let var =
                            row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / o as f32;
                        *rs = 1.0 / (var + LN_EPS).sqrt();
                        for (((v, xv), g), b) in
                            row.iter_mut().zip(xh.iter_mut()).zip(gamma).zip(beta)
                        {
                            *xv = (*v - mean) * *rs;
                            *v = fast_tanh(*xv * g + b);
                        }
                    }
                });
        } else if k < last || s.relu_out {
            relu_inplace(&mut y);
        }
        h = y;
    }
    MlpCache {
        xs,
        xhat,
        rstd,
        out: h,
    }
}

/// Output only (no cache kept).
fn mlp_out(s: &MlpS, p: &[f32], x: Vec<f32>, n: usize) -> Vec<f32> {
    mlp_forward(s, p, x, n).out
}

/// Back-propagates `dout` (the gradient of the output) through the trunk. Parameter gradients are added to
/// `g` when given; returns the input gradient when `want_dx`.
fn mlp_backward(
    s: &MlpS,
    p: &[f32],
    mut g: Option<&mut [f32]>,
    c: &MlpCache,
    mut d: Vec<f32>,
    n: usize,
    want_dx: bool,
) -> Option<Vec<f32>> {
    if s.relu_out {
        relu_mask(&mut d, &c.out);
    }
    for k in (0..s.lin.len()).rev() {
        let l = &s.lin[k];
        // d is the gradient w.r.t. this Linear's output y = x W + b
        if let Some(g) = g.as_deref_mut() {
            matmul(
                &mut g[l.w..l.w + l.i * l.o],
                &c.xs[k],
                &d,
                l.i,
                n,
                l.o,
                true,
                false,
                true,
            );
            add_col_sums(&mut g[l.b..l.b + l.o], &d, l.o);
        }
        if k == 0 && !want_dx {
            return None;
        }
        let mut dx = vec![0.0; n * l.i];
        matmul(
            &mut dx,
            &d,
            &p[l.w..l.w + l.i * l.o],
            n,
            l.o,
            l.i,
            false,
            true,
            false,
        );
        if k == 0 {
            return Some(dx);
        }
        // through the activation that produced x = xs[k]
        let x = &c.xs[k];
        if k == 1 && s.ln.is_some() {
            let (gi, bi) = s.ln.unwrap();
            let h = s.lin[0].o;
            let gamma = &p[gi..gi + h];
            // per task: rows of dx in place, and partial (dγ, dβ) summed after
            let parts: Vec<(Vec<f32>, Vec<f32>)> = dx
                .par_chunks_mut(ROWS * h)
                .zip(x.par_chunks(ROWS * h))
                .zip(c.xhat.par_chunks(ROWS * h))
                .zip(c.rstd.par_chunks(ROWS))
                .map(|(((dx, x), xhat), rstd)| {
                    let (mut dgam, mut dbet) = (vec![0.0f32; h], vec![0.0f32; h]);
                    for (((dr, ar), xh), rs) in dx
                        .chunks_exact_mut(h)
                        .zip(x.chunks_exact(h))
                        .zip(xhat.chunks_exact(h))
                        .zip(rstd)
                    {
                        // tanh'(u) = 1 - tanh²; then LN: dxhat = du γ
                        let (mut m1, mut m2) = (0.0f32, 0.0f32);
                        for j in 0..h {
                            let du = dr[j] * (1.0 - ar[j] * ar[j]);
                            dgam[j] += du * xh[j];
                            dbet[j] += du;
                            let dxh = du * gamma[j];
                            dr[j] = dxh;
                            m1 += dxh;
                            m2 += dxh * xh[j];
                        }
                        let (m1, m2) = (m1 / h as f32, m2 / h as f32);
                        for j in 0..h {
                            dr[j] = rs * (dr[j] - m1 - xh[j] * m2);
                        }
                    }
                    (dgam, dbet)
                })
                .collect();
            let (mut dgam, mut dbet) = (vec![0.0f32; h], vec![0.0f32; h]);
            for (a, b) in &parts {
                dgam.iter_mut().zip(a).for_each(|(x, y)| *x += y);
                dbet.iter_mut().zip(b).for_each(|(x, y)| *x += y);
            }
            if let Some(g) = g.as_deref_mut() {
                g[gi..gi + h]
                    .iter_mut()
                    .zip(&dgam)
                    .for_each(|(a, b)| *a += b);
                g[bi..bi + h]
                    .iter_mut()
                    .zip(&dbet)
                    .for_each(|(a, b)| *a += b);
            }
        } else {
            relu_mask(&mut dx, x);
        }
        d = dx;
    }
    unreachable!()
}

// ------------------------------------------------------------------------------------------------ F, B, π

struct FCache {
    sa: MlpCache,
    sz: MlpCache,
    h1: MlpCache,
    h2: MlpCache,
}

fn f_forward(f: &FSpec, p: &[f32], sa: Vec<f32>, obs: &[f32], z: &[f32], n: usize) -> FCache {
    let (od, d) = (obs.len() / n, z.len() / n);
    let sa = mlp_forward(&f.sa, p, sa, n);
    let sz = mlp_forward(&f.sz, p, cat(obs, od, z, d), n);
    let h = cat(&sa.out, f.p, &sz.out, f.p); // [N, 2p]
    let h1 = mlp_forward(&f.h1, p, h.clone(), n);
    let h2 = mlp_forward(&f.h2, p, h, n);
    FCache { sa, sz, h1, h2 }
}

/// F's backward from `(dF1, dF2)`; parameter gradients into `g` when given; returns d(sa input) when `want_dsa`.
fn f_backward(
    f: &FSpec,
    p: &[f32],
    mut g: Option<&mut [f32]>,
    c: &FCache,
    d1: Vec<f32>,
    d2: Vec<f32>,
    n: usize,
    want_dsa: bool,
) -> Option<Vec<f32>> {
    let mut dh = mlp_backward(&f.h1, p, g.as_deref_mut(), &c.h1, d1, n, true).unwrap();
    let dh2 = mlp_backward(&f.h2, p, g.as_deref_mut(), &c.h2, d2, n, true).unwrap();
    dh.iter_mut().zip(&dh2).for_each(|(a, b)| *a += b);
    let d_sa = cols(&dh, 2 * f.p, 0, f.p);
    if g.is_some() {
        let d_sz = cols(&dh, 2 * f.p, f.p, f.p);
        mlp_backward(&f.sz, p, g.as_deref_mut(), &c.sz, d_sz, n, false);
    }
    mlp_backward(&f.sa, p, g, &c.sa, d_sa, n, want_dsa)
}

/// `√d x / max(‖x‖, 1e-12)` row-wise; returns (y, the norms).
fn normalize(x: &[f32], d: usize) -> (Vec<f32>, Vec<f32>) {
    let mut y = x.to_vec();
    let mut norms = Vec::with_capacity(x.len() / d);
    for row in y.chunks_exact_mut(d) {
        let nr = row.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        let s = (d as f32).sqrt() / nr;
        row.iter_mut().for_each(|v| *v *= s);
        norms.push(nr);
    }
    (y, norms)
}

struct BCache {
    mlp: MlpCache,
    norms: Vec<f32>,
    out: Vec<f32>,
}

fn b_forward(b: &MlpS, p: &[f32], goal: Vec<f32>, n: usize, d: usize) -> BCache {
    let mlp = mlp_forward(b, p, goal, n);
    let (out, norms) = normalize(&mlp.out, d);
    BCache { mlp, norms, out }
}

fn b_backward(b: &MlpS, p: &[f32], g: &mut [f32], c: &BCache, dy: &[f32], n: usize, d: usize) {
    // y = s x / r: dx = (s / r) (dy - x (x·dy) / r²), with the clamp's zero gradient when r ≤ 1e-12
    let sd = (d as f32).sqrt();
    let mut dx = vec![0.0; n * d];
    for i in 0..n {
        let (x, dyr, r) = (
            &c.mlp.out[i * d..(i + 1) * d],
            &dy[i * d..(i + 1) * d],
            c.norms[i],
        );
        let xdy: f32 = x.iter().zip(dyr).map(|(a, b)| a * b).sum();
        // r is the clamped norm: above 1e-12 exactly when the raw norm is
        for j in 0..d {
            dx[i * d + j] = if r > 1e-12 {
                sd / r * (dyr[j] - x[j] * xdy / (r * r))
            } else {
                sd / r * dyr[j]
            };
        }
    }
    mlp_backward(b, p, Some(g), &c.mlp, dx, n, false);
}

struct ActorCache {
    s: MlpCache,
    sz: MlpCache,
    head: MlpCache,
    /// μ = tanh(head output)
    mu: Vec<f32>,
}

fn actor_forward(
    a: &ActorS,
    p: &[f32],
    pi: Vec<f32>,
    obs: &[f32],
    z: &[f32],
    n: usize,
) -> ActorCache {
    let (od, d) = (obs.len() / n, z.len() / n);
    let s = mlp_forward(&a.s, p, pi, n);
    let sz = mlp_forward(&a.sz, p, cat(obs, od, z, d), n);
    let head = mlp_forward(&a.head, p, cat(&s.out, a.p, &sz.out, a.p), n);
    let mu = head.out.iter().map(|&v| fast_tanh(v)).collect();
    ActorCache { s, sz, head, mu }
}

fn actor_backward(a: &ActorS, p: &[f32], g: &mut [f32], c: &ActorCache, dmu: &[f32], n: usize) {
    let du: Vec<f32> = dmu
        .iter()
        .zip(&c.mu)
        .map(|(d, m)| d * (1.0 - m * m))
        .collect();
    let dh = mlp_backward(&a.head, p, Some(&mut *g), &c.head, du, n, true).unwrap();
    mlp_backward(
        &a.s,
        p,
        Some(&mut *g),
        &c.s,
        cols(&dh, 2 * a.p, 0, a.p),
        n,
        false,
    );
    mlp_backward(
        &a.sz,
        p,
        Some(g),
        &c.sz,
        cols(&dh, 2 * a.p, a.p, a.p),
        n,
        false,
    );
}

/// `clamp(μ + clamp(noise, ±c), ±(1 - 1e-6))` (§1.3; the gradient passes straight through the outer clamp).
fn smoothed(mu: &[f32], noise: &[f32], clip: f32) -> Vec<f32> {
    mu.iter()
        .zip(noise)
        .map(|(m, e)| (m + e.clamp(-clip, clip)).clamp(-1.0 + 1e-6, 1.0 - 1e-6))
        .collect()
}

// ------------------------------------------------------------------------------------------------ Adam

/// Adam over one buffer, as Burn's (and PyTorch's): element-wise gradient clamp, bias corrections folded
/// the way Burn folds them.
#[derive(Clone, Debug)]
struct AdamBuf {
    m: Vec<f32>,
    v: Vec<f32>,
    t: usize,
}

impl AdamBuf {
    fn new(len: usize) -> Self {
        AdamBuf {
            m: vec![0.0; len],
            v: vec![0.0; len],
            t: 0,
        }
    }

    fn step(&mut self, p: &mut [f32], g: &mut [f32], cfg: &FbConfig) {
        let (b1, b2, eps, lr) = (0.9f32, 0.999f32, cfg.adam_epsilon, cfg.lr as f32);
        self.t += 1;
        let t = self.t as i32;
        let bc2 = (1.0 - b2.powi(t)).sqrt();
        let factor = bc2 / (1.0 - b1.powi(t));
        let clip = cfg.grad_clip.unwrap_or(f32::INFINITY);
        const CHUNK: usize = 1 << 16;
        p.par_chunks_mut(CHUNK)
            .zip(g.par_chunks_mut(CHUNK))
            .zip(self.m.par_chunks_mut(CHUNK))
            .zip(self.v.par_chunks_mut(CHUNK))
            .for_each(|(((p, g), m), v)| {
                for (((p, g), m), v) in p
                    .iter_mut()
                    .zip(g.iter_mut())
                    .zip(m.iter_mut())
                    .zip(v.iter_mut())
                {
                    let gr = g.clamp(-clip, clip);
                    *m = *m * b1 + gr * (1.0 - b1);
                    *v = *v * b2 + gr * gr * (1.0 - b2);
                    *p -= lr * (*m * factor) / (v.sqrt() + eps * bc2);
                    *g = 0.0;
                }
            });
    }
}

// ------------------------------------------------------------------------------------------------ engine

/// The engine: F ∪ B parameters (Burn's `FbNets` visit order) with their targets and Adam, the actor's with
/// its Adam.
pub struct FusedFb {
    pub cfg: FbConfig,
    inputs: Inputs,
    obs_dim: usize,
    act_dim: usize,
    goal_dim: usize,
    f: FSpec,
    b: MlpS,
    actor: ActorS,
    /// Length of F's part of `nets` (B follows).
    f_len: usize,
    nets: Vec<f32>,
    target: Vec<f32>,
    actor_p: Vec<f32>,
    nets_g: Vec<f32>,
    actor_g: Vec<f32>,
    nets_adam: AdamBuf,
    actor_adam: AdamBuf,
}

/// The layouts of F ∪ B and of the actor, F's buffer length and parameter count.
struct Specs {
    nets: Layout,
    f: FSpec,
    b: MlpS,
    f_len: usize,
    f_count: usize,
    actor_l: Layout,
    actor: ActorS,
}

fn specs(cfg: &FbConfig, inputs: Inputs, od: usize, ad: usize, gd: usize) -> Specs {
    let a = cfg.archi;
    let (p, depth) = (a.preprocessor_dim, inputs.depth());
    let mut l = Layout {
        len: 0,
        params: Vec::new(),
    };
    let f = FSpec {
        sa: l.mlp(inputs.sa_dim(od, ad), p, depth, p, true, true),
        sz: l.mlp(od + a.z_dim, p, 1, p, true, true),
        h1: l.mlp(2 * p, a.forward_hidden, 1, a.z_dim, false, false),
        h2: l.mlp(2 * p, a.forward_hidden, 1, a.z_dim, false, false),
        p,
    };
    let (f_len, f_count) = (l.len, l.params.len());
    let b = l.mlp(
        inputs.b_dim(gd, ad),
        a.backward_hidden,
        2,
        a.z_dim,
        true,
        inputs.b_relu(),
    );
    let mut la = Layout {
        len: 0,
        params: Vec::new(),
    };
    let actor = ActorS {
        s: la.mlp(inputs.pi_dim(od, ad), p, depth, p, true, true),
        sz: la.mlp(od + a.z_dim, p, 1, p, true, true),
        head: la.mlp(2 * p, a.actor_hidden, 1, ad, false, false),
        p,
    };
    Specs {
        nets: l,
        f,
        b,
        f_len,
        f_count,
        actor_l: la,
        actor,
    }
}

// ---- Burn conversion: every float parameter in visit order

struct Gather(Vec<(ParamId, Vec<usize>, Vec<f32>)>);
impl<B: Backend> ModuleVisitor<B> for Gather {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let t = param.val();
        let shape = t.dims().to_vec();
        let v = t
            .into_data()
            .convert::<f32>()
            .into_vec::<f32>()
            .expect("float parameter");
        self.0.push((param.id, shape, v));
    }
}

/// Every float parameter of a module, flattened in Burn's visit order (tests compare agents with it).
pub fn parameters<B: Backend, M: Module<B>>(m: &M) -> Vec<f32> {
    gather(m).into_iter().flat_map(|(_, _, v)| v).collect()
}

fn gather<B: Backend, M: Module<B>>(m: &M) -> Vec<(ParamId, Vec<usize>, Vec<f32>)> {
    let mut g = Gather(Vec::new());
    m.visit(&mut g);
    g.0
}

/// Writes a buffer back into a module's parameters (same visit order), keeping the parameter ids.
struct Scatter<'a> {
    src: &'a [f32],
    at: usize,
}
impl<B: Backend> ModuleMapper<B> for Scatter<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<B, D>>) -> Param<Tensor<B, D>> {
        let (id, t, mapper) = param.consume();
        let shape = t.shape();
        let len = shape.num_elements();
        let (dev, grad) = (t.device(), t.is_require_grad());
        let v = self.src[self.at..self.at + len].to_vec();
        self.at += len;
        // a parameter's gradient tracking comes from its tensor: keep it, or the optimiser would skip it
        let value = Tensor::from_data(TensorData::new(v, shape), &dev).set_require_grad(grad);
        Param::from_mapped_value(id, value, mapper)
    }
}

fn scatter<B: Backend, M: Module<B>>(m: M, src: &[f32]) -> M {
    let mut s = Scatter { src, at: 0 };
    let out = m.map(&mut s);
    assert_eq!(s.at, src.len(), "module and buffer differ");
    out
}

fn flatten(
    params: &[(ParamId, Vec<usize>, Vec<f32>)],
    layout: &[(usize, Vec<usize>)],
    what: &str,
) -> Vec<f32> {
    assert_eq!(
        params.len(),
        layout.len(),
        "{what}: parameter count differs from the fused layout"
    );
    let mut out = Vec::new();
    for ((_, shape, v), (off, s)) in params.iter().zip(layout) {
        assert_eq!(
            shape, s,
            "{what}: parameter shape differs from the fused layout"
        );
        assert_eq!(out.len(), *off);
        out.extend_from_slice(v);
    }
    out
}

/// Burn's Adam record (one state per parameter id; the map type is Burn's own).
type Record<B> = <OptimizerAdaptor<Adam, FbNets<B>, B> as Optimizer<FbNets<B>, B>>::Record;

/// Reads Burn's Adam states (per parameter id) into one buffer; a parameter without a state has m = v = 0.
fn adam_from_burn<B: AutodiffBackend>(
    rec: &Record<B>,
    params: &[(ParamId, Vec<usize>, Vec<f32>)],
    len: usize,
) -> AdamBuf {
    let mut a = AdamBuf::new(len);
    let mut at = 0;
    let mut times = Vec::new();
    for (id, shape, v) in params {
        if let Some(r) = rec.get(id) {
            let (t, m1, m2) = match shape.len() {
                1 => {
                    let s: AdamState<B::InnerBackend, 1> = r.clone().into_state();
                    (
                        s.momentum.time,
                        vec_of(s.momentum.moment_1),
                        vec_of(s.momentum.moment_2),
                    )
                }
                2 => {
                    let s: AdamState<B::InnerBackend, 2> = r.clone().into_state();
                    (
                        s.momentum.time,
                        vec_of(s.momentum.moment_1),
                        vec_of(s.momentum.moment_2),
                    )
                }
                _ => unreachable!("FB has rank-1 and rank-2 parameters only"),
            };
            a.m[at..at + v.len()].copy_from_slice(&m1);
            a.v[at..at + v.len()].copy_from_slice(&m2);
            times.push(t);
        }
        at += v.len();
    }
    times.dedup();
    assert!(
        times.len() <= 1,
        "Adam states at different steps cannot be fused"
    );
    a.t = times.first().copied().unwrap_or(0);
    a
}

fn vec_of<B: Backend, const D: usize>(t: Tensor<B, D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .into_vec::<f32>()
        .expect("float tensor")
}

fn adam_to_burn<B: AutodiffBackend>(
    a: &AdamBuf,
    params: &[(ParamId, Vec<usize>, Vec<f32>)],
    dev: &B::Device,
) -> Record<B> {
    let mut rec = Record::<B>::default();
    if a.t == 0 {
        return rec;
    }
    let mut at = 0;
    for (id, shape, v) in params {
        let n = v.len();
        let (m1, m2) = (a.m[at..at + n].to_vec(), a.v[at..at + n].to_vec());
        at += n;
        let r = match shape.len() {
            1 => AdaptorRecord::from_state::<1>(state::<B::InnerBackend, 1>(
                a.t,
                m1,
                m2,
                [shape[0]],
                dev,
            )),
            2 => AdaptorRecord::from_state::<2>(state::<B::InnerBackend, 2>(
                a.t,
                m1,
                m2,
                [shape[0], shape[1]],
                dev,
            )),
            _ => unreachable!(),
        };
        rec.insert(*id, r);
    }
    rec
}

fn state<B: Backend, const D: usize>(
    t: usize,
    m1: Vec<f32>,
    m2: Vec<f32>,
    shape: [usize; D],
    dev: &B::Device,
) -> AdamState<B, D> {
    AdamState {
        momentum: burn::optim::AdaptiveMomentumState {
            time: t,
            moment_1: Tensor::from_data(TensorData::new(m1, shape), dev),
            moment_2: Tensor::from_data(TensorData::new(m2, shape), dev),
            max_moment_2: None,
        },
    }
}

impl FusedFb {
    /// The engine holding exactly an agent's weights, targets and Adam states.
    pub fn from_agent<B: AutodiffBackend>(agent: &FbAgent<B>) -> Self {
        let cfg = agent.cfg;
        let (od, ad, gd, inputs) = (
            agent.obs_dim,
            agent.act_dim,
            agent.goal_dim,
            agent.model.inputs,
        );
        let Specs {
            nets: l,
            f,
            b,
            f_len,
            f_count,
            actor_l: la,
            actor,
        } = specs(&cfg, inputs, od, ad, gd);
        let nets_p = gather(&agent.model.nets.valid());
        let actor_p = gather(&agent.model.actor.valid());
        let mut target = flatten(&gather(&agent.f_target), &l.params[..f_count], "F target");
        target.extend(flatten(
            &gather(&agent.b_target),
            &rebase(&l.params[f_count..], f_len),
            "B target",
        ));
        let nets = flatten(&nets_p, &l.params, "F and B");
        let actor_buf = flatten(&actor_p, &la.params, "actor");
        let nets_adam = adam_from_burn::<B>(&agent.fb_optim.to_record(), &nets_p, l.len);
        let actor_adam = adam_from_burn::<B>(&agent.actor_optim.to_record(), &actor_p, la.len);
        FusedFb {
            cfg,
            inputs,
            obs_dim: od,
            act_dim: ad,
            goal_dim: gd,
            f,
            b,
            actor,
            nets_g: vec![0.0; l.len],
            actor_g: vec![0.0; la.len],
            f_len,
            nets,
            target,
            actor_p: actor_buf,
            nets_adam,
            actor_adam,
        }
    }

    /// Writes the engine's weights, targets and Adam states into `agent` (same architecture).
    pub fn export_into<B: AutodiffBackend>(&self, agent: &mut FbAgent<B>) {
        let dev = agent.device.clone();
        let nets_p = gather(&agent.model.nets.valid());
        let actor_p = gather(&agent.model.actor.valid());
        agent.model.nets = scatter(agent.model.nets.clone(), &self.nets);
        agent.model.actor = scatter(agent.model.actor.clone(), &self.actor_p);
        agent.f_target = scatter(agent.f_target.clone(), &self.target[..self.f_len]);
        agent.b_target = scatter(agent.b_target.clone(), &self.target[self.f_len..]);
        let fb_optim = std::mem::replace(&mut agent.fb_optim, adam(&self.cfg));
        agent.fb_optim = fb_optim.load_record(adam_to_burn::<B>(&self.nets_adam, &nets_p, &dev));
        let actor_optim = std::mem::replace(&mut agent.actor_optim, adam(&self.cfg));
        agent.actor_optim =
            actor_optim.load_record(adam_to_burn::<B>(&self.actor_adam, &actor_p, &dev));
    }

    /// One training step (§2.7), the same as `FbAgent::step`.
    pub fn step(&mut self, x: &FbInputs, noise: &FbNoise) -> FbMetrics {
        let cfg = self.cfg;
        let (n, d) = (x.discount.len(), cfg.archi.z_dim);
        let (od, ad) = (self.obs_dim, self.act_dim);
        let (sd, bd) = (
            self.inputs.sa_dim(od, ad),
            self.inputs.b_dim(self.goal_dim, ad),
        );
        assert_eq!(n, cfg.batch_size, "batch of the wrong size");
        let clip = cfg.actor_noise_clip as f32;

        // z: the prior, with mixed rows replaced by B (online) of the permuted batch goals
        let mut z = noise.z_prior.clone();
        let rows: Vec<usize> = (0..n).filter(|&i| noise.mix[i]).collect();
        if !rows.is_empty() {
            let goals: Vec<f32> = rows
                .iter()
                .flat_map(|&i| {
                    x.goal[noise.perm[i] * bd..(noise.perm[i] + 1) * bd]
                        .iter()
                        .copied()
                })
                .collect();
            let bz = b_forward(&self.b, &self.nets, goals, rows.len(), d).out;
            for (k, &i) in rows.iter().enumerate() {
                z[i * d..(i + 1) * d].copy_from_slice(&bz[k * d..(k + 1) * d]);
            }
        }

        // target M̄ = γ_i min_k F̄_k(s', a', z) B̄(g')ᵀ. The actor is not updated before its own loss, so its
        // forward pass at (s', z) serves both the target action and the actor loss.
        let ac = actor_forward(
            &self.actor,
            &self.actor_p,
            x.next_pi.clone(),
            &x.next_obs,
            &z,
            n,
        );
        let a_next = smoothed(&ac.mu, &noise.target_noise, clip);
        let tf = f_forward(
            &self.f,
            &self.target,
            cat(&x.next_sa_prefix, sd - ad, &a_next, ad),
            &x.next_obs,
            &z,
            n,
        );
        let tb = mlp_out(&self.b, &self.target, x.next_goal.clone(), n);
        let (tb, _) = normalize(&tb, d);
        let (mut t1, mut t2) = (vec![0.0; n * n], vec![0.0; n * n]);
        matmul(&mut t1, &tf.h1.out, &tb, n, d, n, false, true, false);
        matmul(&mut t2, &tf.h2.out, &tb, n, d, n, false, true, false);
        let gamma: Vec<f32> = x
            .discount
            .iter()
            .map(|&g| g * cfg.discount as f32)
            .collect();
        let target: Vec<f32> = t1
            .iter()
            .zip(&t2)
            .enumerate()
            .map(|(k, (a, b))| a.min(*b) * gamma[k / n])
            .collect();

        // online F(s, a, z), B(g')
        let fc = f_forward(&self.f, &self.nets, x.sa.clone(), &x.obs, &z, n);
        let bc = b_forward(&self.b, &self.nets, x.next_goal.clone(), n, d);
        let pairs = (n * (n - 1)) as f32;
        let mut db = vec![0.0f32; n * d];
        let mut df = Vec::new();
        let mut m = FbMetrics::default();
        for fo in [&fc.h1.out, &fc.h2.out] {
            let mut mm = vec![0.0; n * n];
            matmul(&mut mm, fo, &bc.out, n, d, n, false, true, false);
            let (mut off, mut diag) = (0.0f64, 0.0f64);
            // dM = (M - T)∘off / P - I / N
            for i in 0..n {
                for j in 0..n {
                    let k = i * n + j;
                    if i == j {
                        diag += mm[k] as f64;
                        mm[k] = -1.0 / n as f32;
                    } else {
                        let e = mm[k] - target[k];
                        off += (e * e) as f64;
                        mm[k] = e / pairs;
                    }
                }
            }
            let (off, diag) = (0.5 * off / pairs as f64, diag / n as f64);
            m.fb_offdiag += off as f32;
            m.fb_diag += diag as f32;
            m.fb_loss += (off - diag) as f32;
            let mut dfk = vec![0.0; n * d];
            matmul(&mut dfk, &mm, &bc.out, n, n, d, false, false, false); // dF = dM B
            matmul(&mut db, &mm, fo, n, n, d, true, false, true); // dB += dMᵀ F
            df.push(dfk);
        }
        // orthonormality: C = B Bᵀ, dC = 2 C∘off / P - 2 I / N, dB += λ 2 dC B
        let mut c = vec![0.0; n * n];
        matmul(&mut c, &bc.out, &bc.out, n, d, n, false, true, false);
        let (mut c_off, mut c_diag) = (0.0f64, 0.0f64);
        let lam = cfg.ortho_coef as f32;
        for i in 0..n {
            for j in 0..n {
                let k = i * n + j;
                if i == j {
                    c_diag += c[k] as f64;
                    c[k] = lam * 2.0 * (-2.0 / n as f32);
                } else {
                    c_off += (c[k] * c[k]) as f64;
                    c[k] = lam * 2.0 * (2.0 * c[k] / pairs);
                }
            }
        }
        m.ortho_offdiag = (c_off / pairs as f64) as f32;
        m.ortho_loss = (c_off / pairs as f64 - 2.0 * c_diag / n as f64) as f32;
        matmul(&mut db, &c, &bc.out, n, n, d, false, false, true);

        let (d1, d2) = (df.remove(0), df.remove(0));
        f_backward(
            &self.f,
            &self.nets,
            Some(&mut self.nets_g),
            &fc,
            d1,
            d2,
            n,
            false,
        );
        b_backward(&self.b, &self.nets, &mut self.nets_g, &bc, &db, n, d);
        self.nets_adam.step(&mut self.nets, &mut self.nets_g, &cfg);

        // actor: -mean min_k F_k(s', a, z)·z with the updated F; gradients reach the actor only
        let a = smoothed(&ac.mu, &noise.actor_noise, clip);
        let fa = f_forward(
            &self.f,
            &self.nets,
            cat(&x.next_sa_prefix, sd - ad, &a, ad),
            &x.next_obs,
            &z,
            n,
        );
        let (mut d1, mut d2) = (vec![0.0; n * d], vec![0.0; n * d]);
        let mut q_sum = 0.0f64;
        for i in 0..n {
            let zi = &z[i * d..(i + 1) * d];
            let q1: f32 = fa.h1.out[i * d..(i + 1) * d]
                .iter()
                .zip(zi)
                .map(|(a, b)| a * b)
                .sum();
            let q2: f32 = fa.h2.out[i * d..(i + 1) * d]
                .iter()
                .zip(zi)
                .map(|(a, b)| a * b)
                .sum();
            q_sum += q1.min(q2) as f64;
            let dst = if q1 <= q2 { &mut d1 } else { &mut d2 };
            for (o, zv) in dst[i * d..(i + 1) * d].iter_mut().zip(zi) {
                *o = -zv / n as f32;
            }
        }
        m.actor_loss = (-q_sum / n as f64) as f32;
        m.q = -m.actor_loss;
        let dsa = f_backward(&self.f, &self.nets, None, &fa, d1, d2, n, true).unwrap();
        let da = cols(&dsa, sd, sd - ad, ad);
        actor_backward(&self.actor, &self.actor_p, &mut self.actor_g, &ac, &da, n);
        self.actor_adam
            .step(&mut self.actor_p, &mut self.actor_g, &cfg);

        let tau = cfg.tau as f32;
        self.target
            .par_chunks_mut(1 << 16)
            .zip(self.nets.par_chunks(1 << 16))
            .for_each(|(t, o)| {
                t.iter_mut()
                    .zip(o)
                    .for_each(|(t, o)| *t = *t * (1.0 - tau) + o * tau);
            });
        m
    }
}

/// Shifts a layout's offsets down by `base`.
fn rebase(l: &[(usize, Vec<usize>)], base: usize) -> Vec<(usize, Vec<usize>)> {
    l.iter().map(|(o, s)| (o - base, s.clone())).collect()
}
