//! Zero-shot evaluation (algorithms §2.8): per task, z inferred from K labelled dataset states (rewards
//! relabelled from physics under the evaluation dynamics), then rollouts with the occlusion applied online,
//! all episodes of all tasks stepped in lockstep so that one actor forward serves them all. Knows agents only
//! through `agents::ZeroShot`.

use rand::SeedableRng;
use rand::rngs::StdRng;

use crate::agents::{LabelInput, ZeroShot};
use crate::data::sampler::{gather_goal_windows, plan_transitions, relabel_rows, stack_pairs};
use crate::data::views::Views;
use crate::data::{DataError, Dataset};
use crate::env::{Dynamics, Env, Occluded, Occlusion, Task};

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
    let ds = spec.dataset;
    let mut rng = StdRng::seed_from_u64(spec.seed ^ 0x5EED_0000 ^ task.index as u64);
    let input = model.label_input();
    // a window ending at o_j pairs it with a_j, which exists for j ≤ T - 1
    let margin = usize::from(input != LabelInput::State);
    let plan = plan_transitions(ds, spec.labels, margin, &mut rng);
    // the labelled states s' = o_j: their B-view observations (B sees them) and their relabelled rewards
    let rows: Vec<usize> = plan
        .iter()
        .map(|p| ds.episode_starts[p.episode] + p.j)
        .collect();
    let (od, ad, b) = (ds.meta.obs_dim, ds.meta.act_dim, spec.views.b.obs(ds));
    let rewards = relabel_rows(ds, task, spec.dynamics, &rows)?;
    let labels = match input {
        LabelInput::State => rows
            .iter()
            .flat_map(|&r| b[r * od..(r + 1) * od].iter().copied())
            .collect(),
        LabelInput::Windows { l_b, padding } => {
            let (g, a) = gather_goal_windows(ds, spec.views, l_b, padding, &plan);
            stack_pairs(&g, &a, plan.len(), l_b, od, ad) // [K, L_B·(obs + act)]
        }
    };
    let t_last: Vec<usize> = plan.iter().map(|p| p.j).collect();
    Ok(model.infer_z(&labels, &t_last, &rewards))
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
