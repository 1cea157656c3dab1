//! Zero-shot evaluation (algorithms §2.8): per task, z inferred from K labelled dataset states (rewards
//! relabelled from physics under the evaluation dynamics), then rollouts with the occlusion applied online,
//! all episodes of all tasks stepped in lockstep so that one actor forward serves them all.

use burn::prelude::Backend;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rayon::prelude::*;

use crate::agents::fb::FbModel;
use crate::agents::nets::{Inputs, StackConfig};
use crate::data::sampler::{
    Padding, gather_goal_windows, plan_transitions, relabel_rows, stack_pairs,
};
use crate::data::views::Views;
use crate::data::{DataError, Dataset};
use crate::env::{Dynamics, EPISODE_STEPS, Env, EnvError, Environment, Occluded, Occlusion, Task};

/// One evaluation episode's return.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeReturn {
    pub task: Task,
    pub episode: usize,
    pub ret: f64,
}

/// What an evaluation needs besides the model.
pub struct EvalSpec<'a> {
    pub dataset: &'a Dataset,
    pub views: &'a Views,
    pub tasks: &'a [Task],
    pub episodes: usize,
    pub labels: usize,
    /// Occlusion of the actor's observations during rollouts.
    pub occlusion: Occlusion,
    pub dynamics: Dynamics,
    /// Seeds the label sample, resets and occlusion streams.
    pub seed: u64,
}

/// z for one task from K labelled states: B of their B-view observations (FB-stack: B's windows ending
/// there, built like the training `next_goal` windows, algorithms §5.6), weighted by their rewards.
pub fn infer_task_z<B: Backend>(
    model: &FbModel<B>,
    spec: &EvalSpec,
    task: Task,
    device: &B::Device,
) -> Result<Vec<f32>, DataError> {
    let ds = spec.dataset;
    let mut rng = StdRng::seed_from_u64(spec.seed ^ 0x5EED_0000 ^ task.index as u64);
    // a window ending at o_j pairs it with a_j, which exists for j ≤ T - 1
    let margin = usize::from(model.inputs != Inputs::Flat);
    let plan = plan_transitions(ds, spec.labels, margin, &mut rng);
    // the labelled states s' = o_j: their B-view observations (B sees them) and their relabelled rewards
    let rows: Vec<usize> = plan
        .iter()
        .map(|p| ds.episode_starts[p.episode] + p.j)
        .collect();
    let (od, ad, b) = (ds.meta.obs_dim, ds.meta.act_dim, spec.views.b.obs(ds));
    let rewards = relabel_rows(ds, task, spec.dynamics, &rows)?;
    match model.inputs {
        Inputs::Flat => {
            let goals: Vec<f32> = rows
                .iter()
                .flat_map(|&r| b[r * od..(r + 1) * od].iter().copied())
                .collect();
            Ok(model.infer_z(&goals, od, &rewards, device))
        }
        Inputs::Stack(s) => {
            let (g, a) = gather_goal_windows(ds, spec.views, s.l_b, s.padding, &plan);
            let goals = stack_pairs(&g, &a, plan.len(), s.l_b, od, ad); // [K, L_B·(obs + act)]
            Ok(model.infer_z(&goals, s.l_b * (od + ad), &rewards, device))
        }
    }
}

/// FB-stack's actor input during rollouts (algorithms §3, §5.7 with a sliding window): per episode the last
/// L observations and the L actions before each, padded at the start the way training padded its windows
/// (zeros, or copies of `o_0`; actions before the first are zeros).
pub struct ActorWindows {
    cfg: StackConfig,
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

/// Runs `episodes` rollouts of every task with μ(o_t, z_task) (FB-stack: μ of the sliding window); returns
/// every episode's return.
pub fn evaluate<B: Backend>(
    model: &FbModel<B>,
    spec: &EvalSpec,
    device: &B::Device,
) -> Result<Vec<EpisodeReturn>, DataError> {
    let (od, ad) = (spec.dataset.meta.obs_dim, spec.dataset.meta.act_dim);
    let zs: Vec<Vec<f32>> = spec
        .tasks
        .iter()
        .map(|&t| infer_task_z(model, spec, t, device))
        .collect::<Result<_, _>>()?;
    // one env per (task, episode), each with its own reset and occlusion seeds
    let mut envs: Vec<(usize, usize, Occluded<Env>)> = Vec::new();
    for (ti, &task) in spec.tasks.iter().enumerate() {
        for e in 0..spec.episodes {
            let (reset_seed, occ_seed, _) =
                crate::rollout::episode_seeds(spec.seed ^ (ti as u64 + 1) << 32, e);
            envs.push((
                ti,
                e,
                Occluded::new(
                    Env::new(task, reset_seed, spec.dynamics)?,
                    spec.occlusion,
                    occ_seed,
                ),
            ));
        }
    }
    let n = envs.len();
    let mut obs = vec![0.0f32; n * od];
    let z: Vec<f32> = envs
        .iter()
        .flat_map(|(ti, _, _)| zs[*ti].iter().copied())
        .collect();
    envs.par_iter_mut()
        .zip(obs.par_chunks_mut(od))
        .try_for_each(|((_, _, env), o)| env.reset(o))?;
    let mut windows = match model.inputs {
        Inputs::Flat => None,
        Inputs::Stack(s) => Some(ActorWindows::new(s, &obs, od, ad)),
    };
    let mut returns = vec![0.0f64; n];
    for _ in 0..EPISODE_STEPS {
        let actions = match &windows {
            None => model.act(&obs, od, &z, device), // [n · act]
            Some(w) => model.act_windows(&w.input(), w.cfg.l * (od + ad), &obs, od, &z, device),
        };
        envs.par_iter_mut()
            .zip(obs.par_chunks_mut(od))
            .zip(actions.par_chunks(ad))
            .zip(returns.par_iter_mut())
            .try_for_each(|((((_, _, env), o), a), ret)| -> Result<(), EnvError> {
                let info = env.step(a, o)?;
                *ret += info.reward;
                Ok(())
            })?;
        if let Some(w) = &mut windows {
            w.push(&actions, &obs);
        }
    }
    Ok(envs
        .iter()
        .zip(returns)
        .map(|((ti, e, _), ret)| EpisodeReturn {
            task: spec.tasks[*ti],
            episode: *e,
            ret,
        })
        .collect())
}
