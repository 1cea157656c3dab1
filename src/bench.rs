//! Throughput benchmarks of the hot paths, run by `fbm bench` (single thread, one process, one run).

use std::time::Instant;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::data::sampler::{
    Padding, TransitionBatch, WindowBatch, WindowSpec, gather_transitions, gather_windows,
    plan_transitions, plan_windows,
};
use crate::data::views::Views;
use crate::data::{DataError, Dataset, DatasetMeta, store};
use crate::env::{
    Domain, Dynamics, EPISODE_STEPS, Env, EnvError, Environment, Occlusion, Simulator, Task,
};

#[derive(Debug, Serialize)]
pub struct EnvBench {
    pub domain: String,
    /// Control steps per second of raw physics: `n_sub_steps` plain `mj_step` calls, random ctrl.
    pub raw_physics_steps_per_s: f64,
    /// Control steps per second of raw physics with dm_control's legacy call order (`mj_step2`,
    /// `mj_step × (n-1)`, `mj_step1`), the sequence `Env::step` runs; the floor of an exact env step.
    pub raw_legacy_steps_per_s: f64,
    /// Control steps per second of `Env::step` (action mapping, legacy step, observation, reward).
    pub env_steps_per_s: f64,
    /// `raw_legacy / env - 1`: the time fbm adds on top of the physics it must run.
    pub overhead: f64,
}

fn random_actions(n: usize, dim: usize, seed: u64) -> Vec<f32> {
    let mut r = StdRng::seed_from_u64(seed);
    (0..n * dim)
        .map(|_| r.random_range(-1.0f32..=1.0))
        .collect()
}

/// Times `steps` control steps of raw physics and of the full env step on the same trajectory (same resets,
/// same actions, same ctrl), interleaved in rounds so that machine noise hits both alike; the best round of
/// each is kept.
pub fn env_steps(domain: Domain, steps: usize, rounds: usize) -> Result<EnvBench, EnvError> {
    let task = Task { domain, index: 0 };
    let dim = domain.act_dim();
    let actions = random_actions(EPISODE_STEPS, dim, 7);
    let mut raw = Simulator::new(domain, Dynamics::default())?;
    let mut obs = vec![0.0f32; domain.obs_dim()];
    let (mut best_raw, mut best_legacy, mut best_env) =
        (f64::INFINITY, f64::INFINITY, f64::INFINITY);
    let reset_seed = 0;
    for _ in 0..rounds {
        // raw physics: ctrl written, then `n_sub_steps` plain mj_step calls (or the legacy sequence), with the
        // env's reset stream
        for legacy in [false, true] {
            let mut resets = StdRng::seed_from_u64(reset_seed);
            raw.reset(&mut resets)?;
            let t = Instant::now();
            for s in 0..steps {
                raw.set_ctrl(&actions[(s % EPISODE_STEPS) * dim..][..dim])?;
                if legacy {
                    raw.physics_mut().legacy_step(domain.n_sub_steps());
                } else {
                    raw.physics_mut().mj_step(domain.n_sub_steps());
                }
                if s % EPISODE_STEPS == EPISODE_STEPS - 1 {
                    raw.reset(&mut resets)?;
                }
            }
            let best = if legacy {
                &mut best_legacy
            } else {
                &mut best_raw
            };
            *best = best.min(t.elapsed().as_secs_f64());
        }
        // the full env step: legacy stepping, observation, reward
        let mut env = Env::new(task, reset_seed, Dynamics::default())?;
        env.reset(&mut obs)?;
        let t = Instant::now();
        let mut acc = 0.0;
        for s in 0..steps {
            let info = env.step(&actions[(s % EPISODE_STEPS) * dim..][..dim], &mut obs)?;
            acc += info.reward + obs[0] as f64;
            if info.last {
                env.reset(&mut obs)?;
            }
        }
        std::hint::black_box(acc);
        best_env = best_env.min(t.elapsed().as_secs_f64());
    }
    let raw_rate = steps as f64 / best_raw;
    let env_rate = steps as f64 / best_env;
    let legacy_rate = steps as f64 / best_legacy;
    Ok(EnvBench {
        domain: domain.name().into(),
        raw_physics_steps_per_s: raw_rate,
        raw_legacy_steps_per_s: legacy_rate,
        env_steps_per_s: env_rate,
        overhead: legacy_rate / env_rate - 1.0,
    })
}

