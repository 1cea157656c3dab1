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

/// What evaluating a checkpoint needs (`fbm eval`, `prompt` and `render`): the checkpoint, its state and config,
/// the Burn backend to run on, and the run's dataset with its views.
pub struct Loaded {
    pub ckpt: PathBuf,
    pub state: checkpoint::CheckpointState,
    pub cfg: TrainConfig,
    pub kind: crate::backend::BackendKind,
    pub dataset: Dataset,
    pub views: Views,
}

/// Resolves a checkpoint (or a run directory's latest) and loads the dataset task inference reads, found by
/// [`locate_datasets`]; `dataset` names where the run's one dataset lies instead. Evaluation runs on a Burn
/// backend: `backend`, or the run's (the fused engine's runs evaluate on ndarray).
pub fn load_for_eval(
    checkpoint: &std::path::Path,
    backend: Option<crate::backend::Compute>,
    dataset: Option<&std::path::Path>,
) -> Result<Loaded> {
    let ckpt = checkpoint::resolve(checkpoint)?;
    let (state, mut cfg) = checkpoint::read_state(&ckpt)?;
    if let Some(path) = dataset {
        anyhow::ensure!(
            cfg.data.datasets.len() == 1,
            "{}: the run trained on {} datasets; --dataset replaces the path of a run's one dataset",
            ckpt.display(),
            cfg.data.datasets.len()
        );
        anyhow::ensure!(
            path.is_file(),
            "{}: no such dataset file (--dataset names where the run's dataset lies on this machine)",
            path.display()
        );
        cfg.data.datasets[0].path = path.to_path_buf();
        cfg.data.datasets[0].collect = None;
    } else {
        locate_datasets(&mut cfg, &ckpt)?;
    }
    let kind = backend.unwrap_or(cfg.run.backend).backend;
    anyhow::ensure!(kind.compiled(), crate::backend::MissingBackend(kind));
    let dataset = super::prepare_datasets(&cfg, &ckpt.join("config.toml"), &super::NoProgress)?;
    let (f, b) = cfg.views();
    let views = Views::new(&dataset, f, b, cfg.run.seed);
    Ok(Loaded {
        ckpt,
        state,
        cfg,
        kind,
        dataset,
        views,
    })
}

/// The run directory of a checkpoint directory (`RUN/checkpoints/<name>`), if it is one.
pub fn run_dir_of(ckpt: &std::path::Path) -> Option<PathBuf> {
    let parent = ckpt.parent()?;
    (parent.file_name()? == "checkpoints").then(|| parent.parent().map(PathBuf::from))?
}

/// Points each of the config's dataset paths at the file on this machine, trying in order: the path as the
/// config gives it (relative to the current directory), the absolute path the run recorded when training
/// began (`datasets.json` in its run directory), and the path under each folder above the run directory
/// (a run inside the repository it was trained from, evaluated from elsewhere or after the repository
/// moved). A dataset found nowhere is an error naming where it was looked for and `--dataset`.
pub fn locate_datasets(cfg: &mut TrainConfig, ckpt: &std::path::Path) -> Result<()> {
    let run = run_dir_of(ckpt);
    let record: Option<serde_json::Value> = run
        .as_ref()
        .and_then(|r| std::fs::read_to_string(r.join(super::DATASET_RECORD)).ok())
        .and_then(|t| serde_json::from_str(&t).ok());
    for (i, d) in cfg.data.datasets.iter_mut().enumerate() {
        if d.path.exists() {
            continue;
        }
        let mut tried = vec![d.path.clone()];
        let recorded = record
            .as_ref()
            .and_then(|r| r["datasets"][i]["absolute"].as_str())
            .map(PathBuf::from);
        let mut candidates: Vec<PathBuf> = recorded.into_iter().collect();
        if d.path.is_relative()
            && let Some(r) = run.as_ref().and_then(|r| std::fs::canonicalize(r).ok())
        {
            candidates.extend(r.ancestors().skip(1).map(|a| a.join(&d.path)));
        }
        match candidates.iter().find(|c| c.is_file()) {
            Some(found) => {
                d.path = found.clone();
                // found: never collect it again
                d.collect = None;
            }
            None => {
                tried.extend(candidates.into_iter().take(2));
                let tried: Vec<String> = tried.iter().map(|p| p.display().to_string()).collect();
                anyhow::bail!(
                    "{}: the run's dataset {} is missing (looked for {}); task inference needs its labelled states: `--dataset PATH` names where it lies on this machine",
                    ckpt.display(),
                    d.path.display(),
                    tried.join(", ")
                );
            }
        }
    }
    Ok(())
}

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
    /// `--values-out` (a task prompt only): the critic's value of every step beside the return earned from
    /// there, discounted by the run's `agent.discount`.
    pub values: bool,
}

