//! The fused engine's layers. A layer holds the offsets of its parameters in a flat buffer (the buffer of
//! the optimiser that steps it); `forward` returns what `backward` needs, and `backward` adds parameter
//! gradients into a gradient buffer of the same layout (when given) and returns the input gradient (when
//! asked). Offsets come from [`ParamIndex`], a visit of the Burn module the layer mirrors, so the layout is
//! Burn's visit order by construction and the two engines convert losslessly.

use std::collections::HashMap;

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::prelude::*;
use rayon::prelude::*;

use super::kernels::{Product, ROWS, fast_tanh, matmul, matmul_serial};

/// Every float parameter of a Burn module in visit order: its offset in the flat buffer and its shape.
#[derive(Clone, Debug, Default)]
pub struct ParamIndex {
    /// Total length of the buffer.
    pub len: usize,
    /// `(id, offset, shape)` in visit order.
    pub params: Vec<(ParamId, usize, Vec<usize>)>,
    offsets: HashMap<ParamId, usize>,
    /// Parameters without gradients (the transformer's power-iteration vectors), when indexed from an
    /// autodiff module ([`ParamIndex::of_trainable`]): they have no optimiser state.
    pub frozen: std::collections::HashSet<ParamId>,
}

struct Visit<'a>(&'a mut ParamIndex);
impl<B: Backend> ModuleVisitor<B> for Visit<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let shape = param.val().dims().to_vec();
        let ix = &mut *self.0;
        ix.offsets.insert(param.id, ix.len);
        ix.params.push((param.id, ix.len, shape.clone()));
        ix.len += shape.iter().product::<usize>();
    }
}

struct Frozen<'a>(&'a mut std::collections::HashSet<ParamId>);
impl<B: Backend> ModuleVisitor<B> for Frozen<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        if !param.val().is_require_grad() {
            self.0.insert(param.id);
        }
    }
}

impl ParamIndex {
    /// The layout of `module`'s parameters, in Burn's visit order.
    pub fn of<B: Backend, M: Module<B>>(module: &M) -> Self {
        let mut ix = ParamIndex::default();
        module.visit(&mut Visit(&mut ix));
        ix
    }

    /// [`ParamIndex::of`] an autodiff module, noting the parameters without gradients.
    pub fn of_trainable<B: burn::tensor::backend::AutodiffBackend, M: Module<B>>(
        module: &M,
    ) -> Self {
        let mut ix = Self::of(module);
        module.visit(&mut Frozen(&mut ix.frozen));
        ix
    }

    /// The offset of a parameter of the visited module.
    pub fn offset<B: Backend, const D: usize>(&self, p: &Param<Tensor<B, D>>) -> usize {
        *self
            .offsets
            .get(&p.id)
            .expect("a parameter outside the indexed module")
    }
}

// ------------------------------------------------------------------------------------------------ views

/// A layer's parameter spans in the flat buffer, and moving them: what [`Local`] needs.
pub trait Spans: Clone {
    /// Every `(offset, length)` of the layer's parameters.
    fn spans(&self, out: &mut Vec<(usize, usize)>);
    /// Subtracts `by` from every offset.
    fn shift(&mut self, by: usize);
}

/// A sub-network seen within its own slice of the buffer, `range`, its offsets rebased to the slice: two
/// sub-networks over disjoint slices read their weights and write their gradients side by side (FB's two F
/// heads, HILP's two φ networks), with no shared buffer between the tasks.
#[derive(Clone, Debug)]
pub struct Local<T> {
    pub net: T,
    pub range: std::ops::Range<usize>,
}

impl<T: Spans> Local<T> {
    pub fn of(net: &T) -> Self {
        let mut spans = Vec::new();
        net.spans(&mut spans);
        let lo = spans
            .iter()
            .map(|s| s.0)
            .min()
            .expect("a layer with parameters");
        let hi = spans.iter().map(|s| s.0 + s.1).max().unwrap();
        let mut net = net.clone();
        net.shift(lo);
        Local { net, range: lo..hi }
    }

    /// The network's slice of a buffer (weights, or a target copy).
    pub fn of_buf<'a>(&self, buf: &'a [f32]) -> &'a [f32] {
        &buf[self.range.clone()]
    }
}

