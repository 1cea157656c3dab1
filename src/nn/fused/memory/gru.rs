//! Enc_GRU on the fused engine (`nn::memory::GruEncoder`): the GRU over a window with its backward pass
//! through time written out (truncated BPTT over the whole window, h0 = 0), the batch split into parts that
//! run side by side, and the wall-time [`profile`] `fbm bench fb` reads.

use burn::prelude::*;
use rayon::prelude::*;

use std::ops::Range;

use super::pass::{InputGrad, Keep};
use crate::nn::fused::kernels::{self, Product, cols, fast_tanh, matmul_serial};
use crate::nn::fused::layers::{Linear, ParamIndex, Spans, relu_backward, relu_forward};
use crate::nn::fused::mlp::{Mlp, MlpCache};
use crate::nn::memory as burn_memory;

pub mod profile {
    //! Wall time inside the GRU's forward and backward passes, read by `fbm bench fb` to say where an FB-M
    //! step goes. Passes can overlap (F's and B's run side by side), so each kind counts the union of its
    //! passes' intervals: from the first pass that starts while none runs to the moment none runs again.
    use std::sync::Mutex;
    use std::time::Instant;

    struct Clock {
        running: usize,
        since: Option<Instant>,
        total_ns: u128,
    }

    const IDLE: Clock = Clock {
        running: 0,
        since: None,
        total_ns: 0,
    };
    static FORWARD: Mutex<Clock> = Mutex::new(IDLE);
    static BACKWARD: Mutex<Clock> = Mutex::new(IDLE);

    /// Times one pass until dropped.
    pub(super) struct Pass(&'static Mutex<Clock>);

    fn start(clock: &'static Mutex<Clock>) -> Pass {
        let mut c = clock.lock().unwrap();
        if c.running == 0 {
            c.since = Some(Instant::now());
        }
        c.running += 1;
        Pass(clock)
    }

    impl Drop for Pass {
        fn drop(&mut self) {
            let mut c = self.0.lock().unwrap();
            c.running -= 1;
            if c.running == 0 {
                let since = c.since.take().expect("a started clock");
                c.total_ns += since.elapsed().as_nanos();
            }
        }
    }

    pub(super) fn forward() -> Pass {
        start(&FORWARD)
    }
    pub(super) fn backward() -> Pass {
        start(&BACKWARD)
    }

    /// (forward, backward) seconds since the last call.
    pub fn take() -> (f64, f64) {
        let take = |m: &Mutex<Clock>| std::mem::take(&mut m.lock().unwrap().total_ns) as f64 * 1e-9;
        (take(&FORWARD), take(&BACKWARD))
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

/// The batch's rows split into contiguous parts, one per thread of the pool. A batch row's recurrence
/// does not read the others', so the GRU runs each part from the first step to the last on one thread
/// (single-threaded products of `[rows, ·]`), with no synchronisation between steps; the weight gradients
/// are then one parallel product over all rows.
///
/// Arrays over a window's steps are *part-major*: part k's rows step by step, `[k][t][i ∈ k]`. A part's
/// block of `steps` steps and width w is the contiguous range `steps·start·w .. steps·end·w`. Row order
/// never changes a result but for the order of the weight gradients' sums.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Parts(Vec<Range<usize>>);

impl Parts {
    /// One part per thread of the pool, of at least 16 rows each.
    pub fn of(n: usize) -> Self {
        Self::split(n, rayon::current_num_threads().min(n.div_ceil(16)))
    }

    /// `n` rows in `parts` (at least one) parts of nearly equal size.
    pub fn split(n: usize, parts: usize) -> Self {
        let parts = parts.max(1);
        Parts(
            (0..parts)
                .map(|k| k * n / parts..(k + 1) * n / parts)
                .collect(),
        )
    }

    fn n(&self) -> usize {
        self.0.last().map_or(0, |r| r.end)
    }

    /// Each part's block length in a part-major array of `steps` steps and width `w`.
    fn block_lens(&self, steps: usize, w: usize) -> Vec<usize> {
        self.0.iter().map(|r| steps * r.len() * w).collect()
    }

    /// The row (in rows of the array) of batch row i's step t in a part-major array of `steps` steps.
    fn row(&self, i: usize, t: usize, steps: usize) -> usize {
        let r = self
            .0
            .iter()
            .find(|r| r.contains(&i))
            .expect("a row of the batch");
        steps * r.start + t * r.len() + (i - r.start)
    }

    /// `[n, steps·w]` (row i's steps together) to part-major `[steps·n, w]`, or back when `back`.
    pub fn reorder(&self, x: &[f32], steps: usize, w: usize, back: bool) -> Vec<f32> {
        let n = self.n();
        assert_eq!(x.len(), n * steps * w, "a window of whole steps");
        let mut y = vec![0.0; x.len()];
        for i in 0..n {
            for t in 0..steps {
                let (a, b) = ((i * steps + t) * w, self.row(i, t, steps) * w);
                let (src, dst) = if back { (b, a) } else { (a, b) };
                y[dst..dst + w].copy_from_slice(&x[src..src + w]);
            }
        }
        y
    }
}

/// `buf` cut into consecutive pieces of the given lengths.
fn split_lens<'a>(mut buf: &'a mut [f32], lens: &[usize]) -> Vec<&'a mut [f32]> {
    let mut out = Vec::with_capacity(lens.len());
    for &len in lens {
        let (head, tail) = buf.split_at_mut(len);
        out.push(head);
        buf = tail;
    }
    out
}

/// [`split_lens`], shared.
fn split_lens_ref<'a>(mut buf: &'a [f32], lens: &[usize]) -> Vec<&'a [f32]> {
    let mut out = Vec::with_capacity(lens.len());
    for &len in lens {
        let (head, tail) = buf.split_at(len);
        out.push(head);
        buf = tail;
    }
    out
}

