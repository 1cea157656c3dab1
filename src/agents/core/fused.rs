//! The fused engine's networks shared by the actor-critic methods: F(s, a, z) ([`FNet`], FB's F and HILP's
//! ψ), the goal network ([`BNet`]: FB's B, and HILP's φ as its unnormalised trunk), the actor
//! ([`ActorNet`]) and the actor's update through an F ([`ActorStep`]), each composed from `nn::fused` layers
//! with its backward pass written out.

use burn::prelude::*;

use super::nets::{Actor, BackwardMap, ForwardMap};
use super::step::StepInputs;
use crate::nn::fused::kernels::{add_into, cols, concat_rows as cat, fast_tanh};
use crate::nn::fused::layers::{Local, NormCache, ParamIndex, SqrtDNorm, two_mut, two_mut_at};
use crate::nn::fused::memory::{Encoder, EncoderCache, InputGrad, Keep, PassOptions};
use crate::nn::fused::mlp::{Mlp, MlpCache};
use crate::nn::fused::optim::Adam;

// ------------------------------------------------------------------------------------------------ F, B, π

/// F(s, a, z): the (s, a) and (s, z) preprocessors and two heads over their concatenation. Each part sees
/// its own slice of the buffer ([`Local`]), so the two preprocessors, and the two heads, run side by side
/// (`rayon::join`), each writing its own gradients.
pub(crate) struct FNet {
    sa: Local<Encoder>,
    sz: Local<Mlp>,
    h1: Local<Mlp>,
    h2: Local<Mlp>,
    /// The range of the buffer F's parameters fill.
    range: std::ops::Range<usize>,
    /// Preprocessor output width.
    p: usize,
}

pub(crate) struct FCache {
    sa: EncoderCache,
    sz: MlpCache,
    pub h1: MlpCache,
    pub h2: MlpCache,
}

impl FNet {
    pub(crate) fn from_burn<B: Backend>(f: &ForwardMap<B>, ix: &ParamIndex, p: usize) -> Self {
        let (sa, sz) = (
            Local::of(&Encoder::from_burn(&f.sa, ix)),
            Local::of(&Mlp::from_burn(&f.sz, ix)),
        );
        let (h1, h2) = (
            Local::of(&Mlp::from_burn(&f.head1, ix)),
            Local::of(&Mlp::from_burn(&f.head2, ix)),
        );
        let parts = [&sa.range, &sz.range, &h1.range, &h2.range];
        let range = parts.iter().map(|r| r.start).min().unwrap()
            ..parts.iter().map(|r| r.end).max().unwrap();
        FNet {
            sa,
            sz,
            h1,
            h2,
            range,
            p,
        }
    }