#[derive(Debug, Serialize)]
pub struct DataBench {
    pub episodes: usize,
    pub transitions: usize,
    /// Bytes of the loaded arrays.
    pub array_bytes: usize,
    pub file_bytes: u64,
    pub save_s: f64,
    pub load_s: f64,
    /// Of `load_s`, the time spent verifying the column checksums.
    pub verify_s: f64,
    /// Peak resident-memory growth while loading, over the arrays' bytes.
    pub load_peak_rss_ratio: Option<f64>,
    /// FB-M windows (L = L_B = 32, batch 512) sampled per second, F and B views noisy.
    pub windows_per_s: f64,
    /// Transitions (batch 512) sampled per second.
    pub transitions_per_s: f64,
}

/// Resident set size and its peak, in bytes, from /proc (Linux).
fn rss() -> Option<(usize, usize)> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let field = |k: &str| -> Option<usize> {
        let line = s.lines().find(|l| l.starts_with(k))?;
        Some(line.split_whitespace().nth(1)?.parse::<usize>().ok()? * 1024)
    };
    Some((field("VmRSS:")?, field("VmHWM:")?))
}

/// A walker-sized dataset of random values (the layout and sizes of real data).
pub fn synthetic_walker(episodes: usize, seed: u64) -> Dataset {
    let d = Domain::Walker;
    let meta = DatasetMeta::new(d, "synthetic", Some(seed), Dynamics::default(), "none");
    let mut ds = Dataset::new(meta);
    let mut r = StdRng::seed_from_u64(seed);
    let rows = EPISODE_STEPS + 1;
    let mut obs = vec![0.0f32; rows * d.obs_dim()];
    let mut act = vec![0.0f32; rows * d.act_dim()];
    let mut phys = vec![0.0f64; rows * d.state_dim()];
    for _ in 0..episodes {
        obs.iter_mut().for_each(|x| *x = r.random_range(-2.0..2.0));
        act.iter_mut()
            .skip(d.act_dim())
            .for_each(|x| *x = r.random_range(-1.0..=1.0));
        phys.iter_mut().for_each(|x| *x = r.random_range(-2.0..2.0));
        ds.push_episode(&obs, &act, &phys);
    }
    ds
}

/// Save and load times and memory of an `episodes × 1000`-transition walker dataset, then sampling rates.
pub fn data(episodes: usize, dir: &std::path::Path) -> Result<DataBench, DataError> {
    let path = dir.join(format!("fbm-bench-{}.parquet", std::process::id()));
    let (save_s, file_bytes) = {
        let ds = synthetic_walker(episodes, 1);
        let t = Instant::now();
        store::save(&ds, &path)?;
        (
            t.elapsed().as_secs_f64(),
            std::fs::metadata(&path)
                .map_err(|e| DataError::io(&path, e))?
                .len(),
        )
    };
    // reset the peak-RSS counter so that it measures the load alone
    let _ = std::fs::write("/proc/self/clear_refs", "5");
    let before = rss();
    let t = Instant::now();
    let (ds, stats) = store::load_with_stats(&path)?;
    let load_s = t.elapsed().as_secs_f64();
    let after = rss();
    let _ = std::fs::remove_file(&path);
    let load_peak_rss_ratio = match (before, after) {
        (Some((rss0, _)), Some((_, peak))) => {
            Some(peak.saturating_sub(rss0) as f64 / ds.array_bytes() as f64)
        }
        _ => None,
    };
    let views = Views::new(
        &ds,
        Occlusion::Noisy { std: 0.2 },
        Occlusion::Noisy { std: 0.2 },
        0,
    );
    let spec = WindowSpec {
        l: 32,
        l_b: 32,
        padding: Padding::Zeros,
    };
    let mut rng = StdRng::seed_from_u64(0);
    let mut wb = WindowBatch::default();
    let batches = 50;
    let t = Instant::now();
    for _ in 0..batches {
        let plan = plan_windows(&ds, 512, &mut rng);
        gather_windows(&ds, &views, spec, &plan, &mut wb);
        std::hint::black_box(&wb);
    }
    let windows_per_s = (batches * 512) as f64 / t.elapsed().as_secs_f64();
    let mut tb = TransitionBatch::default();
    let t = Instant::now();
    for _ in 0..batches * 20 {
        let plan = plan_transitions(&ds, 512, 0, &mut rng);
        gather_transitions(&ds, &views, &plan, &mut tb);
        std::hint::black_box(&tb);
    }
    let transitions_per_s = (batches * 20 * 512) as f64 / t.elapsed().as_secs_f64();
    Ok(DataBench {
        episodes,
        transitions: ds.transitions(),
        array_bytes: ds.array_bytes(),
        file_bytes,
        save_s,
        load_s,
        verify_s: stats.verify_s,
        load_peak_rss_ratio,
        windows_per_s,
        transitions_per_s,
    })
}

