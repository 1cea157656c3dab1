//! A sweep's plan: every cell resolved to its config (or the reason it has none), frozen in `plan.json`
//! when the sweep is first run, and the run directories a report reads from it.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{Cell, Sweep, SweepError, invalid, io};
use crate::train::config::TrainConfig;

/// A cell with its resolved config, or the reason it has none.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlanCell {
    pub name: String,
    pub labels: Vec<(String, String)>,
    /// The config file the cell starts from.
    pub source: PathBuf,
    /// The resolved config (`fbm config`'s output), when it resolves.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub config: Option<String>,
    /// Why it does not resolve (an unknown method of this fbm, a bad key): the cell is not run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub invalid: Option<String>,
    pub method: String,
    pub domain: String,
    pub setting: String,
    pub seed: u64,
    pub steps: u64,
    pub backend: String,
}

impl PlanCell {
    pub(super) fn resolve(c: Cell, overrides: &[String]) -> PlanCell {
        let mut cell = PlanCell {
            name: c.name,
            labels: c.labels,
            source: c.config.clone(),
            config: None,
            invalid: None,
            method: String::new(),
            domain: String::new(),
            setting: String::new(),
            seed: 0,
            steps: 0,
            backend: String::new(),
        };
        match TrainConfig::load_with(&c.config, &c.set, overrides) {
            Ok(cfg) => {
                cell.method = cfg.run.method.name().to_string();
                cell.domain = cfg.env.domain.name().to_string();
                cell.setting = cfg.setting(&cfg.eval_dynamics()[0]);
                cell.seed = cfg.run.seed;
                cell.steps = cfg.run.steps;
                cell.backend = cfg.run.backend.to_string();
                cell.config = Some(cfg.to_toml());
            }
            Err(e) => {
                // the cell's own overrides are the likely cause: name them with the error
                let mut what = e.to_string();
                if !c.set.is_empty() {
                    let set: Vec<String> = c.set.iter().map(|(k, v)| format!("{k}={v}")).collect();
                    what += &format!(" (the cell sets {})", set.join(", "));
                }
                cell.invalid = Some(what);
            }
        }
        cell
    }
}

/// Every cell of a sweep, resolved: what `plan.json` holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    pub name: String,
    pub description: String,
    pub sweep: PathBuf,
    /// The working directory the cells run in (configs name datasets relative to it).
    pub cwd: PathBuf,
    pub overrides: Vec<String>,
    pub cells: Vec<PlanCell>,
}

impl Plan {
    /// Two cells with the same method, domain, setting and seed would be one run twice in a report.
    pub fn duplicates(&self) -> Option<(&PlanCell, &PlanCell)> {
        let valid: Vec<&PlanCell> = self.cells.iter().filter(|c| c.config.is_some()).collect();
        for (i, a) in valid.iter().enumerate() {
            for b in &valid[i + 1..] {
                if (&a.method, &a.domain, &a.setting, a.seed)
                    == (&b.method, &b.domain, &b.setting, b.seed)
                {
                    return Some((a, b));
                }
            }
        }
        None
    }

    /// [`Plan::duplicates`] as the error that names both cells.
    pub fn refuse_duplicates(&self) -> Result<(), SweepError> {
        match self.duplicates() {
            Some((a, b)) => Err(invalid(
                &self.sweep,
                format!(
                    "cells {} and {} are the same run ({} on {} {}, seed {}): a report would count that seed twice; give them different seeds or `run.setting` labels",
                    a.name, b.name, a.method, a.domain, a.setting, a.seed
                ),
            )),
            None => Ok(()),
        }
    }

    pub fn cell_dir(dir: &Path, cell: &str) -> PathBuf {
        dir.join("cells").join(cell)
    }

