//! Reading evaluation records: a tidy scores file, or run directories.
//!
//! Tidy file: a CSV with a header holding (in any order) `method,domain,setting,task,seed,step,episode,return`,
//! one row per evaluation episode. Run directory: `eval.csv` (`step,task,episode,return`) plus `run.json`
//! (`{"method", "domain", "setting", "seed"}`), which `fbm train` writes beside its resolved config.

use std::path::Path;

use super::ReportError;

/// One evaluation episode.
#[derive(Clone, Debug, PartialEq)]
pub struct Record {
    pub method: String,
    pub domain: String,
    pub setting: String,
    pub task: String,
    pub seed: u64,
    pub step: u64,
    pub episode: u64,
    pub ret: f64,
}

pub(super) fn input(path: &Path, line: usize, msg: impl Into<String>) -> ReportError {
    ReportError::Input {
        path: path.to_path_buf(),
        line,
        msg: msg.into(),
    }
}

/// Parses a CSV with a header; returns, per data line, the fields named in `columns` (in that order).
fn read_csv(path: &Path, columns: &[&str]) -> Result<Vec<(usize, Vec<String>)>, ReportError> {
    read_csv_opt(path, columns, &[]).map(|rows| rows.into_iter().map(|(l, f, _)| (l, f)).collect())
}

/// As [`read_csv`], plus optional columns (`None` where the header lacks them).
pub(super) fn read_csv_opt(
    path: &Path,
    columns: &[&str],
    optional: &[&str],
) -> Result<Vec<(usize, Vec<String>, Vec<Option<String>>)>, ReportError> {
    let text = std::fs::read_to_string(path).map_err(|e| super::io_err(path, e))?;
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let (_, header) = lines
        .next()
        .ok_or_else(|| input(path, 1, "empty file: expected a header line"))?;
    let names: Vec<&str> = header.split(',').map(str::trim).collect();
    let mut idx = Vec::new();
    for c in columns {
        match names.iter().position(|n| n == c) {
            Some(i) => idx.push(i),
            None => {
                return Err(input(
                    path,
                    1,
                    format!(
                        "missing column '{c}' (the header needs {})",
                        columns.join(",")
                    ),
                ));
            }
        }
    }
    let opt_idx: Vec<Option<usize>> = optional
        .iter()
        .map(|c| names.iter().position(|n| n == c))
        .collect();
    let mut rows = Vec::new();
    for (i, l) in lines {
        if l.contains('"') {
            return Err(input(path, i + 1, "quoted fields are not supported"));
        }
        let fields: Vec<&str> = l.split(',').map(str::trim).collect();
        if fields.len() != names.len() {
            return Err(input(
                path,
                i + 1,
                format!(
                    "{} fields, but the header has {}",
                    fields.len(),
                    names.len()
                ),
            ));
        }
        rows.push((
            i + 1,
            idx.iter().map(|&k| fields[k].to_string()).collect(),
            opt_idx
                .iter()
                .map(|k| k.map(|k| fields[k].to_string()))
                .collect(),
        ));
    }
    if rows.is_empty() {
        return Err(input(path, 2, "no data rows"));
    }
    Ok(rows)
}

fn int(path: &Path, line: usize, what: &str, s: &str) -> Result<u64, ReportError> {
    s.parse::<u64>().map_err(|_| {
        input(
            path,
            line,
            format!("{what} '{s}' is not a non-negative integer"),
        )
    })
}

/// `s` as a finite number; otherwise an error naming the file, the line and `what` the field is.
pub(super) fn finite(path: &Path, line: usize, what: &str, s: &str) -> Result<f64, ReportError> {
    match s.parse::<f64>() {
        Ok(x) if x.is_finite() => Ok(x),
        _ => Err(input(
            path,
            line,
            format!("{what} '{s}' is not a finite number"),
        )),
    }
}

/// Reads a tidy scores file.
pub fn read_scores_csv(path: &Path) -> Result<Vec<Record>, ReportError> {
    let cols = [
        "method", "domain", "setting", "task", "seed", "step", "episode", "return",
    ];
    let rows = read_csv(path, &cols)?
        .into_iter()
        .map(|(line, f)| {
            Ok((
                line,
                Record {
                    method: f[0].clone(),
                    domain: f[1].clone(),
                    setting: f[2].clone(),
                    task: f[3].clone(),
                    seed: int(path, line, "seed", &f[4])?,
                    step: int(path, line, "step", &f[5])?,
                    episode: int(path, line, "episode", &f[6])?,
                    ret: finite(path, line, "return", &f[7])?,
                },
            ))
        })
        .collect::<Result<Vec<_>, ReportError>>()?;
    refuse_repeated_episodes(path, &rows)?;
    Ok(rows.into_iter().map(|(_, r)| r).collect())
}

#[derive(serde::Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
struct RunManifest {
    method: String,
    domain: String,
    setting: String,
    seed: u64,
}