/// Synthetic evaluation records: `methods` methods of increasing skill on the 12 tasks (3 domains, setting
/// `noisy`), `seeds` seeds, `steps` evaluation steps (learning curves that rise), 10 episodes each.
pub fn synthetic_scores(
    methods: usize,
    seeds: u64,
    steps: u64,
    seed: u64,
) -> Vec<crate::report::Record> {
    let mut r = StdRng::seed_from_u64(seed);
    let mut out = Vec::new();
    for m in 0..methods {
        for task in Task::all() {
            let difficulty = 0.3 + 0.6 * r.random::<f64>();
            for s in 0..seeds {
                let seed_skill = 0.9 + 0.2 * r.random::<f64>();
                for k in 1..=steps {
                    let progress = 1.0 - (-(k as f64) / 2.0).exp();
                    for episode in 0..10 {
                        let mean =
                            1000.0 * difficulty * seed_skill * progress * (0.4 + 0.1 * m as f64);
                        let ret = (mean + 60.0 * (r.random::<f64>() - 0.5)).clamp(0.0, 1000.0);
                        out.push(crate::report::Record {
                            method: format!("method{m}"),
                            domain: task.domain.name().into(),
                            setting: "noisy".into(),
                            task: task.task_name().into(),
                            seed: s,
                            step: k * 20_000,
                            episode,
                            ret,
                        });
                    }
                }
            }
        }
    }
    out
}

#[derive(Debug, Serialize)]
pub struct ReportBench {
    pub records: usize,
    pub reps: usize,
    /// Scores, step selection and every summary row (all and each domain/setting), with CIs.
    pub summary_s: f64,
    /// The `all` row alone (one method, 60 values).
    pub one_ci_ms: f64,
}

pub fn report(reps: usize) -> Result<ReportBench, crate::report::ReportError> {
    use crate::report::{self, stats};
    let records = synthetic_scores(6, 5, 5, 1);
    let b = stats::Bootstrap {
        reps,
        ci: 0.95,
        seed: 0,
    };
    let t = Instant::now();
    let results = report::evaluate(&report::Scores::from_records(&records), None)?;
    let rows = report::summary(&results, b);
    std::hint::black_box(&rows);
    let summary_s = t.elapsed().as_secs_f64();
    let cols: Vec<Vec<f64>> = results
        .iter()
        .filter(|r| r.method == "method0")
        .flat_map(|r| r.task_scores.values().cloned())
        .collect();
    let t = Instant::now();
    std::hint::black_box(stats::iqm_ci(&cols, b));
    Ok(ReportBench {
        records: records.len(),
        reps,
        summary_s,
        one_ci_ms: t.elapsed().as_secs_f64() * 1e3,
    })
}

