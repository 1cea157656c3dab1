//! Batch samplers: transitions (FB, HILP), trajectory windows (FB-M, algorithms §5.2), frame stacks
//! (FB-stack, algorithms §3), HILP goals (algorithms §4.2) and relabelled samples for zero-shot task inference (algorithms §2.8, §5.6).
//!
//! Every sampler is split in two: a *plan* that draws the random indices (seeded), and a deterministic
//! *gather* that copies rows into row-major batch arrays. Tests check each gather index by index against a
//! naive reference and each plan's distribution.
//!
//! Indices: an episode of T transitions has rows 0..=T. `o_k` is observation row k; `a_k`, the action taken
//! at `o_k`, is stored action row k + 1 (row 0 holds the dummy action).

use rand::Rng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Geometric};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::views::Views;
use super::{DataError, Dataset};
use crate::env::{Dynamics, Simulator, Task};

/// How window entries before the episode start are filled.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Padding {
    /// Zeros (the paper).
    #[default]
    Zeros,
    /// Index clamped to the episode start: observations repeat `o_0`, actions read the dummy row 0.
    RepeatFirst,
}

/// A transition index: `s = o_{j-1}`, `a = action[j]`, `s' = o_j` with `j ∈ [1, T]` (ExORL's convention).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TransitionIdx {
    pub episode: usize,
    pub j: usize,
}

/// Draws `n` transitions: episode uniform, then `j` uniform in `[1, T_e - margin]`.
pub fn plan_transitions(
    ds: &Dataset,
    n: usize,
    margin: usize,
    rng: &mut StdRng,
) -> Vec<TransitionIdx> {
    (0..n)
        .map(|_| {
            let episode = rng.random_range(0..ds.episodes());
            let t = ds.episode_len(episode);
            assert!(
                t > margin,
                "episode {episode} is too short for this sampler"
            );
            TransitionIdx {
                episode,
                j: rng.random_range(1..=t - margin),
            }
        })
        .collect()
}

/// `(s, a, s')` in the F view, and `s`, `s'` in the B view.
#[derive(Clone, Debug, Default)]
pub struct TransitionBatch {
    /// `[N, obs]` F view of s.
    pub obs: Vec<f32>,
    /// `[N, act]`.
    pub action: Vec<f32>,
    /// `[N, obs]` F view of s'.
    pub next_obs: Vec<f32>,
    /// `[N, obs]` B view of s (FB's z-mixing source).
    pub goal: Vec<f32>,
    /// `[N, obs]` B view of s'.
    pub next_goal: Vec<f32>,
    /// Dataset row of s' (its physics state labels rewards).
    pub next_rows: Vec<usize>,
}

fn push_row(out: &mut Vec<f32>, src: &[f32], row: usize, dim: usize) {
    out.extend_from_slice(&src[row * dim..(row + 1) * dim]);
}

pub fn gather_transitions(
    ds: &Dataset,
    views: &Views,
    plan: &[TransitionIdx],
    out: &mut TransitionBatch,
) {
    let (od, ad) = (ds.meta.obs_dim, ds.meta.act_dim);
    let (f, b) = (views.f.obs(ds), views.b.obs(ds));
    *out = TransitionBatch::default();
    for p in plan {
        let r = ds.episode_starts[p.episode] + p.j;
        push_row(&mut out.obs, f, r - 1, od);
        push_row(&mut out.action, &ds.actions, r, ad);
        push_row(&mut out.next_obs, f, r, od);
        push_row(&mut out.goal, b, r - 1, od);
        push_row(&mut out.next_goal, b, r, od);
        out.next_rows.push(r);
    }
}

/// Window lengths and padding of the FB-M sampler.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct WindowSpec {
    /// Context length L of F and π.
    pub l: usize,
    /// Context length L_B of B.
    pub l_b: usize,
    pub padding: Padding,
}

/// The windows of algorithms §5.2 for a batch, all row-major, oldest step first. With `t = j - 1`:
#[derive(Clone, Debug, Default)]
pub struct WindowBatch {
    /// `[N, L, obs]` F view `o_{t-L+1} … o_t`.
    pub obs_hist: Vec<f32>,
    /// `[N, L, obs]` F view `o_{t-L+2} … o_{t+1}`.
    pub next_obs_hist: Vec<f32>,
    /// `[N, L, act]` `a_{t-L+1} … a_t`.
    pub act_hist: Vec<f32>,
    /// `[N, L, act]` `a_{t-L+2} … a_{t+1}`.
    pub next_act_hist: Vec<f32>,
    /// `[N, L_B, obs]` B view `g_{t-L_B+1} … g_t`, with `[N, L_B, act]` actions `a_{t-L_B+1} … a_t`.
    pub goal_hist: Vec<f32>,
    pub goal_act_hist: Vec<f32>,
    /// `[N, L_B, obs]` B view `g_{t-L_B+2} … g_{t+1}`, with `[N, L_B, act]` actions `a_{t-L_B+2} … a_{t+1}`.
    pub next_goal_hist: Vec<f32>,
    pub next_goal_act_hist: Vec<f32>,
    /// `[N]` the index j (transformer positions); next positions are `j + 1`.
    pub positions: Vec<usize>,
    /// Dataset row of `o_{t+1}`.
    pub next_rows: Vec<usize>,
}