/// [`two_mut`] of `g`, a slice that starts at offset `base` of the buffer the ranges index.
pub fn two_mut_at<'g>(
    g: &'g mut [f32],
    base: usize,
    a: &std::ops::Range<usize>,
    b: &std::ops::Range<usize>,
) -> (&'g mut [f32], &'g mut [f32]) {
    two_mut(
        g,
        &(a.start - base..a.end - base),
        &(b.start - base..b.end - base),
    )
}

/// The two slices `a` and `b` of `g`, which must not overlap.
pub fn two_mut<'g>(
    g: &'g mut [f32],
    a: &std::ops::Range<usize>,
    b: &std::ops::Range<usize>,
) -> (&'g mut [f32], &'g mut [f32]) {
    if a.end <= b.start {
        let (lo, hi) = g.split_at_mut(b.start);
        (&mut lo[a.clone()], &mut hi[..b.end - b.start])
    } else {
        assert!(b.end <= a.start, "overlapping parameter ranges");
        let (lo, hi) = g.split_at_mut(a.start);
        (&mut hi[..a.end - a.start], &mut lo[b.clone()])
    }
}

// ------------------------------------------------------------------------------------------------ Linear

/// `y = x W + b` with W `[i, o]` (Burn's layout) and b `[o]`.
#[derive(Clone, Debug)]
pub struct Linear {
    pub w: usize,
    pub b: usize,
    pub i: usize,
    pub o: usize,
}

impl Spans for Linear {
    fn spans(&self, out: &mut Vec<(usize, usize)>) {
        out.extend([(self.w, self.i * self.o), (self.b, self.o)]);
    }
    fn shift(&mut self, by: usize) {
        self.w -= by;
        self.b -= by;
    }
}

impl Linear {
    pub fn from_burn<B: Backend>(l: &burn::nn::Linear<B>, ix: &ParamIndex) -> Self {
        let [i, o] = l.weight.val().dims();
        let bias = l.bias.as_ref().expect("the fused Linear has a bias");
        Linear {
            w: ix.offset(&l.weight),
            b: ix.offset(bias),
            i,
            o,
        }
    }

    /// `[n, i] -> [n, o]`.
    pub fn forward(&self, p: &[f32], x: &[f32], n: usize) -> Vec<f32> {
        let mut y = Vec::with_capacity(n * self.o);
        let bias = &p[self.b..self.b + self.o];
        for _ in 0..n {
            y.extend_from_slice(bias);
        }
        let w = &p[self.w..self.w + self.i * self.o];
        matmul(&mut y, x, w, Product::new(n, self.i, self.o).add());
        y
    }

    /// [`Linear::forward`] on the calling thread alone, into `y` (`[n, o]`, overwritten): a buffer reused
    /// across calls.
    pub fn forward_serial_into(&self, p: &[f32], x: &[f32], n: usize, y: &mut [f32]) {
        let bias = &p[self.b..self.b + self.o];
        for row in y.chunks_exact_mut(self.o) {
            row.copy_from_slice(bias);
        }
        let w = &p[self.w..self.w + self.i * self.o];
        matmul_serial(y, x, w, Product::new(n, self.i, self.o).add());
    }

    /// From `dy` `[n, o]` and the forward input `x`: `dW += xᵀ dy`, `db += Σ dy` into `g` when given;
    /// returns `dx = dy Wᵀ` when `want_dx`.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        p: &[f32],
        g: Option<&mut [f32]>,
        x: &[f32],
        dy: &[f32],
        n: usize,
        want_dx: bool,
    ) -> Option<Vec<f32>> {
        if let Some(g) = g {
            self.weight_grads(g, x, dy, n);
        }
        want_dx.then(|| {
            let mut dx = vec![0.0; n * self.i];
            self.input_grad_into(p, dy, n, &mut dx);
            dx
        })
    }

    /// `dW += xᵀ dy`, `db += Σ dy` into `g`.
    pub fn weight_grads(&self, g: &mut [f32], x: &[f32], dy: &[f32], n: usize) {
        let (i, o) = (self.i, self.o);
        matmul(
            &mut g[self.w..self.w + i * o],
            x,
            dy,
            Product::new(i, n, o).a_t().add(),
        );
        // Σ over rows, in fixed blocks of rows summed in order (the same sums on any number of threads)
        let partial: Vec<Vec<f32>> = dy
            .par_chunks(ROWS * 8 * o)
            .map(|rows| {
                let mut s = vec![0.0f32; o];
                for row in rows.chunks_exact(o) {
                    s.iter_mut().zip(row).for_each(|(a, b)| *a += b);
                }
                s
            })
            .collect();
        let db = &mut g[self.b..self.b + o];
        for s in partial {
            db.iter_mut().zip(&s).for_each(|(a, b)| *a += b);
        }
    }

    /// `dx = dy Wᵀ` into `dx` (`[n, i]`, overwritten).
    pub fn input_grad_into(&self, p: &[f32], dy: &[f32], n: usize, dx: &mut [f32]) {
        let (i, o) = (self.i, self.o);
        matmul(
            dx,
            dy,
            &p[self.w..self.w + i * o],
            Product::new(n, o, i).b_t(),
        );
    }
}

