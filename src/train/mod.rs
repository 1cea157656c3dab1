//! `fbm train` and `fbm eval`: datasets in, run directories out (config, metrics CSVs, checkpoints);
//! [`tasks`] holds what runs on a loaded checkpoint (`fbm eval`, `fbm prompt`).
//! This layer wires `data`, `agents` and `env` together and is the only one that writes run files.

pub mod checkpoint;
pub mod config;
pub mod eval;
pub mod tasks;

pub use tasks::{
    EvalTask, Loaded, PromptOutput, PromptSource, PromptTask, PromptValues, load_for_eval,
    run_eval_task, run_prompt_task,
};

use std::fs::OpenOptions;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use burn::tensor::backend::AutodiffBackend;
use rand::SeedableRng;
use rand::rngs::StdRng;

use crate::agents::{Agent, Batch, BatchSpec, Dims, Metrics};
use crate::backend::{BackendTask, dispatch};
use crate::collect;
use crate::data::sampler::{
    HilpBatch, HilpWindowBatch, TransitionBatch, WindowBatch, gather_hilp, gather_hilp_windows,
    gather_transitions, gather_windows, plan_hilp_goals, plan_hilp_windows, plan_transitions,
    plan_windows,
};
use crate::data::views::Views;
use crate::data::{Dataset, store};
use config::TrainConfig;
use eval::{EpisodeReturn, EvalSpec};

/// Hooks for progress display (the CLI draws bars; tests pass no-ops).
pub trait Progress: Sync {
    fn collect_start(&self, _path: &Path, _episodes: usize) {}
    fn collect_tick(&self) {}
    fn collect_end(&self) {}
    fn train_start(&self, _start: u64, _steps: u64) {}
    fn train_tick(&self, _step: u64, _metrics: &Metrics, _last_eval: Option<f64>) {}
    fn checkpoint(&self, _step: u64) {}
    fn train_end(&self) {}
    fn eval_start(&self, _step: u64) {}
    /// After the evaluation at `step`: its all-task mean return.
    fn eval_end(&self, _step: u64, _all_task: f64) {}
}

pub struct NoProgress;
impl Progress for NoProgress {}

/// Loads (collecting first where the config says how) every dataset and returns their union, in the
/// config's order.
pub fn prepare_datasets(
    cfg: &TrainConfig,
    config_path: &Path,
    progress: &dyn Progress,
) -> Result<Dataset> {
    collect_missing(cfg, config_path, progress)?;
    let mut union: Option<Dataset> = None;
    for spec in &cfg.data.datasets {
        let ds = store::load(&spec.path)?;
        if ds.meta.domain != cfg.env.domain {
            bail!(
                "{}: a {} dataset, but the config trains on {} ({}): point [[data.datasets]] at a {} dataset",
                spec.path.display(),
                ds.meta.domain,
                cfg.env.domain,
                config_path.display(),
                cfg.env.domain
            );
        }
        match &mut union {
            None => union = Some(ds),
            Some(u) => u.extend(&ds),
        }
    }
    Ok(union.expect("validated: at least one dataset"))
}

/// Collects every missing dataset that has a `collect` entry; refuses, before collecting anything, when one
/// is missing without it. Sweep cells running at once may share missing datasets (every Table 4 cell of a
/// domain needs the same two): each process takes one that no other fbm process is collecting, so two
/// cells collect two files side by side, and waits (with a notice) only when every file still missing is
/// being collected by another process; a file that appeared meanwhile is not collected again.
fn collect_missing(cfg: &TrainConfig, config_path: &Path, progress: &dyn Progress) -> Result<()> {
    if let Some(spec) = cfg
        .data
        .datasets
        .iter()
        .find(|s| !s.path.exists() && s.collect.is_none())
    {
        bail!(
            "{}: dataset {} is missing; make it with `fbm collect --domain {} --episodes N --out {}` (or `fbm dataset import-exorl`), or add `collect = {{ agent = \"random\", episodes = 200 }}` to its [[data.datasets]] entry",
            config_path.display(),
            spec.path.display(),
            cfg.env.domain,
            spec.path.display()
        );
    }
    let mut pending: Vec<&config::DatasetSpec> = Vec::new();
    for spec in cfg.data.datasets.iter().filter(|s| !s.path.exists()) {
        // the same file named twice is collected once
        if !pending.iter().any(|p| p.path == spec.path) {
            pending.push(spec);
        }
    }
    while !pending.is_empty() {
        let mut free = None;
        for (i, spec) in pending.iter().enumerate() {
            if let Some(lock) = try_collection_lock(&spec.path)? {
                free = Some((i, lock));
                break;
            }
        }
        let (i, _lock) = match free {
            Some(f) => f,
            None => (0, collection_lock(&pending[0].path)?),
        };
        let spec = pending.remove(i);
        if !spec.path.exists() {
            collect_one(cfg, config_path, spec, progress)?;
        }
    }
    Ok(())
}

