//! One cell of a sweep: its state, read from its folder alone (so it survives any crash of whatever ran
//! it), and running it as its own `fbm train` process.
//!
//! A cell's folder `cells/<cell>/` holds `config.toml`, `train.log`, `lock`, `failed.json` and `run/`. Its
//! state: `invalid` (its config does not resolve in this fbm), `running` (a process holds `lock`: the lock
//! goes with the process, however it ends), `done` (its latest checkpoint is at `run.steps`), `failed`
//! (`failed.json`: the last attempt exited with an error, which it quotes), `interrupted` (a run directory
//! short of its steps, nothing running), or `pending`.

use std::fs::{File, OpenOptions};
use std::io::{BufRead, Write};
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::{Plan, PlanCell, SweepError, invalid, io};

#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "state", content = "why", rename_all = "lowercase")]
pub enum CellState {
    Invalid(String),
    Pending,
    Running,
    Interrupted,
    Failed(String),
    Done,
    /// Not done in the sweep directory, finished in a results folder (`fbm sweep status --results`).
    Committed,
}

impl CellState {
    pub fn name(&self) -> &'static str {
        match self {
            CellState::Invalid(_) => "invalid",
            CellState::Pending => "pending",
            CellState::Running => "running",
            CellState::Interrupted => "interrupted",
            CellState::Failed(_) => "failed",
            CellState::Done => "done",
            CellState::Committed => "committed",
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CellStatus {
    pub cell: String,
    #[serde(flatten)]
    pub state: CellState,
    /// The step of its latest checkpoint (0 before the first).
    pub step: u64,
    pub steps: u64,
    /// The step and all-task score (mean over tasks of the IQM over episodes) of its last evaluation.
    pub last_eval: Option<(u64, f64)>,
}

/// What the last attempt left when it failed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Failure {
    pub exit_code: i32,
    pub error: String,
    pub unix_time: u64,
}

fn now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

/// Whether a process holds the lock file (a missing file: nobody).
fn locked(path: &Path) -> bool {
    match File::open(path) {
        Ok(f) => matches!(f.try_lock(), Err(std::fs::TryLockError::WouldBlock)),
        Err(_) => false,
    }
}

/// The step of the run directory's latest checkpoint, without verifying it (the resume does).
fn checkpoint_step(run: &Path) -> Option<u64> {
    let ckpt = crate::train::checkpoint::resolve(run).ok()?;
    let text = std::fs::read_to_string(ckpt.join("state.json")).ok()?;
    let state: crate::train::checkpoint::CheckpointState = serde_json::from_str(&text).ok()?;
    Some(state.step)
}

/// The last evaluation of a run: its step and all-task score (of the first setting evaluated).
fn last_eval(run: &Path) -> Option<(u64, f64)> {
    let records = crate::report::read_run_dirs(&[run]).ok()?;
    let step = records.iter().map(|r| r.step).max()?;
    let setting = &records.iter().find(|r| r.step == step)?.setting;
    let mut tasks: Vec<(&str, Vec<f64>)> = Vec::new();
    for r in records
        .iter()
        .filter(|r| r.step == step && &r.setting == setting)
    {
        match tasks.iter_mut().find(|(t, _)| *t == r.task) {
            Some((_, v)) => v.push(r.ret),
            None => tasks.push((&r.task, vec![r.ret])),
        }
    }
    let score = crate::report::stats::all_task_score(tasks.iter().map(|(_, v)| v.as_slice()));
    Some((step, score))
}

pub fn failure(cell_dir: &Path) -> Option<Failure> {
    let text = std::fs::read_to_string(cell_dir.join("failed.json")).ok()?;
    serde_json::from_str(&text).ok()
}

/// A cell's state, from its folder.
pub fn status(dir: &Path, cell: &PlanCell) -> CellStatus {
    let cdir = Plan::cell_dir(dir, &cell.name);
    let run = cdir.join("run");
    let step = checkpoint_step(&run).unwrap_or(0);
    let state = if let Some(why) = &cell.invalid {
        CellState::Invalid(why.clone())
    } else if locked(&cdir.join("lock")) {
        CellState::Running
    } else if step >= cell.steps && run.exists() {
        CellState::Done
    } else if let Some(f) = failure(&cdir) {
        CellState::Failed(f.error)
    } else if run.exists() {
        CellState::Interrupted
    } else {
        CellState::Pending
    };
    CellStatus {
        cell: cell.name.clone(),
        state,
        step,
        steps: cell.steps,
        last_eval: last_eval(&run),
    }
}

/// How an attempt at a cell ended.
#[derive(Clone, Debug, PartialEq)]
pub enum Outcome {
    /// Trained to its last step in this attempt (`resumed_from`: the checkpoint step it started at).
    Done { resumed_from: u64, seconds: f64 },
    /// Already done before: nothing was run.
    AlreadyDone,
    /// Another process holds the cell.
    Busy,
    /// Its config does not resolve: not run.
    Invalid(String),
    /// `fbm train` exited with an error (quoted).
    Failed(String),
    /// `fbm train` was killed by a signal (scancel, a kill): resumable.
    Killed(String),
}

impl Outcome {
    /// The outcome in words, as the sweep commands print it after the cell's name.
    pub fn describe(&self) -> String {
        match self {
            Outcome::Done {
                resumed_from,
                seconds,
            } if *resumed_from > 0 => {
                format!("done in {seconds:.1} s (resumed from step {resumed_from})")
            }
            Outcome::Done { seconds, .. } => format!("done in {seconds:.1} s"),
            Outcome::AlreadyDone => "already done".into(),
            Outcome::Busy => "running in another process, left to it".into(),
            Outcome::Invalid(why) => format!("not runnable in this fbm: {why}"),
            Outcome::Failed(e) => format!("FAILED: {e}"),
            Outcome::Killed(e) => format!("interrupted: {e}"),
        }
    }
}

/// The last `error:` line `fbm train` wrote to the log after `offset`.
fn error_line(log: &Path, offset: u64) -> Option<String> {
    let mut f = File::open(log).ok()?;
    use std::io::Seek;
    f.seek(std::io::SeekFrom::Start(offset)).ok()?;
    std::io::BufReader::new(f)
        .lines()
        .map_while(Result::ok)
        .filter(|l| l.starts_with("error:"))
        .last()
        .map(|l| l.trim_start_matches("error:").trim().to_string())
}

/// Runs one cell to its last step as an `fbm train` child process of `exe` (fresh, or `--resume` from its
/// latest checkpoint), its output appended to the cell's `train.log`, while holding the cell's lock.
/// `threads` caps the child's worker threads (RAYON_NUM_THREADS, unless set already).
pub fn run_cell(
    exe: &Path,
    dir: &Path,
    plan: &Plan,
    cell: &PlanCell,
    threads: Option<usize>,
) -> Result<Outcome, SweepError> {
    if let Some(why) = &cell.invalid {
        return Ok(Outcome::Invalid(why.clone()));
    }
    let dir = std::path::absolute(dir).map_err(|e| io(dir, e))?;
    let cdir = Plan::cell_dir(&dir, &cell.name);
    std::fs::create_dir_all(&cdir).map_err(|e| io(&cdir, e))?;
    let Some(_lock) = lock_cell(&cdir.join("lock"))? else {
        return Ok(Outcome::Busy);
    };
    let config = cdir.join("config.toml");
    if !config.is_file() {
        return Err(invalid(
            &config,
            "missing: the cell's config is written with the plan (run `fbm sweep run` or `fbm sweep slurm` again)",
        ));
    }
    let run = cdir.join("run");
    let resumed_from = checkpoint_step(&run);
    if resumed_from.is_some_and(|s| s >= cell.steps) {
        return Ok(Outcome::AlreadyDone);
    }
    let _ = std::fs::remove_file(cdir.join("failed.json"));
    let mut cmd = train_command(exe, plan, cell, &config, &run, resumed_from, threads)?;
    let log_path = cdir.join("train.log");
    let offset = log_into(&mut cmd, &log_path, cell, resumed_from)?;
    let t0 = Instant::now();
    let status = cmd.status().map_err(|e| io(exe, e))?;
    let seconds = t0.elapsed().as_secs_f64();
    if status.success() {
        return Ok(Outcome::Done {
            resumed_from: resumed_from.unwrap_or(0),
            seconds,
        });
    }
    match status.code() {
        Some(code) => {
            let error = error_line(&log_path, offset).unwrap_or_else(|| {
                format!(
                    "fbm train exited with status {code}; see {}",
                    log_path.display()
                )
            });
            record_failure(&cdir.join("failed.json"), code, &error)?;
            Ok(Outcome::Failed(error))
        }
        None => {
            use std::os::unix::process::ExitStatusExt;
            Ok(Outcome::Killed(format!(
                "fbm train was killed by signal {}",
                status.signal().unwrap_or(0)
            )))
        }
    }
}

/// The cell's lock, held while the returned file is open; `None` when another process holds it. A
/// `status` call holds the lock for an instant: it retries briefly before calling the cell busy.
fn lock_cell(lock_path: &Path) -> Result<Option<File>, SweepError> {
    let lock = OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(lock_path)
        .map_err(|e| io(lock_path, e))?;
    for _ in 0..20 {
        match lock.try_lock() {
            Ok(()) => return Ok(Some(lock)),
            Err(std::fs::TryLockError::WouldBlock) => std::thread::sleep(Duration::from_millis(50)),
            Err(std::fs::TryLockError::Error(e)) => return Err(io(lock_path, e)),
        }
    }
    Ok(None)
}

/// `fbm train --resume RUN --set run.steps=N` where the run has a checkpoint (the plan's last step: a sweep
/// re-planned with more steps continues its cells), else a fresh `fbm train --config CONFIG --out RUN`
/// (a run killed before its first checkpoint has nothing to keep, and is removed).
fn train_command(
    exe: &Path,
    plan: &Plan,
    cell: &PlanCell,
    config: &Path,
    run: &Path,
    resumed_from: Option<u64>,
    threads: Option<usize>,
) -> Result<Command, SweepError> {
    let mut cmd = Command::new(exe);
    cmd.current_dir(&plan.cwd);
    match resumed_from {
        Some(_) => {
            cmd.arg("train")
                .arg("--resume")
                .arg(run)
                .arg("--set")
                .arg(format!("run.steps={}", cell.steps));
        }
        None => {
            if run.exists() {
                std::fs::remove_dir_all(run).map_err(|e| io(run, e))?;
            }
            cmd.arg("train")
                .arg("--config")
                .arg(config)
                .arg("--out")
                .arg(run);
        }
    }
    if let Some(n) = threads
        && std::env::var_os("RAYON_NUM_THREADS").is_none()
    {
        cmd.env("RAYON_NUM_THREADS", n.max(1).to_string());
    }
    Ok(cmd)
}

/// Sends the child's stdout and stderr to the end of `train.log` after a header line, and (on Linux) has
/// the kernel kill the child with its parent, so that no training outlives the runner that holds the
/// cell's lock. Returns where this attempt's lines start in the log.
fn log_into(
    cmd: &mut Command,
    log_path: &Path,
    cell: &PlanCell,
    resumed_from: Option<u64>,
) -> Result<u64, SweepError> {
    let mut log = OpenOptions::new()
        .create(true)
        .append(true)
        .open(log_path)
        .map_err(|e| io(log_path, e))?;
    let offset = log.metadata().map(|m| m.len()).unwrap_or(0);
    let what = match resumed_from {
        Some(s) => format!("resuming from step {s}"),
        None => "starting".to_string(),
    };
    writeln!(
        log,
        "== fbm sweep: cell {} {what} (pid {}, unix time {})",
        cell.name,
        std::process::id(),
        now()
    )
    .map_err(|e| io(log_path, e))?;
    let err = log.try_clone().map_err(|e| io(log_path, e))?;
    cmd.stdout(log)
        .stderr(err)
        .stdin(std::process::Stdio::null());
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::process::CommandExt;
        // SAFETY: prctl is async-signal-safe; it only asks the kernel to kill the child with its parent.
        unsafe {
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
                Ok(())
            });
        }
    }
    Ok(offset)
}