/// Appends the `len` entries ending at episode index `last` (oldest first) of a per-step array.
/// `shift` maps the window index k to the stored row (0 for observations, 1 for actions `a_k = action[k+1]`).
fn push_window(
    out: &mut Vec<f32>,
    src: &[f32],
    dim: usize,
    start: usize,
    last: usize,
    len: usize,
    shift: usize,
    padding: Padding,
) {
    for i in 0..len {
        let k = last as isize + 1 - len as isize + i as isize;
        if k < 0 {
            match padding {
                Padding::Zeros => out.extend(std::iter::repeat_n(0.0, dim)),
                Padding::RepeatFirst => {
                    push_row(out, src, start + (k + shift as isize).max(0) as usize, dim)
                }
            }
        } else {
            push_row(out, src, start + k as usize + shift, dim);
        }
    }
}

/// FB-M windows need a next action: `j ∈ [1, T - 1]`.
pub fn plan_windows(ds: &Dataset, n: usize, rng: &mut StdRng) -> Vec<TransitionIdx> {
    plan_transitions(ds, n, 1, rng)
}

pub fn gather_windows(
    ds: &Dataset,
    views: &Views,
    spec: WindowSpec,
    plan: &[TransitionIdx],
    out: &mut WindowBatch,
) {
    let (od, ad) = (ds.meta.obs_dim, ds.meta.act_dim);
    let (f, b) = (views.f.obs(ds), views.b.obs(ds));
    let (l, lb, pad) = (spec.l, spec.l_b, spec.padding);
    *out = WindowBatch::default();
    for p in plan {
        let start = ds.episode_starts[p.episode];
        assert!(
            p.j >= 1 && p.j < ds.episode_len(p.episode),
            "window index out of range"
        );
        let t = p.j - 1;
        push_window(&mut out.obs_hist, f, od, start, t, l, 0, pad);
        push_window(&mut out.next_obs_hist, f, od, start, t + 1, l, 0, pad);
        push_window(&mut out.act_hist, &ds.actions, ad, start, t, l, 1, pad);
        push_window(
            &mut out.next_act_hist,
            &ds.actions,
            ad,
            start,
            t + 1,
            l,
            1,
            pad,
        );
        push_window(&mut out.goal_hist, b, od, start, t, lb, 0, pad);
        push_window(
            &mut out.goal_act_hist,
            &ds.actions,
            ad,
            start,
            t,
            lb,
            1,
            pad,
        );
        push_window(&mut out.next_goal_hist, b, od, start, t + 1, lb, 0, pad);
        push_window(
            &mut out.next_goal_act_hist,
            &ds.actions,
            ad,
            start,
            t + 1,
            lb,
            1,
            pad,
        );
        out.positions.push(p.j);
        out.next_rows.push(start + p.j);
    }
}

/// B's windows ending at given states (for z inference): the L_B aligned `(g_k, a_k)` pairs ending at the
/// labelled state `o_j`, built exactly like the training `next_goal` windows (algorithms §5.6).
pub fn gather_goal_windows(
    ds: &Dataset,
    views: &Views,
    l_b: usize,
    padding: Padding,
    at: &[TransitionIdx],
) -> (Vec<f32>, Vec<f32>) {
    let (od, ad) = (ds.meta.obs_dim, ds.meta.act_dim);
    let b = views.b.obs(ds);
    let (mut g, mut a) = (Vec::new(), Vec::new());
    for p in at {
        let start = ds.episode_starts[p.episode];
        assert!(p.j < ds.episode_len(p.episode), "a_j must exist: j ≤ T - 1");
        push_window(&mut g, b, od, start, p.j, l_b, 0, padding);
        push_window(&mut a, &ds.actions, ad, start, p.j, l_b, 1, padding);
    }
    (g, a)
}

/// FB-stack's input: `[N, L·(obs + act)]`, the window's `[o_k, a_k]` pairs flattened time-major
/// (`o_1, a_1, o_2, a_2, …`).
pub fn stack_pairs(
    obs_hist: &[f32],
    act_hist: &[f32],
    n: usize,
    l: usize,
    od: usize,
    ad: usize,
) -> Vec<f32> {
    assert_eq!(obs_hist.len(), n * l * od);
    assert_eq!(act_hist.len(), n * l * ad);
    let mut out = Vec::with_capacity(n * l * (od + ad));
    for i in 0..n {
        for k in 0..l {
            out.extend_from_slice(&obs_hist[(i * l + k) * od..][..od]);
            out.extend_from_slice(&act_hist[(i * l + k) * ad..][..ad]);
        }
    }
    out
}