/// Collects one dataset as its `collect` entry says (the caller holds its lock).
fn collect_one(
    cfg: &TrainConfig,
    config_path: &Path,
    spec: &config::DatasetSpec,
    progress: &dyn Progress,
) -> Result<()> {
    let c = spec.collect.as_ref().expect("checked: a collect entry");
    progress.collect_start(&spec.path, c.episodes);
    let dynamics = spec.dynamics.unwrap_or_default();
    if c.agent == collect::Collector::Rnd {
        collect_rnd(cfg, config_path, spec, c, dynamics, progress)?;
    } else {
        if c.config.is_some() {
            bail!(
                "{}: `config` in the collect entry of {} belongs to agent = \"rnd\"; remove it",
                config_path.display(),
                spec.path.display()
            );
        }
        let ds = collect::random::collect(
            cfg.env.domain,
            c.agent,
            c.episodes,
            c.seed,
            dynamics,
            &|| progress.collect_tick(),
        )?;
        store::save(&ds, &spec.path)?;
    }
    progress.collect_end();
    Ok(())
}

/// A missing dataset collected by RND (`collect::rnd`), resuming an unfinished collection of the same settings.
fn collect_rnd(
    cfg: &TrainConfig,
    config_path: &Path,
    spec: &config::DatasetSpec,
    c: &config::CollectSpec,
    dynamics: crate::env::Dynamics,
    progress: &dyn Progress,
) -> Result<()> {
    use crate::collect::rnd::{RndCollectSpec, collect_rnd};
    let base = match &c.config {
        Some(p) => RndCollectSpec::load(p).with_context(|| {
            format!(
                "the collect entry of {} in {}",
                spec.path.display(),
                config_path.display()
            )
        })?,
        None => RndCollectSpec::new(cfg.env.domain, spec.path.clone()),
    };
    let rnd = RndCollectSpec {
        domain: cfg.env.domain,
        steps: c.episodes * crate::env::EPISODE_STEPS,
        out: spec.path.clone(),
        seed: c.seed,
        dynamics,
        ..base
    };
    let mut episodes = 0;
    collect_rnd(&rnd, &mut |p| {
        while episodes < p.episodes {
            progress.collect_tick();
            episodes += 1;
        }
    })?;
    Ok(())
}

/// The lock file `.NAME.lock` beside a dataset, opened (created when missing).
fn open_collection_lock(path: &Path) -> Result<(std::fs::File, PathBuf)> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let lock_path = path.with_file_name(format!(".{name}.lock"));
    if let Some(d) = lock_path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
    }
    let f = OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&lock_path)
        .with_context(|| format!("cannot open {}", lock_path.display()))?;
    Ok((f, lock_path))
}

/// The exclusive lock on `.NAME.lock` beside a dataset about to be collected, held until dropped, or `None`
/// while another fbm process holds it.
fn try_collection_lock(path: &Path) -> Result<Option<std::fs::File>> {
    let (f, lock_path) = open_collection_lock(path)?;
    Ok(take_lock(&f, &lock_path)?.then_some(f))
}

/// Takes `f`'s exclusive lock without waiting: true when taken, false while another process holds it.
fn take_lock(f: &std::fs::File, lock_path: &Path) -> Result<bool> {
    match f.try_lock() {
        Ok(()) => Ok(true),
        Err(std::fs::TryLockError::WouldBlock) => Ok(false),
        Err(std::fs::TryLockError::Error(e)) => {
            Err(e).with_context(|| format!("cannot lock {}", lock_path.display()))
        }
    }
}

