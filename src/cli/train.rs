//! `fbm train`, `fbm config`, `fbm eval`: progress bars over the library's training loop, and score tables.

use std::path::PathBuf;

use anyhow::Result;
use indicatif::ProgressBar;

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
    /// Rollouts per task (default: the run's eval.episodes).
    #[arg(long, value_parser = super::positive)]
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
    /// Labelled samples for task inference (default: the run's eval.labels).
    #[arg(long, value_parser = super::positive)]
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
    /// Seed of the labels, resets and occlusion (fbm eval's default: the seed of training's evaluation at the
    /// checkpoint's step, so that it prints that evaluation's returns; fbm prompt's default: 1).
    #[arg(long)]
    pub(crate) seed: Option<u64>,
    /// Backend of the forward passes: fused or ndarray (both evaluate on Burn's ndarray: the fused engine
    /// only trains), flex, wgpu or cuda, where compiled in (default: the run's).
    #[arg(long)]
    pub(crate) backend: Option<fbm::backend::Compute>,
    /// Print JSON on stdout.
    #[arg(long)]
    pub(crate) json: bool,
}

/// Progress bars for `fbm train`, on stderr; when it is not a terminal, where the bars hide, a plain line
/// every `FBM_PROGRESS_SECONDS` (30 s) and one at each evaluation instead.
pub(crate) struct Bars {
    collect: std::sync::Mutex<Option<ProgressBar>>,
    train: std::sync::Mutex<Option<ProgressBar>>,
    lines: super::LogLines,
    /// The training's first step, its last, and when it started (for the lines' rate and ETA).
    span: std::sync::Mutex<(u64, u64, std::time::Instant)>,
}

impl Bars {
    pub(crate) fn new() -> Bars {
        Bars {
            collect: Default::default(),
            train: Default::default(),
            lines: super::LogLines::new(),
            span: std::sync::Mutex::new((0, 0, std::time::Instant::now())),
        }
    }

    /// `step 12000/100000 (12%) | 55.2 steps/s | eta 26 min 35 s`.
    fn line_head(&self, step: u64) -> String {
        let (start, total, t0) = *self.span.lock().unwrap();
        let rate = (step - start.min(step)) as f64 / t0.elapsed().as_secs_f64().max(1e-9);
        let eta = total.saturating_sub(step) as f64 / rate.max(1e-9);
        format!(
            "step {step}/{total} ({:.0}%) | {} steps/s | eta {}",
            100.0 * step as f64 / total.max(1) as f64,
            super::rounded_rate(rate),
            super::human_duration(eta)
        )
    }
}

impl fbm::train::Progress for Bars {
    fn collect_start(&self, path: &std::path::Path, episodes: usize) {
        *self.collect.lock().unwrap() = Some(progress(
            episodes as u64,
            &format!("collecting {}", path.display()),
        ));
        if self.lines.on {
            eprintln!("collecting {} ({episodes} episodes)", path.display());
            self.lines.start();
        }
    }
    fn collect_tick(&self) {
        if let Some(b) = &*self.collect.lock().unwrap() {
            b.inc(1);
            if self.lines.due() {
                eprintln!(
                    "collecting: {}/{} episodes",
                    b.position(),
                    b.length().unwrap_or(0)
                );
            }
        }
    }
    fn collect_end(&self) {
        if let Some(b) = self.collect.lock().unwrap().take() {
            b.finish_and_clear();
        }
    }
    fn train_start(&self, start: u64, steps: u64) {
        let bar = progress(steps, "training");
        bar.set_style(super::bar_style(
            "{msg} [{bar:25}] {pos}/{len} {rate} eta {eta}",
        ));
        bar.set_position(start);
        *self.train.lock().unwrap() = Some(bar);
        *self.span.lock().unwrap() = (start, steps, std::time::Instant::now());
        if self.lines.on {
            self.lines.start();
        }
    }
    fn train_tick(&self, step: u64, m: &fbm::agents::Metrics, last_eval: Option<f64>) {
        let due = self.lines.due();
        if step % 10 != 0 && !due {
            if let Some(b) = &*self.train.lock().unwrap() {
                b.set_position(step);
            }
            return;
        }
        let ev = last_eval.map_or("–".to_string(), |x| format!("{x:.1}"));
        // the agent's losses, by name
        let losses: Vec<String> =
            m.0.iter()
                .filter_map(|(n, v)| n.strip_suffix("/loss").map(|n| format!("{n} {v:.2}")))
                .collect();
        if due {
            eprintln!(
                "{} | {} | last eval {ev}",
                self.line_head(step),
                losses.join(" ")
            );
        }
        if let Some(b) = &*self.train.lock().unwrap() {
            b.set_position(step);
            b.set_message(format!("{} | eval {ev}", losses.join(" ")));
        }
    }
    fn eval_end(&self, step: u64, all_task: f64) {
        if self.lines.on {
            eprintln!(
                "{} | evaluated: all-task mean return {all_task:.1}",
                self.line_head(step)
            );
            self.lines.start();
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
    let bars = Bars::new();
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
    if scores.is_empty() {
        // a resumed run that had already reached run.steps
        eprintln!(
            "{}: the run had already reached its last step; nothing was trained (`--set run.steps=N` with a larger N continues it; `fbm eval --checkpoint {}` evaluates it)",
            run_dir.display(),
            run_dir.display()
        );
    } else {
        print_scores(
            &format!("final evaluation ({})", run_dir.display()),
            &scores,
        );
    }
    Ok(())
}

pub(crate) fn evaluate(a: EvalArgs) -> Result<()> {
    use fbm::train;
    let fbm::train::Loaded {
        ckpt,
        state,
        cfg,
        kind,
        dataset,
        views,
    } = fbm::train::load_for_eval(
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
    // by default the draws of training's evaluation at this step, which this evaluation then reproduces
    let seed = a
        .model
        .seed
        .unwrap_or_else(|| train::eval_seed(cfg.run.seed, state.step));
    if !a.model.json {
        match a.model.seed {
            None => eprintln!(
                "seed {seed}: the draws of training's evaluation at step {} (its returns, if the options match the run's; --seed N for other draws)",
                state.step
            ),
            Some(_) => eprintln!("seed {seed}"),
        }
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
        seed,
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
                &serde_json::json!({"checkpoint": ckpt, "step": state.step, "seed": seed, "tasks": v})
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