/// The `--serve` protocol of `benches/paired.py`, which alternates two such servers' steps so that both
/// are timed under the same load on a shared host: after the warm-up, prints `ready`, then for each `step`
/// line on stdin runs one step and prints its milliseconds; ends at end of input or any other line. Returns
/// nothing: the driver has the figures.
pub fn serve_steps(mut step: impl FnMut()) {
    use std::io::{BufRead, Write};
    let mut out = std::io::stdout().lock();
    let ready = writeln!(out, "ready").and_then(|()| out.flush());
    if ready.is_ok() {
        for line in std::io::stdin().lock().lines() {
            match line {
                Ok(l) if l.trim() == "step" => {}
                _ => break,
            }
            let t = Instant::now();
            step();
            let ms = 1e3 * t.elapsed().as_secs_f64();
            if writeln!(out, "{ms:.4}").and_then(|()| out.flush()).is_err() {
                break;
            }
        }
    }
}

/// The row of a served bench (`--serve`): no time (`NaN`), the driver has the figures.
const SERVED: FbStepTime = FbStepTime {
    ms_per_step: f64::NAN,
    gru_forward_ms: None,
    gru_backward_ms: None,
};

/// Two warm-up calls of `step`, then either [`serve_steps`] (`serve`; returns `None`) or the milliseconds
/// per call over `steps` calls. A GPU backend queues work, so each timing waits for `device`'s queue to
/// drain (`B::sync`). The fused engine's GRU profile (`nn::fused::memory::profile`) is reset before the timed calls.
fn timed_steps<B: burn::prelude::Backend>(
    device: &B::Device,
    steps: usize,
    serve: bool,
    mut step: impl FnMut(),
) -> Option<f64> {
    let sync = || B::sync(device).expect("the backend's queue failed");
    for _ in 0..2 {
        step();
    }
    sync();
    if serve {
        serve_steps(|| {
            step();
            sync();
        });
        return None;
    }
    crate::nn::fused::memory::profile::take();
    let t = Instant::now();
    for _ in 0..steps {
        step();
    }
    sync();
    Some(1e3 * t.elapsed().as_secs_f64() / steps as f64)
}

/// The sizes `fbm bench fb` times: (name, widths, batch, FB-M's window length L = L_B and GRU width).
/// "paper" is algorithms §7 (L = 32, GRU 512); "small" a size these CPUs train at in hours (L = 8, GRU 256).
pub const FB_SIZES: [(&str, crate::agents::core::nets::Archi, usize, usize, usize); 2] = [
    (
        "paper",
        crate::agents::core::nets::Archi::PAPER,
        512,
        32,
        512,
    ),
    (
        "small",
        crate::agents::core::nets::Archi {
            z_dim: 50,
            preprocessor_dim: 256,
            forward_hidden: 256,
            backward_hidden: 256,
            actor_hidden: 256,
        },
        256,
        8,
        256,
    ),
];

/// Which step `fbm bench fb` times for a method, read from its registry row: the FB family's step with
/// the inputs its networks read (FB and the oracle flat, FB-stack its 4 stacked pairs, FB-M a memory of
/// `model` over windows of `l`), or HILP's (φ as wide as B, ψ as F). `None` for a method without a step benchmark (HILP-M).
/// The benchmark builds the agent's networks directly rather than through `agents::build_agent`: it times
/// the bare update on fixed random inputs, without the batch sampling and preparation of a training step.
pub fn step_kind(
    method: crate::agents::Method,
    l: usize,
    gru_dim: usize,
    model: crate::agents::core::nets::MemoryModel,
) -> Option<StepKind> {
    use crate::agents::core::nets::{Inputs, MemoryConfig, StackConfig};
    use crate::agents::{Family, Reads};
    let e = method.entry();
    match (e.family, e.reads) {
        (Family::Fb, Reads::Flat) => Some(StepKind::Fb(Inputs::Flat)),
        // the paper's frame stacking is 4 at every size
        (Family::Fb, Reads::Stack) => Some(StepKind::Fb(Inputs::Stack(StackConfig::default()))),
        (Family::Fb, Reads::Memory) => Some(StepKind::Fb(Inputs::Memory(MemoryConfig {
            l,
            l_b: l,
            gru_dim,
            model,
            ..MemoryConfig::default()
        }))),
        (Family::Hilp, Reads::Flat) => Some(StepKind::Hilp),
        (Family::Hilp, Reads::Stack | Reads::Memory) => None,
    }
}

