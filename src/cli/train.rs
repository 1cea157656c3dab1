//! `fbm train`, `fbm config`, `fbm eval`: progress bars over the library's training loop, and score tables.

use std::path::PathBuf;

use anyhow::Result;
use indicatif::{ProgressBar, ProgressStyle};

use fbm::env::{Dynamics, Occlusion, Task};
use fbm::report::stats::{iqm, mean};

use super::{print_scores, progress};

#[derive(clap::Args, Debug)]
pub(crate) struct TrainArgs {
    /// Config file (TOML), e.g. configs/walker_noisy.toml.
    #[arg(long, required_unless_present = "resume")]
    config: Option<PathBuf>,
    /// Override a config value: `section.key=value` (repeatable), e.g. `--set run.steps=1000`.
    #[arg(long = "set")]
    set: Vec<String>,
    /// Run directory (default: runs/{domain}__{method}__{setting}__{seed}__{time}).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue the run in this directory from its latest checkpoint (its config; `--set` may raise run.steps).
    #[arg(long, conflicts_with_all = ["config", "out"])]
    resume: Option<PathBuf>,
    /// Backend override: ndarray, flex, wgpu, cuda or fused (the hand-written CPU step).
    #[arg(long)]
    backend: Option<fbm::backend::Compute>,
}

#[derive(clap::Args, Debug)]
pub(crate) struct ConfigArgs {
    /// Config file (TOML).
    #[arg(long)]
    config: PathBuf,
    /// Override a config value: `section.key=value` (repeatable).
    #[arg(long = "set")]
    set: Vec<String>,
}

#[derive(clap::Args, Debug)]
pub(crate) struct EvalArgs {
    /// Tasks to evaluate (comma-separated; default: the run's).
    #[arg(long, value_delimiter = ',')]
    tasks: Vec<String>,
    /// Rollouts per task.
    #[arg(long)]
    episodes: Option<usize>,
    #[command(flatten)]
    pub(crate) model: ModelArgs,
}

/// What `fbm eval` and `fbm prompt` share: the checkpoint, how its rollouts run, and the output.
#[derive(clap::Args, Debug)]
pub(crate) struct ModelArgs {
    /// A checkpoint directory, or a run directory (its checkpoints/latest).
    #[arg(long)]
    pub(crate) checkpoint: PathBuf,
    /// Labelled samples for task inference.
    #[arg(long)]
    pub(crate) labels: Option<usize>,
    /// The run's dataset where it lies elsewhere on this machine (default: the path in the run's config;
    /// for a run trained on one dataset).
    #[arg(long)]
    pub(crate) dataset: Option<PathBuf>,
    /// Occlusion of the rollouts' observations (default: the run's F/π occlusion).
    #[arg(long)]
    pub(crate) occlusion: Option<Occlusion>,
    /// Dynamics of the rollouts and of the task labels' relabelling.
    #[arg(long, default_value = "1.0")]
    pub(crate) dynamics: Dynamics,
    /// Seed of the labels, resets and occlusion.
    #[arg(long, default_value_t = 1)]
    pub(crate) seed: u64,
    /// Backend: ndarray, flex or wgpu (default: the run's).
    #[arg(long)]
    pub(crate) backend: Option<fbm::backend::Compute>,
    /// Print JSON on stdout.
    #[arg(long)]
    pub(crate) json: bool,
}

/// Progress bars for `fbm train`, on stderr, hidden when it is not a terminal.
pub(crate) struct Bars {
    collect: std::sync::Mutex<Option<ProgressBar>>,
    train: std::sync::Mutex<Option<ProgressBar>>,
}

