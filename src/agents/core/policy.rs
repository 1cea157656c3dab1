//! The actor's evaluation policy, shared by every actor-critic method (FB, the oracle, FB-stack, FB-M, HILP,
//! HILP-M): μ(o, z) per episode (FB-stack: μ of a sliding window of the most recent pairs, padded like the
//! training windows; FB-M: the actor's memory stepped one `(o_t, a_{t-1})` at a time with its state
//! carried over the episode, or the sliding window).

use burn::prelude::{Backend, Tensor};

use super::nets::{Actor, Inputs, MemoryEval};
use crate::agents::{Dims, Policy};
use crate::data::sampler::{Padding, stack_pairs};
use crate::nn::fused::kernels::concat_rows;
use crate::nn::memory::Windows;
use crate::nn::{tensor2, to_vec};

/// The actor's sliding window during rollouts (algorithms §3, §5.7 with a sliding window): per episode the
/// last L observations and the L actions before each, padded at the start the way training padded its
/// windows (zeros, or copies of `o_0`; actions before the first are zeros).
pub struct ActorWindows {
    pub l: usize,
    pub padding: Padding,
    od: usize,
    ad: usize,
    /// `[n, L, obs]` and `[n, L, act]`, oldest first.
    obs: Vec<f32>,
    act: Vec<f32>,
    /// The time index of the newest observation (the env step since reset).
    pub t: usize,
}

impl ActorWindows {
    pub fn new(l: usize, padding: Padding, first_obs: &[f32], od: usize, ad: usize) -> Self {
        let n = first_obs.len() / od;
        let mut obs = Vec::with_capacity(n * l * od);
        for o in first_obs.chunks_exact(od) {
            for _ in 0..l - 1 {
                match padding {
                    Padding::Zeros => obs.extend(std::iter::repeat_n(0.0, od)),
                    Padding::RepeatFirst => obs.extend_from_slice(o),
                }
            }
            obs.extend_from_slice(o);
        }
        ActorWindows {
            l,
            padding,
            od,
            ad,
            obs,
            act: vec![0.0; n * l * ad],
            t: 0,
        }
    }

    /// `[n, L·(obs + act)]`: the staggered pairs `(o_k, a_{k-1})` ending at the current observation.
    pub fn input(&self) -> Vec<f32> {
        let n = self.act.len() / (self.l * self.ad);
        stack_pairs(&self.obs, &self.act, n, self.l, self.od, self.ad)
    }

    /// After taking `actions` and observing `obs`.
    pub fn push(&mut self, actions: &[f32], obs: &[f32]) {
        let l = self.l;
        self.t += 1;
        for (w, o) in self
            .obs
            .chunks_exact_mut(l * self.od)
            .zip(obs.chunks_exact(self.od))
        {
            w.rotate_left(self.od);
            w[(l - 1) * self.od..].copy_from_slice(o);
        }
        for (w, a) in self
            .act
            .chunks_exact_mut(l * self.ad)
            .zip(actions.chunks_exact(self.ad))
        {
            w.rotate_left(self.ad);
            w[(l - 1) * self.ad..].copy_from_slice(a);
        }
    }
}

/// μ(o_t, z) of an actor per episode (FB's, or HILP's, which is the same network); FB-stack and FB-M
/// (sliding window) keep each episode's window, FB-M (carried) its memory's state.
pub struct ActorPolicy<'a, B: Backend> {
    actor: &'a Actor<B>,
    inputs: Inputs,
    z_dim: usize,
    dims: Dims,
    device: &'a B::Device,
    z: Vec<f32>,
    /// `z` on the device `[n, d]`, uploaded at the first step (it is the same for the whole episode).
    z_rows: Option<Tensor<B, 2>>,
    windows: Option<ActorWindows>,
    /// The actor memory's state `[n, H]` after the last step.
    state: Option<Tensor<B, 2>>,
    /// The state of the actor's (o, z) memory (`agent.memory.actor_obs_z`) after the last step.
    state_sz: Option<Tensor<B, 2>>,
    last_actions: Vec<f32>,
}

impl<'a, B: Backend> ActorPolicy<'a, B> {
    /// A policy for `z.len() / z_dim` episodes in lockstep.
    pub fn new(
        actor: &'a Actor<B>,
        inputs: Inputs,
        z_dim: usize,
        dims: Dims,
        device: &'a B::Device,
        z: Vec<f32>,
    ) -> Self {
        ActorPolicy {
            actor,
            inputs,
            z_dim,
            dims,
            device,
            z,
            z_rows: None,
            windows: None,
            state: None,
            state_sz: None,
            last_actions: Vec::new(),
        }
    }