// ------------------------------------------------------------------------------------------------ LayerNorm

/// Burn's `LayerNormConfig` default ε.
pub const LN_EPS: f32 = 1e-5;

/// `y = γ (x - mean) / sqrt(var + ε) + β` over the last dimension.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    pub gamma: usize,
    pub beta: usize,
    pub dim: usize,
}

/// LayerNorm's normalised values and 1/σ per row.
#[derive(Clone, Debug, Default)]
pub struct LnCache {
    pub(super) xhat: Vec<f32>,
    pub(super) rstd: Vec<f32>,
}

impl Spans for LayerNorm {
    fn spans(&self, out: &mut Vec<(usize, usize)>) {
        out.extend([(self.gamma, self.dim), (self.beta, self.dim)]);
    }
    fn shift(&mut self, by: usize) {
        self.gamma -= by;
        self.beta -= by;
    }
}

impl LayerNorm {
    pub fn from_burn<B: Backend>(ln: &burn::nn::LayerNorm<B>, ix: &ParamIndex) -> Self {
        let beta = ln.beta.as_ref().expect("the fused LayerNorm has a bias");
        LayerNorm {
            gamma: ix.offset(&ln.gamma),
            beta: ix.offset(beta),
            dim: ln.gamma.val().dims()[0],
        }
    }

    /// In place on `x` `[n, dim]`.
    pub fn forward(&self, p: &[f32], x: &mut [f32], n: usize) -> LnCache {
        self.forward_then(p, x, n, false)
    }

    /// In place on `x`, followed by tanh in the same pass when `tanh` (the `LayerNorm → Tanh` pair of every
    /// trunk: one pass over memory instead of two).
    pub fn forward_then(&self, p: &[f32], x: &mut [f32], n: usize, tanh: bool) -> LnCache {
        let o = self.dim;
        let (gamma, beta) = (&p[self.gamma..self.gamma + o], &p[self.beta..self.beta + o]);
        let mut c = LnCache {
            xhat: vec![0.0; n * o],
            rstd: vec![0.0; n],
        };
        x.par_chunks_mut(ROWS * o)
            .zip(c.xhat.par_chunks_mut(ROWS * o))
            .zip(c.rstd.par_chunks_mut(ROWS))
            .for_each(|((y, xhat), rstd)| {
                if tanh {
                    ln_rows::<true>(y, xhat, rstd, gamma, beta)
                } else {
                    ln_rows::<false>(y, xhat, rstd, gamma, beta)
                }
            });
        c
    }

    /// In place: `d` holds dy and becomes dx; dγ, dβ are added into `g` when given.
    pub fn backward(&self, p: &[f32], g: Option<&mut [f32]>, c: &LnCache, d: &mut [f32], n: usize) {
        self.backward_after(p, g, c, d, n, None)
    }