/// The exclusive lock on `.NAME.lock` beside a dataset about to be collected, held until dropped; waits (with
/// a notice) while another fbm process holds it.
fn collection_lock(path: &Path) -> Result<std::fs::File> {
    let (f, lock_path) = open_collection_lock(path)?;
    if !take_lock(&f, &lock_path)? {
        eprintln!(
            "waiting for another fbm process collecting {} (it holds {})",
            path.display(),
            lock_path.display()
        );
        f.lock()
            .with_context(|| format!("cannot lock {}", lock_path.display()))?;
    }
    Ok(f)
}

/// A per-step random stream derived from (seed, step), so that a resumed run draws what an uninterrupted one
/// would have.
pub fn step_rng(seed: u64, step: u64) -> StdRng {
    StdRng::seed_from_u64(
        seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ step.wrapping_add(1).wrapping_mul(0xBF58_476D_1CE4_E5B9),
    )
}

/// `timing.csv` of a run directory: at each evaluation, the wall seconds the run's trainings have taken so
/// far (summed over resumed sittings, evaluations included; measured beside whatever else the machine ran)
/// and the worker threads of the sitting. Not part of any result's bytes: a rerun's other files are equal.
pub const TIMING_CSV: &str = "timing.csv";
const TIMING_HEADER: &str = "step,seconds,threads";

/// The seconds of `timing.csv`'s last row (0 without one).
fn last_timing_seconds(path: &Path) -> f64 {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| {
            t.lines()
                .skip(1)
                .filter_map(|l| l.split(',').nth(1)?.parse::<f64>().ok())
                .last()
        })
        .unwrap_or(0.0)
}

/// Appends a line to a CSV, writing the header first when the file is new.
fn append_csv(path: &Path, header: &str, line: &str) -> Result<()> {
    let new = !path.exists();
    let mut f = OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("cannot write {}", path.display()))?;
    let text = if new {
        format!("{header}\n{line}\n")
    } else {
        format!("{line}\n")
    };
    f.write_all(text.as_bytes())?;
    Ok(())
}

/// Keeps the header and the complete rows (as many fields as the header, newline-terminated) whose first
/// field, the step, is ≤ `step`: what a run killed at any moment after that checkpoint had written before
/// it. Rewritten atomically.
fn truncate_csv(path: &Path, step: u64) -> Result<()> {
    if !path.exists() {
        return Ok(());
    }
    let text = std::fs::read_to_string(path)?;
    let mut lines = text.split_inclusive('\n');
    let Some(header) = lines.next().filter(|h| h.ends_with('\n')) else {
        return Ok(std::fs::remove_file(path)?);
    };
    let fields = header.split(',').count();
    let mut out = String::from(header);
    for line in lines {
        let complete = line.ends_with('\n') && line.split(',').count() == fields;
        let keep = complete
            && line
                .split(',')
                .next()
                .and_then(|s| s.parse::<u64>().ok())
                .is_some_and(|s| s <= step);
        if keep {
            out += line;
        }
    }
    crate::atomic::write_file(
        path,
        |tmp| std::fs::write(tmp, &out).with_context(|| format!("cannot write {}", tmp.display())),
        |p, e| anyhow::Error::new(e).context(format!("cannot replace {}", p.display())),
    )
}

/// `step,<the agent's metric names>,steps_per_s`.
fn train_header(m: &Metrics) -> String {
    let mut h = String::from("step");
    for n in m.names() {
        h.push(',');
        h.push_str(n);
    }
    h + ",steps_per_s"
}

const EVAL_HEADER: &str = "step,task,episode,return,setting";

/// Everything a run needs, backend-independent.
pub struct RunPlan<'a> {
    pub cfg: TrainConfig,
    pub run_dir: PathBuf,
    pub dataset: Dataset,
    pub views: Views,
    /// Resume from this checkpoint.
    pub resume: Option<PathBuf>,
    pub progress: &'a dyn Progress,
}

/// The scores of the last evaluation: (setting, task, per-episode returns).
pub type EvalScores = Vec<(String, String, Vec<f64>)>;

struct TrainTask<'a>(RunPlan<'a>);

impl BackendTask for TrainTask<'_> {
    type Output = Result<EvalScores>;
    fn run<B: AutodiffBackend>(self, device: B::Device) -> Result<EvalScores> {
        run_loop::<B>(self.0, &device)
    }
}

