//! Zero-shot evaluation (algorithms §2.8): per task, z inferred from K labelled dataset states (rewards
//! relabelled from physics under the evaluation dynamics), then rollouts with the occlusion applied online,
//! all episodes of all tasks stepped in lockstep so that one actor forward serves them all. Knows agents only
//! through `agents::ZeroShot`.

use rand::SeedableRng;
use rand::rngs::StdRng;

use crate::agents::{LabelInput, ZeroShot};
use crate::data::sampler::{
    TransitionIdx, gather_goal_windows, plan_transitions, relabel_rows, stack_pairs,
};
use crate::data::views::Views;
use crate::data::{DataError, Dataset};
use crate::env::{Dynamics, Env, Environment, Occluded, Occlusion, Task};
use crate::rollout::Watcher;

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

/// z for one task from K labelled states: the model's label inputs there (the B view of the state, or the
/// windows ending there, built like the training `next_goal` windows, algorithms §5.6) and their rewards.
pub fn infer_task_z(
    model: &dyn ZeroShot,
    spec: &EvalSpec,
    task: Task,
) -> Result<Vec<f32>, DataError> {
    let (rows, rewards) = task_labels(model, spec, task)?;
    Ok(infer_z_of_plan(
        model,
        spec,
        &plan_of_rows(spec.dataset, &rows),
        &rewards,
    ))
}

/// The labelled states task inference uses for `task` (dataset rows of s' = o_j, their time indices j and
/// rewards relabelled under `spec.dynamics`), drawn as [`infer_task_z`] draws them.
pub fn task_labels(
    model: &dyn ZeroShot,
    spec: &EvalSpec,
    task: Task,
) -> Result<(Vec<usize>, Vec<f32>), DataError> {
    let ds = spec.dataset;
    let mut rng = StdRng::seed_from_u64(spec.seed ^ 0x5EED_0000 ^ task.index as u64);
    // a window ending at o_j pairs it with a_j, which exists for j ≤ T - 1
    let margin = usize::from(model.label_input() != LabelInput::State);
    let plan = plan_transitions(ds, spec.labels, margin, &mut rng);
    let rows: Vec<usize> = plan
        .iter()
        .map(|p| ds.episode_starts[p.episode] + p.j)
        .collect();
    let rewards = relabel_rows(ds, task, spec.dynamics, &rows)?;
    Ok((rows, rewards))
}

/// Why dataset row `row` cannot be a labelled state of `model`, if it cannot.
fn label_row_error(ds: &Dataset, model: &dyn ZeroShot, row: usize) -> Option<String> {
    let rows = ds.episode_starts[ds.episodes()];
    if row >= rows {
        return Some(format!("row {row} is past the dataset's {rows} rows"));
    }
    let e = ds.episode_starts.partition_point(|&s| s <= row) - 1;
    let j = row - ds.episode_starts[e];
    match model.label_input() {
        LabelInput::State => None,
        LabelInput::Windows { .. } if j == ds.episode_len(e) => Some(format!(
            "row {row} is the last state of episode {e}, which has no action to end the model's window with"
        )),
        LabelInput::Windows { .. } => None,
    }
}

/// z from labelled dataset rows and their rewards (a user's own reward function): the model's label inputs at
/// those rows, built as [`infer_task_z`] builds them. A row the model cannot read is an error naming it.
pub fn infer_z_from_rows(
    model: &dyn ZeroShot,
    spec: &EvalSpec,
    rows: &[usize],
    rewards: &[f32],
) -> Result<Vec<f32>, String> {
    assert_eq!(rows.len(), rewards.len(), "one reward per row");
    let ds = spec.dataset;
    if let Some(why) = rows.iter().find_map(|&r| label_row_error(ds, model, r)) {
        return Err(why);
    }
    Ok(infer_z_of_plan(
        model,
        spec,
        &plan_of_rows(ds, rows),
        rewards,
    ))
}

/// Dataset rows as labelled states s' = o_j: their episodes and time indices.
fn plan_of_rows(ds: &Dataset, rows: &[usize]) -> Vec<TransitionIdx> {
    rows.iter()
        .map(|&r| {
            let episode = ds.episode_starts.partition_point(|&s| s <= r) - 1;
            TransitionIdx {
                episode,
                j: r - ds.episode_starts[episode],
            }
        })
        .collect()
}

/// The model's z from labelled states `plan` (s' = o_j) and their rewards.
fn infer_z_of_plan(
    model: &dyn ZeroShot,
    spec: &EvalSpec,
    plan: &[TransitionIdx],
    rewards: &[f32],
) -> Vec<f32> {
    let (labels, t_last) = labels_at(model, spec.dataset, spec.views, plan);
    model.infer_z(&labels, &t_last, rewards)
}