/// The step [`step_kind`] chose.
#[derive(Clone, Copy, Debug)]
pub enum StepKind {
    Fb(crate::agents::core::nets::Inputs),
    Hilp,
}

/// One row of `fbm bench fb`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct FbStepTime {
    /// Milliseconds per update (after two warm-up updates).
    pub ms_per_step: f64,
    /// Of which (fused engine, GRU memory only) the GRU forward passes and their backward passes through time.
    pub gru_forward_ms: Option<f64>,
    pub gru_backward_ms: Option<f64>,
}

/// The FB or FB-M update step, timed on the backend `B` at one size (walker dimensions).
pub struct FbStepBench {
    pub archi: crate::agents::core::nets::Archi,
    pub batch: usize,
    pub steps: usize,
    /// Flat (FB) or FB-M's memory.
    pub inputs: crate::agents::core::nets::Inputs,
    /// Time the hand-written CPU step instead of Burn's.
    pub fused: bool,
    /// Serve single timed steps on stdin/stdout ([`serve_steps`]) instead of timing `steps`.
    pub serve: bool,
    /// Burn: read the update's metrics back after every update (one host round trip each), as fbm did before
    /// issue 33; off, the metrics stay on the device as between the training loop's log steps.
    pub metrics_every_step: bool,
}

/// Network inputs of the widths `inputs` reads, uniform in [-1, 1) (windows for FB-M).
pub fn random_fb_inputs(
    inputs: crate::agents::core::nets::Inputs,
    n: usize,
    od: usize,
    ad: usize,
    rng: &mut StdRng,
) -> crate::agents::core::step::StepInputs {
    use crate::agents::core::step::{FlatBatch, StepInputs};
    let (sd, pd, bd) = (
        inputs.sa_dim(od, ad),
        inputs.pi_dim(od, ad),
        inputs.b_dim(od, ad),
    );
    let w = FlatBatch::random(n, sd, pd, bd, rng);
    let last = FlatBatch::random(n, od, od, 1, rng);
    let prefix = FlatBatch::random(n, sd - ad, 1, 1, rng).obs;
    StepInputs {
        obs: last.obs,
        sa: w.obs,
        next_obs: last.action,
        next_sa_prefix: prefix,
        next_pi: w.action,
        goal: w.goal,
        next_goal: w.next_goal,
        discount: w.discount,
        // windows' newest time indices spread over an episode (read by the transformer only)
        t: (0..n).map(|i| (i * 37) % 999).collect(),
    }
}

impl crate::backend::BackendTask for FbStepBench {
    type Output = FbStepTime;
    fn run<B: burn::tensor::backend::AutodiffBackend>(self, device: B::Device) -> FbStepTime {
        use crate::agents::fb::fused::FusedFb;
        use crate::agents::fb::{FbAgent, FbConfig};
        use crate::nn::fused::memory::profile;
        let n = self.batch;
        let cfg = FbConfig {
            archi: self.archi,
            batch_size: n,
            ..FbConfig::default()
        };
        let (od, ad) = (24, 6);
        let mut agent = FbAgent::<B>::with_inputs(cfg, self.inputs, od, ad, od, 0, &device);
        agent.read_metrics = self.metrics_every_step;
        let inputs = random_fb_inputs(self.inputs, n, od, ad, &mut StdRng::seed_from_u64(0));
        let mut fused = self.fused.then(|| FusedFb::from_agent(&agent));
        let mut rng = StdRng::seed_from_u64(1);
        let mut step = |rng: &mut StdRng| {
            let noise = cfg.draw_noise(n, cfg.archi.z_dim, ad, rng);
            match &mut fused {
                Some(f) => f.step(&inputs, &noise),
                None => agent.step(&inputs, &noise),
            }
        };
        let Some(ms_per_step) = timed_steps::<B>(&device, self.steps, self.serve, || {
            std::hint::black_box(step(&mut rng));
        }) else {
            return SERVED;
        };
        let per_step = |s: f64| 1e3 * s / self.steps as f64;
        let (fwd, bwd) = profile::take();
        let gru = self.fused
            && matches!(self.inputs, crate::agents::core::nets::Inputs::Memory(m) if m.model == crate::agents::core::nets::MemoryModel::Gru);
        FbStepTime {
            ms_per_step,
            gru_forward_ms: gru.then(|| per_step(fwd)),
            gru_backward_ms: gru.then(|| per_step(bwd)),
        }
    }
}

