//! FB's training step on the fused CPU engine (`--backend fused`): the same networks, losses, Adam and
//! Polyak update as [`FbAgent`] (algorithms §2, §3), written as loss maths over the layers of
//! `nn::fused`, with the backward pass spelled out.
//!
//! Every parameter of an optimiser lives in one buffer in Burn's visit order (F ∪ B, and the actor), with
//! the layers' offsets read off the Burn modules, so an engine converts losslessly to and from an `FbAgent`
//! (weights, targets and both Adam states): checkpoints, evaluation and resume go through the Burn agent,
//! and `tests/fused.rs` checks one step of each against the other. Two savings over a plain autodiff step:
//! the actor's forward pass at (s', z) serves both the target action and the actor loss (the actor is not
//! updated in between), and the actor loss back-propagates through F to the action without F's weight
//! gradients (they would be discarded).

use burn::module::AutodiffModule;
use burn::optim::Optimizer;
use burn::prelude::*;
use burn::tensor::backend::AutodiffBackend;

use super::nets::{Actor, BackwardMap, ForwardMap, Inputs};
use super::{FbAgent, FbConfig, FbInputs, FbMetrics, FbNets, FbNoise, at};
use crate::nn::adam;
use crate::nn::fused::burn_io::{adam_from_burn, adam_to_burn, buffer, parameters, scatter};
use crate::nn::fused::kernels::{add_into, cols, concat_rows as cat, fast_tanh, matmul};
use crate::nn::fused::layers::{
    Local, Mlp, MlpCache, NormCache, ParamIndex, SqrtDNorm, two_mut, two_mut_at,
};
use crate::nn::fused::memory::{
    Encoder, EncoderCache, InputGrad, Keep, PassOptions, dropout_stream,
};
use crate::nn::fused::optim::{Adam, polyak, polyak_except};
use crate::nn::memory::Power;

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
    fn from_burn<B: Backend>(b: &BackwardMap<B>, ix: &ParamIndex, d: usize) -> Self {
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

/// `clamp(μ + clamp(noise, ±c), ±(1 - 1e-6))` (§1.3; the gradient passes straight through the outer clamp).
pub(crate) fn smoothed(mu: &[f32], noise: &[f32], clip: f32) -> Vec<f32> {
    mu.iter()
        .zip(noise)
        .map(|(m, e)| (m + e.clamp(-clip, clip)).clamp(-1.0 + 1e-6, 1.0 - 1e-6))
        .collect()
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
    f: FNet,
    b: BNet,
    actor: ActorNet,
    /// Layouts of F ∪ B and of the actor.
    nets_ix: ParamIndex,
    actor_ix: ParamIndex,
    /// Length of F's part of `nets` (B follows).
    f_len: usize,
    nets: Vec<f32>,
    target: Vec<f32>,
    actor_p: Vec<f32>,
    nets_g: Vec<f32>,
    actor_g: Vec<f32>,
    nets_adam: Adam,
    actor_adam: Adam,
    /// The transformer's power iteration before every forward pass, each network's u and v its own
    /// (algorithms §5.8), rather than once per update.
    power_every_forward: bool,
    /// Dropout in the training passes off the graph too (the reference's train mode).
    train_mode_dropout: bool,
    /// `(offset, length)` in `nets` (and `target`) of the parameters without gradients (u and v).
    frozen: Vec<(usize, usize)>,
}

impl FusedFb {
    /// The engine holding exactly an agent's weights, targets and Adam states.
    pub fn from_agent<B: AutodiffBackend>(agent: &FbAgent<B>) -> Self {
        assert!(
            agent.model.actor.sz_mem.is_none(),
            "the fused engine has no (o, z) memory for the actor: refused when the agent is built"
        );
        let cfg = agent.cfg;
        let (p, d) = (cfg.archi.preprocessor_dim, cfg.archi.z_dim);
        let nets = agent.model.nets.valid();
        let actor = agent.model.actor.valid();
        let nets_ix = ParamIndex::of(&nets);
        let actor_ix = ParamIndex::of(&actor);
        let f_ix = ParamIndex::of(&nets.f);
        let mut target = buffer(&agent.f_target, &f_ix, "F target");
        target.extend(buffer(
            &agent.b_target,
            &ParamIndex::of(&nets.b),
            "B target",
        ));
        let settings = cfg.adam();
        let trainable = ParamIndex::of_trainable(&agent.model.nets);
        let frozen = trainable
            .params
            .iter()
            .filter(|(id, _, _)| trainable.frozen.contains(id))
            .map(|(_, offset, shape)| (*offset, shape.iter().product()))
            .collect();
        let tf = agent.model.inputs.transformer();
        FusedFb {
            cfg,
            power_every_forward: tf.is_some_and(|t| t.power == Power::EveryForward),
            train_mode_dropout: tf.is_some_and(|t| t.train_mode_dropout),
            frozen,
            inputs: agent.model.inputs,
            obs_dim: agent.obs_dim,
            act_dim: agent.act_dim,
            goal_dim: agent.goal_dim,
            f: FNet::from_burn(&nets.f, &nets_ix, p),
            b: BNet::from_burn(&nets.b, &nets_ix, d),
            actor: ActorNet::from_burn(&actor, &actor_ix, p),
            nets_g: vec![0.0; nets_ix.len],
            actor_g: vec![0.0; actor_ix.len],
            nets_adam: adam_from_burn::<B, FbNets<B>>(
                &agent.fb_optim.to_record(),
                &nets_ix,
                settings,
            ),
            actor_adam: adam_from_burn::<B, Actor<B>>(
                &agent.actor_optim.to_record(),
                &actor_ix,
                settings,
            ),
            nets: parameters(&nets),
            actor_p: parameters(&actor),
            f_len: f_ix.len,
            target,
            nets_ix,
            actor_ix,
        }
    }

    /// Writes the engine's weights, targets and Adam states into `agent` (same architecture).
    pub fn export_into<B: AutodiffBackend>(&self, agent: &mut FbAgent<B>) {
        let dev = agent.device.clone();
        // the same layout, with the receiving agent's parameter ids (which its Adam records are keyed by)
        let nets_ix = ParamIndex::of_trainable(&agent.model.nets);
        let actor_ix = ParamIndex::of_trainable(&agent.model.actor);
        assert_eq!(
            (nets_ix.len, actor_ix.len),
            (self.nets_ix.len, self.actor_ix.len),
            "another architecture"
        );
        agent.model.nets = scatter(agent.model.nets.clone(), &self.nets);
        agent.model.actor = scatter(agent.model.actor.clone(), &self.actor_p);
        agent.f_target = scatter(agent.f_target.clone(), &self.target[..self.f_len]);
        agent.b_target = scatter(agent.b_target.clone(), &self.target[self.f_len..]);
        let fb_optim = std::mem::replace(&mut agent.fb_optim, adam(&self.cfg.adam()));
        agent.fb_optim = fb_optim.load_record(adam_to_burn::<B, FbNets<B>>(
            &self.nets_adam,
            &nets_ix,
            &dev,
        ));
        let actor_optim = std::mem::replace(&mut agent.actor_optim, adam(&self.cfg.adam()));
        agent.actor_optim = actor_optim.load_record(adam_to_burn::<B, Actor<B>>(
            &self.actor_adam,
            &actor_ix,
            &dev,
        ));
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
        // the transformer memory's power iteration: before each network's every forward pass (the
        // reference), or once per update before the losses; the same schedule as Burn's step
        let every = self.power_every_forward;
        if !every {
            self.f.power_step(&mut self.nets);
            self.b.power_step(&mut self.nets);
            self.actor.power_step(&mut self.actor_p);
        }
        // time indices: s windows end at t, s' windows at t + 1; dropout in the training forward passes
        // (each with its own masks) when the update has a dropout seed, off the graph too in train mode
        let next_t = x.next_t();
        let (t, next_t) = (at(&x.t), at(&next_t));
        let drop = |stream: u64| noise.dropout_seed.map(|s| dropout_stream(s, stream));
        let train_mode = self.train_mode_dropout;
        let drop_off_graph = |stream: u64| drop(stream).filter(|_| train_mode);

        // z: the prior, with mixed rows replaced by B (online) of the permuted batch goals
        if every {
            self.b.power_step(&mut self.nets);
        }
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
            let t_goals: Option<Vec<usize>> =
                t.map(|t| rows.iter().map(|&i| t[noise.perm[i]]).collect());
            let win = PassOptions {
                t_last: t_goals.as_deref(),
                dropout: drop_off_graph(5),
            };
            let bz = self.b.output(&self.nets, goals, rows.len(), win);
            for (k, &i) in rows.iter().enumerate() {
                z[i * d..(i + 1) * d].copy_from_slice(&bz[k * d..(k + 1) * d]);
            }
        }

        // target M̄ = γ_i min_k F̄_k(s', a', z) B̄(g')ᵀ. The actor is not updated before its own loss, so its
        // forward pass at (s', z) serves both the target action and the actor loss (but with dropout, which
        // the loss's pass has and the target's has not in fbm's earlier mode, or with a power step between
        // the two).
        if every {
            self.actor.power_step(&mut self.actor_p);
            self.f.power_step(&mut self.target);
            self.b.power_step(&mut self.target);
        }
        let at_next = |dropout: Option<u64>| PassOptions {
            t_last: next_t,
            dropout,
        };
        let ac = self.actor.forward(
            &self.actor_p,
            x.next_pi.clone(),
            &x.next_obs,
            &z,
            n,
            at_next(drop_off_graph(6)),
        );
        let a_next = smoothed(&ac.mu, &noise.target_noise, clip);
        let next_sa = cat(&x.next_sa_prefix, sd - ad, &a_next, ad);
        // the target's values alone: its memory keeps no caches
        let (tf, tb) = rayon::join(
            || {
                self.f.forward(
                    &self.target,
                    next_sa,
                    &x.next_obs,
                    &z,
                    n,
                    Keep::Nothing,
                    at_next(drop_off_graph(7)),
                )
            },
            || {
                let win = at_next(drop_off_graph(8));
                self.b.output(&self.target, x.next_goal.clone(), n, win)
            },
        );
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
        if every {
            self.f.power_step(&mut self.nets);
            self.b.power_step(&mut self.nets);
        }
        let (fc, bc) = rayon::join(
            || {
                let win = PassOptions {
                    t_last: t,
                    dropout: drop(1),
                };
                self.f
                    .forward(&self.nets, x.sa.clone(), &x.obs, &z, n, Keep::All, win)
            },
            || {
                let win = PassOptions {
                    t_last: next_t,
                    dropout: drop(2),
                };
                self.b.forward(&self.nets, x.next_goal.clone(), n, win)
            },
        );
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
        // F's and B's backward passes side by side, into their own slices of the gradient buffer
        let (f, b, nets) = (&self.f, &self.b, &self.nets);
        let (g_f, g_b) = two_mut(&mut self.nets_g, f.range(), b.range());
        rayon::join(
            || f.backward(nets, Some(g_f), &fc, d1, d2, n, InputGrad::None),
            || b.backward_in(nets, g_b, &bc, &db, n),
        );
        self.nets_adam.step(&mut self.nets, &mut self.nets_g);

        // actor: -mean min_k F_k(s', a, z)·z with the updated F; gradients reach the actor only
        if every {
            self.actor.power_step(&mut self.actor_p);
            self.f.power_step(&mut self.nets);
        }
        let parts = ActorStep {
            f: &self.f,
            f_weights: &self.nets,
            actor: &self.actor,
            sa_dim: sd,
            act_dim: ad,
            clip,
            f_pass: PassOptions {
                t_last: next_t,
                dropout: drop(4),
            },
        };
        // a pass of its own when its masks or its power step make it differ from the target action's
        let ac_loss = (every || drop(3).is_some()).then(|| {
            let win = at_next(drop(3));
            self.actor
                .forward(&self.actor_p, x.next_pi.clone(), &x.next_obs, &z, n, win)
        });
        m.actor_loss = parts.update(
            &mut self.actor_p,
            &mut self.actor_g,
            &mut self.actor_adam,
            ac_loss.as_ref().unwrap_or(&ac),
            x,
            &z,
            &noise.actor_noise,
        );
        m.q = -m.actor_loss;

        if every {
            // u and v are each network's own buffers: the targets keep theirs
            polyak_except(&mut self.target, &self.nets, cfg.tau as f32, &self.frozen);
        } else {
            polyak(&mut self.target, &self.nets, cfg.tau as f32);
        }
        m
    }
}

/// The actor's update (§2.6) through an F (FB's F or HILP's ψ): `-mean_i min_k F_k(s'_i, a_i, z_i)·z_i` with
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
        x: &FbInputs,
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
