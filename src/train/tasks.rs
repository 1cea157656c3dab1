//! What runs on a loaded checkpoint, apart from training: `fbm eval` (fresh labels and rollouts of the
//! zero-shot model alone) and `fbm prompt` (a z from a task, a reward file, a goal or at random, rolled out).

use std::path::PathBuf;

use anyhow::Result;
use burn::tensor::backend::AutodiffBackend;
use rand::SeedableRng;
use rand::rngs::StdRng;

use super::checkpoint;
use super::config::TrainConfig;
use super::eval::{self, EpisodeReturn, EvalSpec};
use crate::backend::{BackendTask, dispatch};
use crate::data::Dataset;
use crate::data::views::Views;

/// `fbm eval`: the model alone, fresh labels and rollouts.
pub struct EvalTask<'a> {
    pub checkpoint: PathBuf,
    pub dataset: &'a Dataset,
    pub views: &'a Views,
    pub cfg: &'a TrainConfig,
    pub tasks: Vec<crate::env::Task>,
    pub episodes: usize,
    pub labels: usize,
    pub occlusion: crate::env::Occlusion,
    pub dynamics: crate::env::Dynamics,
    pub seed: u64,
}

impl BackendTask for EvalTask<'_> {
    type Output = Result<Vec<EpisodeReturn>>;
    fn run<B: AutodiffBackend>(self, device: B::Device) -> Result<Vec<EpisodeReturn>> {
        let (model, _, _) =
            checkpoint::load_zero_shot::<B::InnerBackend>(&self.checkpoint, &device)?;
        let spec = EvalSpec {
            dataset: self.dataset,
            views: self.views,
            tasks: &self.tasks,
            episodes: self.episodes,
            labels: self.labels,
            occlusion: self.occlusion,
            dynamics: self.dynamics,
            seed: self.seed,
        };
        Ok(eval::evaluate(model.as_ref(), &spec)?)
    }
}

/// Where a prompt's z comes from.
pub enum PromptSource<'a> {
    /// Task inference for the prompt's task, as evaluation infers it.
    Task,
    /// Labelled dataset rows with a user's rewards (read from `path`).
    Rows {
        path: PathBuf,
        rows: Vec<usize>,
        rewards: Vec<f32>,
    },
    /// Physics states (`[n · state_dim]`) with a user's rewards (read from `path`).
    States {
        path: PathBuf,
        physics: Vec<f64>,
        rewards: Vec<f32>,
    },
    /// A stored z (read from `path`).
    Z { path: PathBuf, z: Vec<f32> },
    /// Goal inference for the state at `row` of `dataset` (its views under the run's occlusions).
    GoalRow {
        what: String,
        dataset: &'a Dataset,
        views: &'a Views,
        row: usize,
    },
    /// Goal inference for a physics state (`qpos | qvel | act`, read from `what`).
    GoalState { what: String, physics: Vec<f64> },
}

/// `fbm prompt`: a z from `source`, and `episodes` rollouts of its policy seeded as evaluation's episodes of
/// `task` (eval::rollout_z).
pub struct PromptTask<'a> {
    pub checkpoint: PathBuf,
    pub dataset: &'a Dataset,
    pub views: &'a Views,
    pub task: crate::env::Task,
    pub source: PromptSource<'a>,
    pub episodes: usize,
    pub labels: usize,
    pub occlusion: crate::env::Occlusion,
    pub dynamics: crate::env::Dynamics,
    pub seed: u64,
    /// Roll out a random z instead of the inferred one (a standard normal draw from this seed, normalised to
    /// √d): the baseline of a prompt, measured the same way (a goal prompt still reports its distances).
    pub random_z: Option<u64>,
    /// What watches the rollouts besides the scoring (`--render`'s recorder, `--states-out`'s log).
    pub watchers: Vec<&'a mut dyn crate::rollout::Watcher<crate::env::Occluded<crate::env::Env>>>,
}

/// What a prompt used and earned.
pub struct PromptOutput {
    pub z: Vec<f32>,
    /// For a task prompt, the labelled rows and their rewards.
    pub labels: Option<(Vec<usize>, Vec<f32>)>,
    /// Per episode, the return of every task of the domain (registry order).
    pub returns: Vec<Vec<f64>>,
    /// For a goal prompt, per episode: the distance of the true observation to the goal's at the end, at the
    /// closest approach and on average (eval::GoalDistance).
    pub goal_distances: Option<Vec<(f64, f64, f64)>>,
}

