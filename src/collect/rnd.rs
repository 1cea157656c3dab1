//! The RND collection run (`fbm collect --agent rnd`): URLB's reward-free pre-training loop (environments §9) that
//! writes every finished episode into the native store, checkpointed with the data so that a killed run
//! resumes from its last checkpoint and ends with the same file as an uninterrupted one.
//!
//! Per env step `k` (0-based, over the whole run), as URLB's loop: act (uniform for the first `seed_steps`,
//! then `clip(μ(s) + σε)`), update when `k ≥ seed_steps` and `k % update_every == 0` (from the replay of
//! finished episodes; none while it is empty), then step the environment. Every draw of step `k` comes from
//! a stream seeded by `(seed, k)`, and episode `e`'s reset from `episode_seeds(seed, e)`, so a resumed run
//! needs no generator state: the agent's files, the running reward statistics and the stored episodes (the
//! replay is rebuilt from them) are the whole state.
//!
//! Files: `<out>.collecting/` holds `spec.json` (the run's settings; a resume must match them),
//! `episodes/part_<first>.parquet` (each checkpoint's new episodes, native store) and `checkpoint/` (the
//! agent's `.mpk` files and `state.json`, replaced atomically). The finished dataset is written to `<out>`
//! atomically and the folder removed.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use burn::tensor::backend::AutodiffBackend;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::agents::rnd::{
    Explorer, RndAgent, RndBatch, RndConfig, RndMetrics, RndNoise, RunningMeanStd, acting_noise,
    on_engine, uniform_actions,
};
use crate::backend::{BackendTask, Compute, MissingBackend, dispatch};
use crate::data::coverage::Coverage;
use crate::data::{Dataset, DatasetMeta, store};
use crate::env::{Domain, Dynamics, EPISODE_STEPS, Env, Environment, Task, mujoco_version};
use crate::rollout::episode_seeds;

/// An RND collection: what `fbm collect --agent rnd` takes on the command line or in a config file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RndCollectSpec {
    pub domain: Domain,
    /// Env steps in all (whole 1000-step episodes).
    pub steps: usize,
    /// The output dataset (native store).
    pub out: PathBuf,
    #[serde(default)]
    pub seed: u64,
    /// Changed dynamics of the collection env (`{ mass = 1.5, damping = 1.5 }`).
    #[serde(default)]
    pub dynamics: Dynamics,
    /// `fused` (the CPU engine, default), `ndarray`, `flex` or `wgpu` (Burn).
    #[serde(default = "fused")]
    pub backend: Compute,
    /// Episodes between checkpoints (each writes the new episodes and the agent).
    #[serde(default = "ten")]
    pub checkpoint_episodes: usize,
    /// The agent; URLB's values where absent.
    #[serde(default)]
    pub rnd: RndConfig,
}

fn fused() -> Compute {
    Compute::FUSED
}
fn ten() -> usize {
    10
}

impl RndCollectSpec {
    /// A collection of `domain` into `out` with every other setting at its default (seed 0, nominal
    /// dynamics, the fused engine, a checkpoint every 10 episodes, URLB's agent); `steps` is still to set.
    pub fn new(domain: Domain, out: PathBuf) -> Self {
        RndCollectSpec {
            domain,
            steps: 0,
            out,
            seed: 0,
            dynamics: Dynamics::default(),
            backend: fused(),
            checkpoint_episodes: ten(),
            rnd: RndConfig::default(),
        }
    }

