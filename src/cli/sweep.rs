//! `fbm sweep`: plan a sweep file's cells, run them here or as a Slurm job array, show their states, report.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Subcommand;

use fbm::sweep::cell::{self, CellState, Outcome};
use fbm::sweep::results;
use fbm::sweep::slurm::{self, SlurmOptions};
use fbm::sweep::{Plan, Sweep};

#[derive(Subcommand, Debug)]
pub(crate) enum SweepCommand {
    /// Print the cells of a sweep file (one resolved config and run directory each) as a table.
    Plan(PlanArgs),
    /// Run the cells here, N at a time, each as its own `fbm train` process; done cells are skipped,
    /// interrupted ones resume from their latest checkpoint.
    Run(RunArgs),
    /// Write an sbatch job-array script (one array task per cell, requeue-safe) and optionally submit it.
    Slurm(SlurmArgs),
    /// Each cell's state (pending, running, done, interrupted, failed with its error, invalid), step and last
    /// score, read from the sweep directory.
    Status(StatusArgs),
    /// `fbm report` over the cells that have evaluations.
    Report(SweepReportArgs),
    /// Copy each done cell's small files (config.toml, run.json, eval.csv, train.csv, and timing.csv where the
    /// run has one; no checkpoints) to
    /// `<results>/<cell>/`, for committing; `fbm report <results>` reads them and `fbm sweep run --results`
    /// skips them.
    Export(ExportArgs),
    /// Run one cell of a planned sweep directory (what a Slurm array task runs).
    #[command(hide = true)]
    Cell(CellArgs),
}

#[derive(clap::Args, Debug)]
pub(crate) struct Where {
    /// The sweep file (sweeps/*.toml).
    sweep: PathBuf,
    /// The sweep directory (default: runs/sweeps/<the file's name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Override a config value of every cell: `section.key=value` (repeatable).
    #[arg(long = "set")]
    set: Vec<String>,
}

impl Where {
    fn load(&self) -> Result<(Sweep, PathBuf)> {
        let sweep = Sweep::load(&self.sweep)?;
        let dir = self
            .out
            .clone()
            .unwrap_or_else(|| Plan::default_dir(&sweep));
        Ok((sweep, dir))
    }
}

#[derive(clap::Args, Debug)]
pub(crate) struct PlanArgs {
    #[command(flatten)]
    at: Where,
    /// Print the plan as JSON (every cell's resolved config included).
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args, Debug)]
pub(crate) struct RunArgs {
    #[command(flatten)]
    at: Where,
    /// Cells at once (each gets the machine's cores divided by this as its worker threads).
    #[arg(long, default_value_t = 1)]
    jobs: usize,
    /// A results folder (`fbm sweep export`'s): cells finished there, with the same config, are not run.
    #[arg(long)]
    results: Option<PathBuf>,
}

#[derive(clap::Args, Debug)]
pub(crate) struct ExportArgs {
    /// The sweep file, or its sweep directory.
    sweep: PathBuf,
    /// The sweep directory (default: runs/sweeps/<the file's name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// The results folder, e.g. results/table3_mini.
    #[arg(long)]
    to: PathBuf,
}

#[derive(clap::Args, Debug)]
pub(crate) struct SlurmArgs {
    #[command(flatten)]
    at: Where,
    /// Submit the script with sbatch (otherwise only write it).
    #[arg(long)]
    submit: bool,
    /// Slurm partition.
    #[arg(long)]
    partition: Option<String>,
    /// Wall-clock limit per cell, e.g. 2-00:00:00.
    #[arg(long)]
    time: Option<String>,
    /// CPUs per cell.
    #[arg(long, default_value_t = 2)]
    cpus: u32,
    /// GPUs per cell (for `run.backend = "wgpu"`).
    #[arg(long)]
    gpus: Option<u32>,
    /// Memory per cell, e.g. 16G.
    #[arg(long)]
    mem: Option<String>,
    /// At most this many cells at once.
    #[arg(long)]
    max_running: Option<u32>,
}