impl fbm::train::Progress for Bars {
    fn collect_start(&self, path: &std::path::Path, episodes: usize) {
        *self.collect.lock().unwrap() = Some(progress(
            episodes as u64,
            &format!("collecting {}", path.display()),
        ));
    }
    fn collect_tick(&self) {
        if let Some(b) = &*self.collect.lock().unwrap() {
            b.inc(1);
        }
    }
    fn collect_end(&self) {
        if let Some(b) = self.collect.lock().unwrap().take() {
            b.finish_and_clear();
        }
    }
    fn train_start(&self, start: u64, steps: u64) {
        let bar = progress(steps, "training");
        bar.set_style(
            ProgressStyle::with_template("{msg} [{bar:25}] {pos}/{len} {per_sec} eta {eta}")
                .unwrap()
                .progress_chars("=> "),
        );
        bar.set_position(start);
        *self.train.lock().unwrap() = Some(bar);
    }
    fn train_tick(&self, step: u64, m: &fbm::agents::Metrics, last_eval: Option<f64>) {
        if let Some(b) = &*self.train.lock().unwrap() {
            b.set_position(step);
            if step % 10 == 0 {
                let ev = last_eval.map_or("–".to_string(), |x| format!("{x:.1}"));
                // the agent's losses, by name
                let losses: Vec<String> =
                    m.0.iter()
                        .filter_map(|(n, v)| n.strip_suffix("/loss").map(|n| format!("{n} {v:.2}")))
                        .collect();
                b.set_message(format!("{} | eval {ev}", losses.join(" ")));
            }
        }
    }
    fn checkpoint(&self, step: u64) {
        if let Some(b) = &*self.train.lock().unwrap() {
            b.set_message(format!("checkpoint at step {step}"));
        }
    }
    fn train_end(&self) {
        if let Some(b) = self.train.lock().unwrap().take() {
            b.finish_and_clear();
        }
    }
    fn eval_start(&self, step: u64) {
        if let Some(b) = &*self.train.lock().unwrap() {
            b.set_message(format!("evaluating at step {step}"));
        }
    }
}

/// A new run's `--backend` as one more `--set run.backend=…`, so that the config is checked with the backend it
/// will train on (a config naming the fused engine, with a memory only Burn has, trains with `--backend ndarray`).
fn with_backend(
    set: &[String],
    backend: Option<fbm::backend::Compute>,
    new_run: bool,
) -> Vec<String> {
    let mut set = set.to_vec();
    if let (Some(b), true) = (backend, new_run) {
        set.push(format!("run.backend={b}"));
    }
    set
}

pub(crate) fn train(a: TrainArgs) -> Result<()> {
    use fbm::train;
    let train::RunStart {
        mut cfg,
        config_path,
        run_dir,
        resume,
    } = train::RunStart::new(
        a.config.as_deref(),
        a.out.clone(),
        a.resume.as_deref(),
        &with_backend(&a.set, a.backend, a.resume.is_none()),
    )?;
    // a new run's --backend went in as run.backend above; a resumed run takes its stored config's
    if let (Some(b), Some(_)) = (a.backend, &a.resume) {
        cfg.run.backend = b;
        cfg.validate(&config_path)?;
    }
    anyhow::ensure!(
        cfg.run.backend.compiled(),
        fbm::backend::MissingBackend(cfg.run.backend.backend)
    );
    let bars = Bars {
        collect: Default::default(),
        train: Default::default(),
    };
    let dataset = train::prepare_datasets(&cfg, &config_path, &bars)?;
    let (f, b) = cfg.views();
    let views = fbm::data::views::Views::new(&dataset, f, b, cfg.run.seed);
    if resume.is_none() {
        train::init_run_dir(&cfg, &run_dir)?;
    }
    eprintln!(
        "training {} on {} ({} episodes, {} transitions), backend {}, run directory {}",
        cfg.run.method.name(),
        cfg.env.domain,
        dataset.episodes(),
        dataset.transitions(),
        cfg.run.backend,
        run_dir.display()
    );
    let scores = train::run(train::RunPlan {
        cfg,
        run_dir: run_dir.clone(),
        dataset,
        views,
        resume,
        progress: &bars,
    })?;
    print_scores(
        &format!("final evaluation ({})", run_dir.display()),
        &scores,
    );
    Ok(())
}

/// What evaluating a checkpoint needs: the checkpoint, its state and config, the Burn backend to run on
/// (`backend`, or the run's), and the run's dataset with its views.
pub(crate) struct Loaded {
    pub ckpt: PathBuf,
    pub state: fbm::train::checkpoint::CheckpointState,
    pub cfg: fbm::train::config::TrainConfig,
    pub kind: fbm::backend::BackendKind,
    pub dataset: fbm::data::Dataset,
    pub views: fbm::data::views::Views,
}