    /// A config file (`configs/collect/*.toml`), unknown keys refused.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("{}: cannot read the collection config", path.display()))?;
        let spec: RndCollectSpec = toml::from_str(&text).map_err(|e| {
            anyhow::anyhow!(
                "{}: {} (fix the config; its keys are documented in explore::RndCollectSpec)",
                path.display(),
                e.message()
            )
        })?;
        Ok(spec)
    }

    pub fn check(&self) -> Result<()> {
        if self.steps == 0 || self.steps % EPISODE_STEPS != 0 {
            bail!(
                "--steps must be a positive multiple of {EPISODE_STEPS} (whole episodes); got {}",
                self.steps
            );
        }
        if self.checkpoint_episodes == 0 {
            bail!("checkpoint_episodes must be at least 1");
        }
        self.rnd.check().map_err(|e| anyhow::anyhow!(e))?;
        if !self.backend.compiled() {
            return Err(MissingBackend(self.backend.backend).into());
        }
        Ok(())
    }

    pub fn episodes(&self) -> usize {
        self.steps / EPISODE_STEPS
    }

    /// The working folder beside the output.
    pub fn work_dir(&self) -> PathBuf {
        let mut name = self.out.file_name().unwrap_or_default().to_os_string();
        name.push(".collecting");
        self.out.with_file_name(name)
    }
}

/// What the progress display sees after every `PROGRESS_STEPS` env steps.
#[derive(Clone, Debug, Default)]
pub struct CollectProgress {
    pub env_steps: usize,
    pub episodes: usize,
    pub updates: usize,
    /// Since the run (or resume) started.
    pub env_steps_per_s: f64,
    pub updates_per_s: f64,
    /// The last update's figures.
    pub last: RndMetrics,
    /// Occupied cells of `data::coverage`'s grid over the episodes so far.
    pub occupied_cells: usize,
    /// Episode the run resumed from (0 when fresh).
    pub resumed_from: usize,
}

/// Steps between progress callbacks.
pub const PROGRESS_STEPS: usize = 100;

/// The checkpoint's `state.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct CollectState {
    /// Finished (and stored) episodes.
    episodes: usize,
    updates: usize,
    rms: RunningMeanStd,
    /// The episode files holding them, in order.
    parts: Vec<String>,
}

/// The replay: the newest finished episodes, whole, up to the capacity in transitions.
struct Replay {
    od: usize,
    ad: usize,
    capacity: usize,
    /// (obs `[T+1, od]`, actions `[T+1, ad]`)
    episodes: VecDeque<(Vec<f32>, Vec<f32>)>,
}

impl Replay {
    fn push(&mut self, obs: Vec<f32>, actions: Vec<f32>) {
        self.episodes.push_back((obs, actions));
        while self.episodes.len() * EPISODE_STEPS > self.capacity {
            self.episodes.pop_front();
        }
    }

    /// URLB's n-step sample: an episode uniformly, then `idx ∈ [1, T - n + 1]`, giving
    /// `(o[idx-1], a[idx], o[idx+n-1])`.
    fn sample(&self, n: usize, nstep: usize, rng: &mut StdRng) -> RndBatch {
        let (od, ad) = (self.od, self.ad);
        let mut b = RndBatch {
            n,
            obs: Vec::with_capacity(n * od),
            action: Vec::with_capacity(n * ad),
            next_obs: Vec::with_capacity(n * od),
        };
        for _ in 0..n {
            let (obs, act) = &self.episodes[rng.random_range(0..self.episodes.len())];
            let idx = rng.random_range(1..=EPISODE_STEPS - nstep + 1);
            b.obs.extend_from_slice(&obs[(idx - 1) * od..idx * od]);
            b.action.extend_from_slice(&act[idx * ad..(idx + 1) * ad]);
            b.next_obs
                .extend_from_slice(&obs[(idx + nstep - 1) * od..(idx + nstep) * od]);
        }
        b
    }
}

/// The stream of env step `k`.
fn step_rng(seed: u64, k: usize) -> StdRng {
    StdRng::seed_from_u64(
        (seed ^ 0xD1B5_4A32_D192_ED03)
            .wrapping_add((k as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15)),
    )
}

/// What a finished run reports.
#[derive(Clone, Debug)]
pub struct CollectSummary {
    pub episodes: usize,
    pub transitions: usize,
    pub updates: usize,
    pub resumed_from: usize,
    pub occupied_cells: usize,
    pub seconds: f64,
}

/// Runs (or resumes) the collection and writes `spec.out`.
pub fn collect_rnd(
    spec: &RndCollectSpec,
    progress: &mut dyn FnMut(&CollectProgress),
) -> Result<CollectSummary> {
    spec.check()?;
    if spec.out.exists() {
        bail!(
            "{} already exists: remove it or choose another --out (an RND collection is never overwritten)",
            spec.out.display()
        );
    }
    dispatch(spec.backend.backend, CollectTask { spec, progress })?
}