#[derive(clap::Args, Debug)]
pub(crate) struct StatusArgs {
    /// The sweep file, or its sweep directory.
    sweep: PathBuf,
    /// The sweep directory (default: runs/sweeps/<the file's name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print JSON on stdout.
    #[arg(long)]
    json: bool,
    /// A results folder: cells finished there count as done (state `committed`) when not done here.
    #[arg(long)]
    results: Option<PathBuf>,
}

#[derive(clap::Args, Debug)]
pub(crate) struct SweepReportArgs {
    /// The sweep file, or its sweep directory.
    sweep: PathBuf,
    /// The sweep directory (default: runs/sweeps/<the file's name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// The report folder (default: <sweep directory>/report).
    #[arg(long)]
    report: Option<PathBuf>,
    /// Any further `fbm report` option, e.g. `--normalise-by mdp` or `--poi fbm:fb`.
    #[arg(last = true)]
    rest: Vec<String>,
}

#[derive(clap::Args, Debug)]
pub(crate) struct CellArgs {
    /// The sweep directory (with plan.json).
    #[arg(long)]
    dir: PathBuf,
    /// The cell's index in the plan (a Slurm array task's SLURM_ARRAY_TASK_ID).
    #[arg(long, conflicts_with = "cell")]
    index: Option<usize>,
    /// The cell, by name.
    #[arg(long)]
    cell: Option<String>,
}

pub(crate) fn sweep_command(c: SweepCommand) -> Result<()> {
    match c {
        SweepCommand::Plan(a) => plan(a),
        SweepCommand::Run(a) => run(a),
        SweepCommand::Slurm(a) => slurm_command(a),
        SweepCommand::Status(a) => status(a),
        SweepCommand::Report(a) => report(a),
        SweepCommand::Export(a) => export(a),
        SweepCommand::Cell(a) => run_one(a),
    }
}

fn print_plan(plan: &Plan, dir: &Path) {
    println!(
        "sweep {} ({}): {} cells in {}",
        plan.name,
        plan.sweep.display(),
        plan.cells.len(),
        dir.display()
    );
    if !plan.description.is_empty() {
        println!("{}", plan.description.trim());
    }
    println!(
        "each cell: {}/cells/<cell>/config.toml (resolved), run directory {}/cells/<cell>/run",
        dir.display(),
        dir.display()
    );
    println!(
        "{:>4}  {:<58} {:<9} {:<10} {:<18} {:>4} {:>8}  {}",
        "#", "cell", "method", "domain", "setting", "seed", "steps", "config"
    );
    for (i, c) in plan.cells.iter().enumerate() {
        match &c.invalid {
            None => println!(
                "{i:>4}  {:<58} {:<9} {:<10} {:<18} {:>4} {:>8}  {}",
                c.name,
                c.method,
                c.domain,
                c.setting,
                c.seed,
                c.steps,
                c.source.display()
            ),
            Some(why) => println!("{i:>4}  {:<58} not runnable in this fbm: {why}", c.name),
        }
    }
    let invalid = plan.cells.iter().filter(|c| c.invalid.is_some()).count();
    if invalid > 0 {
        println!(
            "{invalid} of {} cells cannot run in this fbm (above); the others can",
            plan.cells.len()
        );
    }
}

fn plan(a: PlanArgs) -> Result<()> {
    let (sweep, dir) = a.at.load()?;
    let plan = sweep.plan(&a.at.set)?;
    plan.refuse_duplicates()?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&plan)?);
    } else {
        print_plan(&plan, &dir);
    }
    Ok(())
}

fn exe() -> Result<PathBuf> {
    std::env::current_exe().context("cannot find the fbm binary itself (current_exe)")
}

/// Plans the sweep and writes the plan and cell configs into its directory.
fn planned(at: &Where) -> Result<(Plan, PathBuf)> {
    let (sweep, dir) = at.load()?;
    let plan = sweep.plan(&at.set)?;
    if plan.cells.iter().all(|c| c.invalid.is_some()) {
        let why = plan
            .cells
            .first()
            .and_then(|c| c.invalid.clone())
            .unwrap_or_default();
        bail!(
            "{}: no cell of the sweep can run in this fbm (the first: {why})",
            sweep.path.display()
        );
    }
    plan.write(&dir)?;
    Ok((plan, dir))
}

