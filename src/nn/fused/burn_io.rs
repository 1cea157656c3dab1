//! Lossless conversion between flat buffers and Burn: module parameters (in visit order, ids kept) and
//! Adam's per-parameter records.

use burn::module::{AutodiffModule, Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::adaptor::OptimizerAdaptor;
use burn::optim::record::AdaptorRecord;
use burn::optim::{Adam as BurnAdam, AdamState, Optimizer};
use burn::prelude::*;
use burn::tensor::TensorData;
use burn::tensor::backend::AutodiffBackend;

use super::layers::ParamIndex;
use super::optim::Adam;
use crate::nn::AdamSettings;

/// Burn's Adam record of a module `M`: one state per parameter id.
pub type AdamRecord<M, B> = <OptimizerAdaptor<BurnAdam, M, B> as Optimizer<M, B>>::Record;

struct Gather(Vec<f32>);
impl<B: Backend> ModuleVisitor<B> for Gather {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        self.0.extend(crate::nn::to_vec(param.val()));
    }
}

/// Every float parameter of a module, flattened in Burn's visit order.
pub fn parameters<B: Backend, M: Module<B>>(m: &M) -> Vec<f32> {
    let mut g = Gather(Vec::new());
    m.visit(&mut g);
    g.0
}

/// A module's parameters as a buffer of the layout `ix` (a module of the same architecture: targets are
/// copies of the online networks, with other parameter ids).
pub fn buffer<B: Backend, M: Module<B>>(m: &M, ix: &ParamIndex, what: &str) -> Vec<f32> {
    let other = ParamIndex::of(m);
    assert_eq!(
        other.params.len(),
        ix.params.len(),
        "{what}: parameter count differs from the fused layout"
    );
    for ((_, _, a), (_, _, b)) in other.params.iter().zip(&ix.params) {
        assert_eq!(
            a, b,
            "{what}: parameter shape differs from the fused layout"
        );
    }
    parameters(m)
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

pub fn scatter<B: Backend, M: Module<B>>(m: M, src: &[f32]) -> M {
    let mut s = Scatter { src, at: 0 };
    let out = m.map(&mut s);
    assert_eq!(s.at, src.len(), "module and buffer differ");
    out
}

/// Burn's Adam states (per parameter id of `ix`) as one buffer's; a parameter without a state has m = v = 0.
pub fn adam_from_burn<B: AutodiffBackend, M: AutodiffModule<B>>(
    rec: &AdamRecord<M, B>,
    ix: &ParamIndex,
    settings: AdamSettings,
) -> Adam {
    let mut a = Adam::new(ix.len, settings);
    let mut times = Vec::new();
    for (id, at, shape) in &ix.params {
        let Some(r) = rec.get(id) else { continue };
        let (t, m1, m2) = match shape.len() {
            1 => {
                let s: AdamState<B::InnerBackend, 1> = r.clone().into_state();
                let m = s.momentum;
                (
                    m.time,
                    crate::nn::to_vec(m.moment_1),
                    crate::nn::to_vec(m.moment_2),
                )
            }
            2 => {
                let s: AdamState<B::InnerBackend, 2> = r.clone().into_state();
                let m = s.momentum;
                (
                    m.time,
                    crate::nn::to_vec(m.moment_1),
                    crate::nn::to_vec(m.moment_2),
                )
            }
            _ => unreachable!("the fused layers have rank-1 and rank-2 parameters only"),
        };
        a.m[*at..*at + m1.len()].copy_from_slice(&m1);
        a.v[*at..*at + m2.len()].copy_from_slice(&m2);
        times.push(t);
    }
    times.dedup();
    assert!(
        times.len() <= 1,
        "Adam states at different steps cannot be fused"
    );
    a.t = times.first().copied().unwrap_or(0);
    a
}

/// The buffer's Adam state as Burn's record for the parameters of `ix` (but its frozen ones).
pub fn adam_to_burn<B: AutodiffBackend, M: AutodiffModule<B>>(
    a: &Adam,
    ix: &ParamIndex,
    dev: &B::Device,
) -> AdamRecord<M, B> {
    let mut rec = AdamRecord::<M, B>::default();
    if a.t == 0 {
        return rec;
    }
    for (id, at, shape) in &ix.params {
        if ix.frozen.contains(id) {
            // no gradient, so no optimiser state (Burn's Adam never steps it)
            continue;
        }
        let n: usize = shape.iter().product();
        let (m1, m2) = (a.m[*at..*at + n].to_vec(), a.v[*at..*at + n].to_vec());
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
