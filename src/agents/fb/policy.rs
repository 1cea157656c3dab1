//! FB's inference side (the [`ZeroShot`] of FB, the oracle, FB-stack and FB-M): z from labelled goals (or
//! B's windows ending there) through B; the rollouts act through the shared actor policy
//! ([`ActorPolicy`]).

use burn::prelude::Backend;

use super::FbModel;
use crate::agents::core::nets::Rows;
use crate::agents::core::policy::ActorPolicy;
use crate::agents::{Dims, LabelInput, Policy, ZeroShot};

/// FB's inference model on a backend.
pub struct FbZeroShot<B: Backend> {
    pub model: FbModel<B>,
    pub dims: Dims,
    pub device: B::Device,
}

impl<B: Backend> FbZeroShot<B> {
    /// Labelled states as B's input rows (`[K · width]`), with their time indices where B reads positions.
    fn label_rows<'a>(&self, labels: &'a [f32], t_last: &'a [usize]) -> Rows<'a> {
        let width = self.model.inputs.b_dim(self.dims.goal, self.dims.act);
        let t = self.model.nets.b.enc.reads_positions().then_some(t_last);
        Rows::new(labels, width).at(t)
    }
}

impl<B: Backend> ZeroShot for FbZeroShot<B> {
    fn z_dim(&self) -> usize {
        self.model.z_dim
    }

    fn label_input(&self) -> LabelInput {
        self.model.inputs.label_input()
    }

    fn infer_z(&self, labels: &[f32], t_last: &[usize], rewards: &[f32]) -> Vec<f32> {
        self.model
            .infer_z(self.label_rows(labels, t_last), rewards, &self.device)
    }

    fn infer_goal_z(&self, label: &[f32], t_last: usize) -> Vec<f32> {
        let width = self.model.inputs.b_dim(self.dims.goal, self.dims.act);
        assert_eq!(label.len(), width, "one goal");
        let t = [t_last];
        let t = self.model.nets.b.enc.reads_positions().then_some(&t[..]);
        let b = self
            .model
            .backward(Rows::new(label, width).at(t), &self.device);
        self.model.project_z(&b, &self.device)
    }

    fn task_vector(&self, labels: &[f32], t_last: &[usize], rewards: &[f32]) -> Option<Vec<f32>> {
        Some(
            self.model
                .task_vector(self.label_rows(labels, t_last), rewards, &self.device),
        )
    }

    fn critic(&self, obs: &[f32], actions: &[f32], z: &[f32], w: &[f32]) -> Option<Vec<f32>> {
        if self.model.inputs.f_steps().is_some() {
            return None;
        }
        let (od, ad, d) = (self.dims.obs, self.dims.act, self.model.z_dim);
        let n = obs.len() / od;
        assert_eq!(actions.len(), n * ad, "one action per observation");
        assert_eq!((z.len(), w.len()), (d, d), "one z and one w");
        let zs: Vec<f32> = (0..n).flat_map(|_| z.iter().copied()).collect();
        let ws: Vec<f32> = (0..n).flat_map(|_| w.iter().copied()).collect();
        let (q1, q2) = self
            .model
            .q_values(obs, od, actions, ad, &zs, &ws, &self.device);
        Some(q1.iter().zip(&q2).map(|(a, b)| a.min(*b)).collect())
    }

    fn policy(&self, z: Vec<f32>) -> Box<dyn Policy + '_> {
        let m = &self.model;
        Box::new(ActorPolicy::new(
            &m.actor,
            m.inputs,
            m.z_dim,
            self.dims,
            &self.device,
            z,
        ))
    }
}