struct CollectTask<'a> {
    spec: &'a RndCollectSpec,
    progress: &'a mut dyn FnMut(&CollectProgress),
}

impl BackendTask for CollectTask<'_> {
    type Output = Result<CollectSummary>;
    fn run<B: AutodiffBackend>(self, device: B::Device) -> Result<CollectSummary> {
        run::<B>(self.spec, self.progress, &device)
    }
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> anyhow::Error + '_ {
    move |e| anyhow::anyhow!("{}: {e}", path.display())
}

/// The working folder's state: fresh (written `spec.json`) or resumed (checked against it).
fn open_work_dir(spec: &RndCollectSpec) -> Result<Option<CollectState>> {
    let dir = spec.work_dir();
    let spec_path = dir.join("spec.json");
    let text = serde_json::to_string_pretty(spec)?;
    if spec_path.exists() {
        let stored = std::fs::read_to_string(&spec_path).map_err(io(&spec_path))?;
        let stored: RndCollectSpec = serde_json::from_str(&stored).with_context(|| {
            format!(
                "{}: unreadable; delete {} to start over",
                spec_path.display(),
                dir.display()
            )
        })?;
        let same = RndCollectSpec {
            checkpoint_episodes: spec.checkpoint_episodes,
            ..stored.clone()
        };
        if &same != spec {
            bail!(
                "{}: an unfinished collection with other settings is there; resume it with the same settings (see its spec.json) or delete the folder to start over",
                dir.display()
            );
        }
    } else {
        std::fs::create_dir_all(dir.join("episodes")).map_err(io(&dir))?;
        crate::atomic::write_file(
            &spec_path,
            |p| std::fs::write(p, &text).map_err(io(p)),
            |p, e| io(p)(e),
        )?;
    }
    let ck = checkpoint_dir(&dir);
    let state_path = ck.join("state.json");
    if !state_path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&state_path).map_err(io(&state_path))?;
    let state: CollectState = serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: corrupt checkpoint; delete {} to start over",
            state_path.display(),
            dir.display()
        )
    })?;
    Ok(Some(state))
}

/// `checkpoint/`, or its `.previous` copy when a replacement was cut short.
fn checkpoint_dir(dir: &Path) -> PathBuf {
    let ck = dir.join("checkpoint");
    let prev = crate::atomic::previous_dir(&ck);
    if !ck.join("state.json").exists() && prev.join("state.json").exists() {
        prev
    } else {
        ck
    }
}