/// HILP goal mixing (algorithms §4.2; config section `[agent.goals]` of HILP).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HilpGoalSpec {
    /// Discount of the geometric future offset (`p = 1 - future`).
    pub future: f64,
    /// Probability that the goal is the current state s.
    pub p_cur: f64,
    /// Probability that the goal is a uniformly random dataset state.
    pub p_rand: f64,
}

impl Default for HilpGoalSpec {
    fn default() -> Self {
        HilpGoalSpec {
            future: 0.99,
            p_cur: 0.2,
            p_rand: 0.3,
        }
    }
}

/// The random draws of one HILP goal.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HilpGoalDraw {
    pub at: TransitionIdx,
    /// Geometric offset, ≥ 1.
    pub offset: usize,
    pub u_cur: f64,
    pub u_rand: f64,
    /// A uniformly random dataset row (episode uniform, row uniform in it).
    pub random_row: usize,
}

pub fn plan_hilp_goals(
    ds: &Dataset,
    n: usize,
    spec: HilpGoalSpec,
    rng: &mut StdRng,
) -> Vec<HilpGoalDraw> {
    let at = plan_transitions(ds, n, 0, rng);
    draw_hilp_goals(ds, at, spec, rng)
}

/// The goal draws of algorithms §4.2 for given transitions.
pub fn draw_hilp_goals(
    ds: &Dataset,
    at: Vec<TransitionIdx>,
    spec: HilpGoalSpec,
    rng: &mut StdRng,
) -> Vec<HilpGoalDraw> {
    let geom = Geometric::new(1.0 - spec.future).expect("0 ≤ future < 1");
    at.into_iter()
        .map(|at| {
            let offset = geom.sample(rng) as usize + 1;
            let u_cur = rng.random::<f64>();
            let u_rand = rng.random::<f64>();
            // a uniformly random state o_0..o_{T-1} of a uniformly random episode (algorithms §4.2: every goal is a state
            // some transition starts from)
            let e = rng.random_range(0..ds.episodes());
            let random_row = ds.episode_starts[e] + rng.random_range(0..ds.episode_len(e));
            HilpGoalDraw {
                at,
                offset,
                u_cur,
                u_rand,
                random_row,
            }
        })
        .collect()
}

/// The goal row of a draw (algorithms §4.2): the future index `min(j + offset, T)` and the goal
/// `o_{future - 1}` (so `s'` at the earliest, `o_{T-1}` at the latest, and `s` itself when `j = T`), replaced
/// by the current state with probability `p_cur / (1 - p_rand)`, then by the random state with probability
/// `p_rand`.
pub fn hilp_goal_row(ds: &Dataset, spec: HilpGoalSpec, d: &HilpGoalDraw) -> usize {
    let start = ds.episode_starts[d.at.episode];
    let t = ds.episode_len(d.at.episode);
    let future = (d.at.j + d.offset).min(t);
    let mut row = start + future - 1;
    if spec.p_rand < 1.0 && d.u_cur < spec.p_cur / (1.0 - spec.p_rand) {
        row = start + d.at.j - 1;
    }
    if d.u_rand < spec.p_rand {
        row = d.random_row;
    }
    row
}

/// HILP's batch (algorithms §4.2): transitions, and per row the B view of its goal g⁺.
#[derive(Clone, Debug, Default)]
pub struct HilpBatch {
    pub transitions: TransitionBatch,
    /// `[N, obs]` B view of g⁺.
    pub future_goal: Vec<f32>,
    /// Dataset row of each g⁺.
    pub future_rows: Vec<usize>,
}

pub fn gather_hilp(
    ds: &Dataset,
    views: &Views,
    spec: HilpGoalSpec,
    draws: &[HilpGoalDraw],
    out: &mut HilpBatch,
) {
    let at: Vec<TransitionIdx> = draws.iter().map(|d| d.at).collect();
    gather_transitions(ds, views, &at, &mut out.transitions);
    let (od, b) = (ds.meta.obs_dim, views.b.obs(ds));
    out.future_goal.clear();
    out.future_rows.clear();
    for d in draws {
        let row = hilp_goal_row(ds, spec, d);
        push_row(&mut out.future_goal, b, row, od);
        out.future_rows.push(row);
    }
}

/// HILP-M's batch: the algorithms §5.2 windows, and per row B's window of `(g_k, a_k)` pairs ending at its goal g⁺
/// (every goal of algorithms §4.2 is some `o_k` with `k ≤ T - 1`, so its action exists, as for every B window).
#[derive(Clone, Debug, Default)]
pub struct HilpWindowBatch {
    pub windows: WindowBatch,
    /// `[N, L_B, obs]` B view and `[N, L_B, act]` actions of the window ending at g⁺.
    pub future_goal_hist: Vec<f32>,
    pub future_goal_act_hist: Vec<f32>,
}