/// One part's cache over its kept steps (steps `first..L`), `[(L - first)·m, ·]` for its m rows: what BPTT
/// reads. Each part's task allocates (and zeroes) its own.
struct PartCache {
    /// `h_{t-1}` (zeros at t = 0).
    h_prev: Vec<f32>,
    r: Vec<f32>,
    z: Vec<f32>,
    /// The candidate n.
    c: Vec<f32>,
    /// `W_hn h_{t-1} + b_hn`.
    ghn: Vec<f32>,
}

/// What BPTT reads, per part of the batch ([`Parts::of`]`(n)`). The input is not kept: the backward pass
/// is given it again (the encoder's preprocessor cache holds it).
pub struct GruCache {
    parts_cache: Vec<PartCache>,
    /// The final hidden state `[n, H]`, batch order.
    pub h_last: Vec<f32>,
    l: usize,
    /// The first step kept: 0 (all of them), L - 1 (the newest) or L (none).
    first: usize,
    parts: Parts,
}

/// What the gates keep of a step for the backward pass, `[rows · H]` each: the reset and update gates r and
/// z, the candidate n and `gh`'s n block (written by the forward pass, read by the backward pass).
struct Kept<S> {
    r: S,
    z: S,
    cand: S,
    ghn: S,
}

impl<S> Kept<S> {
    /// The same rows of every kept array.
    #[inline(always)]
    fn map<'a, T>(&'a mut self, f: impl Fn(&'a mut S) -> T) -> Kept<T> {
        Kept {
            r: f(&mut self.r),
            z: f(&mut self.z),
            cand: f(&mut self.cand),
            ghn: f(&mut self.ghn),
        }
    }
}

kernels::multiversion!(gate_forward => gate_forward_rows(
    hd: usize, gi: &[f32], gh: &[f32], h: &mut [f32], kept: Kept<&mut [f32]>
));
kernels::multiversion!(gate_backward => gate_backward_rows(
    hd: usize, dh: &mut [f32], dgi: &mut [f32], dgh: &mut [f32], h_prev: &[f32], kept: Kept<&[f32]>
));

/// [`gate_forward_row`] over every row of a chunk.
#[inline(always)]
fn gate_forward_rows(hd: usize, gi: &[f32], gh: &[f32], h: &mut [f32], mut kept: Kept<&mut [f32]>) {
    for row in 0..h.len() / hd {
        let (a, b) = (row * hd..(row + 1) * hd, row * 3 * hd..(row + 1) * 3 * hd);
        let rows = kept.map(|x| &mut x[a.clone()]);
        gate_forward_row(&gi[b.clone()], &gh[b], &mut h[a], rows);
    }
}