/// A prompt's `--values-out`: the discount its returns use and every step of every episode.
pub struct PromptValues {
    pub discount: f64,
    pub rows: Vec<eval::ValueRow>,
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
    /// With [`PromptTask::values`]: every step of every episode, the critic's `Q(o_t, a_t)` for the task's
    /// reward (in its units) beside the discounted return `G_t` earned from there (eval::ValueLog).
    pub values: Option<PromptValues>,
}

impl BackendTask for PromptTask<'_> {
    type Output = Result<PromptOutput>;
    fn run<B: AutodiffBackend>(self, device: B::Device) -> Result<PromptOutput> {
        let (model, _, cfg) =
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
        // what a degenerate z says of its source
        let zero_why = match &self.source {
            PromptSource::Task => format!(
                "every one of the {} labelled states has reward 0 for {}, so z = E[r·B] has no direction (try more --labels or another --seed)",
                self.labels, self.task
            ),
            PromptSource::Rows { path, .. } | PromptSource::States { path, .. } => format!(
                "{}: the rewards give z no direction (they are all 0, or they cancel); give rewards that are not all zero",
                path.display()
            ),
            PromptSource::Z { path, .. } => {
                format!("{}: the stored z is all zeros", path.display())
            }
            PromptSource::GoalRow { what, .. } | PromptSource::GoalState { what, .. } => {
                format!("{what}: the goal's z is all zeros")
            }
        };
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
        check_z(&z, &zero_why)?;
        // the task's vector w_R before normalisation, so that F·w_R is in the reward's units; refused before the
        // rollouts for a model whose critic cannot be read so
        let values = match (self.values, &labels) {
            (false, _) => None,
            (true, Some((rows, rewards))) => {
                let cannot = || {
                    anyhow::anyhow!(
                        "{}: --values-out reads the critic F(o, a, z)·w_R of an FB whose F reads the current step alone (methods fb and mdp); this checkpoint is a {} run",
                        self.checkpoint.display(),
                        cfg.run.method
                    )
                };
                let discount = cfg.agent.as_fb().ok_or_else(cannot)?.discount;
                let w =
                    eval::task_vector_of_rows(model, &spec, rows, rewards).ok_or_else(cannot)?;
                let (od, ad) = (self.dataset.meta.obs_dim, self.dataset.meta.act_dim);
                model
                    .critic(&vec![0.0; od], &vec![0.0; ad], &z, &w)
                    .ok_or_else(cannot)?;
                Some((discount, w))
            }
            (true, None) => anyhow::bail!("--values-out needs a task prompt (--task)"),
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
        let mut value_log = values
            .as_ref()
            .map(|_| eval::ValueLog::new(self.dataset.meta.obs_dim));
        if let Some(v) = value_log.as_mut() {
            watchers.push(v);
        }
        let returns = eval::rollout_z(model, &spec, self.task, &z, &mut watchers)?;
        drop(watchers);
        let values = match (values, value_log) {
            (Some((discount, w)), Some(log)) => Some(PromptValues {
                discount,
                rows: log
                    .rows(discount, |obs, actions| model.critic(obs, actions, &z, &w))
                    .expect("the critic was read before the rollouts"),
            }),
            _ => None,
        };
        Ok(PromptOutput {
            z,
            labels,
            returns,
            goal_distances: goal.map(|g| g.summary()),
            values,
        })
    }
}

/// A prompt's z before its rollouts: finite, and not the zero vector (which a method's normalisation leaves at
/// zero when the vector it normalises is zero, e.g. all-zero rewards); `zero_why` says why it would be zero.
fn check_z(z: &[f32], zero_why: &str) -> Result<()> {
    if let Some(i) = z.iter().position(|x| !x.is_finite()) {
        anyhow::bail!(
            "z is not finite (z[{i}] = {}): the model or its inputs hold NaN or infinity",
            z[i]
        );
    }
    anyhow::ensure!(z.iter().any(|&x| x != 0.0), "{zero_why}");
    Ok(())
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
