//! FB's inference side (the [`ZeroShot`] and [`Policy`] of FB, the oracle and FB-stack): z from labelled
//! goals through B, and μ(o, z) (FB-stack: μ of a sliding window of the most recent pairs, padded like the
//! training windows).

use burn::prelude::Backend;

use super::FbModel;
use super::nets::{Inputs, StackConfig};
use crate::agents::{Dims, LabelInput, Policy, ZeroShot};
use crate::data::sampler::{Padding, stack_pairs};

/// FB-stack's actor input during rollouts (algorithms §3, §5.7 with a sliding window): per episode the last
/// L observations and the L actions before each, padded at the start the way training padded its windows
/// (zeros, or copies of `o_0`; actions before the first are zeros).
pub struct ActorWindows {
    pub cfg: StackConfig,
    od: usize,
    ad: usize,
    /// `[n, L, obs]` and `[n, L, act]`, oldest first.
    obs: Vec<f32>,
    act: Vec<f32>,
}

impl ActorWindows {
    pub fn new(cfg: StackConfig, first_obs: &[f32], od: usize, ad: usize) -> Self {
        let (n, l) = (first_obs.len() / od, cfg.l);
        let mut obs = Vec::with_capacity(n * l * od);
        for o in first_obs.chunks_exact(od) {
            for _ in 0..l - 1 {
                match cfg.padding {
                    Padding::Zeros => obs.extend(std::iter::repeat_n(0.0, od)),
                    Padding::RepeatFirst => obs.extend_from_slice(o),
                }
            }
            obs.extend_from_slice(o);
        }
        ActorWindows {
            cfg,
            od,
            ad,
            obs,
            act: vec![0.0; n * l * ad],
        }
    }

    /// `[n, L·(obs + act)]`: the staggered pairs `(o_k, a_{k-1})` ending at the current observation.
    pub fn input(&self) -> Vec<f32> {
        let n = self.act.len() / (self.cfg.l * self.ad);
        stack_pairs(&self.obs, &self.act, n, self.cfg.l, self.od, self.ad)
    }

    /// After taking `actions` and observing `obs`.
    pub fn push(&mut self, actions: &[f32], obs: &[f32]) {
        let l = self.cfg.l;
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

/// FB's inference model on a backend.
pub struct FbZeroShot<B: Backend> {
    pub model: FbModel<B>,
    pub dims: Dims,
    pub device: B::Device,
}

impl<B: Backend> ZeroShot for FbZeroShot<B> {
    fn z_dim(&self) -> usize {
        self.model.z_dim
    }

    fn label_input(&self) -> LabelInput {
        match self.model.inputs {
            Inputs::Flat => LabelInput::State,
            Inputs::Stack(s) => LabelInput::Windows {
                l_b: s.l_b,
                padding: s.padding,
            },
        }
    }

    fn infer_z(&self, labels: &[f32], rewards: &[f32]) -> Vec<f32> {
        let width = self.model.inputs.b_dim(self.dims.goal, self.dims.act);
        self.model.infer_z(labels, width, rewards, &self.device)
    }

    fn policy(&self, z: Vec<f32>) -> Box<dyn Policy + '_> {
        Box::new(FbPolicy {
            zs: self,
            z,
            windows: None,
            last_actions: Vec::new(),
        })
    }
}

/// μ(o_t, z) per episode; FB-stack keeps each episode's sliding window.
struct FbPolicy<'a, B: Backend> {
    zs: &'a FbZeroShot<B>,
    z: Vec<f32>,
    windows: Option<ActorWindows>,
    last_actions: Vec<f32>,
}

impl<B: Backend> Policy for FbPolicy<'_, B> {
    fn reset(&mut self) {
        self.windows = None;
        self.last_actions.clear();
    }

    fn act(&mut self, obs: &[f32]) -> Vec<f32> {
        let (m, dev) = (&self.zs.model, &self.zs.device);
        let (od, ad) = (self.zs.dims.obs, self.zs.dims.act);
        match m.inputs {
            Inputs::Flat => m.act(obs, od, &self.z, dev),
            Inputs::Stack(s) => {
                match &mut self.windows {
                    None => self.windows = Some(ActorWindows::new(s, obs, od, ad)),
                    Some(w) => w.push(&self.last_actions, obs),
                }
                let w = self.windows.as_ref().expect("set above");
                let a = m.act_windows(&w.input(), s.l * (od + ad), obs, od, &self.z, dev);
                self.last_actions.clone_from(&a);
                a
            }
        }
    }
}