    /// [`LayerNorm::backward`], or with `tanh_out` the backward pass of the pair `LayerNorm → Tanh` from the
    /// gradient of the tanh output `tanh_out`, in one pass.
    pub fn backward_after(
        &self,
        p: &[f32],
        g: Option<&mut [f32]>,
        c: &LnCache,
        d: &mut [f32],
        n: usize,
        tanh_out: Option<&[f32]>,
    ) {
        let h = self.dim;
        let gamma = &p[self.gamma..self.gamma + h];
        debug_assert_eq!(d.len(), n * h);
        // per task: rows of d in place, and partial (dγ, dβ) summed after
        let run = |(task, ((d, xhat), rstd)): (usize, ((&mut [f32], &[f32]), &[f32]))| {
            let (mut dgam, mut dbet) = (vec![0.0f32; h], vec![0.0f32; h]);
            match tanh_out {
                Some(y) => {
                    let y = &y[task * ROWS * h..task * ROWS * h + d.len()];
                    ln_back_rows::<true>(d, y, xhat, rstd, gamma, &mut dgam, &mut dbet)
                }
                None => ln_back_rows::<false>(d, &[], xhat, rstd, gamma, &mut dgam, &mut dbet),
            }
            (dgam, dbet)
        };
        let parts: Vec<(Vec<f32>, Vec<f32>)> = d
            .par_chunks_mut(ROWS * h)
            .zip(c.xhat.par_chunks(ROWS * h))
            .zip(c.rstd.par_chunks(ROWS))
            .enumerate()
            .map(run)
            .collect();
        if let Some(g) = g {
            for (a, b) in &parts {
                g[self.gamma..self.gamma + h]
                    .iter_mut()
                    .zip(a)
                    .for_each(|(x, y)| *x += y);
                g[self.beta..self.beta + h]
                    .iter_mut()
                    .zip(b)
                    .for_each(|(x, y)| *x += y);
            }
        }
    }
}

/// LayerNorm (then tanh when `TANH`) of whole rows in place, keeping x̂ and 1/σ.
fn ln_rows<const TANH: bool>(
    y: &mut [f32],
    xhat: &mut [f32],
    rstd: &mut [f32],
    gamma: &[f32],
    beta: &[f32],
) {
    let o = gamma.len();
    for ((row, xh), rs) in y
        .chunks_exact_mut(o)
        .zip(xhat.chunks_exact_mut(o))
        .zip(rstd.iter_mut())
    {
        let mean = row.iter().sum::<f32>() / o as f32;
        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / o as f32;
        *rs = 1.0 / (var + LN_EPS).sqrt();
        for (((v, xv), g), b) in row.iter_mut().zip(xh.iter_mut()).zip(gamma).zip(beta) {
            *xv = (*v - mean) * *rs;
            *v = if TANH {
                fast_tanh(*xv * g + b)
            } else {
                *xv * g + b
            };
        }
    }
}