/// The seed of training's evaluation at `step` (its labels, resets and occlusion draws): each evaluation of a
/// run draws anew, and `fbm eval` of the checkpoint saved at `step` uses the same seed by default, so that it
/// reproduces that evaluation's returns.
pub fn eval_seed(run_seed: u64, step: u64) -> u64 {
    run_seed ^ step.wrapping_mul(0x2545_F491_4F6C_DD1D)
}

fn run_eval(agent: &mut dyn Agent, plan: &RunPlan, step: u64) -> Result<EvalScores> {
    let cfg = &plan.cfg;
    plan.progress.eval_start(step);
    let model = agent.zero_shot();
    let tasks = cfg.tasks().map_err(anyhow::Error::msg)?;
    let mut scores = Vec::new();
    for d in cfg.eval_dynamics() {
        let spec = EvalSpec {
            dataset: &plan.dataset,
            views: &plan.views,
            tasks: &tasks,
            episodes: cfg.eval.episodes,
            labels: cfg.eval.labels,
            occlusion: cfg.views().0,
            dynamics: d,
            seed: eval_seed(cfg.run.seed, step),
        };
        let returns: Vec<EpisodeReturn> = eval::evaluate(model.as_ref(), &spec)?;
        let setting = cfg.setting(&d);
        let lines: Vec<String> = returns
            .iter()
            .map(|r| format!("{step},{},{},{},{setting}", r.task, r.episode, r.ret))
            .collect();
        if !lines.is_empty() {
            append_csv(
                &plan.run_dir.join("eval.csv"),
                EVAL_HEADER,
                &lines.join("\n"),
            )?;
        }
        for &t in &tasks {
            let v: Vec<f64> = returns
                .iter()
                .filter(|r| r.task == t)
                .map(|r| r.ret)
                .collect();
            scores.push((setting.clone(), t.name(), v));
        }
    }
    Ok(scores)
}

/// Samples the batch an agent asks for, reusing the previous batch's buffers.
fn sample(spec: BatchSpec, plan: &RunPlan, rng: &mut StdRng, spare: &mut Option<Batch>) -> Batch {
    sample_batch(spec, &plan.dataset, &plan.views, rng, spare)
}

/// Samples the batch `spec` asks for from `ds` under `views` with `rng` (the training loop's step stream), in
/// the buffers of `spare` when it holds a batch of the same kind.
pub fn sample_batch(
    spec: BatchSpec,
    ds: &Dataset,
    views: &Views,
    rng: &mut StdRng,
    spare: &mut Option<Batch>,
) -> Batch {
    match spec {
        BatchSpec::Transitions { batch } => {
            let mut out = match spare.take() {
                Some(Batch::Transitions(t)) => t,
                _ => TransitionBatch::default(),
            };
            let p = plan_transitions(ds, batch, 0, rng);
            gather_transitions(ds, views, &p, &mut out);
            Batch::Transitions(out)
        }
        BatchSpec::Windows { batch, window } => {
            let mut out = match spare.take() {
                Some(Batch::Windows(w)) => w,
                _ => WindowBatch::default(),
            };
            let p = plan_windows(ds, batch, rng);
            gather_windows(ds, views, window, &p, &mut out);
            Batch::Windows(out)
        }
        BatchSpec::Hilp { batch, goals } => {
            let mut out = match spare.take() {
                Some(Batch::Hilp(h)) => h,
                _ => HilpBatch::default(),
            };
            let p = plan_hilp_goals(ds, batch, goals, rng);
            gather_hilp(ds, views, goals, &p, &mut out);
            Batch::Hilp(out)
        }
        BatchSpec::HilpWindows {
            batch,
            goals,
            window,
        } => {
            let mut out = match spare.take() {
                Some(Batch::HilpWindows(h)) => h,
                _ => HilpWindowBatch::default(),
            };
            let p = plan_hilp_windows(ds, batch, goals, rng);
            gather_hilp_windows(ds, views, window, goals, &p, &mut out);
            Batch::HilpWindows(out)
        }
    }
}