fn run<B: AutodiffBackend>(
    spec: &RndCollectSpec,
    progress: &mut dyn FnMut(&CollectProgress),
    device: &B::Device,
) -> Result<CollectSummary> {
    let started = Instant::now();
    let dir = spec.work_dir();
    let (domain, cfg) = (spec.domain, &spec.rnd);
    let (od, ad) = (domain.obs_dim(), domain.act_dim());
    let meta = DatasetMeta::new(
        domain,
        "rnd",
        Some(spec.seed),
        spec.dynamics,
        mujoco_version(),
    );
    let mut replay = Replay {
        od,
        ad,
        capacity: cfg.buffer_transitions,
        episodes: VecDeque::new(),
    };
    let mut coverage = Coverage::new(domain);

    let (mut state, agent) = resume_or_start::<B>(spec, &mut replay, &mut coverage, device)?;
    let mut agent = on_engine(agent, spec.backend.engine);
    let resumed_from = state.episodes;
    let (steps_at_start, updates_at_start) = (resumed_from * EPISODE_STEPS, state.updates);
    let loop_start = Instant::now();
    let mut report = CollectProgress {
        resumed_from,
        ..Default::default()
    };
    let mut pending = Dataset::new(meta.clone());

    for e in state.episodes..spec.episodes() {
        let (reset_seed, _, _) = episode_seeds(spec.seed, e);
        let mut env = Env::new(Task { domain, index: 0 }, reset_seed, spec.dynamics)?;
        let rows = EPISODE_STEPS + 1;
        let mut obs_rows = Vec::with_capacity(rows * od);
        let mut action_rows = vec![0.0f32; ad]; // row 0: the dummy zero action
        let mut physics_rows = Vec::with_capacity(rows * domain.state_dim());
        let mut obs = vec![0.0f32; od];
        env.reset(&mut obs)?;
        obs_rows.extend_from_slice(&obs);
        env.simulator().physics().write_state(&mut physics_rows);
        for t in 0..EPISODE_STEPS {
            let k = e * EPISODE_STEPS + t;
            let mut rng = step_rng(spec.seed, k);
            let action = if k < cfg.seed_steps {
                uniform_actions(1, ad, &mut rng)
            } else {
                let noise = acting_noise(1, ad, cfg, &mut rng);
                agent.act(&obs, &noise)
            };
            if k >= cfg.seed_steps && k % cfg.update_every == 0 && !replay.episodes.is_empty() {
                let batch = replay.sample(cfg.batch, cfg.nstep, &mut rng);
                let noise = RndNoise::draw(cfg.batch, ad, cfg, &mut rng);
                // losses read back (a Burn engine waits for its queue) only in the update before a progress
                // report, the last one before the next update falls into the next window of PROGRESS_STEPS
                agent.read_metrics(k / PROGRESS_STEPS != (k + cfg.update_every) / PROGRESS_STEPS);
                report.last = agent.update(&batch, &noise);
                state.updates += 1;
                if !report.last.rnd_loss.is_finite() || !report.last.critic_loss.is_finite() {
                    bail!(
                        "the RND agent diverged at env step {k} (losses {:?}); the last checkpoint in {} is intact",
                        report.last,
                        dir.display()
                    );
                }
            }
            env.step(&action, &mut obs)?;
            action_rows.extend_from_slice(&action);
            obs_rows.extend_from_slice(&obs);
            env.simulator().physics().write_state(&mut physics_rows);
            if (k + 1) % PROGRESS_STEPS == 0 {
                let secs = loop_start.elapsed().as_secs_f64().max(1e-9);
                report.env_steps = k + 1;
                report.episodes = e;
                report.updates = state.updates;
                report.env_steps_per_s = (k + 1 - steps_at_start) as f64 / secs;
                report.updates_per_s = (state.updates - updates_at_start) as f64 / secs;
                report.occupied_cells = coverage.occupied();
                progress(&report);
            }
        }
        for state in physics_rows.chunks_exact(domain.state_dim()) {
            coverage.add(state);
        }
        pending.push_episode(&obs_rows, &action_rows, &physics_rows);
        replay.push(obs_rows, action_rows);
        state.episodes = e + 1;
        if state.episodes % spec.checkpoint_episodes == 0 || state.episodes == spec.episodes() {
            checkpoint(&dir, &mut state, &mut pending, agent.as_mut(), &meta)?;
        }
    }

    // the dataset: every part in order, then the folder goes
    let mut ds = Dataset::new(meta);
    for part in &state.parts {
        ds.extend(&store::load(&dir.join("episodes").join(part))?);
    }
    store::save(&ds, &spec.out)?;
    std::fs::remove_dir_all(&dir).map_err(io(&dir))?;
    Ok(CollectSummary {
        episodes: ds.episodes(),
        transitions: ds.transitions(),
        updates: state.updates,
        resumed_from,
        occupied_cells: coverage.occupied(),
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// The episodes an unfinished RND collection has checkpointed so far, read from its working folder
/// (`<out>.collecting/`: the parts its last checkpoint names, in order). Because every draw of env step `k` is
/// seeded by `(seed, k)` and nothing depends on the run's length, these are the first episodes of any
/// collection with the same settings, whatever its `steps` (`fbm dataset head`).
pub fn collected_so_far(dir: &Path) -> Result<Dataset> {
    let state_path = checkpoint_dir(dir).join("state.json");
    let text = std::fs::read_to_string(&state_path).with_context(|| {
        format!(
            "{}: not an RND collection's working folder with a checkpoint (no {})",
            dir.display(),
            state_path.display()
        )
    })?;
    let state: CollectState = serde_json::from_str(&text)
        .with_context(|| format!("{}: corrupt checkpoint", state_path.display()))?;
    let mut parts = state.parts.iter();
    let first = parts.next().with_context(|| {
        format!(
            "{}: the checkpoint names no episodes yet",
            state_path.display()
        )
    })?;
    let mut ds = store::load(&dir.join("episodes").join(first))?;
    for part in parts {
        ds.extend(&store::load(&dir.join("episodes").join(part))?);
    }
    Ok(ds)
}

/// The run's start: fresh, or the last checkpoint's agent, statistics and episodes (the replay and the
/// coverage rebuilt from its parts; parts written after it removed).
fn resume_or_start<B: AutodiffBackend>(
    spec: &RndCollectSpec,
    replay: &mut Replay,
    coverage: &mut Coverage,
    device: &B::Device,
) -> Result<(CollectState, RndAgent<B>)> {
    let dir = spec.work_dir();
    let cfg = &spec.rnd;
    let (od, ad) = (spec.domain.obs_dim(), spec.domain.act_dim());
    Ok(match open_work_dir(spec)? {
        Some(state) => {
            let ck = checkpoint_dir(&dir);
            let mut agent = RndAgent::<B>::load(cfg.clone(), od, ad, &ck, device)
                .map_err(|e| anyhow::anyhow!("{e}; delete {} to start over", dir.display()))?;
            agent.set_stats(state.rms);
            remove_parts_after(&dir, &state.parts)?;
            for part in &state.parts {
                let ds = store::load(&dir.join("episodes").join(part))?;
                coverage.add_dataset(&ds);
                for e in 0..ds.episodes() {
                    let r = ds.episode(e);
                    replay.push(
                        ds.obs[r.start * od..r.end * od].to_vec(),
                        ds.actions[r.start * ad..r.end * ad].to_vec(),
                    );
                }
            }
            (state, agent)
        }
        None => {
            remove_parts_after(&dir, &[])?;
            let state = CollectState {
                episodes: 0,
                updates: 0,
                rms: RunningMeanStd::default(),
                parts: Vec::new(),
            };
            (
                state,
                RndAgent::<B>::new(cfg.clone(), od, ad, spec.seed, device),
            )
        }
    })
}

fn part_name(first: usize) -> String {
    format!("part_{first:06}.parquet")
}

/// Writes the pending episodes as a new part, then the checkpoint naming it (the order that keeps every
/// checkpoint's parts on disk).
fn checkpoint(
    dir: &Path,
    state: &mut CollectState,
    pending: &mut Dataset,
    agent: &mut dyn Explorer,
    meta: &DatasetMeta,
) -> Result<()> {
    let first = state.episodes - pending.episodes();
    let name = part_name(first);
    store::save(pending, &dir.join("episodes").join(&name))?;
    state.parts.push(name);
    *pending = Dataset::new(meta.clone());
    let ck = dir.join("checkpoint");
    state.rms = agent.stats();
    let text = serde_json::to_string_pretty(state)?;
    crate::atomic::replace_dir(
        &ck,
        |tmp| -> Result<()> {
            agent.save(tmp).map_err(|e| anyhow::anyhow!("{e}"))?;
            std::fs::write(tmp.join("state.json"), &text).map_err(io(tmp))?;
            Ok(())
        },
        |p, e| io(p)(e),
    )
}

/// Removes episode files that no checkpoint names (written by a run killed before its checkpoint).
fn remove_parts_after(dir: &Path, keep: &[String]) -> Result<()> {
    let eps = dir.join("episodes");
    std::fs::create_dir_all(&eps).map_err(io(&eps))?;
    for entry in std::fs::read_dir(&eps).map_err(io(&eps))? {
        let entry = entry.map_err(io(&eps))?;
        let name = entry.file_name().to_string_lossy().to_string();
        if !keep.contains(&name) {
            let _ = std::fs::remove_file(entry.path());
        }
    }
    Ok(())
}
