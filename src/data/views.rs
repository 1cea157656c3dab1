//! The observation views a partially observed agent trains on, made once at load (algorithms §6): the F/π
//! view and the B view each get their own occlusion and independent draws; the true view stays in the dataset
//! for the MDP oracle.

use rand::SeedableRng;
use rand::rngs::StdRng;
use rayon::prelude::*;

use super::Dataset;
use crate::env::Occlusion;

/// One occluded copy of the observations (or the true ones, without a copy, when the occlusion is `none`).
#[derive(Clone, Debug)]
pub struct View {
    pub occlusion: Occlusion,
    data: Option<Vec<f32>>,
}

impl View {
    /// Applies `occlusion` to every row, each episode with its own stream derived from `(seed, episode)`, so
    /// the result does not depend on the thread count.
    pub fn new(ds: &Dataset, occlusion: Occlusion, seed: u64) -> View {
        if occlusion == Occlusion::None {
            return View {
                occlusion,
                data: None,
            };
        }
        let od = ds.meta.obs_dim;
        let mut data = ds.obs.clone();
        let mut chunks: Vec<(usize, &mut [f32])> = Vec::with_capacity(ds.episodes());
        let mut rest = data.as_mut_slice();
        for e in 0..ds.episodes() {
            let (head, tail) = rest.split_at_mut(ds.episode(e).len() * od);
            chunks.push((e, head));
            rest = tail;
        }
        let domain = ds.meta.domain;
        chunks.into_par_iter().for_each(|(e, rows)| {
            let mut rng =
                StdRng::seed_from_u64(seed ^ (e as u64 + 1).wrapping_mul(0xD6E8_FEB8_6659_FD93));
            for row in rows.chunks_exact_mut(od) {
                occlusion.apply(row, domain, &mut rng);
            }
        });
        View {
            occlusion,
            data: Some(data),
        }
    }
    /// `[rows, obs_dim]`.
    pub fn obs<'a>(&'a self, ds: &'a Dataset) -> &'a [f32] {
        self.data.as_deref().unwrap_or(&ds.obs)
    }
}

/// The two views of the paper's experiments: F and π see `f`, B sees `b`.
#[derive(Clone, Debug)]
pub struct Views {
    pub f: View,
    pub b: View,
}

impl Views {
    /// Independent draws for the two views (seeds derived from `seed`).
    pub fn new(ds: &Dataset, f: Occlusion, b: Occlusion, seed: u64) -> Views {
        Views {
            f: View::new(ds, f, seed.wrapping_mul(2).wrapping_add(1)),
            b: View::new(ds, b, seed.wrapping_mul(2).wrapping_add(2)),
        }
    }
    /// Both views the true observations (the MDP oracle).
    pub fn truth() -> Views {
        Views {
            f: View {
                occlusion: Occlusion::None,
                data: None,
            },
            b: View {
                occlusion: Occlusion::None,
                data: None,
            },
        }
    }
}