/// The HILP update step (algorithms §4.8), timed like [`FbStepBench`]: φ's hidden width is B's, ψ and the
/// actor are FB's F and actor (walker dimensions).
pub struct HilpStepBench {
    pub archi: crate::agents::core::nets::Archi,
    pub batch: usize,
    pub steps: usize,
    /// Time the hand-written CPU step instead of Burn's.
    pub fused: bool,
    /// Serve single timed steps on stdin/stdout ([`serve_steps`]) instead of timing `steps`.
    pub serve: bool,
    /// Burn: read the update's metrics back after every update (one host round trip each), as fbm did before
    /// issue 33; off, the metrics stay on the device as between the training loop's log steps.
    pub metrics_every_step: bool,
}

impl crate::backend::BackendTask for HilpStepBench {
    type Output = FbStepTime;
    fn run<B: burn::tensor::backend::AutodiffBackend>(self, device: B::Device) -> FbStepTime {
        use crate::agents::core::step::StepNoise;
        use crate::agents::hilp::fused::FusedHilp;
        use crate::agents::hilp::{HilpAgent, HilpConfig, HilpInputs};
        let n = self.batch;
        let cfg = HilpConfig {
            archi: self.archi,
            phi_hidden: self.archi.backward_hidden,
            batch_size: n,
            ..HilpConfig::default()
        };
        let (od, ad) = (24, 6);
        let mut agent = HilpAgent::<B>::new(cfg, od, ad, od, 0, &device);
        agent.read_metrics = self.metrics_every_step;
        let inputs = HilpInputs::random(n, od, ad, &mut StdRng::seed_from_u64(0));
        let mut fused = self.fused.then(|| FusedHilp::from_agent(&agent));
        let mut rng = StdRng::seed_from_u64(1);
        let d = cfg.archi.z_dim;
        let mut step = |rng: &mut StdRng| {
            let noise = StepNoise::sample(n, d, ad, cfg.z_mix_ratio, cfg.actor_noise_std, rng);
            match &mut fused {
                Some(f) => f.step(&inputs, &noise),
                None => agent.step(&inputs, &noise),
            }
        };
        let Some(ms_per_step) = timed_steps::<B>(&device, self.steps, self.serve, || {
            std::hint::black_box(step(&mut rng));
        }) else {
            return SERVED;
        };
        FbStepTime {
            ms_per_step,
            gru_forward_ms: None,
            gru_backward_ms: None,
        }
    }
}

/// The sizes `fbm bench rnd` times: (name, hidden width, batch); RND's output is half the hidden width
/// (URLB: 1024 → 512).
pub const RND_SIZES: [(&str, usize, usize); 2] = [("urlb", 1024, 1024), ("small", 256, 256)];

/// One row of `fbm bench rnd`: the cost of one collection env step split into its parts.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RndStepTime {
    /// `Env::step` (physics, observation, reward), ms per env step.
    pub env_ms: f64,
    /// The actor's forward pass for one observation, ms per env step.
    pub act_ms: f64,
    /// One RND + DDPG update, ms (one per `update_every` env steps).
    pub update_ms: f64,
    pub update_every: usize,
    /// Env steps per second after the seed steps: `1 / (env + act + update / update_every)`.
    pub steps_per_s: f64,
    /// Shares of an env step's time.
    pub physics_share: f64,
    pub update_share: f64,
    /// Implied hours for 1M and 10M env steps at this rate.
    pub hours_1m: f64,
    pub hours_10m: f64,
}