fn run_loop<B: AutodiffBackend>(plan: RunPlan, device: &B::Device) -> Result<EvalScores> {
    let cfg = plan.cfg.clone();
    let ds = &plan.dataset;
    let dims = Dims {
        obs: ds.meta.obs_dim,
        act: ds.meta.act_dim,
        goal: ds.meta.obs_dim,
    };
    let engine = cfg.run.backend.engine;
    let (mut agent, start) = match &plan.resume {
        Some(dir) => {
            let (agent, state, _) = checkpoint::load_agent::<B>(dir, engine, device)?;
            crate::atomic::remove_partials(&plan.run_dir.join("checkpoints"));
            truncate_csv(&plan.run_dir.join("train.csv"), state.step)?;
            truncate_csv(&plan.run_dir.join("eval.csv"), state.step)?;
            truncate_csv(&plan.run_dir.join(TIMING_CSV), state.step)?;
            (agent, state.step)
        }
        None => (
            crate::agents::build_agent::<B>(
                cfg.run.method,
                &cfg.agent,
                dims,
                engine,
                cfg.run.seed,
                device,
            )?,
            0,
        ),
    };
    let ckpt = plan.run_dir.join("checkpoints");
    let mut last = Vec::new();
    let mut last_score = None;
    let all_task = |s: &EvalScores| -> f64 {
        crate::report::stats::all_task_score(s.iter().map(|(_, _, v)| v.as_slice()))
    };
    // the wall time of this run's trainings so far (earlier sittings' from timing.csv), for `timing.csv`
    let timing = plan.run_dir.join(TIMING_CSV);
    let earlier = last_timing_seconds(&timing);
    let t0 = Instant::now();
    let record_time = |step: u64| {
        append_csv(
            &timing,
            TIMING_HEADER,
            &format!(
                "{step},{:.1},{}",
                earlier + t0.elapsed().as_secs_f64(),
                rayon::current_num_threads()
            ),
        )
    };
    if start == 0 && cfg.eval.every > 0 {
        last = run_eval(agent.as_mut(), &plan, 0)?;
        last_score = Some(all_task(&last));
        record_time(0)?;
    }
    plan.progress.train_start(start, cfg.run.steps);
    let train_csv = plan.run_dir.join("train.csv");
    let spec = agent.batch_spec();
    let mut spare = None;
    let mut window = Instant::now();
    let mut window_steps = 0u64;
    let every = std::time::Duration::from_secs_f64(cfg.run.checkpoint_minutes * 60.0);
    let mut last_checkpoint = Instant::now();
    // the metrics of the last step that read them: a Burn agent reads its losses back to the host (a wait for
    // the device) at log steps only, where they are written, checked for NaN and shown
    let mut m = Metrics::default();
    for step in start..cfg.run.steps {
        let done = step + 1;
        let log_now = done % cfg.run.log_every.max(1) == 0 || done == cfg.run.steps;
        let mut rng = step_rng(cfg.run.seed, step);
        let batch = sample(spec, &plan, &mut rng, &mut spare);
        agent.read_metrics(log_now);
        let step_metrics = agent.step(&batch, &mut rng);
        spare = Some(batch);
        if !step_metrics.0.is_empty() {
            m = step_metrics;
        }
        if let Some((name, value)) = m.non_finite() {
            bail!(
                "training diverged by step {done}: {name} is {value} (lower the agent's lr or check the dataset)"
            );
        }
        window_steps += 1;
        if log_now {
            let sps = window_steps as f64 / window.elapsed().as_secs_f64();
            let mut line = done.to_string();
            for (_, v) in &m.0 {
                line += &format!(",{v}");
            }
            append_csv(&train_csv, &train_header(&m), &format!("{line},{sps:.2}"))?;
            window = Instant::now();
            window_steps = 0;
        }
        let eval_now = (cfg.eval.every > 0 && done % cfg.eval.every == 0) || done == cfg.run.steps;
        if eval_now {
            last = run_eval(agent.as_mut(), &plan, done)?;
            let score = all_task(&last);
            last_score = Some(score);
            plan.progress.eval_end(done, score);
            record_time(done)?;
            checkpoint::save(
                agent.as_mut(),
                &cfg,
                dims,
                done,
                &ckpt.join(format!("step_{done}")),
            )?;
        }
        let timer = cfg.run.checkpoint_minutes > 0.0 && last_checkpoint.elapsed() >= every;
        if eval_now || timer {
            plan.progress.checkpoint(done);
            checkpoint::save(agent.as_mut(), &cfg, dims, done, &ckpt.join("latest"))?;
            last_checkpoint = Instant::now();
        }
        plan.progress.train_tick(done, &m, last_score);
    }
    plan.progress.train_end();
    Ok(last)
}