    /// Writes `plan.json` and every valid cell's `config.toml` into the sweep directory `dir` (a plan already
    /// there is replaced). A cell whose run exists with a different config is an error (another `--out`, or
    /// remove that cell's folder), unless only `run.steps` grew: the cell then continues to the new last step.
    pub fn write(&self, dir: &Path) -> Result<(), SweepError> {
        self.refuse_duplicates()?;
        for c in &self.cells {
            let Some(config) = &c.config else { continue };
            let cdir = Self::cell_dir(dir, &c.name);
            let path = cdir.join("config.toml");
            if let Ok(old) = std::fs::read_to_string(&path)
                && !crate::train::config::same_config(&old, config)
                && cdir.join("run").exists()
                && !only_more_steps(&old, config)
            {
                return Err(invalid(
                    &path,
                    format!(
                        "cell {} already ran with another config than {} now gives it: pass another --out, or remove {} to start that cell again",
                        c.name,
                        self.sweep.display(),
                        cdir.display()
                    ),
                ));
            }
        }
        for c in &self.cells {
            let Some(config) = &c.config else { continue };
            let path = Self::cell_dir(dir, &c.name).join("config.toml");
            if std::fs::read_to_string(&path).ok().as_ref() != Some(config) {
                crate::atomic::write_file(
                    &path,
                    |t| std::fs::write(t, config).map_err(|e| io(t, e)),
                    io,
                )?;
            }
        }
        let json = serde_json::to_string_pretty(self).expect("a plan serialises");
        crate::atomic::write_file(
            &dir.join("plan.json"),
            |t| std::fs::write(t, &json).map_err(|e| io(t, e)),
            io,
        )
    }

    pub fn read(dir: &Path) -> Result<Plan, SweepError> {
        let path = dir.join("plan.json");
        let text = std::fs::read_to_string(&path).map_err(|e| {
            invalid(
                &path,
                format!("cannot read the sweep's plan ({e}): is {} a sweep directory (`fbm sweep run` writes it)?", dir.display()),
            )
        })?;
        serde_json::from_str(&text).map_err(|e| invalid(&path, format!("not a sweep plan: {e}")))
    }

    /// The default sweep directory: `runs/sweeps/<name>`.
    pub fn default_dir(sweep: &Sweep) -> PathBuf {
        PathBuf::from("runs").join("sweeps").join(&sweep.name)
    }
}

/// Whether the config `new` is `old` trained for longer (only `run.steps` differs, and it grew): a cell that
/// ran may then continue to the new last step.
fn only_more_steps(old: &str, new: &str) -> bool {
    let steps = |t: &mut toml::Table| -> Option<i64> {
        t.get_mut("run")?
            .as_table_mut()?
            .remove("steps")?
            .as_integer()
    };
    let resolved = |t: &str| crate::train::config::normalized(t).unwrap_or_else(|| t.to_string());
    match (
        resolved(old).parse::<toml::Table>(),
        resolved(new).parse::<toml::Table>(),
    ) {
        (Ok(mut a), Ok(mut b)) => match (steps(&mut a), steps(&mut b)) {
            (Some(x), Some(y)) => y >= x && a == b,
            _ => false,
        },
        _ => false,
    }
}

/// Whether `dir` is a sweep directory (it has a `plan.json`).
pub fn is_sweep_dir(dir: &Path) -> bool {
    dir.join("plan.json").is_file()
}

/// The run directories of a sweep's cells that hold evaluations (what `fbm report` reads), and the names of
/// the cells that have none yet.
pub fn run_dirs(dir: &Path) -> Result<(Vec<PathBuf>, Vec<String>), SweepError> {
    let plan = Plan::read(dir)?;
    let mut runs = Vec::new();
    let mut missing = Vec::new();
    for c in plan.cells.iter().filter(|c| c.config.is_some()) {
        let run = Plan::cell_dir(dir, &c.name).join("run");
        if run.join("eval.csv").is_file() {
            runs.push(run);
        } else {
            missing.push(c.name.clone());
        }
    }
    Ok((runs, missing))
}