/// LayerNorm's backward pass over whole rows of `d` in place (through tanh first, from its output `y`, when
/// `TANH`), accumulating dγ and dβ.
fn ln_back_rows<const TANH: bool>(
    d: &mut [f32],
    y: &[f32],
    xhat: &[f32],
    rstd: &[f32],
    gamma: &[f32],
    dgam: &mut [f32],
    dbet: &mut [f32],
) {
    let h = gamma.len();
    for (r, ((dr, xh), rs)) in d
        .chunks_exact_mut(h)
        .zip(xhat.chunks_exact(h))
        .zip(rstd)
        .enumerate()
    {
        let (mut m1, mut m2) = (0.0f32, 0.0f32);
        for j in 0..h {
            // tanh'(u) = 1 - y²; then LN: dx̂ = du γ
            let du = if TANH {
                let yj = y[r * h + j];
                dr[j] * (1.0 - yj * yj)
            } else {
                dr[j]
            };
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
}

// ------------------------------------------------------------------------------------------------ activations

const CHUNK: usize = ROWS * 256;

/// tanh in place ([`fast_tanh`]).
pub fn tanh_forward(x: &mut [f32]) {
    x.par_chunks_mut(CHUNK)
        .for_each(|c| c.iter_mut().for_each(|v| *v = fast_tanh(*v)));
}

/// `d *= 1 - y²` with `y` tanh's output.
pub fn tanh_backward(d: &mut [f32], y: &[f32]) {
    d.par_chunks_mut(CHUNK)
        .zip(y.par_chunks(CHUNK))
        .for_each(|(d, y)| d.iter_mut().zip(y).for_each(|(d, y)| *d *= 1.0 - y * y));
}

pub fn relu_forward(x: &mut [f32]) {
    x.par_chunks_mut(CHUNK)
        .for_each(|c| c.iter_mut().for_each(|v| *v = v.max(0.0)));
}

/// Zeroes `d` where ReLU's output `y` is ≤ 0.
pub fn relu_backward(d: &mut [f32], y: &[f32]) {
    d.par_chunks_mut(CHUNK)
        .zip(y.par_chunks(CHUNK))
        .for_each(|(d, y)| {
            d.iter_mut().zip(y).for_each(|(d, y)| {
                if *y <= 0.0 {
                    *d = 0.0
                }
            })
        });
}

// ------------------------------------------------------------------------------------------------ √d norm

/// `normalize_sqrt_d`: `√d x / max(‖x‖, 1e-12)` row-wise.
#[derive(Clone, Copy, Debug)]
pub struct SqrtDNorm {
    pub d: usize,
}

/// The clamped norms of a forward pass (its input stays with the caller, which passes it back).
pub struct NormCache {
    norms: Vec<f32>,
}

impl SqrtDNorm {
    pub fn forward(&self, x: &[f32]) -> (Vec<f32>, NormCache) {
        let d = self.d;
        let mut y = x.to_vec();
        let mut norms = Vec::with_capacity(x.len() / d);
        for row in y.chunks_exact_mut(d) {
            let nr = row.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
            let s = (d as f32).sqrt() / nr;
            row.iter_mut().for_each(|v| *v *= s);
            norms.push(nr);
        }
        (y, NormCache { norms })
    }

    /// `y = s x / r` with `x` the forward input: `dx = (s / r) (dy - x (x·dy) / r²)`, with the clamp's zero
    /// gradient when r ≤ 1e-12.
    pub fn backward(&self, x: &[f32], c: &NormCache, dy: &[f32]) -> Vec<f32> {
        let d = self.d;
        let sd = (d as f32).sqrt();
        let mut dx = vec![0.0; dy.len()];
        for (i, r) in c.norms.iter().copied().enumerate() {
            let (x, dyr) = (&x[i * d..(i + 1) * d], &dy[i * d..(i + 1) * d]);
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
        dx
    }
}

// ------------------------------------------------------------------------------------------------ BatchNorm

/// `BatchNorm1d(affine=False)` in training mode: each column normalised by the batch's mean and biased
/// variance, `(x - mean) / sqrt(var + ε)` (RND's input normalisation; no parameters, no running statistics).
#[derive(Clone, Copy, Debug)]
pub struct BatchNorm {
    pub dim: usize,
    pub eps: f64,
}

/// The normalised values and 1/σ per column.
pub struct BnCache {
    xhat: Vec<f32>,
    rstd: Vec<f32>,
}

impl BatchNorm {
    /// `[n, dim] -> [n, dim]`; column statistics in float64.
    pub fn forward(&self, x: &[f32], n: usize) -> (Vec<f32>, BnCache) {
        let d = self.dim;
        assert_eq!(x.len(), n * d, "BatchNorm input of the wrong size");
        let mut mean = vec![0.0f64; d];
        for row in x.chunks_exact(d) {
            mean.iter_mut().zip(row).for_each(|(m, v)| *m += *v as f64);
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        let mut var = vec![0.0f64; d];
        for row in x.chunks_exact(d) {
            for ((s, v), m) in var.iter_mut().zip(row).zip(&mean) {
                *s += (*v as f64 - m).powi(2);
            }
        }
        let rstd: Vec<f64> = var
            .iter()
            .map(|s| 1.0 / (s / n as f64 + self.eps).sqrt())
            .collect();
        let mut xhat = Vec::with_capacity(x.len());
        for row in x.chunks_exact(d) {
            for ((v, m), r) in row.iter().zip(&mean).zip(&rstd) {
                xhat.push(((*v as f64 - m) * r) as f32);
            }
        }
        let c = BnCache {
            xhat: xhat.clone(),
            rstd: rstd.iter().map(|r| *r as f32).collect(),
        };
        (xhat, c)
    }

    /// `dx = (1/σ) (dy - mean(dy) - x̂ mean(dy x̂))` per column, from the output gradient `dy` `[n, dim]`.
    pub fn backward(&self, c: &BnCache, dy: &[f32], n: usize) -> Vec<f32> {
        let d = self.dim;
        let (mut m1, mut m2) = (vec![0.0f64; d], vec![0.0f64; d]);
        for (dr, xr) in dy.chunks_exact(d).zip(c.xhat.chunks_exact(d)) {
            for j in 0..d {
                m1[j] += dr[j] as f64;
                m2[j] += (dr[j] * xr[j]) as f64;
            }
        }
        let mut dx = Vec::with_capacity(dy.len());
        for (dr, xr) in dy.chunks_exact(d).zip(c.xhat.chunks_exact(d)) {
            for j in 0..d {
                let g = dr[j] as f64 - m1[j] / n as f64 - xr[j] as f64 * m2[j] / n as f64;
                dx.push((c.rstd[j] as f64 * g) as f32);
            }
        }
        dx
    }
}