    /// `win`: the (s, a) windows' time indices and dropout.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward(
        &self,
        w: &[f32],
        sa: Vec<f32>,
        obs: &[f32],
        z: &[f32],
        n: usize,
        keep: Keep,
        win: PassOptions,
    ) -> FCache {
        let (od, d) = (obs.len() / n, z.len() / n);
        let (sa, sz) = rayon::join(
            || self.sa.net.forward_in(self.sa.of_buf(w), sa, n, keep, win),
            || {
                self.sz
                    .net
                    .forward(self.sz.of_buf(w), cat(obs, od, z, d), n)
            },
        );
        let h = cat(sa.out(), self.p, &sz.out, self.p); // [N, 2p]
        let h_copy = h.clone();
        let (h1, h2) = rayon::join(
            || self.h1.net.forward(self.h1.of_buf(w), h, n),
            || self.h2.net.forward(self.h2.of_buf(w), h_copy, n),
        );
        FCache { sa, sz, h1, h2 }
    }

    /// The range of the buffer F's parameters fill.
    pub(crate) fn range(&self) -> &std::ops::Range<usize> {
        &self.range
    }

    /// The memory's once-per-update power iteration (the transformer's) on F's weights `w`.
    pub(crate) fn power_step(&self, w: &mut [f32]) {
        self.sa.net.power_step(&mut w[self.sa.range.clone()]);
    }

    /// From `(dF1, dF2)`: parameter gradients into `g_own` when given, F's slice of the gradient buffer
    /// ([`FNet::range`]; all of it when the buffer holds F alone); returns the gradient of F's (s, a) input
    /// that `want` asks for.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn backward(
        &self,
        w: &[f32],
        mut g_own: Option<&mut [f32]>,
        c: &FCache,
        d1: Vec<f32>,
        d2: Vec<f32>,
        n: usize,
        want: InputGrad,
    ) -> Option<Vec<f32>> {
        let (p, base) = (self.p, self.range.start);
        if let Some(g) = &g_own {
            assert_eq!(
                g.len(),
                self.range.len(),
                "F's slice of the gradient buffer"
            );
        }
        let (h1, h2) = (&self.h1, &self.h2);
        let head = |h: &Local<Mlp>, g: Option<&mut [f32]>, c: &MlpCache, d: Vec<f32>| {
            h.net.backward(h.of_buf(w), g, c, d, n, true).unwrap()
        };
        let (g1, g2) = match g_own.as_deref_mut() {
            Some(g) => {
                let (g1, g2) = two_mut_at(g, base, &h1.range, &h2.range);
                (Some(g1), Some(g2))
            }
            None => (None, None),
        };
        let (mut dh, dh2) = rayon::join(|| head(h1, g1, &c.h1, d1), || head(h2, g2, &c.h2, d2));
        add_into(&mut dh, &dh2);
        let d_sa = cols(&dh, 2 * p, 0, p);
        let (sa, sz) = (&self.sa, &self.sz);
        match g_own {
            // the (s, z) preprocessor's input gradient is never wanted: it runs only for its weights
            Some(g) => {
                let d_sz = cols(&dh, 2 * p, p, p);
                let (g_sa, g_sz) = two_mut_at(g, base, &sa.range, &sz.range);
                rayon::join(
                    || {
                        sa.net
                            .backward(sa.of_buf(w), Some(g_sa), &c.sa, d_sa, n, want)
                    },
                    || {
                        sz.net
                            .backward(sz.of_buf(w), Some(g_sz), &c.sz, d_sz, n, false)
                    },
                )
                .0
            }
            None => sa.net.backward(sa.of_buf(w), None, &c.sa, d_sa, n, want),
        }
    }

    /// The gradient of F's (s, a) input that `want` asks for, of a loss that reads head 1 at rows `rows1`
    /// and head 2 at rows `rows2` (together every row once; `d1` and `d2`: those rows' output gradients, in
    /// the same order): each head back-propagates its own rows only, half the heads' work of
    /// [`FNet::backward`] with zero gradients in the other head's rows. No parameter gradients.
    pub(crate) fn input_grad_split(
        &self,
        w: &[f32],
        c: &FCache,
        (rows1, d1): (&[usize], Vec<f32>),
        (rows2, d2): (&[usize], Vec<f32>),
        n: usize,
        want: InputGrad,
    ) -> Option<Vec<f32>> {
        let p = self.p;
        let (h1, h2) = (&self.h1, &self.h2);
        let head = |h: &Local<Mlp>, c: &MlpCache, rows: &[usize], d: Vec<f32>| {
            if rows.is_empty() {
                return Vec::new();
            }
            let c = c.gather_rows(rows, n);
            h.net
                .backward(h.of_buf(w), None, &c, d, rows.len(), true)
                .unwrap()
        };
        let (dh1, dh2) = rayon::join(|| head(h1, &c.h1, rows1, d1), || head(h2, &c.h2, rows2, d2));
        // the (s, a) half of each row's input gradient, from the head that read it
        let mut d_sa = vec![0.0f32; n * p];
        for (rows, dh) in [(rows1, &dh1), (rows2, &dh2)] {
            for (j, &r) in rows.iter().enumerate() {
                d_sa[r * p..(r + 1) * p].copy_from_slice(&dh[j * 2 * p..j * 2 * p + p]);
            }
        }
        self.sa
            .net
            .backward(self.sa.of_buf(w), None, &c.sa, d_sa, n, want)
    }
}

/// B(g): the trunk and the √d normalisation. HILP's φ is the same trunk, normalised or not. The trunk sees
/// its own slice of the buffer ([`Local`]), so HILP runs its two φ networks side by side.
pub(crate) struct BNet {
    enc: Local<Encoder>,
    norm: Option<SqrtDNorm>,
}

pub(crate) struct BCache {
    enc: EncoderCache,
    norm: Option<NormCache>,
    /// [N, d]
    pub out: Vec<f32>,
}

impl BNet {
    pub(crate) fn from_burn<B: Backend>(b: &BackwardMap<B>, ix: &ParamIndex, d: usize) -> Self {
        Self::trunk(&b.enc, ix, Some(d))
    }

