//! The `fbm` command line: parses the arguments and dispatches to the commands in `cli/`. Logs and
//! progress go to stderr, machine-readable output to stdout; an error is one line on stderr and exit 1.

mod cli;

use clap::{Parser, Subcommand};

use cli::bench::{BenchCommand, bench_command};
use cli::data::{CollectArgs, DatasetCommand, collect, dataset_command};
use cli::env::{EnvCommand, RolloutArgs, env_command, rollout};
use cli::prompt::{PromptArgs, prompt};
use cli::render::{RenderArgs, render};
use cli::report::{ReportArgs, report};
use cli::sweep::{SweepCommand, sweep_command};
use cli::train::{ConfigArgs, EvalArgs, TrainArgs, config, evaluate, train};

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
    /// Prompt a checkpoint zero-shot (by task, rewards over dataset or physics states, a goal state or dataset
    /// row, or a stored z), roll the policy out and print the rollouts' returns on every task of the domain.
    Prompt(PromptArgs),
    /// Draw rollouts with MuJoCo's renderer (offscreen EGL) as an animated GIF or PNG frames: a checkpoint
    /// prompted by a task (several side by side), random actions, or a dataset episode replayed.
    Render(RenderArgs),
    /// Roll out a uniform random policy and print every task's return (mean and IQM over episodes).
    Rollout(RolloutArgs),
    /// Inspect the simulator: replay actions from a physics state, relabel stored states, list tasks.
    #[command(subcommand)]
    Env(EnvCommand),
    /// Collect a reward-free dataset in the simulator (episodes in parallel, deterministic under --seed).
    Collect(CollectArgs),
    /// Datasets: import ExORL data, show what a dataset holds, verify it, take its first episodes.
    #[command(subcommand)]
    Dataset(DatasetCommand),
    /// Reports from evaluation scores: IQM with stratified bootstrap CIs, the paper's tables, figures.
    Report(ReportArgs),
    /// Sweeps: a paper experiment grid (sweeps/*.toml) as cells, run here (`--jobs N`) or as a Slurm job array.
    #[command(subcommand)]
    Sweep(SweepCommand),
    /// Throughput benchmarks of the hot paths (single thread).
    #[command(subcommand)]
    Bench(BenchCommand),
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

/// Writing to a closed pipe (`fbm sweep status DIR | head`) ends the process quietly, as it does for other
/// Unix tools, instead of Rust's default of ignoring SIGPIPE and panicking in `println!`.
fn die_quietly_on_closed_pipe() {
    #[cfg(unix)]
    // SAFETY: restores the default disposition of one signal, once, before any other thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn main() {
    keep_freed_memory();
    die_quietly_on_closed_pipe();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Rollout(a) => rollout(a),
        Command::Train(a) => train(a),
        Command::Config(a) => config(a),
        Command::Eval(a) => evaluate(a),
        Command::Prompt(a) => prompt(a),
        Command::Render(a) => render(a),
        Command::Env(c) => env_command(c),
        Command::Collect(a) => collect(a),
        Command::Dataset(c) => dataset_command(c),
        Command::Report(a) => report(a),
        Command::Sweep(c) => sweep_command(c),
        Command::Bench(c) => bench_command(c),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