fn run(a: RunArgs) -> Result<()> {
    let (mut plan, dir) = planned(&a.at)?;
    if let Some(r) = &a.results {
        let before = plan.cells.len();
        plan.cells.retain(|c| !results::committed(r, c));
        eprintln!(
            "sweep {}: {} of {before} cells are finished in {} and not run again",
            plan.name,
            before - plan.cells.len(),
            r.display()
        );
    }
    let exe = exe()?;
    let runnable = plan.cells.iter().filter(|c| c.invalid.is_none()).count();
    eprintln!(
        "sweep {}: {runnable} cells to run in {} ({} at a time; logs in cells/<cell>/train.log)",
        plan.name,
        dir.display(),
        a.jobs
    );
    let bar = super::progress(plan.cells.len() as u64, "cells");
    let results = cell::run_all(&exe, &dir, &plan, a.jobs, &|c, r| {
        let line = match r {
            Ok(o) => format!("{}: {}", c.name, o.describe()),
            Err(e) => format!("{}: FAILED: {e}", c.name),
        };
        bar.suspend(|| eprintln!("{line}"));
        bar.inc(1);
    });
    bar.finish_and_clear();
    let failed: Vec<&String> = results
        .iter()
        .filter(|(_, r)| matches!(r, Ok(Outcome::Failed(_)) | Ok(Outcome::Killed(_)) | Err(_)))
        .map(|(n, _)| n)
        .collect();
    let invalid = results
        .iter()
        .filter(|(_, r)| matches!(r, Ok(Outcome::Invalid(_))))
        .count();
    let busy = results
        .iter()
        .filter(|(_, r)| matches!(r, Ok(Outcome::Busy)))
        .count();
    eprintln!(
        "sweep {}: {} cells done, {} failed or interrupted, {busy} running elsewhere, {invalid} not runnable; `fbm sweep status {}` shows each",
        plan.name,
        results.len() - failed.len() - invalid - busy,
        failed.len(),
        dir.display()
    );
    if !failed.is_empty() {
        bail!(
            "{} of the sweep's cells did not finish: {}",
            failed.len(),
            failed
                .iter()
                .map(|s| s.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    Ok(())
}

fn slurm_command(a: SlurmArgs) -> Result<()> {
    let (plan, dir) = planned(&a.at)?;
    let dir = std::path::absolute(&dir)?;
    let indices: Vec<usize> = plan
        .cells
        .iter()
        .enumerate()
        .filter(|(_, c)| c.invalid.is_none())
        .map(|(i, _)| i)
        .collect();
    let opts = SlurmOptions {
        partition: a.partition,
        time: a.time,
        cpus: a.cpus,
        gpus: a.gpus,
        mem: a.mem,
        max_running: a.max_running,
    };
    let text = slurm::script(&exe()?, &dir, &plan, &indices, &opts);
    let path = dir.join("slurm").join("array.sbatch");
    fbm::atomic::write_file(
        &path,
        |t| std::fs::write(t, &text).with_context(|| format!("cannot write {}", t.display())),
        |p, e| anyhow::Error::new(e).context(format!("cannot write {}", p.display())),
    )?;
    eprintln!(
        "wrote {} ({} array tasks, one per cell)",
        path.display(),
        indices.len()
    );
    if a.submit {
        let out = std::process::Command::new("sbatch")
            .arg("--parsable")
            .arg(&path)
            .output()
            .context("cannot run sbatch: is Slurm installed here (its client commands on PATH)?")?;
        if !out.status.success() {
            bail!(
                "sbatch {} failed: {}",
                path.display(),
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
        let id = String::from_utf8_lossy(&out.stdout).trim().to_string();
        let id = id.split(';').next().unwrap_or(&id).to_string();
        let jobs = dir.join("slurm").join("jobs.txt");
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&jobs)
            .with_context(|| format!("cannot write {}", jobs.display()))?;
        use std::io::Write;
        writeln!(f, "{id}")?;
        eprintln!("submitted job array {id}");
        println!("{id}");
    } else {
        println!("{}", path.display());
    }
    Ok(())
}

/// A sweep file or a sweep directory, to the sweep directory.
fn sweep_dir(arg: &Path, out: Option<&PathBuf>) -> Result<PathBuf> {
    if let Some(o) = out {
        return Ok(o.clone());
    }
    if arg.is_dir() {
        return Ok(arg.to_path_buf());
    }
    let sweep = Sweep::load(arg)?;
    Ok(Plan::default_dir(&sweep))
}

fn status(a: StatusArgs) -> Result<()> {
    let dir = sweep_dir(&a.sweep, a.out.as_ref())?;
    let plan = Plan::read(&dir)?;
    let states: Vec<_> = plan
        .cells
        .iter()
        .map(|c| {
            let mut s = cell::status(&dir, c);
            if let Some(r) = &a.results
                && s.state != CellState::Done
                && results::committed(r, c)
            {
                s.state = CellState::Committed;
                s.step = c.steps;
            }
            s
        })
        .collect();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&states)?);
        return Ok(());
    }
    println!(
        "{:<58} {:<12} {:>17} {:>18}  error",
        "cell", "state", "step", "last eval (step)"
    );
    for s in &states {
        let eval = s
            .last_eval
            .map_or("–".to_string(), |(step, x)| format!("{x:.1} ({step})"));
        let why = match &s.state {
            CellState::Failed(e) | CellState::Invalid(e) => e.as_str(),
            _ => "",
        };
        println!(
            "{:<58} {:<12} {:>17} {:>18}  {why}",
            s.cell,
            s.state.name(),
            format!("{}/{}", s.step, s.steps),
            eval
        );
    }
    let mut counts: Vec<(&str, usize)> = Vec::new();
    for s in &states {
        match counts.iter_mut().find(|(n, _)| *n == s.state.name()) {
            Some((_, k)) => *k += 1,
            None => counts.push((s.state.name(), 1)),
        }
    }
    let counts: Vec<String> = counts.iter().map(|(n, k)| format!("{k} {n}")).collect();
    println!("{} cells: {}", states.len(), counts.join(", "));
    Ok(())
}

fn export(a: ExportArgs) -> Result<()> {
    let dir = sweep_dir(&a.sweep, a.out.as_ref())?;
    let plan = Plan::read(&dir)?;
    let e = results::export(&dir, &plan, &a.to)?;
    for c in &e.written {
        eprintln!("{c}: written to {}", a.to.join(c).display());
    }
    eprintln!(
        "sweep {}: {} cells written to {}, {} there already, {} not done (left out)",
        plan.name,
        e.written.len(),
        a.to.display(),
        e.unchanged.len(),
        e.not_done.len()
    );
    Ok(())
}

fn report(a: SweepReportArgs) -> Result<()> {
    use clap::Parser;
    let dir = sweep_dir(&a.sweep, a.out.as_ref())?;
    let out = a.report.unwrap_or_else(|| dir.join("report"));
    #[derive(Parser)]
    struct Wrap {
        #[command(flatten)]
        args: super::report::ReportArgs,
    }
    let mut argv: Vec<std::ffi::OsString> =
        vec!["fbm-report".into(), dir.into(), "--out".into(), out.into()];
    argv.extend(a.rest.into_iter().map(Into::into));
    let w = Wrap::try_parse_from(argv)?;
    super::report::report(w.args)
}

fn run_one(a: CellArgs) -> Result<()> {
    let plan = Plan::read(&a.dir)?;
    let c =
        match (a.index, &a.cell) {
            (Some(i), _) => cell::cell_by_index(&plan, i, &a.dir)?,
            (None, Some(n)) => plan.cells.iter().find(|c| &c.name == n).with_context(|| {
                format!("{}: no cell named {n}", a.dir.join("plan.json").display())
            })?,
            (None, None) => bail!("give --index I or --cell NAME"),
        };
    let threads = std::env::var("SLURM_CPUS_PER_TASK")
        .ok()
        .and_then(|s| s.parse().ok());
    let outcome = cell::run_cell(&exe()?, &a.dir, &plan, c, threads)?;
    let line = format!("cell {}: {}", c.name, outcome.describe());
    match outcome {
        Outcome::Done { .. } | Outcome::AlreadyDone => eprintln!("{line}"),
        _ => bail!("{line}"),
    }
    Ok(())
}