/// Resolves a checkpoint (or a run directory's latest) and loads the dataset task inference reads.
/// `dataset` replaces the path of the run's one dataset.
pub(crate) fn load_for_eval(
    checkpoint: &std::path::Path,
    backend: Option<fbm::backend::Compute>,
    dataset: Option<&std::path::Path>,
) -> Result<Loaded> {
    use fbm::train;
    let ckpt = train::checkpoint::resolve(checkpoint)?;
    let (state, mut cfg) = train::checkpoint::read_state(&ckpt)?;
    if let Some(path) = dataset {
        anyhow::ensure!(
            cfg.data.datasets.len() == 1,
            "{}: the run trained on {} datasets; --dataset replaces the path of a run's one dataset",
            ckpt.display(),
            cfg.data.datasets.len()
        );
        cfg.data.datasets[0].path = path.to_path_buf();
        cfg.data.datasets[0].collect = None;
    }
    // evaluation runs on a Burn backend (the fused engine trains only)
    let kind = backend.unwrap_or(cfg.run.backend).backend;
    anyhow::ensure!(kind.compiled(), fbm::backend::MissingBackend(kind));
    let mut missing = cfg.data.datasets.iter().filter(|d| !d.path.exists());
    if let Some(d) = missing.next() {
        anyhow::bail!(
            "{}: the run's dataset {} is missing; task inference needs its labelled states (`--dataset PATH` of `fbm eval` or `fbm prompt` names where it lies on this machine)",
            ckpt.display(),
            d.path.display()
        );
    }
    let dataset = train::prepare_datasets(&cfg, &ckpt.join("config.toml"), &train::NoProgress)?;
    let (f, b) = cfg.views();
    let views = fbm::data::views::Views::new(&dataset, f, b, cfg.run.seed);
    Ok(Loaded {
        ckpt,
        state,
        cfg,
        kind,
        dataset,
        views,
    })
}

pub(crate) fn evaluate(a: EvalArgs) -> Result<()> {
    use fbm::train;
    let Loaded {
        ckpt,
        state,
        cfg,
        kind,
        dataset,
        views,
    } = load_for_eval(
        &a.model.checkpoint,
        a.model.backend,
        a.model.dataset.as_deref(),
    )?;
    let f = cfg.views().0;
    let tasks = if a.tasks.is_empty() {
        cfg.tasks().map_err(anyhow::Error::msg)?
    } else {
        a.tasks
            .iter()
            .map(|t| t.parse::<Task>())
            .collect::<Result<Vec<_>, _>>()?
    };
    if let Some(t) = tasks.iter().find(|t| t.domain != cfg.env.domain) {
        anyhow::bail!(
            "task {t} is not a {} task (the checkpoint's domain)",
            cfg.env.domain
        );
    }
    let task = train::EvalTask {
        checkpoint: ckpt.clone(),
        dataset: &dataset,
        views: &views,
        cfg: &cfg,
        tasks,
        episodes: a.episodes.unwrap_or(cfg.eval.episodes),
        labels: a.model.labels.unwrap_or(cfg.eval.labels),
        occlusion: a.model.occlusion.unwrap_or(f),
        dynamics: a.model.dynamics,
        seed: a.model.seed,
    };
    let returns = train::run_eval_task(kind, task)?;
    let mut rows: Vec<(String, String, Vec<f64>)> = Vec::new();
    for r in &returns {
        match rows.iter_mut().find(|x| x.1 == r.task.name()) {
            Some(x) => x.2.push(r.ret),
            None => rows.push((cfg.setting(&a.model.dynamics), r.task.name(), vec![r.ret])),
        }
    }
    if a.model.json {
        let v: Vec<_> = rows
            .iter()
            .map(|(s, t, v)| serde_json::json!({"setting": s, "task": t, "mean": mean(v), "iqm": iqm(v), "returns": v}))
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({"checkpoint": ckpt, "step": state.step, "tasks": v})
            )?
        );
    } else {
        print_scores(&format!("{} at step {}", ckpt.display(), state.step), &rows);
    }
    Ok(())
}

/// `fbm config`: the resolved config on stdout.
pub(crate) fn config(a: ConfigArgs) -> Result<()> {
    let cfg = fbm::train::config::TrainConfig::load(&a.config, &a.set)?;
    print!("{}", cfg.to_toml());
    Ok(())
}