/// [`gate_backward_row`] over every row of a chunk.
#[inline(always)]
fn gate_backward_rows(
    hd: usize,
    dh: &mut [f32],
    dgi: &mut [f32],
    dgh: &mut [f32],
    h_prev: &[f32],
    mut kept: Kept<&[f32]>,
) {
    for row in 0..dh.len() / hd {
        let (a, b) = (row * hd..(row + 1) * hd, row * 3 * hd..(row + 1) * 3 * hd);
        let rows = kept.map(|x| &x[a.clone()]);
        gate_backward_row(
            &mut dh[a.clone()],
            &mut dgi[b.clone()],
            &mut dgh[b],
            &h_prev[a],
            rows,
        );
    }
}

/// One row of the gates, forward: from `gi = x W_ih + b_ih` and `gh = h W_hh + b_hh` (`[3H]` each, r | z | n)
/// and `h` (`[H]`, overwritten with h'), keeping r, z, n and `gh`'s n block. Slices of exact lengths, so the
/// loop vectorises.
#[inline(always)]
fn gate_forward_row(gi: &[f32], gh: &[f32], h: &mut [f32], kept: Kept<&mut [f32]>) {
    let Kept { r, z, cand, ghn } = kept;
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
#[inline(always)]
fn gate_backward_row(
    dh: &mut [f32],
    dgi: &mut [f32],
    dgh: &mut [f32],
    h_prev: &[f32],
    kept: Kept<&[f32]>,
) {
    let Kept { r, z, cand, ghn } = kept;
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

impl Spans for Gru {
    fn spans(&self, out: &mut Vec<(usize, usize)>) {
        self.input.spans(out);
        self.hidden.spans(out);
    }
    fn shift(&mut self, by: usize) {
        self.input.shift(by);
        self.hidden.shift(by);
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

    /// `x` part-major `[L·n, in]` (over [`Parts::of`]`(n)`) -> the cache (with the final state).
    pub fn forward(&self, p: &[f32], x: &[f32], n: usize, l: usize) -> GruCache {
        self.forward_from(p, x, n, l, 0)
    }

    /// The forward pass keeping steps `first..l` for BPTT, one task per part of the batch, each running its
    /// rows' recurrence over every step.
    pub fn forward_from(&self, p: &[f32], x: &[f32], n: usize, l: usize, first: usize) -> GruCache {
        let _timed = profile::forward();
        let (hd, i) = (self.h, self.input.i);
        assert!(
            first <= l && x.len() == l * n * i,
            "a window of whole steps"
        );
        let parts = Parts::of(n);
        let mut h_last = vec![0.0f32; n * hd];
        let parts_cache: Vec<PartCache> = split_lens_ref(x, &parts.block_lens(l, i))
            .into_par_iter()
            .zip(split_lens(&mut h_last, &parts.block_lens(1, hd)))
            .map(|(x, h)| self.forward_part(p, x, h, l, first))
            .collect();
        GruCache {
            parts_cache,
            h_last,
            l,
            first,
            parts,
        }
    }

    /// One part's recurrence from `h` = h0 = 0, left holding the final state: per step, `x_t W_ih + b_ih`
    /// and `h W_hh + b_hh` on this thread, then the gates, cached from step `first` on.
    fn forward_part(
        &self,
        p: &[f32],
        x: &[f32],
        h: &mut [f32],
        l: usize,
        first: usize,
    ) -> PartCache {
        let (hd, i) = (self.h, self.input.i);
        let m = h.len() / hd;
        let kept = (l - first) * m * hd;
        let mut c = PartCache {
            h_prev: vec![0.0; kept],
            r: vec![0.0; kept],
            z: vec![0.0; kept],
            c: vec![0.0; kept],
            ghn: vec![0.0; kept],
        };
        let (mut gi, mut gh) = (vec![0.0f32; m * 3 * hd], vec![0.0f32; m * 3 * hd]);
        // the gates of the steps that are not kept land here
        let mut scratch = vec![0.0f32; if first > 0 { 4 * m * hd } else { 0 }];
        for t in 0..l {
            self.input
                .forward_serial_into(p, &x[t * m * i..(t + 1) * m * i], m, &mut gi);
            self.hidden.forward_serial_into(p, h, m, &mut gh);
            let (r, z, cand, ghn) = if t >= first {
                let block = (t - first) * m * hd..(t - first + 1) * m * hd;
                c.h_prev[block.clone()].copy_from_slice(h);
                (
                    &mut c.r[block.clone()],
                    &mut c.z[block.clone()],
                    &mut c.c[block.clone()],
                    &mut c.ghn[block],
                )
            } else {
                let (r, rest) = scratch.split_at_mut(m * hd);
                let (z, rest) = rest.split_at_mut(m * hd);
                let (cand, ghn) = rest.split_at_mut(m * hd);
                (r, z, cand, ghn)
            };
            gate_forward(hd, &gi, &gh, h, Kept { r, z, cand, ghn });
        }
        c
    }

    /// BPTT from `dh` (the gradient of the final state `[n, H]`), given the forward pass's input `x` again:
    /// parameter gradients into `g` when given; returns the input gradient, part-major `[L·n, in]`, when
    /// `want_dx` (with `g` absent and `last_only`, only the newest step's `[n, in]`, batch order: the
    /// recursion stops there; `x` is then not read).
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        p: &[f32],
        g: Option<&mut [f32]>,
        c: &GruCache,
        x: &[f32],
        mut dh: Vec<f32>,
        n: usize,
        want_dx: bool,
        last_only: bool,
    ) -> Option<Vec<f32>> {
        let _timed = profile::backward();
        let (hd, l, i) = (self.h, c.l, self.input.i);
        let last_only = last_only && g.is_none();
        let steps = if last_only { 1 } else { l };
        let kept = l - c.first;
        assert!(
            steps <= kept,
            "BPTT over {steps} steps from a cache that kept {kept}"
        );
        // per part, `[steps·m, 3H]` each
        let gates: Vec<(Vec<f32>, Vec<f32>)> = c
            .parts_cache
            .par_iter()
            .zip(split_lens(&mut dh, &c.parts.block_lens(1, hd)))
            .map(|(pc, dh)| self.backward_part(p, pc, dh, kept, steps))
            .collect();
        if let Some(g) = g {
            // steps == kept == l here: each part's whole input and cache
            let x_parts = split_lens_ref(x, &c.parts.block_lens(l, i));
            for (k, (dgi, dgh)) in gates.iter().enumerate() {
                let rows = steps * c.parts.0[k].len();
                self.hidden
                    .weight_grads(g, &c.parts_cache[k].h_prev, dgh, rows);
                self.input.weight_grads(g, x_parts[k], dgi, rows);
            }
        }
        want_dx.then(|| {
            let mut dx = vec![0.0f32; steps * n * i];
            let dx_parts = split_lens(&mut dx, &c.parts.block_lens(steps, i));
            for (k, ((dgi, _), dx_k)) in gates.iter().zip(dx_parts).enumerate() {
                let rows = steps * c.parts.0[k].len();
                self.input.input_grad_into(p, dgi, rows, dx_k);
            }
            dx
        })
    }

    /// One part's BPTT over its newest `steps` of the `kept` cached steps, from `dh` (its rows): returns the
    /// gate gradients `(dgi, dgh)` (`[steps·m, 3H]` each), with `dh_{t-1} = dh ⊙ z + dgh W_hhᵀ` on this
    /// thread.
    fn backward_part(
        &self,
        p: &[f32],
        c: &PartCache,
        dh: &mut [f32],
        kept: usize,
        steps: usize,
    ) -> (Vec<f32>, Vec<f32>) {
        let hd = self.h;
        let m = dh.len() / hd;
        let w_hh = &p[self.hidden.w..self.hidden.w + hd * 3 * hd];
        let (mut dgi_all, mut dgh_all) = (
            vec![0.0f32; steps * m * 3 * hd],
            vec![0.0f32; steps * m * 3 * hd],
        );
        for s in (0..steps).rev() {
            let t = kept - steps + s; // the step's index in the cache
            let block = t * m * hd..(t + 1) * m * hd;
            let dgi = &mut dgi_all[s * m * 3 * hd..(s + 1) * m * 3 * hd];
            let dgh = &mut dgh_all[s * m * 3 * hd..(s + 1) * m * 3 * hd];
            // dh becomes dh ⊙ z (the direct path to h_{t-1}); the gate gradients fill dgi, dgh
            gate_backward(
                hd,
                dh,
                dgi,
                dgh,
                &c.h_prev[block.clone()],
                Kept {
                    r: &c.r[block.clone()],
                    z: &c.z[block.clone()],
                    cand: &c.c[block.clone()],
                    ghn: &c.ghn[block],
                },
            );
            if s > 0 {
                matmul_serial(dh, dgh, w_hh, Product::new(m, 3 * hd, hd).b_t().add());
            }
        }
        (dgi_all, dgh_all)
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
    /// The preprocessor's cache over the kept steps' rows, if any: all L·n (part-major, as the GRU's), or
    /// the newest step's n (batch order).
    pre: Option<MlpCache>,
    gru: GruCache,
    pub out: Vec<f32>,
}

impl Spans for GruEncoder {
    fn spans(&self, out: &mut Vec<(usize, usize)>) {
        self.pre.spans(out);
        self.gru.spans(out);
        self.post.spans(out);
    }
    fn shift(&mut self, by: usize) {
        self.pre.shift(by);
        self.gru.shift(by);
        self.post.shift(by);
    }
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
        self.forward_keeping(p, x, n, Keep::All)
    }

    /// `x [n, L·step]` (row i's steps together) -> the output, keeping what `keep` asks for. The window is
    /// put in the GRU's part-major row order first (it is narrow), so the preprocessor's rows are already
    /// the GRU's.
    pub fn forward_keeping(&self, p: &[f32], x: Vec<f32>, n: usize, keep: Keep) -> GruEncoderCache {
        let l = x.len() / (n * self.step);
        assert_eq!(l * n * self.step, x.len(), "a window of whole steps");
        let parts = Parts::of(n);
        let x_parts = parts.reorder(&x, l, self.step, false);
        let (pre, gru) = match keep {
            Keep::All => {
                let pre = self.pre.forward(p, x_parts, n * l);
                let gru = self.gru.forward(p, &pre.out, n, l);
                (Some(pre), gru)
            }
            Keep::NewestStep => {
                // the preprocessor over every step without caches, then again over the newest step (one
                // L-th more work) with its cache, whose output replaces the newest rows
                let newest = cols(&x, l * self.step, (l - 1) * self.step, self.step);
                let newest = self.pre.forward(p, newest, n);
                let mut gru_in = self.pre.output(p, x_parts, n * l);
                let w = self.gru.input.i;
                for i in 0..n {
                    let at = parts.row(i, l - 1, l) * w;
                    gru_in[at..at + w].copy_from_slice(&newest.out[i * w..(i + 1) * w]);
                }
                (Some(newest), self.gru.forward_from(p, &gru_in, n, l, l - 1))
            }
            Keep::Nothing => {
                let gru_in = self.pre.output(p, x_parts, n * l);
                (None, self.gru.forward_from(p, &gru_in, n, l, l))
            }
        };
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
        let pre = c
            .pre
            .as_ref()
            .expect("a backward pass through a forward pass that kept nothing");
        // part-major `[L·n, p]`, or the newest step's `[n, p]` (batch order); the GRU's input is the
        // preprocessor's output (read for the weight gradients, which need every step's)
        let mut d_pre = self.gru.backward(
            p,
            g.as_deref_mut(),
            &c.gru,
            &pre.out,
            dh,
            n,
            want_x,
            last_only,
        )?;
        let w = self.gru.input.i;
        let rows = pre.out.len() / w;
        if d_pre.len() / w < rows {
            // the newest step alone through a preprocessor cache of every step: the older rows get zeros
            let mut d = vec![0.0; rows * w];
            for i in 0..n {
                let at = c.gru.parts.row(i, l - 1, l) * w;
                d[at..at + w].copy_from_slice(&d_pre[i * w..(i + 1) * w]);
            }
            d_pre = d;
        }
        let want_dx = want != InputGrad::None;
        let dx = self.pre.backward(p, g, pre, d_pre, rows, want_dx)?; // [rows, step], the cache's order
        let step = self.step;
        Some(match want {
            InputGrad::LastStep(s) if rows == n => cols(&dx, step, step - s, s),
            InputGrad::LastStep(s) => {
                let mut newest = Vec::with_capacity(n * s);
                for i in 0..n {
                    let at = c.gru.parts.row(i, l - 1, l) * step;
                    newest.extend_from_slice(&dx[at + step - s..at + step]);
                }
                newest
            }
            _ => c.gru.parts.reorder(&dx, l, step, true),
        })
    }
}
