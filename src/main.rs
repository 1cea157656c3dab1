//! The `fbm` command line: wires the library's modules together. Logs and progress go to stderr,
//! machine-readable output to stdout.

use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use fbm::env::{Domain, Dynamics, Occlusion, Task, mujoco_version};
use fbm::report::stats::{iqm, mean};

/// Zero-shot RL under partial observability: behaviour foundation models on the ExORL DeepMind-Control tasks.
#[derive(Parser, Debug)]
#[command(name = "fbm", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Train an agent offline from a config; writes a run directory (config, train.csv, eval.csv, checkpoints).
    Train(TrainArgs),
    /// Print a config fully resolved (its `extends` chain, `--set` overrides and every default written out),
    /// as `fbm train` would run it.
    Config(ConfigArgs),
    /// Evaluate a checkpoint zero-shot: infer z per task from labelled dataset states, roll out, print returns.
    Eval(EvalArgs),
    /// Roll out a uniform random policy and print every task's return (mean and IQM over episodes).
    Rollout(RolloutArgs),
    /// Inspect the simulator: replay actions from a physics state, relabel stored states, list tasks.
    #[command(subcommand)]
    Env(EnvCommand),
    /// Collect a reward-free dataset in the simulator (episodes in parallel, deterministic under --seed).
    Collect(CollectArgs),
    /// Datasets: import ExORL data, show what a dataset holds.
    #[command(subcommand)]
    Dataset(DatasetCommand),
    /// Reports from evaluation scores: IQM with stratified bootstrap CIs, the paper's tables, figures.
    Report(ReportArgs),
    /// Throughput benchmarks of the hot paths (single thread).
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(clap::Args, Debug)]
struct RolloutArgs {
    /// Domain to roll out: walker, cheetah or quadruped.
    #[arg(long, default_value = "walker")]
    domain: Domain,
    /// Number of 1000-step episodes (run in parallel over the available cores).
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Seed of the reset, occlusion and policy streams.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Observation occlusion: none, noisy[:std] (default std 0.2) or flickering[:p] (default p 0.2).
    #[arg(long, default_value = "none")]
    occlusion: Occlusion,
    /// Changed dynamics: `mass=K,damping=K[,set_const=false]` or a bare K for both.
    #[arg(long, default_value = "1.0")]
    dynamics: Dynamics,
    /// Print the table as JSON on stdout instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args, Debug)]
struct TrainArgs {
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
    /// Backend override: ndarray, flex, wgpu or fused (the hand-written CPU step).
    #[arg(long)]
    backend: Option<fbm::backend::Compute>,
}

#[derive(clap::Args, Debug)]
struct ConfigArgs {
    /// Config file (TOML).
    #[arg(long)]
    config: PathBuf,
    /// Override a config value: `section.key=value` (repeatable).
    #[arg(long = "set")]
    set: Vec<String>,
}

#[derive(clap::Args, Debug)]
struct EvalArgs {
    /// A checkpoint directory, or a run directory (its checkpoints/latest).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Tasks to evaluate (comma-separated; default: the run's).
    #[arg(long, value_delimiter = ',')]
    tasks: Vec<String>,
    /// Rollouts per task.
    #[arg(long)]
    episodes: Option<usize>,
    /// Labelled samples for task inference.
    #[arg(long)]
    labels: Option<usize>,
    /// Occlusion of the rollouts' observations (default: the run's F/π occlusion).
    #[arg(long)]
    occlusion: Option<Occlusion>,
    /// Evaluation dynamics (default: nominal).
    #[arg(long, default_value = "1.0")]
    dynamics: Dynamics,
    /// Seed of the labels, resets and occlusion.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Backend: ndarray, flex or wgpu (default: the run's).
    #[arg(long)]
    backend: Option<fbm::backend::Compute>,
    /// Print JSON on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args, Debug)]
struct CollectArgs {
    /// Domain to collect in: walker, cheetah or quadruped.
    #[arg(long)]
    domain: Domain,
    /// Behaviour policy: random (uniform actions) or rnd (arrives with the agents).
    #[arg(long, default_value = "random")]
    agent: fbm::data::collect::Collector,
    /// Number of 1000-step episodes.
    #[arg(long)]
    episodes: usize,
    /// Output dataset file (Parquet); written atomically.
    #[arg(long)]
    out: PathBuf,
    /// Changed dynamics: `mass=K,damping=K[,set_const=false]` or a bare K for both.
    #[arg(long, default_value = "1.0")]
    dynamics: Dynamics,
    /// Seed of the reset and policy streams.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(clap::Args, Debug)]
struct ReportArgs {
    /// Run directories (each with eval.csv and run.json).
    runs: Vec<PathBuf>,
    /// A tidy scores file instead: columns method,domain,setting,task,seed,step,episode,return.
    #[arg(long, conflicts_with = "runs")]
    scores: Option<PathBuf>,
    /// Output folder: tables.md, summary.csv, summary.json, report.json and figures (SVG and PNG).
    #[arg(long)]
    out: PathBuf,
    /// Normalise every score by this (oracle, MDP) method's per-task score.
    #[arg(long)]
    normalise_by: Option<String>,
    /// Bootstrap replicates of the aggregate CIs.
    #[arg(long, default_value_t = 50_000)]
    reps: usize,
    /// Bootstrap replicates per step of the learning-curve bands.
    #[arg(long, default_value_t = 2_000)]
    curve_reps: usize,
    /// Bootstrap replicates of probabilities of improvement (rliable's README uses 2,000).
    #[arg(long, default_value_t = 2_000)]
    poi_reps: usize,
    /// Seed of the bootstrap.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Probability of improvement of method A over method B, as `A:B` (repeatable).
    #[arg(long)]
    poi: Vec<String>,
    /// Skip the figures.
    #[arg(long)]
    no_figures: bool,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Subcommand, Debug)]
enum DatasetCommand {
    /// Convert an ExORL folder of `episode_*_*.npz` files (or its parent holding `buffer/`) to the native store.
    ImportExorl {
        /// The ExORL dataset folder, e.g. datasets/walker/rnd (holding buffer/) or the buffer folder itself.
        src: PathBuf,
        /// Domain the data belongs to; every array's dimensions are checked against it.
        #[arg(long)]
        domain: Domain,
        /// Output dataset file (Parquet); written atomically.
        #[arg(long)]
        out: PathBuf,
        /// Import only the first N episodes (sorted by index).
        #[arg(long)]
        max_episodes: Option<usize>,
    },
    /// Episodes, transitions, dimensions, provenance and size of a dataset.
    Info {
        /// Dataset file.
        path: PathBuf,
        /// Print JSON on stdout.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand, Debug)]
enum EnvCommand {
    /// Impose a physics state, apply normalised actions, print observation, physics and every task's reward per
    /// step. Input: `{"domain": "walker", "physics": [..], "actions": [[..], ..]}`.
    Replay {
        /// JSON input file.
        #[arg(long)]
        input: PathBuf,
    },
    /// Relabel stored physics states with every task's reward and the observation there. Input:
    /// `{"domain": "quadruped", "states": [[..], ..]}`.
    Relabel {
        /// JSON input file.
        #[arg(long)]
        input: PathBuf,
    },
    /// List the registered tasks with their dimensions and the linked MuJoCo version.
    Tasks,
}

#[derive(Subcommand, Debug)]
enum BenchCommand {
    /// The FB update step (ms/step) at the paper's sizes and at a small CPU size (widths 256, batch 256), per
    /// backend; compare with benches/reference/fb_step.py (PyTorch) via scripts/bench_fb.sh.
    Fb {
        /// Backends to time (those compiled in; default: all compiled).
        #[arg(long, value_delimiter = ',')]
        backends: Vec<fbm::backend::Compute>,
        /// Timed updates per size.
        #[arg(long, default_value_t = 10)]
        steps: usize,
        /// Sizes to time: paper, small (default: both).
        #[arg(long, value_delimiter = ',')]
        sizes: Vec<String>,
        /// Print JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Report statistics on 6 methods × 12 tasks × 5 seeds (synthetic scores): the full summary with CIs.
    Report {
        /// Bootstrap replicates.
        #[arg(long, default_value_t = 50_000)]
        reps: usize,
        /// Also write the synthetic scores as a tidy CSV here (input for `fbm report --scores`).
        #[arg(long)]
        write_scores: Option<PathBuf>,
        /// Print JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Dataset save/load time and memory (a walker-sized dataset), and window / transition sampling rates.
    Data {
        /// Episodes of 1000 transitions (1000 = 1M transitions).
        #[arg(long, default_value_t = 1000)]
        episodes: usize,
        /// Folder for the temporary dataset file.
        #[arg(long, default_value = "datasets")]
        dir: PathBuf,
        /// Print JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Control steps per second of raw physics and of the full env step, per domain.
    Env {
        /// Control steps timed per round and domain.
        #[arg(long, default_value_t = 20_000)]
        steps: usize,
        /// Rounds (raw and env interleaved); the best of each is reported.
        #[arg(long, default_value_t = 3)]
        rounds: usize,
        /// Domains to benchmark (default: all three).
        #[arg(long, value_delimiter = ',')]
        domains: Vec<Domain>,
        /// Print JSON on stdout.
        #[arg(long)]
        json: bool,
    },
}

/// A progress bar on stderr, hidden when stderr is not a terminal.
fn progress(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    if !std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} {per_sec} eta {eta}")
            .unwrap()
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

fn rollout(a: RolloutArgs) -> Result<()> {
    anyhow::ensure!(a.episodes > 0, "--episodes must be at least 1");
    let task = Task {
        domain: a.domain,
        index: 0,
    };
    let bar = progress(a.episodes as u64, &format!("{} random policy", a.domain));
    let episodes = fbm::rollout::random_policy_returns(
        task,
        a.episodes,
        a.seed,
        a.occlusion,
        a.dynamics,
        &|| bar.inc(1),
    )?;
    bar.finish_and_clear();
    let rows: Vec<(String, f64, f64)> = a
        .domain
        .tasks()
        .map(|t| {
            let r: Vec<f64> = episodes.iter().map(|e| e.per_task[t.index]).collect();
            (t.name(), mean(&r), iqm(&r))
        })
        .collect();
    if a.json {
        let v: Vec<_> = rows
            .iter()
            .map(|(t, m, i)| serde_json::json!({"task": t, "mean": m, "iqm": i}))
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({"episodes": a.episodes, "returns": v})
            )?
        );
    } else {
        println!(
            "random policy, {} episodes, occlusion {}, mass ×{} damping ×{}",
            a.episodes, a.occlusion, a.dynamics.mass, a.dynamics.damping
        );
        println!("{:<26} {:>10} {:>10}", "task", "mean", "IQM");
        for (t, m, i) in rows {
            println!("{t:<26} {m:>10.2} {i:>10.2}");
        }
    }
    Ok(())
}

/// Progress bars for `fbm train`, on stderr, hidden when it is not a terminal.
struct Bars {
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
                let losses: Vec<String> = m
                    .0
                    .iter()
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

fn print_scores(title: &str, rows: &[(String, String, Vec<f64>)]) {
    println!("{title}");
    println!(
        "{:<16} {:<26} {:>10} {:>10} {:>9}",
        "setting", "task", "mean", "IQM", "episodes"
    );
    for (s, t, v) in rows {
        println!(
            "{s:<16} {t:<26} {:>10.1} {:>10.1} {:>9}",
            mean(v),
            iqm(v),
            v.len()
        );
    }
}

fn train(a: TrainArgs) -> Result<()> {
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
        &a.set,
    )?;
    if let Some(b) = a.backend {
        cfg.run.backend = b;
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

fn evaluate(a: EvalArgs) -> Result<()> {
    use fbm::train;
    let ckpt = train::checkpoint::resolve(&a.checkpoint)?;
    let (state, cfg) = train::checkpoint::read_state(&ckpt)?;
    // evaluation runs on a Burn backend (the fused engine trains only)
    let kind = a.backend.unwrap_or(cfg.run.backend).backend;
    anyhow::ensure!(kind.compiled(), fbm::backend::MissingBackend(kind));
    let mut missing = cfg.data.datasets.iter().filter(|d| !d.path.exists());
    if let Some(d) = missing.next() {
        anyhow::bail!(
            "{}: the run's dataset {} is missing; task inference needs its labelled states",
            ckpt.display(),
            d.path.display()
        );
    }
    let dataset = train::prepare_datasets(&cfg, &ckpt.join("config.toml"), &train::NoProgress)?;
    let (f, b) = cfg.views();
    let views = fbm::data::views::Views::new(&dataset, f, b, cfg.run.seed);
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
        labels: a.labels.unwrap_or(cfg.eval.labels),
        occlusion: a.occlusion.unwrap_or(f),
        dynamics: a.dynamics,
        seed: a.seed,
    };
    let returns = train::run_eval_task(kind, task)?;
    let mut rows: Vec<(String, String, Vec<f64>)> = Vec::new();
    for r in &returns {
        match rows.iter_mut().find(|x| x.1 == r.task.name()) {
            Some(x) => x.2.push(r.ret),
            None => rows.push((cfg.setting(&a.dynamics), r.task.name(), vec![r.ret])),
        }
    }
    if a.json {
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

fn collect(a: CollectArgs) -> Result<()> {
    anyhow::ensure!(a.episodes > 0, "--episodes must be at least 1");
    let bar = progress(
        a.episodes as u64,
        &format!("collecting {} ({})", a.domain, a.agent.name()),
    );
    let ds =
        fbm::data::collect::collect(a.domain, a.agent, a.episodes, a.seed, a.dynamics, &|| {
            bar.inc(1)
        })?;
    bar.finish_and_clear();
    fbm::data::store::save(&ds, &a.out)?;
    eprintln!(
        "wrote {} episodes, {} transitions to {}",
        ds.episodes(),
        ds.transitions(),
        a.out.display()
    );
    Ok(())
}

fn dataset_command(c: DatasetCommand) -> Result<()> {
    match c {
        DatasetCommand::ImportExorl {
            src,
            domain,
            out,
            max_episodes,
        } => {
            let mut files = fbm::data::exorl::episode_files(&src)?;
            files.truncate(max_episodes.unwrap_or(usize::MAX));
            let bar = progress(files.len() as u64, &format!("importing {domain} episodes"));
            let ds = fbm::data::exorl::import_files(&src, &files, domain, &|| bar.inc(1))?;
            bar.finish_and_clear();
            fbm::data::store::save(&ds, &out)?;
            eprintln!(
                "imported {} episodes, {} transitions into {}",
                ds.episodes(),
                ds.transitions(),
                out.display()
            );
        }
        DatasetCommand::Info { path, json } => {
            let i = fbm::data::store::info(&path)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&i)?);
            } else {
                let m = &i.meta;
                println!("{}", i.path);
                println!("  domain        {}", m.domain);
                println!("  episodes      {}", i.episodes);
                println!("  transitions   {}", i.transitions);
                println!(
                    "  dims          obs {} / act {} / physics {}",
                    m.obs_dim, m.act_dim, m.physics_dim
                );
                println!(
                    "  collector     {} (seed {})",
                    m.collector,
                    m.seed.map_or("unknown".into(), |s| s.to_string())
                );
                println!(
                    "  dynamics      mass ×{} damping ×{}{}",
                    m.dynamics.mass,
                    m.dynamics.damping,
                    if m.dynamics.set_const {
                        ""
                    } else {
                        " (no mj_setConst)"
                    }
                );
                println!("  mujoco        {}", m.mujoco_version);
                println!(
                    "  size          {:.1} MB on disk, {:.1} MB in memory",
                    i.file_bytes as f64 / 1e6,
                    i.array_bytes as f64 / 1e6
                );
            }
        }
    }
    Ok(())
}

fn report(a: ReportArgs) -> Result<()> {
    use fbm::report::{self, stats::Bootstrap};
    let records = match (&a.scores, a.runs.is_empty()) {
        (Some(f), _) => report::read_scores_csv(f)?,
        (None, false) => report::read_run_dirs(&a.runs)?,
        (None, true) => anyhow::bail!("give run directories or --scores FILE.csv"),
    };
    let poi = a
        .poi
        .iter()
        .map(|p| {
            p.split_once(':')
                .map(|(x, y)| (x.to_string(), y.to_string()))
                .with_context(|| format!("--poi '{p}': expected METHOD_A:METHOD_B"))
        })
        .collect::<Result<Vec<_>>>()?;
    anyhow::ensure!(a.out.file_name().is_some(), "--out must name a folder");
    let options = report::ReportOptions {
        normalise_by: a.normalise_by.as_deref(),
        boot: Bootstrap {
            reps: a.reps.max(1),
            ci: 0.95,
            seed: a.seed,
        },
        curve_reps: a.curve_reps,
        poi_reps: a.poi_reps,
        poi,
        figures: !a.no_figures,
    };
    let report::ReportOutput {
        summary,
        poi,
        files: written,
        stats_s,
    } = report::write_report(&records, &a.out, &options)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "{:<16} {:<24} {:>10} {:>22} {:>6}",
            "method", "group", "IQM", "95% CI", "runs"
        );
        for r in &summary {
            println!(
                "{:<16} {:<24} {:>10.3} {:>22} {:>6}",
                r.method,
                r.group,
                r.iqm,
                format!("[{:.3}, {:.3}]", r.ci_low, r.ci_high),
                r.n_runs
            );
        }
        for p in &poi {
            println!(
                "P({} > {}) = {:.3} [{:.3}, {:.3}] over {} task columns",
                p.a, p.b, p.probability, p.ci_low, p.ci_high, p.columns
            );
        }
    }
    eprintln!(
        "report: {} records, statistics in {:.2} s, wrote {} files to {}",
        records.len(),
        stats_s,
        written.len(),
        a.out.display()
    );
    Ok(())
}

fn env_command(c: EnvCommand) -> Result<()> {
    match c {
        EnvCommand::Replay { input } => {
            println!("{}", serde_json::to_string(&fbm::inspect::replay(&input)?)?)
        }
        EnvCommand::Relabel { input } => println!(
            "{}",
            serde_json::to_string(&fbm::inspect::relabel(&input)?)?
        ),
        EnvCommand::Tasks => {
            println!("MuJoCo {}", mujoco_version());
            println!(
                "{:<26} {:>4} {:>4} {:>6} {:>6}",
                "task", "obs", "act", "state", "substeps"
            );
            for t in Task::all() {
                let d = t.domain;
                println!(
                    "{:<26} {:>4} {:>4} {:>6} {:>6}",
                    t.name(),
                    d.obs_dim(),
                    d.act_dim(),
                    d.state_dim(),
                    d.n_sub_steps()
                );
            }
        }
    }
    Ok(())
}

fn bench_command(c: BenchCommand) -> Result<()> {
    match c {
        BenchCommand::Fb {
            backends,
            steps,
            sizes: only,
            json,
        } => {
            use fbm::backend::Compute;
            let backends: Vec<Compute> = if backends.is_empty() {
                Compute::ALL.into_iter().filter(|b| b.compiled()).collect()
            } else {
                backends
            };
            let sizes = fbm::bench::FB_SIZES;
            let mut rows = Vec::new();
            for s in &only {
                anyhow::ensure!(
                    sizes.iter().any(|(n, _, _)| n == s),
                    "unknown size '{s}' for --sizes: expected paper or small"
                );
            }
            for b in backends {
                for &(name, archi, batch) in sizes
                    .iter()
                    .filter(|(n, _, _)| only.is_empty() || only.iter().any(|s| s == n))
                {
                    let ms = fbm::backend::dispatch(
                        b.backend,
                        fbm::bench::FbStepBench {
                            archi,
                            batch,
                            steps,
                            fused: b.engine == fbm::agents::Engine::Fused,
                        },
                    )?;
                    if !json {
                        println!(
                            "{:<8} {:<6} batch {:>4}: {:>8.1} ms/step",
                            b, name, batch, ms
                        );
                    }
                    rows.push(serde_json::json!({"backend": b.name(), "size": name, "batch": batch, "ms_per_step": ms}));
                }
            }
            if json {
                println!("{}", serde_json::to_string_pretty(&rows)?);
            }
        }
        BenchCommand::Report {
            reps,
            write_scores,
            json,
        } => {
            if let Some(path) = write_scores {
                let mut s = String::from("method,domain,setting,task,seed,step,episode,return\n");
                for r in fbm::bench::synthetic_scores(6, 5, 5, 1) {
                    s += &format!(
                        "{},{},{},{},{},{},{},{}\n",
                        r.method, r.domain, r.setting, r.task, r.seed, r.step, r.episode, r.ret
                    );
                }
                std::fs::write(&path, s)
                    .with_context(|| format!("cannot write {}", path.display()))?;
            }
            let r = fbm::bench::report(reps)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "report: {} records, {} replicates: full summary (6 methods × 4 groups) in {:.2} s; one aggregate CI in {:.1} ms",
                    r.records, r.reps, r.summary_s, r.one_ci_ms
                );
            }
        }
        BenchCommand::Data {
            episodes,
            dir,
            json,
        } => {
            let r = fbm::bench::data(episodes, &dir)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "dataset: {} transitions, {:.0} MB of arrays, {:.0} MB on disk",
                    r.transitions,
                    r.array_bytes as f64 / 1e6,
                    r.file_bytes as f64 / 1e6
                );
                println!(
                    "  save {:.2} s, load {:.2} s, peak RSS growth while loading {}",
                    r.save_s,
                    r.load_s,
                    r.load_peak_rss_ratio
                        .map_or("unknown".into(), |x| format!("{x:.3} × the arrays"))
                );
                println!(
                    "  FB-M windows (batch 512, L = L_B = 32): {:.0} windows/s ({:.1} ms per batch)",
                    r.windows_per_s,
                    512e3 / r.windows_per_s
                );
                println!(
                    "  transitions (batch 512): {:.0} transitions/s ({:.3} ms per batch)",
                    r.transitions_per_s,
                    512e3 / r.transitions_per_s
                );
            }
        }
        BenchCommand::Env {
            steps,
            rounds,
            domains,
            json,
        } => {
            let domains = if domains.is_empty() {
                Domain::ALL.to_vec()
            } else {
                domains
            };
            let mut out = Vec::new();
            for d in domains {
                let r = fbm::bench::env_steps(d, steps, rounds.max(1))
                    .with_context(|| format!("benchmarking {d}"))?;
                if !json {
                    println!(
                        "{:<10} mj_step×n {:>8.0}/s   legacy step {:>8.0}/s   fbm env step {:>8.0}/s   overhead {:>5.1}%",
                        r.domain,
                        r.raw_physics_steps_per_s,
                        r.raw_legacy_steps_per_s,
                        r.env_steps_per_s,
                        100.0 * r.overhead
                    );
                }
                out.push(r);
            }
            if json {
                println!("{}", serde_json::to_string_pretty(&out)?);
            }
        }
    }
    Ok(())
}

/// Keeps freed memory in glibc's heap instead of handing large blocks back to the kernel: a training step
/// allocates and frees the same large buffers every step, and fresh pages cost a page fault and a TLB
/// shoot-down on first write (about 10% of the fused CPU step on 2 cores).
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator thresholds; called once before any other thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 256 << 20);
    }
}

fn main() {
    keep_freed_memory();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Rollout(a) => rollout(a),
        Command::Train(a) => train(a),
        Command::Config(a) => fbm::train::config::TrainConfig::load(&a.config, &a.set)
            .map(|c| print!("{}", c.to_toml()))
            .map_err(Into::into),
        Command::Eval(a) => evaluate(a),
        Command::Env(c) => env_command(c),
        Command::Collect(a) => collect(a),
        Command::Dataset(c) => dataset_command(c),
        Command::Report(a) => report(a),
        Command::Bench(c) => bench_command(c),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