/// The model's task vector before normalisation ([`ZeroShot::task_vector`]) from labelled dataset rows and
/// their rewards, read as [`infer_z_from_rows`] reads them; `None` for a model without one.
pub fn task_vector_of_rows(
    model: &dyn ZeroShot,
    spec: &EvalSpec,
    rows: &[usize],
    rewards: &[f32],
) -> Option<Vec<f32>> {
    let plan = plan_of_rows(spec.dataset, rows);
    let (labels, t_last) = labels_at(model, spec.dataset, spec.views, &plan);
    model.task_vector(&labels, &t_last, rewards)
}

/// A rollout's values against what it earned (`fbm prompt --values-out`): per episode and step t, the
/// observation the policy saw, the action it took there and the task reward of the step that followed, so
/// that the critic's prediction `Q(o_t, a_t)` can be set beside the discounted return actually earned from
/// there, `G_t = Σ_{k ≥ 0} γ^k r_{t+1+k}` (cut at the episode's end).
pub struct ValueLog {
    od: usize,
    /// Per episode: observations `[T·o]`, actions `[T·a]`, rewards `[T]` (r_{t+1} at index t).
    episodes: Vec<(Vec<f32>, Vec<f32>, Vec<f64>)>,
    /// The observations of the current step, not yet paired with their action.
    pending: Vec<f32>,
}

/// One step of a [`ValueLog`] with the critic's value: episode, t, `Q(o_t, a_t)`, `r_{t+1}`, `G_t`.
#[derive(Clone, Debug, PartialEq)]
pub struct ValueRow {
    pub episode: usize,
    pub t: usize,
    pub q: f64,
    pub reward: f64,
    pub ret: f64,
}

impl ValueLog {
    pub fn new(obs_dim: usize) -> ValueLog {
        ValueLog {
            od: obs_dim,
            episodes: Vec::new(),
            pending: Vec::new(),
        }
    }

    /// Every step of every episode with the critic's value (`critic(obs, actions)` over one episode's rows)
    /// and the discounted return from there. `None` where the model has no critic to read.
    pub fn rows(
        &self,
        discount: f64,
        critic: impl Fn(&[f32], &[f32]) -> Option<Vec<f32>>,
    ) -> Option<Vec<ValueRow>> {
        let mut out = Vec::new();
        for (e, (obs, actions, rewards)) in self.episodes.iter().enumerate() {
            let q = critic(obs, actions)?;
            // G_t = r_{t+1} + γ G_{t+1}, from the episode's end
            let mut ret = vec![0.0f64; rewards.len()];
            let mut g = 0.0f64;
            for t in (0..rewards.len()).rev() {
                g = rewards[t] + discount * g;
                ret[t] = g;
            }
            out.extend((0..rewards.len()).map(|t| ValueRow {
                episode: e,
                t,
                q: q[t] as f64,
                reward: rewards[t],
                ret: ret[t],
            }));
        }
        Some(out)
    }
}

impl<E: Environment> Watcher<E> for ValueLog {
    fn first(&mut self, envs: &[E], obs: &[f32]) {
        self.episodes = vec![(Vec::new(), Vec::new(), Vec::new()); envs.len()];
        self.pending = obs.to_vec();
    }
    fn step(&mut self, s: &crate::rollout::Step<E>) {
        let n = self.episodes.len();
        let ad = s.actions.len() / n.max(1);
        for (i, (obs, actions, rewards)) in self.episodes.iter_mut().enumerate() {
            obs.extend_from_slice(&self.pending[i * self.od..(i + 1) * self.od]);
            actions.extend_from_slice(&s.actions[i * ad..(i + 1) * ad]);
            rewards.push(s.info[i].reward);
        }
        self.pending.copy_from_slice(s.obs);
    }
}

/// z for reaching the state at a dataset row (`fbm prompt --goal-row`): the model's label input there (the
/// B view of the state, or B's window ending there), through [`ZeroShot::infer_goal_z`]. `views` are the
/// dataset's views under the run's occlusions.
pub fn goal_z_of_row(
    model: &dyn ZeroShot,
    ds: &Dataset,
    views: &Views,
    row: usize,
) -> Result<Vec<f32>, String> {
    if let Some(why) = label_row_error(ds, model, row) {
        return Err(why);
    }
    let (labels, t_last) = labels_at(model, ds, views, &plan_of_rows(ds, &[row]));
    Ok(model.infer_goal_z(&labels, t_last[0]))
}