    /// A trunk, normalised to √d when `norm` gives d.
    pub(crate) fn trunk<B: Backend>(
        enc: &crate::nn::memory::Encoder<B>,
        ix: &ParamIndex,
        norm: Option<usize>,
    ) -> Self {
        BNet {
            enc: Local::of(&Encoder::from_burn(enc, ix)),
            norm: norm.map(|d| SqrtDNorm { d }),
        }
    }

    /// The range of the buffer this network's parameters fill.
    pub(crate) fn range(&self) -> &std::ops::Range<usize> {
        &self.enc.range
    }

    /// The memory's once-per-update power iteration (the transformer's) on B's weights `w`.
    pub(crate) fn power_step(&self, w: &mut [f32]) {
        self.enc.net.power_step(&mut w[self.enc.range.clone()]);
    }

    /// `win`: the goal windows' time indices and dropout.
    pub(crate) fn forward(&self, w: &[f32], goal: Vec<f32>, n: usize, win: PassOptions) -> BCache {
        // the trunk's output stays in its cache: the norm's and a final ReLU's backward passes read it
        let enc = self
            .enc
            .net
            .forward_in(self.enc.of_buf(w), goal, n, Keep::All, win);
        match &self.norm {
            Some(norm) => {
                let (out, c) = norm.forward(enc.out());
                BCache {
                    enc,
                    norm: Some(c),
                    out,
                }
            }
            None => BCache {
                out: enc.out().to_vec(),
                enc,
                norm: None,
            },
        }
    }

    /// Without dropout; `win` gives the goal windows' time indices.
    pub(crate) fn output(&self, w: &[f32], goal: Vec<f32>, n: usize, win: PassOptions) -> Vec<f32> {
        let out = self.enc.net.output_in(self.enc.of_buf(w), goal, n, win);
        match &self.norm {
            Some(norm) => norm.forward(&out).0,
            None => out,
        }
    }

    /// Parameter gradients into `g_own`, this network's slice of the buffer ([`BNet::range`]).
    pub(crate) fn backward_in(
        &self,
        w: &[f32],
        g_own: &mut [f32],
        c: &BCache,
        dy: &[f32],
        n: usize,
    ) {
        let dx = match (&self.norm, &c.norm) {
            (Some(norm), Some(nc)) => norm.backward(c.enc.out(), nc, dy),
            _ => dy.to_vec(),
        };
        self.enc.net.backward(
            self.enc.of_buf(w),
            Some(g_own),
            &c.enc,
            dx,
            n,
            InputGrad::None,
        );
    }
}

/// π(s, z) = tanh(head([pre_s(s), pre_sz(o, z)])); the two preprocessors run side by side, as F's.
pub(crate) struct ActorNet {
    s: Local<Encoder>,
    sz: Local<Mlp>,
    head: Mlp,
    p: usize,
}

pub(crate) struct ActorCache {
    s: EncoderCache,
    sz: MlpCache,
    head: MlpCache,
    /// μ = tanh(head output)
    pub mu: Vec<f32>,
}

impl ActorNet {
    pub(crate) fn from_burn<B: Backend>(a: &Actor<B>, ix: &ParamIndex, p: usize) -> Self {
        ActorNet {
            s: Local::of(&Encoder::from_burn(&a.s, ix)),
            sz: Local::of(&Mlp::from_burn(&a.sz, ix)),
            head: Mlp::from_burn(&a.head, ix),
            p,
        }
    }

    /// The memory's once-per-update power iteration (the transformer's) on the actor's weights `w`.
    pub(crate) fn power_step(&self, w: &mut [f32]) {
        self.s.net.power_step(&mut w[self.s.range.clone()]);
    }

    /// `win`: the actor windows' time indices and dropout.
    pub(crate) fn forward(
        &self,
        w: &[f32],
        pi: Vec<f32>,
        obs: &[f32],
        z: &[f32],
        n: usize,
        win: PassOptions,
    ) -> ActorCache {
        let (od, d) = (obs.len() / n, z.len() / n);
        let (s, sz) = rayon::join(
            || {
                self.s
                    .net
                    .forward_in(self.s.of_buf(w), pi, n, Keep::All, win)
            },
            || {
                self.sz
                    .net
                    .forward(self.sz.of_buf(w), cat(obs, od, z, d), n)
            },
        );
        let head = self
            .head
            .forward(w, cat(s.out(), self.p, &sz.out, self.p), n);
        let mu = head.out.iter().map(|&v| fast_tanh(v)).collect();
        ActorCache { s, sz, head, mu }
    }