/// HILP goals for windows: the window plan (`j ∈ [1, T - 1]`), then the goal draws of algorithms §4.2.
pub fn plan_hilp_windows(
    ds: &Dataset,
    n: usize,
    spec: HilpGoalSpec,
    rng: &mut StdRng,
) -> Vec<HilpGoalDraw> {
    let at = plan_windows(ds, n, rng);
    draw_hilp_goals(ds, at, spec, rng)
}

/// The episode holding dataset row `row`.
fn episode_of(ds: &Dataset, row: usize) -> usize {
    ds.episode_starts.partition_point(|&s| s <= row) - 1
}

pub fn gather_hilp_windows(
    ds: &Dataset,
    views: &Views,
    window: WindowSpec,
    spec: HilpGoalSpec,
    draws: &[HilpGoalDraw],
    out: &mut HilpWindowBatch,
) {
    let at: Vec<TransitionIdx> = draws.iter().map(|d| d.at).collect();
    gather_windows(ds, views, window, &at, &mut out.windows);
    let goals: Vec<TransitionIdx> = draws
        .iter()
        .map(|d| {
            let row = hilp_goal_row(ds, spec, d);
            let episode = episode_of(ds, row);
            let j = row - ds.episode_starts[episode];
            debug_assert!(
                j < ds.episode_len(episode),
                "a HILP goal is never an episode's last state"
            );
            TransitionIdx { episode, j }
        })
        .collect();
    let (g, a) = gather_goal_windows(ds, views, window.l_b, window.padding, &goals);
    out.future_goal_hist = g;
    out.future_goal_act_hist = a;
}

/// Rewards of `task` at dataset rows, relabelled from their physics states (environments §7) under `dynamics`, in
/// parallel (one simulator per chunk). Float64 rewards stored as float32, as ExORL does.
pub fn relabel_rows(
    ds: &Dataset,
    task: Task,
    dynamics: Dynamics,
    rows: &[usize],
) -> Result<Vec<f32>, DataError> {
    if task.domain != ds.meta.domain {
        return Err(DataError::invalid(
            format!("task {task}"),
            format!("cannot label a {} dataset", ds.meta.domain),
        ));
    }
    relabel_with(ds, dynamics, rows, |sim| sim.reward(task.index) as f32)
}

/// Every task's reward at dataset rows, `[row][task]` in registry order, relabelled like [`relabel_rows`]
/// with one state set per row.
pub fn relabel_rows_every_task(
    ds: &Dataset,
    dynamics: Dynamics,
    rows: &[usize],
) -> Result<Vec<Vec<f32>>, DataError> {
    relabel_with(ds, dynamics, rows, |sim| {
        sim.rewards().into_iter().map(|r| r as f32).collect()
    })
}

/// `read` of the simulator set to each row's physics state, in parallel (one simulator per chunk).
fn relabel_with<T: Send>(
    ds: &Dataset,
    dynamics: Dynamics,
    rows: &[usize],
    read: impl Fn(&Simulator) -> T + Sync,
) -> Result<Vec<T>, DataError> {
    let chunk = rows.len().div_ceil(rayon::current_num_threads()).max(1);
    let parts: Vec<Vec<T>> = rows
        .par_chunks(chunk)
        .map(|rs| -> Result<Vec<T>, DataError> {
            let mut sim = Simulator::new(ds.meta.domain, dynamics)?;
            rs.iter()
                .map(|&r| {
                    sim.set_state(ds.physics_row(r))?;
                    Ok(read(&sim))
                })
                .collect()
        })
        .collect::<Result<_, _>>()?;
    Ok(parts.into_iter().flatten().collect())
}

/// K labelled samples for zero-shot task inference: states `s' = o_j` (`j ∈ [1, T - 1]`, so that B's window
/// ending there has its action) with their relabelled rewards.
#[derive(Clone, Debug)]
pub struct LabelledSamples {
    pub at: Vec<TransitionIdx>,
    pub rows: Vec<usize>,
    pub rewards: Vec<f32>,
}

pub fn sample_labelled(
    ds: &Dataset,
    task: Task,
    dynamics: Dynamics,
    k: usize,
    rng: &mut StdRng,
) -> Result<LabelledSamples, DataError> {
    let at = plan_transitions(ds, k, 1, rng);
    let rows: Vec<usize> = at
        .iter()
        .map(|p| ds.episode_starts[p.episode] + p.j)
        .collect();
    let rewards = relabel_rows(ds, task, dynamics, &rows)?;
    Ok(LabelledSamples { at, rows, rewards })
}