/// Runs a training plan on the configured backend.
pub fn run(plan: RunPlan) -> Result<EvalScores> {
    let kind = plan.cfg.run.backend.backend;
    dispatch(kind, TrainTask(plan))?
}

/// Where a `fbm train` starts: a config (fresh run) or a run directory (resume), with `--set` overrides.
pub struct RunStart {
    pub cfg: TrainConfig,
    /// The file the config came from (named in errors).
    pub config_path: PathBuf,
    pub run_dir: PathBuf,
    /// The checkpoint to resume from.
    pub resume: Option<PathBuf>,
}

impl RunStart {
    /// `resume` is a run directory: its latest checkpoint's config (overrides may raise `run.steps`);
    /// otherwise `config` (required) and the run directory `out` (default: [`default_run_dir`]).
    pub fn new(
        config: Option<&Path>,
        out: Option<PathBuf>,
        resume: Option<&Path>,
        set: &[String],
    ) -> Result<RunStart> {
        match resume {
            Some(dir) => {
                let (ckpt, _, cfg) = checkpoint::resolve_intact(dir)?;
                let path = ckpt.join("config.toml");
                let cfg = TrainConfig::parse(&cfg.to_toml(), &path, set)?;
                Ok(RunStart {
                    cfg,
                    config_path: path,
                    run_dir: dir.to_path_buf(),
                    resume: Some(ckpt),
                })
            }
            None => {
                let path = config.context("give --config FILE or --resume RUN_DIR")?;
                let cfg = TrainConfig::load(path, set)?;
                let run_dir = out.unwrap_or_else(|| default_run_dir(&cfg));
                Ok(RunStart {
                    cfg,
                    config_path: path.to_path_buf(),
                    run_dir,
                    resume: None,
                })
            }
        }
    }
}

/// The run directory name: `{domain}__{method}__{setting}__{seed}__{unix time}`.
pub fn default_run_dir(cfg: &TrainConfig) -> PathBuf {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let setting = cfg.setting(&cfg.eval_dynamics()[0]);
    PathBuf::from("runs").join(format!(
        "{}__{}__{}__{}__{t}",
        cfg.env.domain,
        cfg.run.method.name(),
        setting,
        cfg.run.seed
    ))
}

/// Creates the run directory with its resolved config and `run.json` (what `fbm report` reads).
pub fn init_run_dir(cfg: &TrainConfig, dir: &Path) -> Result<()> {
    if dir.exists() {
        bail!(
            "{} already exists: pass another --out, or --resume {} to continue that run",
            dir.display(),
            dir.display()
        );
    }
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    std::fs::write(dir.join("config.toml"), cfg.to_toml())?;
    let setting = cfg.setting(&cfg.eval_dynamics()[0]);
    let run = serde_json::json!({"method": cfg.run.method.name(), "domain": cfg.env.domain.name(), "setting": setting, "seed": cfg.run.seed});
    std::fs::write(dir.join("run.json"), serde_json::to_string_pretty(&run)?)?;
    write_dataset_record(cfg, dir)
}

/// `datasets.json` of a run directory: where this machine held the run's datasets when training began (the
/// directory training ran in, and each dataset's absolute path), so that `fbm eval`, `prompt` and `render`
/// find them from any directory (`tasks::locate_datasets`). Machine-specific: `fbm sweep export` leaves it.
pub const DATASET_RECORD: &str = "datasets.json";

fn write_dataset_record(cfg: &TrainConfig, dir: &Path) -> Result<()> {
    let cwd = std::env::current_dir().context("cannot read the current directory")?;
    let datasets: Vec<serde_json::Value> = cfg
        .data
        .datasets
        .iter()
        .map(|d| {
            let abs = std::fs::canonicalize(&d.path).unwrap_or_else(|_| cwd.join(&d.path));
            serde_json::json!({"path": d.path, "absolute": abs})
        })
        .collect();
    let record = serde_json::json!({"cwd": cwd, "datasets": datasets});
    std::fs::write(
        dir.join(DATASET_RECORD),
        serde_json::to_string_pretty(&record)?,
    )
    .with_context(|| format!("cannot write {}", dir.join(DATASET_RECORD).display()))
}