    pub(crate) fn backward(&self, w: &[f32], g: &mut [f32], c: &ActorCache, dmu: &[f32], n: usize) {
        let p = self.p;
        let du: Vec<f32> = dmu
            .iter()
            .zip(&c.mu)
            .map(|(d, m)| d * (1.0 - m * m))
            .collect();
        let dh = self
            .head
            .backward(w, Some(&mut *g), &c.head, du, n, true)
            .unwrap();
        let (d_s, d_sz) = (cols(&dh, 2 * p, 0, p), cols(&dh, 2 * p, p, p));
        let (s, sz) = (&self.s, &self.sz);
        let (g_s, g_sz) = two_mut(g, &s.range, &sz.range);
        rayon::join(
            || {
                s.net
                    .backward(s.of_buf(w), Some(g_s), &c.s, d_s, n, InputGrad::None)
            },
            || {
                sz.net
                    .backward(sz.of_buf(w), Some(g_sz), &c.sz, d_sz, n, false)
            },
        );
    }
}

/// `clamp(μ + clamp(noise, ±c), ±(1 - 1e-6))` (algorithms §1.3; the gradient passes straight through the outer clamp).
pub(crate) fn smoothed(mu: &[f32], noise: &[f32], clip: f32) -> Vec<f32> {
    mu.iter()
        .zip(noise)
        .map(|(m, e)| (m + e.clamp(-clip, clip)).clamp(-1.0 + 1e-6, 1.0 - 1e-6))
        .collect()
}

/// The actor's update (algorithms §2.6) through an F (FB's F or HILP's ψ): `-mean_i min_k F_k(s'_i, a_i, z_i)·z_i` with
/// the smoothed action of the actor's forward pass `ac` at (s', z); the loss back-propagates through F to
/// the action only (F's weight gradients would be discarded), then through the actor, and Adam steps it.
pub(crate) struct ActorStep<'a> {
    pub f: &'a FNet,
    pub f_weights: &'a [f32],
    pub actor: &'a ActorNet,
    pub sa_dim: usize,
    pub act_dim: usize,
    pub clip: f32,
    /// What F's forward pass at the s' windows reads besides them: their time indices and its dropout seed
    /// (the transformer memory's; [`PassOptions::NONE`] for inputs without either).
    pub f_pass: PassOptions<'a>,
}

impl ActorStep<'_> {
    /// Returns the actor loss.
    #[allow(clippy::too_many_arguments)]
    pub fn update(
        &self,
        actor_p: &mut [f32],
        actor_g: &mut [f32],
        adam: &mut Adam,
        ac: &ActorCache,
        x: &StepInputs,
        z: &[f32],
        noise: &[f32],
    ) -> f32 {
        let (sd, ad) = (self.sa_dim, self.act_dim);
        let n = x.discount.len();
        let d = z.len() / n;
        let a = smoothed(&ac.mu, noise, self.clip);
        let fa = self.f.forward(
            self.f_weights,
            cat(&x.next_sa_prefix, sd - ad, &a, ad),
            &x.next_obs,
            z,
            n,
            Keep::NewestStep,
            self.f_pass,
        );
        // each row's loss reads the head with the smaller Q: its gradient -z/N reaches that head only
        let (mut rows1, mut d1, mut rows2, mut d2) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut q_sum = 0.0f64;
        for i in 0..n {
            let zi = &z[i * d..(i + 1) * d];
            let q = |f: &[f32]| -> f32 {
                f[i * d..(i + 1) * d]
                    .iter()
                    .zip(zi)
                    .map(|(a, b)| a * b)
                    .sum()
            };
            let (q1, q2) = (q(&fa.h1.out), q(&fa.h2.out));
            q_sum += q1.min(q2) as f64;
            let (rows, dst) = if q1 <= q2 {
                (&mut rows1, &mut d1)
            } else {
                (&mut rows2, &mut d2)
            };
            rows.push(i);
            dst.extend(zi.iter().map(|zv| -zv / n as f32));
        }
        let da = self
            .f
            .input_grad_split(
                self.f_weights,
                &fa,
                (&rows1, d1),
                (&rows2, d2),
                n,
                InputGrad::LastStep(ad),
            )
            .unwrap(); // [N, act]
        self.actor.backward(actor_p, actor_g, ac, &da, n);
        adam.step(actor_p, actor_g);
        (-q_sum / n as f64) as f32
    }
}