impl BackendTask for PromptTask<'_> {
    type Output = Result<PromptOutput>;
    fn run<B: AutodiffBackend>(self, device: B::Device) -> Result<PromptOutput> {
        let (model, _, _) =
            checkpoint::load_zero_shot::<B::InnerBackend>(&self.checkpoint, &device)?;
        let model = model.as_ref();
        let tasks = [self.task];
        let spec = EvalSpec {
            dataset: self.dataset,
            views: self.views,
            tasks: &tasks,
            episodes: self.episodes,
            labels: self.labels,
            occlusion: self.occlusion,
            dynamics: self.dynamics,
            seed: self.seed,
        };
        let mut goal = None;
        let (z, labels) = match self.source {
            PromptSource::Task => {
                // the labels evaluation draws for the task, relabelled once, and z from them as eval infers it
                let (rows, rewards) = eval::task_labels(model, &spec, self.task)?;
                let z = eval::infer_z_from_rows(model, &spec, &rows, &rewards)
                    .map_err(anyhow::Error::msg)?;
                (z, Some((rows, rewards)))
            }
            PromptSource::Rows {
                path,
                rows,
                rewards,
            } => {
                let z = eval::infer_z_from_rows(model, &spec, &rows, &rewards)
                    .map_err(|why| anyhow::anyhow!("{}: {why}", path.display()))?;
                (z, None)
            }
            PromptSource::States {
                path,
                physics,
                rewards,
            } => {
                let z = eval::infer_z_from_states(
                    model,
                    self.task.domain,
                    self.dynamics,
                    &physics,
                    &rewards,
                )
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
                (z, None)
            }
            PromptSource::Z { path, z } => {
                anyhow::ensure!(
                    z.len() == model.z_dim(),
                    "{}: z has {} values; this model's z has {}",
                    path.display(),
                    z.len(),
                    model.z_dim()
                );
                (z, None)
            }
            PromptSource::GoalRow {
                what,
                dataset,
                views,
                row,
            } => {
                let z = eval::goal_z_of_row(model, dataset, views, row)
                    .map_err(|why| anyhow::anyhow!("{what}: {why}"))?;
                goal = Some(eval::GoalDistance::new(
                    dataset.obs_row(row).to_vec(),
                    self.task.domain,
                ));
                (z, None)
            }
            PromptSource::GoalState { what, physics } => {
                let (z, obs) =
                    eval::goal_z_of_state(model, self.task.domain, self.dynamics, &physics)
                        .map_err(|e| anyhow::anyhow!("{what}: {e}"))?;
                goal = Some(eval::GoalDistance::new(obs, self.task.domain));
                (z, None)
            }
        };
        let z = match self.random_z {
            None => z,
            Some(seed) => {
                use rand_distr::Distribution;
                let mut rng = StdRng::seed_from_u64(seed);
                let w: Vec<f64> = (0..z.len())
                    .map(|_| rand_distr::StandardNormal.sample(&mut rng))
                    .collect();
                crate::nn::linalg::to_sqrt_d(&w)
            }
        };
        let mut watchers: Vec<&mut dyn crate::rollout::Watcher<_>> = self
            .watchers
            .into_iter()
            .map(|w| -> &mut dyn crate::rollout::Watcher<_> { w })
            .collect();
        if let Some(g) = goal.as_mut() {
            watchers.push(g);
        }
        let returns = eval::rollout_z(model, &spec, self.task, &z, &mut watchers)?;
        drop(watchers);
        Ok(PromptOutput {
            z,
            labels,
            returns,
            goal_distances: goal.map(|g| g.summary()),
        })
    }
}

pub fn run_prompt_task(
    kind: crate::backend::BackendKind,
    task: PromptTask,
) -> Result<PromptOutput> {
    dispatch(kind, task)?
}

pub fn run_eval_task(
    kind: crate::backend::BackendKind,
    task: EvalTask,
) -> Result<Vec<EpisodeReturn>> {
    dispatch(kind, task)?
}