/// `failed.json`: the exit code and the error line of a failed attempt, written atomically.
fn record_failure(path: &Path, exit_code: i32, error: &str) -> Result<(), SweepError> {
    let f = Failure {
        exit_code,
        error: error.to_string(),
        unix_time: now(),
    };
    let json = serde_json::to_string_pretty(&f).expect("a failure serialises");
    crate::atomic::write_file(path, |t| std::fs::write(t, &json).map_err(|e| io(t, e)), io)
}

/// Runs every runnable cell of a plan here, `jobs` at a time, each as its own `fbm train` process; done
/// cells are skipped and interrupted ones resumed. `report` is called with each cell's outcome as it ends.
/// A failed cell never stops the others.
pub fn run_all(
    exe: &Path,
    dir: &Path,
    plan: &Plan,
    jobs: usize,
    report: &(dyn Fn(&PlanCell, &Result<Outcome, SweepError>) + Sync),
) -> Vec<(String, Result<Outcome, SweepError>)> {
    let jobs = jobs.max(1);
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = (cores / jobs).max(1);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..jobs {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    let Some(cell) = plan.cells.get(i) else { break };
                    let r = run_cell(exe, dir, plan, cell, Some(threads));
                    report(cell, &r);
                    results.lock().unwrap().push((i, cell.name.clone(), r));
                }
            });
        }
    });
    let mut out = results.into_inner().unwrap();
    out.sort_by_key(|(i, _, _)| *i);
    out.into_iter().map(|(_, n, r)| (n, r)).collect()
}

/// The cell a Slurm array task runs: by its index in the plan.
pub fn cell_by_index<'p>(
    plan: &'p Plan,
    index: usize,
    dir: &Path,
) -> Result<&'p PlanCell, SweepError> {
    plan.cells.get(index).ok_or_else(|| {
        invalid(
            &dir.join("plan.json"),
            format!(
                "no cell {index}: the plan has {} cells (was the sweep re-planned after the script was written?)",
                plan.cells.len()
            ),
        )
    })
}