/// Physics states (`[n · state_dim]`) as a dataset of one-state episodes (each state twice, zero actions),
/// with their true observations: a model reads each as the first state of an episode (a memory model's
/// window holds it alone, padded as at an episode's start).
fn states_as_episodes(
    domain: crate::env::Domain,
    dynamics: Dynamics,
    physics: &[f64],
) -> Result<Dataset, DataError> {
    let sd = domain.state_dim();
    let mut sim = crate::env::Simulator::new(domain, dynamics)?;
    let meta = crate::data::DatasetMeta::new(domain, "states", None, dynamics, "");
    let mut ds = Dataset::new(meta);
    for state in physics.chunks_exact(sd) {
        sim.set_state(state)?;
        let obs = sim.observation();
        let obs2: Vec<f32> = obs.iter().chain(&obs).copied().collect();
        let phys2: Vec<f64> = state.iter().chain(state).copied().collect();
        ds.push_episode(&obs2, &vec![0.0; 2 * domain.act_dim()], &phys2);
    }
    Ok(ds)
}

/// z for reaching a physics state (`fbm prompt --goal F.json`), from the state's true observation
/// ([`states_as_episodes`]). Also returns that observation.
pub fn goal_z_of_state(
    model: &dyn ZeroShot,
    domain: crate::env::Domain,
    dynamics: Dynamics,
    physics: &[f64],
) -> Result<(Vec<f32>, Vec<f32>), DataError> {
    let ds = states_as_episodes(domain, dynamics, physics)?;
    let views = Views::new(&ds, Occlusion::None, Occlusion::None, 0);
    let z = goal_z_of_row(model, &ds, &views, 0).map_err(|why| DataError::invalid("goal", why))?;
    Ok((z, ds.obs_row(0).to_vec()))
}

/// z from physics states a user labelled with rewards (`fbm prompt --rewards` with `phys_*` columns): each
/// state's true observation ([`states_as_episodes`]) as a labelled state, z inferred as the method infers it.
pub fn infer_z_from_states(
    model: &dyn ZeroShot,
    domain: crate::env::Domain,
    dynamics: Dynamics,
    physics: &[f64],
    rewards: &[f32],
) -> Result<Vec<f32>, DataError> {
    let ds = states_as_episodes(domain, dynamics, physics)?;
    let views = Views::new(&ds, Occlusion::None, Occlusion::None, 0);
    let plan: Vec<TransitionIdx> = (0..ds.episodes())
        .map(|episode| TransitionIdx { episode, j: 0 })
        .collect();
    let (labels, t_last) = labels_at(model, &ds, &views, &plan);
    Ok(model.infer_z(&labels, &t_last, rewards))
}

/// How close rollouts came to a goal: per episode, the Euclidean distance between the pose part of the true
/// observation and the goal's (the observation without the domain's velocity entries, `Domain::velocities`:
/// a goal's velocities are not a state a policy can hold), at the end, at the closest approach, and on
/// average over the steps.
pub struct GoalDistance {
    goal: Vec<f32>,
    /// Observation entries that are not velocities.
    pose: Vec<usize>,
    /// Per episode: (last, closest, sum over steps, steps).
    per_episode: Vec<(f64, f64, f64, usize)>,
}

impl GoalDistance {
    pub fn new(goal_obs: Vec<f32>, domain: crate::env::Domain) -> GoalDistance {
        let velocities = domain.velocities();
        let pose = (0..goal_obs.len())
            .filter(|i| !velocities.iter().any(|r| r.contains(i)))
            .collect();
        GoalDistance {
            goal: goal_obs,
            pose,
            per_episode: Vec::new(),
        }
    }
    fn distance(&self, sim: &crate::env::Simulator) -> f64 {
        let o = sim.observation();
        self.pose
            .iter()
            .map(|&i| ((o[i] - self.goal[i]) as f64).powi(2))
            .sum::<f64>()
            .sqrt()
    }
    /// Per episode: (final distance, closest approach, mean distance over the steps).
    pub fn summary(&self) -> Vec<(f64, f64, f64)> {
        self.per_episode
            .iter()
            .map(|&(last, min, sum, n)| (last, min, sum / n.max(1) as f64))
            .collect()
    }
}

impl<E: Environment> Watcher<E> for GoalDistance {
    fn first(&mut self, envs: &[E], _obs: &[f32]) {
        self.per_episode = envs
            .iter()
            .map(|e| {
                let d = self.distance(e.simulator());
                (d, d, 0.0, 0)
            })
            .collect();
    }
    fn step(&mut self, s: &crate::rollout::Step<E>) {
        for (i, e) in s.envs.iter().enumerate() {
            let d = self.distance(e.simulator());
            let p = &mut self.per_episode[i];
            *p = (d, p.1.min(d), p.2 + d, p.3 + 1);
        }
    }
}