/// Refuses a second record of the same episode (method, domain, setting, task, seed, step, episode): a report
/// counts every evaluation episode once.
fn refuse_repeated_episodes(path: &Path, records: &[(usize, Record)]) -> Result<(), ReportError> {
    let mut seen: std::collections::HashMap<(&str, &str, &str, &str, u64, u64, u64), usize> =
        std::collections::HashMap::new();
    for (line, r) in records {
        let key = (
            r.method.as_str(),
            r.domain.as_str(),
            r.setting.as_str(),
            r.task.as_str(),
            r.seed,
            r.step,
            r.episode,
        );
        if let Some(first) = seen.insert(key, *line) {
            return Err(input(
                path,
                *line,
                format!(
                    "episode {} of {} at step {} (seed {}) is recorded twice (first on line {first}): a report counts each episode once; remove the repeated rows",
                    r.episode, r.task, r.step, r.seed
                ),
            ));
        }
    }
    Ok(())
}

/// Reads `eval.csv` and `run.json` of every run directory. Two directories that are the same run (method,
/// domain, setting and seed), and an episode recorded twice, are refused: a report counts each seed once.
pub fn read_run_dirs(dirs: &[impl AsRef<Path>]) -> Result<Vec<Record>, ReportError> {
    let mut out = Vec::new();
    let mut runs: Vec<(RunManifest, std::path::PathBuf)> = Vec::new();
    for d in dirs {
        let d = d.as_ref();
        let eval = d.join("eval.csv");
        if !eval.is_file() {
            return Err(input(
                &eval,
                0,
                "missing: not a run directory (a run writes eval.csv at its first evaluation)",
            ));
        }
        let manifest = d.join("run.json");
        let text = std::fs::read_to_string(&manifest).map_err(|e| super::io_err(&manifest, e))?;
        let m: RunManifest =
            serde_json::from_str(&text).map_err(|e| input(&manifest, e.line(), e.to_string()))?;
        if let Some((_, other)) = runs.iter().find(|(r, _)| *r == m) {
            return Err(input(
                &manifest,
                0,
                format!(
                    "the same run as {} ({} on {} {}, seed {}): a report counts each seed of a method once; give only one of them (or tell them apart with run.setting or different seeds)",
                    other.display(),
                    m.method,
                    m.domain,
                    m.setting,
                    m.seed
                ),
            ));
        }
        let mut rows = Vec::new();
        // an optional `setting` column (changed-dynamics runs evaluate several settings) overrides run.json's
        for (line, f, opt) in
            read_csv_opt(&eval, &["step", "task", "episode", "return"], &["setting"])?
        {
            rows.push((
                line,
                Record {
                    method: m.method.clone(),
                    domain: m.domain.clone(),
                    setting: opt[0].clone().unwrap_or_else(|| m.setting.clone()),
                    task: f[1].clone(),
                    seed: m.seed,
                    step: int(&eval, line, "step", &f[0])?,
                    episode: int(&eval, line, "episode", &f[2])?,
                    ret: finite(&eval, line, "return", &f[3])?,
                },
            ));
        }
        refuse_repeated_episodes(&eval, &rows)?;
        out.extend(rows.into_iter().map(|(_, r)| r));
        runs.push((m, d.to_path_buf()));
    }
    Ok(out)
}

/// Which label of a record a [`Rename`] changes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Field {
    Method,
    Setting,
}

/// `fbm report --rename FIELD:FROM=TO`: every record whose `field` is `from` gets `to`, optionally only the
/// records of one method (`setting@mdp:none=dynamics_1x`). Table 4-mini's report uses it to put its two
/// oracles in the paper's one MDP column: the ×2.0-trained oracle's cells (`mdp_2x`) and Table 3-mini's
/// ×1.0-trained oracle (`mdp`, setting `none`), which is the interpolation oracle (`dynamics_1x`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rename {
    pub field: Field,
    /// Only the records of this method (before any renaming).
    pub method: Option<String>,
    pub from: String,
    pub to: String,
}

impl std::str::FromStr for Rename {
    type Err = String;
    fn from_str(s: &str) -> Result<Rename, String> {
        let bad = || {
            format!(
                "--rename '{s}': expected FIELD:FROM=TO or FIELD@METHOD:FROM=TO with FIELD method or setting (e.g. method:mdp_2x=mdp, setting@mdp:none=dynamics_1x)"
            )
        };
        let (head, pair) = s.split_once(':').ok_or_else(bad)?;
        let (from, to) = pair.split_once('=').ok_or_else(bad)?;
        let (field, method) = match head.split_once('@') {
            Some((f, m)) if !m.is_empty() => (f, Some(m.to_string())),
            Some(_) => return Err(bad()),
            None => (head, None),
        };
        let field = match field {
            "method" => Field::Method,
            "setting" => Field::Setting,
            _ => return Err(bad()),
        };
        if from.is_empty() || to.is_empty() {
            return Err(bad());
        }
        Ok(Rename {
            field,
            method,
            from: from.to_string(),
            to: to.to_string(),
        })
    }
}

/// Applies each rename to every record it matches, in order; returns how many records each changed.
pub fn rename(records: &mut [Record], renames: &[Rename]) -> Vec<usize> {
    let mut changed = vec![0; renames.len()];
    for r in records.iter_mut() {
        let method = r.method.clone();
        for (k, n) in renames.iter().enumerate() {
            if n.method.as_ref().is_some_and(|m| *m != method) {
                continue;
            }
            let label = match n.field {
                Field::Method => &mut r.method,
                Field::Setting => &mut r.setting,
            };
            if *label == n.from {
                *label = n.to.clone();
                changed[k] += 1;
            }
        }
    }
    changed
}