    /// The episodes' z on the device `[n, d]`: uploaded once, at the first step.
    fn z_rows(&mut self, n: usize) -> Tensor<B, 2> {
        let (z, d, dev) = (&self.z, self.z_dim, self.device);
        match &self.z_rows {
            Some(rows) if rows.dims()[0] == n => rows.clone(),
            _ => {
                let rows = tensor2::<B>(z, n, d, dev);
                self.z_rows = Some(rows.clone());
                rows
            }
        }
    }

    /// μ(pi, o, z) for a batch of episodes, whose windows' newest steps are at time `t` (the episodes run
    /// in lockstep); `pi` is `None` where the actor's input is the observation itself (one upload).
    fn mean(&mut self, pi: Option<(&[f32], usize)>, obs: &[f32], t: usize) -> Vec<f32> {
        let (od, dev) = (self.dims.obs, self.device);
        let n = obs.len() / od;
        let t_last = self.actor.s.reads_positions().then(|| vec![t; n]);
        let obs_rows = tensor2::<B>(obs, n, od, dev);
        let pi_rows = match pi {
            Some((pi, pi_dim)) => tensor2::<B>(pi, n, pi_dim, dev),
            None => obs_rows.clone(),
        };
        let z = self.z_rows(n);
        to_vec(
            self.actor
                .mean(Windows::at(pi_rows, t_last.as_deref()), obs_rows, z),
        )
    }

    /// One step of the actor's memory on `(o_t, a_{t-1})`, `a_{-1} = 0`, then μ.
    fn act_carried(&mut self, obs: &[f32]) -> Vec<f32> {
        let (actor, dev) = (self.actor, self.device);
        let (od, ad) = (self.dims.obs, self.dims.act);
        let n = obs.len() / od;
        let z = self.z_rows(n);
        let state = match self.state.take() {
            Some(h) => h,
            None => {
                self.last_actions = vec![0.0; n * ad];
                actor.s.start(n, dev).expect("a recurrent encoder")
            }
        };
        let x_t = concat_rows(obs, od, &self.last_actions, ad);
        let e_sz = match &actor.sz_mem {
            Some(enc) => {
                let state_sz = match self.state_sz.take() {
                    Some(h) => h,
                    None => enc.start(n, dev).expect("a recurrent encoder"),
                };
                let xz_t = concat_rows(&x_t, od + ad, &self.z, self.z_dim); // (o_t, a_{t-1}, z)
                let (state_sz, e_sz) =
                    enc.step(tensor2(&xz_t, n, od + ad + self.z_dim, dev), state_sz);
                self.state_sz = Some(state_sz);
                e_sz
            }
            None => actor.e_sz(tensor2(obs, n, od, dev), z),
        };
        let (state, e_s) = actor.s.step(tensor2(&x_t, n, od + ad, dev), state);
        self.state = Some(state);
        let a = to_vec(actor.mean_from(e_s, e_sz));
        self.last_actions.clone_from(&a);
        a
    }

    /// μ of the sliding window of the last `l` staggered pairs.
    fn act_window(&mut self, obs: &[f32], l: usize, padding: Padding) -> Vec<f32> {
        let (od, ad) = (self.dims.obs, self.dims.act);
        match &mut self.windows {
            None => self.windows = Some(ActorWindows::new(l, padding, obs, od, ad)),
            Some(w) => w.push(&self.last_actions, obs),
        }
        let w = self.windows.as_ref().expect("set above");
        let (input, t) = (w.input(), w.t);
        let a = self.mean(Some((&input, l * (od + ad))), obs, t);
        self.last_actions.clone_from(&a);
        a
    }
}

impl<B: Backend> Policy for ActorPolicy<'_, B> {
    fn reset(&mut self) {
        self.windows = None;
        self.state = None;
        self.state_sz = None;
        self.last_actions.clear();
    }

    fn act(&mut self, obs: &[f32]) -> Vec<f32> {
        let inputs = self.inputs;
        let (Some(l), Some(w)) = (inputs.f_steps(), inputs.window()) else {
            return self.mean(None, obs, 0);
        };
        match inputs {
            Inputs::Memory(mem) if mem.eval == MemoryEval::Carried && self.actor.s.recurrent() => {
                self.act_carried(obs)
            }
            _ => self.act_window(obs, l, w.padding),
        }
    }
}
