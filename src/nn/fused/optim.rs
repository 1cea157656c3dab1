//! Optimisation over flat parameter buffers: Adam (as Burn's and PyTorch's, with the element-wise gradient
//! clamp) and Polyak averaging of target networks.

use rayon::prelude::*;

use crate::nn::AdamSettings;

const CHUNK: usize = 1 << 16;

/// Adam's state over one buffer.
#[derive(Clone, Debug)]
pub struct Adam {
    pub settings: AdamSettings,
    pub m: Vec<f32>,
    pub v: Vec<f32>,
    /// Steps taken.
    pub t: usize,
}

impl Adam {
    pub fn new(len: usize, settings: AdamSettings) -> Self {
        Adam {
            settings,
            m: vec![0.0; len],
            v: vec![0.0; len],
            t: 0,
        }
    }

    /// One step on `p` with gradient `g` (clamped element-wise to ±grad_clip first), which is zeroed for
    /// the next accumulation. Bias corrections are folded the way Burn folds them.
    pub fn step(&mut self, p: &mut [f32], g: &mut [f32]) {
        let s = self.settings;
        let (b1, b2, eps, lr) = (s.beta_1, s.beta_2, s.epsilon, s.lr as f32);
        assert!(
            p.len() == self.m.len() && g.len() == p.len(),
            "Adam buffer sizes"
        );
        self.t += 1;
        let t = self.t as i32;
        let bc2 = (1.0 - b2.powi(t)).sqrt();
        let factor = bc2 / (1.0 - b1.powi(t));
        let clip = s.grad_clip.unwrap_or(f32::INFINITY);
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

/// `target ← τ online + (1 - τ) target`, element-wise.
pub fn polyak(target: &mut [f32], online: &[f32], tau: f32) {
    assert_eq!(
        target.len(),
        online.len(),
        "target and online buffers differ"
    );
    target
        .par_chunks_mut(CHUNK)
        .zip(online.par_chunks(CHUNK))
        .for_each(|(t, o)| {
            t.iter_mut()
                .zip(o)
                .for_each(|(t, o)| *t = *t * (1.0 - tau) + o * tau);
        });
}

/// [`polyak`] but for the spans `(offset, length)` of `keep`, which keep the target's values (parameters
/// that are each network's own buffers: the transformer's power-iteration vectors).
pub fn polyak_except(target: &mut [f32], online: &[f32], tau: f32, keep: &[(usize, usize)]) {
    let kept: Vec<Vec<f32>> = keep
        .iter()
        .map(|&(o, l)| target[o..o + l].to_vec())
        .collect();
    polyak(target, online, tau);
    for (&(o, l), v) in keep.iter().zip(kept) {
        target[o..o + l].copy_from_slice(&v);
    }
}
