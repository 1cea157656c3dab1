//! A sweep's committed results: each finished cell's small files under `<results>/<cell>/`, so that a sweep
//! that outlasts a machine keeps what it finished in the repository, `fbm report <results>` reads it, and a
//! later `fbm sweep run --results <results>` runs only the cells missing there.
//!
//! A cell counts as committed when `<results>/<cell>/config.toml` is the cell's resolved config (the text the
//! plan gives it, or a text that resolves to it in this fbm: a config written by an earlier fbm, whose
//! `[agent]` kept other methods' sections; results of another config never stand in for it) and its
//! `eval.csv` holds an evaluation at the cell's last step.

use std::path::Path;

use super::cell::{self, CellState};
use super::{Plan, PlanCell, SweepError, io};

/// The files of a run directory that results keep (no checkpoints): what a report and a rerun need.
pub const SMALL_FILES: [&str; 4] = ["config.toml", "run.json", "eval.csv", "train.csv"];

/// Small files copied when the run has them: `timing.csv` (wall time per evaluation step; runs from before
/// it have none).
pub const OPTIONAL_FILES: [&str; 1] = [crate::train::TIMING_CSV];

/// The largest step of an `eval.csv` (its `step` column), if it has rows.
fn last_eval_step(eval_csv: &Path) -> Option<u64> {
    let text = std::fs::read_to_string(eval_csv).ok()?;
    let mut lines = text.lines();
    let col = lines.next()?.split(',').position(|h| h.trim() == "step")?;
    lines
        .filter_map(|l| l.split(',').nth(col)?.trim().parse::<u64>().ok())
        .max()
}

/// Whether `results` holds the cell finished: its resolved config and an evaluation at its last step.
pub fn committed(results: &Path, cell: &PlanCell) -> bool {
    let Some(config) = &cell.config else {
        return false;
    };
    let dir = results.join(&cell.name);
    let same_config = std::fs::read_to_string(dir.join("config.toml"))
        .is_ok_and(|c| crate::train::config::same_config(&c, config));
    same_config
        && SMALL_FILES.iter().all(|f| dir.join(f).is_file())
        && last_eval_step(&dir.join("eval.csv")) == Some(cell.steps)
}

/// What [`export`] did.
#[derive(Debug, Default, PartialEq)]
pub struct Exported {
    /// Cells whose files were written (new or changed).
    pub written: Vec<String>,
    /// Done cells whose files were there already, byte for byte.
    pub unchanged: Vec<String>,
    /// Cells not done in the sweep directory (nothing copied).
    pub not_done: Vec<String>,
}

/// Copies each done cell's [`SMALL_FILES`] from `dir/cells/<cell>/run/` to `results/<cell>/`, each file
/// atomically; cells not done are left out (their results folder, if any, is not touched).
pub fn export(dir: &Path, plan: &Plan, results: &Path) -> Result<Exported, SweepError> {
    let mut out = Exported::default();
    for c in plan.cells.iter().filter(|c| c.config.is_some()) {
        let run = Plan::cell_dir(dir, &c.name).join("run");
        let done = cell::status(dir, c).state == CellState::Done
            && last_eval_step(&run.join("eval.csv")) == Some(c.steps);
        if !done {
            out.not_done.push(c.name.clone());
            continue;
        }
        let to = results.join(&c.name);
        let mut changed = false;
        let present = OPTIONAL_FILES.into_iter().filter(|f| run.join(f).is_file());
        for f in SMALL_FILES.into_iter().chain(present) {
            let src = run.join(f);
            let bytes = std::fs::read(&src).map_err(|e| io(&src, e))?;
            let dst = to.join(f);
            if std::fs::read(&dst).ok().as_ref() == Some(&bytes) {
                continue;
            }
            crate::atomic::write_file(
                &dst,
                |t| std::fs::write(t, &bytes).map_err(|e| io(t, e)),
                io,
            )?;
            changed = true;
        }
        if changed {
            out.written.push(c.name.clone());
        } else {
            out.unchanged.push(c.name.clone());
        }
    }
    Ok(out)
}