/// The label inputs of labelled states `plan` and their time indices.
fn labels_at(
    model: &dyn ZeroShot,
    ds: &Dataset,
    views: &Views,
    plan: &[TransitionIdx],
) -> (Vec<f32>, Vec<usize>) {
    let (od, ad, b) = (ds.meta.obs_dim, ds.meta.act_dim, views.b.obs(ds));
    let labels = match model.label_input() {
        LabelInput::State => plan
            .iter()
            .map(|p| ds.episode_starts[p.episode] + p.j)
            .flat_map(|r| b[r * od..(r + 1) * od].iter().copied())
            .collect(),
        LabelInput::Windows { l_b, padding } => {
            let (g, a) = gather_goal_windows(ds, views, l_b, padding, plan);
            stack_pairs(&g, &a, plan.len(), l_b, od, ad) // [K, L_B·(obs + act)]
        }
    };
    let t_last: Vec<usize> = plan.iter().map(|p| p.j).collect();
    (labels, t_last)
}

/// The envs of evaluation's episodes of `task` at its position `ti` in the task list: each with its own
/// reset and occlusion seeds.
fn task_envs(task: Task, ti: usize, spec: &EvalSpec) -> Result<Vec<Occluded<Env>>, DataError> {
    (0..spec.episodes)
        .map(|e| {
            let (reset_seed, occ_seed, _) =
                crate::rollout::episode_seeds(spec.seed ^ (ti as u64 + 1) << 32, e);
            Ok(Occluded::new(
                Env::new(task, reset_seed, spec.dynamics)?,
                spec.occlusion,
                occ_seed,
            ))
        })
        .collect()
}

/// A prompt's rollouts: `spec.episodes` episodes of the policy for one `z`, in lockstep, each scored on every
/// task of the domain (in registry order) from the same trajectory. The episodes reset and occlude as
/// evaluation's episodes of `task` do when it is the only task asked for, so a prompt by `task` earns that
/// task's evaluation returns.
/// `watchers` see the rollout as it runs (`fbm prompt --render`, `--states-out`); they do not change it.
pub fn rollout_z(
    model: &dyn ZeroShot,
    spec: &EvalSpec,
    task: Task,
    z: &[f32],
    watchers: &mut [&mut dyn Watcher<Occluded<Env>>],
) -> Result<Vec<Vec<f64>>, DataError> {
    let mut envs = task_envs(task, 0, spec)?;
    let n_tasks = task.domain.tasks().count();
    let all_z: Vec<f32> = (0..envs.len()).flat_map(|_| z.iter().copied()).collect();
    let mut policy = model.policy(all_z);
    let mut returns = vec![vec![0.0f64; n_tasks]; envs.len()];
    // both callbacks reach the watchers (one at a time)
    let watchers = std::cell::RefCell::new(watchers);
    crate::rollout::run(
        &mut envs,
        policy.as_mut(),
        |envs, obs| {
            watchers
                .borrow_mut()
                .iter_mut()
                .for_each(|w| w.first(envs, obs))
        },
        |step| {
            watchers.borrow_mut().iter_mut().for_each(|w| w.step(&step));
            for (r, env) in returns.iter_mut().zip(step.envs) {
                for (acc, x) in r.iter_mut().zip(env.simulator().rewards()) {
                    *acc += x;
                }
            }
        },
    )?;
    Ok(returns)
}

/// Runs `episodes` rollouts of every task with the model's policy for z_task, all episodes in lockstep;
/// returns every episode's return.
pub fn evaluate(model: &dyn ZeroShot, spec: &EvalSpec) -> Result<Vec<EpisodeReturn>, DataError> {
    let zs: Vec<Vec<f32>> = spec
        .tasks
        .iter()
        .map(|&t| infer_task_z(model, spec, t))
        .collect::<Result<_, _>>()?;
    // one env per (task, episode), each with its own reset and occlusion seeds
    let mut envs: Vec<(usize, usize, Occluded<Env>)> = Vec::new();
    for (ti, &task) in spec.tasks.iter().enumerate() {
        for (e, env) in task_envs(task, ti, spec)?.into_iter().enumerate() {
            envs.push((ti, e, env));
        }
    }
    let z: Vec<f32> = envs
        .iter()
        .flat_map(|(ti, _, _)| zs[*ti].iter().copied())
        .collect();
    let mut policy = model.policy(z);
    let (labels, mut episodes): (Vec<(usize, usize)>, Vec<Occluded<Env>>) =
        envs.into_iter().map(|(t, e, env)| ((t, e), env)).unzip();
    let returns = crate::rollout::run(&mut episodes, policy.as_mut(), |_, _| {}, |_| {})?;
    Ok(labels
        .iter()
        .zip(returns)
        .map(|((ti, e), ret)| EpisodeReturn {
            task: spec.tasks[*ti],
            episode: *e,
            ret,
        })
        .collect())
}