/// Times RND collection's parts on the backend `B` (or the fused engine) in `domain`.
pub struct RndStepBench {
    pub domain: Domain,
    pub hidden: usize,
    pub batch: usize,
    pub updates: usize,
    pub engine: crate::agents::Engine,
}

impl crate::backend::BackendTask for RndStepBench {
    type Output = Result<RndStepTime, EnvError>;
    fn run<B: burn::tensor::backend::AutodiffBackend>(
        self,
        device: B::Device,
    ) -> Result<RndStepTime, EnvError> {
        use crate::agents::rnd::{RndAgent, RndBatch, RndConfig, RndNoise, on_engine};
        let (od, ad) = (self.domain.obs_dim(), self.domain.act_dim());
        let cfg = RndConfig {
            hidden: self.hidden,
            rnd_rep_dim: self.hidden / 2,
            batch: self.batch,
            ..RndConfig::default()
        };
        let agent = RndAgent::<B>::new(cfg.clone(), od, ad, 0, &device);
        let mut engine = on_engine(agent, self.engine);
        // as the collection loop runs between progress reports: no loss read back
        engine.read_metrics(false);
        let mut rng = StdRng::seed_from_u64(0);
        // the env: one episode of random actions
        let mut env = Env::new(
            Task {
                domain: self.domain,
                index: 0,
            },
            0,
            Dynamics::default(),
        )?;
        let mut obs = vec![0.0f32; od];
        env.reset(&mut obs)?;
        let actions = random_actions(EPISODE_STEPS, ad, 1);
        let t = Instant::now();
        for s in 0..EPISODE_STEPS {
            env.step(&actions[s * ad..(s + 1) * ad], &mut obs)?;
        }
        let env_ms = 1e3 * t.elapsed().as_secs_f64() / EPISODE_STEPS as f64;
        let noise = vec![0.0f32; ad];
        let acts = 200;
        let t = Instant::now();
        for _ in 0..acts {
            std::hint::black_box(engine.act(&obs, &noise));
        }
        let act_ms = 1e3 * t.elapsed().as_secs_f64() / acts as f64;
        let n = self.batch;
        let draw = |k: usize, rng: &mut StdRng| -> Vec<f32> {
            (0..k).map(|_| rng.random_range(-1.0f32..1.0)).collect()
        };
        let batch = RndBatch {
            n,
            obs: draw(n * od, &mut rng),
            action: draw(n * ad, &mut rng),
            next_obs: draw(n * od, &mut rng),
        };
        let update = |engine: &mut dyn crate::agents::rnd::Explorer, rng: &mut StdRng| {
            let noise = RndNoise::draw(n, ad, &cfg, rng);
            engine.update(&batch, &noise)
        };
        update(engine.as_mut(), &mut rng);
        engine.stats();
        let t = Instant::now();
        for _ in 0..self.updates {
            std::hint::black_box(update(engine.as_mut(), &mut rng));
        }
        // a Burn engine's updates read nothing back: wait for its queue to drain (one read)
        engine.stats();
        let update_ms = 1e3 * t.elapsed().as_secs_f64() / self.updates as f64;
        let step_ms = env_ms + act_ms + update_ms / cfg.update_every as f64;
        let steps_per_s = 1e3 / step_ms;
        Ok(RndStepTime {
            env_ms,
            act_ms,
            update_ms,
            update_every: cfg.update_every,
            steps_per_s,
            physics_share: env_ms / step_ms,
            update_share: update_ms / cfg.update_every as f64 / step_ms,
            hours_1m: 1e6 / steps_per_s / 3600.0,
            hours_10m: 1e7 / steps_per_s / 3600.0,
        })
    }
}
