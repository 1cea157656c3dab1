//! Reports from evaluation scores: the paper's protocol (paper §5.1), IQM aggregates with stratified bootstrap CIs,
//! Tables 3–4 in markdown, a summary in CSV and JSON, and figures. Knows numbers, nothing of Burn.
//!
//! Protocol: per (run, task, step) the IQM over evaluation episodes is the score; per (method, domain,
//! setting) the selected step is the one where the all-task score (mean over tasks, then mean over seeds) is
//! highest (or, with `StepRule::Last`, the last step every run evaluated); task scores are read at that step;
//! tables show mean ± std over seeds; aggregates over tasks, domains and settings are IQMs with 95%
//! stratified bootstrap CIs over seeds.

pub mod load;
pub mod plots;
pub mod reference;
pub mod stats;
mod tables;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use serde::Serialize;

pub use load::{Field, Record, Rename, read_run_dirs, read_scores_csv, rename};
pub use reference::{Reference, read_reference_csv};
use stats::{Bootstrap, Interval};
pub use tables::tables_md;

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{path}:{line}: {msg}")]
    Input {
        path: PathBuf,
        line: usize,
        msg: String,
    },
    #[error("{0}")]
    Protocol(String),
    /// (`error` rather than `source`: the message already holds the I/O error, so it is not also a source
    /// that `{:#}` would print a second time)
    #[error("{path}: {error}")]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{0}")]
    Plot(String),
}

/// A run: one training seed of one method in one (domain, setting).
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
pub struct RunKey {
    pub method: String,
    pub domain: String,
    pub setting: String,
    pub seed: u64,
}

/// A (method, domain, setting) group of runs over seeds.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct GroupKey {
    pub method: String,
    pub domain: String,
    pub setting: String,
}

/// Per-episode records reduced to the protocol's scores.
#[derive(Clone, Debug)]
pub struct Scores {
    /// (run, task, step) → IQM over episodes.
    pub cells: BTreeMap<(RunKey, String, u64), f64>,
}

impl Scores {
    pub fn from_records(records: &[Record]) -> Scores {
        let mut eps: BTreeMap<(RunKey, String, u64), Vec<f64>> = BTreeMap::new();
        for r in records {
            let run = RunKey {
                method: r.method.clone(),
                domain: r.domain.clone(),
                setting: r.setting.clone(),
                seed: r.seed,
            };
            eps.entry((run, r.task.clone(), r.step))
                .or_default()
                .push(r.ret);
        }
        Scores {
            cells: eps.into_iter().map(|(k, v)| (k, stats::iqm(&v))).collect(),
        }
    }
}

/// Which evaluated step a group's task scores are read at.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum StepRule {
    /// The step with the highest all-task score, ties to the earliest (the paper's protocol, paper §5.1). With
    /// noisy curves this picks the luckiest evaluation: an optimistic reading.
    #[default]
    Best,
    /// The last step that every run and task of the group evaluated: no selection over evaluations.
    Last,
}

impl std::str::FromStr for StepRule {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "best" => Ok(StepRule::Best),
            "last" => Ok(StepRule::Last),
            other => Err(format!(
                "'{other}': expected `best` (the highest all-task score) or `last` (the last evaluated step)"
            )),
        }
    }
}

/// What the protocol selected for one group.
#[derive(Clone, Debug, Serialize)]
pub struct GroupResult {
    pub method: String,
    pub domain: String,
    pub setting: String,
    /// The rule that chose `selected_step`.
    pub rule: StepRule,
    pub selected_step: u64,
    /// task → per-seed scores at the selected step (seed order).
    pub task_scores: BTreeMap<String, Vec<f64>>,
    pub seeds: Vec<u64>,
    /// step → all-task score (mean over tasks, then seeds), normalised if asked: the learning curve.
    pub curve: BTreeMap<u64, f64>,
    /// step → task → per-seed scores (for curve bands).
    #[serde(skip)]
    pub per_step: BTreeMap<u64, BTreeMap<String, Vec<f64>>>,
}

/// The protocol over every group. `normalise_by` names the oracle (MDP) method whose per-task score (mean over
/// its seeds at its selected step) divides every score of that domain and task.
pub fn evaluate(
    scores: &Scores,
    normalise_by: Option<&str>,
) -> Result<Vec<GroupResult>, ReportError> {
    evaluate_at(scores, normalise_by, StepRule::Best)
}

/// `evaluate` with the step of each group (and of the oracle that normalises it) chosen by `rule`.
pub fn evaluate_at(
    scores: &Scores,
    normalise_by: Option<&str>,
    rule: StepRule,
) -> Result<Vec<GroupResult>, ReportError> {
    // group → run seeds, tasks, steps present per (seed, task)
    let mut groups: BTreeMap<GroupKey, BTreeMap<(u64, String), BTreeMap<u64, f64>>> =
        BTreeMap::new();
    for ((run, task, step), s) in &scores.cells {
        let g = GroupKey {
            method: run.method.clone(),
            domain: run.domain.clone(),
            setting: run.setting.clone(),
        };
        groups
            .entry(g)
            .or_default()
            .entry((run.seed, task.clone()))
            .or_default()
            .insert(*step, *s);
    }
    let mut results = Vec::new();
    for (g, cells) in &groups {
        let seeds: Vec<u64> = cells
            .keys()
            .map(|(s, _)| *s)
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect();
        let tasks: Vec<String> = cells
            .keys()
            .map(|(_, t)| t.clone())
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect();
        for s in &seeds {
            for t in &tasks {
                if !cells.contains_key(&(*s, t.clone())) {
                    return Err(ReportError::Protocol(format!(
                        "{}/{}/{}: seed {s} has no evaluation of task {t}; every run of a group must evaluate the same tasks",
                        g.method, g.domain, g.setting
                    )));
                }
            }
        }
        // steps evaluated by every (seed, task)
        let mut common: Option<BTreeSet<u64>> = None;
        for steps in cells.values() {
            let s: BTreeSet<u64> = steps.keys().copied().collect();
            common = Some(match common {
                None => s,
                Some(c) => c.intersection(&s).copied().collect(),
            });
        }
        let common = common.unwrap_or_default();
        if common.is_empty() {
            return Err(ReportError::Protocol(format!(
                "{}/{}/{}: no step is evaluated by every run and task",
                g.method, g.domain, g.setting
            )));
        }
        let mut per_step: BTreeMap<u64, BTreeMap<String, Vec<f64>>> = BTreeMap::new();
        for &step in &common {
            let m = per_step.entry(step).or_default();
            for t in &tasks {
                m.insert(
                    t.clone(),
                    seeds
                        .iter()
                        .map(|s| cells[&(*s, t.clone())][&step])
                        .collect(),
                );
            }
        }
        results.push(GroupResult {
            method: g.method.clone(),
            domain: g.domain.clone(),
            setting: g.setting.clone(),
            rule,
            selected_step: 0,
            task_scores: BTreeMap::new(),
            seeds,
            curve: BTreeMap::new(),
            per_step,
        });
    }
    // step selection on raw scores, so that raw and normalised reports agree on the step
    select(&mut results, rule);
    if let Some(oracle) = normalise_by {
        normalise(&mut results, oracle)?;
        for r in &mut results {
            r.curve = curve(r);
        }
    }
    Ok(results)
}

/// Divides every score by the oracle's per-task score (its selected step, mean over its seeds), matching the
/// oracle group by domain and setting, or by domain alone when the oracle has one setting there.
fn normalise(results: &mut [GroupResult], oracle: &str) -> Result<(), ReportError> {
    let oracle_groups: Vec<GroupResult> = results
        .iter()
        .filter(|r| r.method == oracle)
        .cloned()
        .collect();
    if oracle_groups.is_empty() {
        return Err(ReportError::Protocol(format!(
            "--normalise-by {oracle}: no runs of method '{oracle}'"
        )));
    }
    let mut reference: BTreeMap<(String, String), BTreeMap<String, f64>> = BTreeMap::new();
    for o in &oracle_groups {
        let per_task = o
            .task_scores
            .iter()
            .map(|(t, v)| (t.clone(), stats::mean(v)))
            .collect();
        reference.insert((o.domain.clone(), o.setting.clone()), per_task);
    }
    for r in results.iter_mut() {
        let settings: Vec<&str> = reference
            .keys()
            .filter(|(d, _)| *d == r.domain)
            .map(|(_, s)| s.as_str())
            .collect();
        let per_task = match oracle_setting(&settings, &r.setting) {
            Some(s) => &reference[&(r.domain.clone(), s.to_string())],
            None if settings.is_empty() => {
                return Err(ReportError::Protocol(format!(
                    "--normalise-by {oracle}: no {oracle} runs on {}",
                    r.domain
                )));
            }
            None => {
                return Err(ReportError::Protocol(format!(
                    "--normalise-by {oracle}: {oracle} has several settings on {} but not '{}'",
                    r.domain, r.setting
                )));
            }
        };
        for tasks in r
            .per_step
            .values_mut()
            .chain(std::iter::once(&mut r.task_scores))
        {
            for (t, v) in tasks.iter_mut() {
                let o = *per_task.get(t).ok_or_else(|| {
                    ReportError::Protocol(format!(
                        "--normalise-by {oracle}: no {oracle} score for {}/{t}",
                        r.domain
                    ))
                })?;
                if o <= 0.0 {
                    return Err(ReportError::Protocol(format!(
                        "--normalise-by {oracle}: its score on {}/{t} is {o}, cannot divide by it",
                        r.domain
                    )));
                }
                v.iter_mut().for_each(|x| *x /= o);
            }
        }
    }
    Ok(())
}

/// The oracle setting whose scores divide those of `setting` on a domain where the oracle has `settings`:
/// the same setting, else the domain's only one (Table 3's oracle has only `none`). A normalised report
/// matches its own groups by it, and its reference's cells (`Reference::normalised_by`).
pub(crate) fn oracle_setting<'a>(settings: &[&'a str], setting: &str) -> Option<&'a str> {
    let only = match settings {
        [one] => Some(*one),
        _ => None,
    };
    settings.iter().copied().find(|s| *s == setting).or(only)
}

/// The learning curve: per step, the all-task score (mean over tasks per seed, then mean over seeds).
fn curve(r: &GroupResult) -> BTreeMap<u64, f64> {
    let n = r.seeds.len();
    r.per_step
        .iter()
        .map(|(step, tasks)| {
            let per_seed: Vec<f64> = (0..n)
                .map(|i| tasks.values().map(|v| v[i]).sum::<f64>() / tasks.len() as f64)
                .collect();
            (*step, stats::mean(&per_seed))
        })
        .collect()
}

/// Selects each group's step by `rule`: the highest all-task score, ties to the earliest step, or the last
/// step (of those every run and task evaluated).
fn select(results: &mut [GroupResult], rule: StepRule) {
    for r in results {
        r.curve = curve(r);
        let step = match rule {
            StepRule::Best => {
                r.curve
                    .iter()
                    .fold((0u64, f64::NEG_INFINITY), |acc, (s, v)| {
                        if *v > acc.1 { (*s, *v) } else { acc }
                    })
                    .0
            }
            StepRule::Last => *r
                .curve
                .keys()
                .next_back()
                .expect("a group has a common step"),
        };
        r.selected_step = step;
        r.task_scores = r.per_step[&step].clone();
    }
}

/// One row of `summary.json` / `summary.csv`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SummaryRow {
    pub method: String,
    /// `all`, or `domain/setting`.
    pub group: String,
    pub iqm: f64,
    pub ci_low: f64,
    pub ci_high: f64,
    pub n_runs: usize,
}

/// The columns (strata) of one method over a set of groups: one per (domain, setting, task), holding its seeds.
fn strata<'a>(results: impl Iterator<Item = &'a GroupResult>) -> (Vec<Vec<f64>>, usize) {
    let mut cols = Vec::new();
    let mut runs = 0;
    for r in results {
        cols.extend(r.task_scores.values().cloned());
        runs += r.seeds.len();
    }
    (cols, runs)
}

/// The methods in `results` in the paper's column order (the registry's `paper_column`: FB, HILP,
/// FB-stack, FB-M), then any other method or ablation label alphabetically, and the oracle last.
pub fn methods(results: &[GroupResult]) -> Vec<String> {
    let rank = |m: &str| match crate::agents::Method::named(m).map(|m| m.entry()) {
        Some(e) if e.oracle => (2, 0),
        Some(e) => e.paper_column.map_or((1, 0), |c| (0, c)),
        None => (1, 0),
    };
    let mut ms: Vec<String> = results
        .iter()
        .map(|r| r.method.clone())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    ms.sort_by(|a, b| rank(a).cmp(&rank(b)).then_with(|| a.cmp(b)));
    ms
}

/// IQM and CI per method, for `all` and for every `domain/setting`.
pub fn summary(results: &[GroupResult], b: Bootstrap) -> Vec<SummaryRow> {
    let mut rows = Vec::new();
    let groups: BTreeSet<(String, String)> = results
        .iter()
        .map(|r| (r.domain.clone(), r.setting.clone()))
        .collect();
    for m in methods(results) {
        let mut push = |group: String, sel: Vec<&GroupResult>| {
            if sel.is_empty() {
                return;
            }
            let (cols, n_runs) = strata(sel.into_iter());
            let Interval { point, low, high } = stats::iqm_ci(&cols, b);
            rows.push(SummaryRow {
                method: m.clone(),
                group,
                iqm: point,
                ci_low: low,
                ci_high: high,
                n_runs,
            });
        };
        push(
            "all".into(),
            results.iter().filter(|r| r.method == m).collect(),
        );
        for (d, s) in &groups {
            push(
                format!("{d}/{s}"),
                results
                    .iter()
                    .filter(|r| r.method == m && &r.domain == d && &r.setting == s)
                    .collect(),
            );
        }
    }
    rows
}

/// P(A > B) over every (domain, setting, task) column both methods have, with a 2,000-replicate interval;
/// with `setting`, over that setting's columns only (every domain's).
#[derive(Clone, Debug, Serialize)]
pub struct Improvement {
    pub a: String,
    pub b: String,
    pub setting: Option<String>,
    pub probability: f64,
    pub ci_low: f64,
    pub ci_high: f64,
    pub columns: usize,
}

pub fn improvement(
    results: &[GroupResult],
    a: &str,
    b_name: &str,
    setting: Option<&str>,
    b: Bootstrap,
) -> Result<Improvement, ReportError> {
    let (mut xa, mut xb) = (Vec::new(), Vec::new());
    let in_setting = |r: &&GroupResult| setting.is_none_or(|s| r.setting == s);
    for ra in results.iter().filter(|r| r.method == a).filter(in_setting) {
        if let Some(rb) = results
            .iter()
            .find(|r| r.method == b_name && r.domain == ra.domain && r.setting == ra.setting)
        {
            for (t, v) in &ra.task_scores {
                if let Some(w) = rb.task_scores.get(t) {
                    xa.push(v.clone());
                    xb.push(w.clone());
                }
            }
        }
    }
    if xa.is_empty() {
        return Err(ReportError::Protocol(format!(
            "probability of improvement: methods '{a}' and '{b_name}' share no task{}",
            setting.map_or(String::new(), |s| format!(" in setting {s}"))
        )));
    }
    let i = stats::probability_of_improvement_ci(&xa, &xb, b);
    Ok(Improvement {
        a: a.into(),
        b: b_name.into(),
        setting: setting.map(String::from),
        probability: i.point,
        ci_low: i.low,
        ci_high: i.high,
        columns: xa.len(),
    })
}

/// The settings in which both methods have a group on the same domain.
fn shared_settings(results: &[GroupResult], a: &str, b: &str) -> Vec<String> {
    let of = |m: &str| -> BTreeSet<(&str, &str)> {
        results
            .iter()
            .filter(|r| r.method == m)
            .map(|r| (r.domain.as_str(), r.setting.as_str()))
            .collect()
    };
    of(a)
        .intersection(&of(b))
        .map(|(_, s)| s.to_string())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect()
}

pub fn summary_csv(rows: &[SummaryRow]) -> String {
    let mut s = String::from("method,group,iqm,ci_low,ci_high,n_runs\n");
    for r in rows {
        s += &format!(
            "{},{},{},{},{},{}\n",
            r.method, r.group, r.iqm, r.ci_low, r.ci_high, r.n_runs
        );
    }
    s
}

/// Writes `bytes` to `dir/name` atomically.
pub fn write_file(dir: &Path, name: &str, bytes: &[u8]) -> Result<(), ReportError> {
    crate::atomic::write_file(
        &dir.join(name),
        |tmp| std::fs::write(tmp, bytes).map_err(|e| io_err(tmp, e)),
        io_err,
    )
}

pub(crate) fn io_err(path: &Path, error: std::io::Error) -> ReportError {
    ReportError::Io {
        path: path.to_path_buf(),
        error,
    }
}

/// What `fbm report` computes and writes.
pub struct ReportOptions<'a> {
    /// Normalise every score by this (oracle) method's per-task score.
    pub normalise_by: Option<&'a str>,
    /// Which step each group is read at.
    pub select: StepRule,
    /// Aggregate CIs, learning-curve bands and probabilities of improvement.
    pub boot: Bootstrap,
    pub curve_reps: usize,
    pub poi_reps: usize,
    /// `(A, B)`: the probability that A improves on B.
    pub poi: Vec<(String, String)>,
    pub figures: bool,
    /// A published table whose means `tables.md` and the figures set beside this report's (divided by its own
    /// oracle's when the report is normalised).
    pub reference: Option<Reference>,
}

/// A written report.
pub struct ReportOutput {
    pub summary: Vec<SummaryRow>,
    pub poi: Vec<Improvement>,
    /// Files written into the output folder.
    pub files: Vec<String>,
    /// Seconds spent on the statistics.
    pub stats_s: f64,
    /// With a reference: how many of its cells `tables.md` cites, and how many it has.
    pub reference_cited: Option<(usize, usize)>,
}

/// The whole report from `records` into the folder `out` (tables.md, summary.csv / .json, report.json and
/// the figures), which appears complete or not at all.
pub fn write_report(
    records: &[Record],
    out: &Path,
    o: &ReportOptions,
) -> Result<ReportOutput, ReportError> {
    // normalised scores stand beside the published table in the same units
    let reference = match (o.normalise_by, &o.reference) {
        (Some(n), Some(r)) => Some(r.normalised_by(n)),
        (_, r) => r.clone(),
    };
    let t = std::time::Instant::now();
    let scores = Scores::from_records(records);
    let results = evaluate_at(&scores, o.normalise_by, o.select)?;
    let summary = summary(&results, o.boot);
    // each pair over every column both methods share, then, where they share two or more settings, over
    // each setting's columns (the paper's per-setting reading: Table 4's interpolation and extrapolation)
    let poi_boot = Bootstrap {
        reps: o.poi_reps.max(1),
        ..o.boot
    };
    let mut poi = Vec::new();
    for (x, y) in &o.poi {
        poi.push(improvement(&results, x, y, None, poi_boot)?);
        let shared = shared_settings(&results, x, y);
        if shared.len() >= 2 {
            for s in &shared {
                poi.push(improvement(&results, x, y, Some(s), poi_boot)?);
            }
        }
    }
    let stats_s = t.elapsed().as_secs_f64();
    let norm = o.normalise_by;
    let (mut tables, cited) = tables_md(&results, &summary, norm, reference.as_ref());
    tables += &tables::poi_md(&poi);
    let files = crate::atomic::replace_dir(
        out,
        |tmp| -> Result<Vec<String>, ReportError> {
            write_file(tmp, "tables.md", tables.as_bytes())?;
            write_file(tmp, "summary.csv", summary_csv(&summary).as_bytes())?;
            write_file(tmp, "summary.json", pretty(&summary).as_bytes())?;
            let selected: Vec<_> = results
                .iter()
                .map(|r| serde_json::json!({"method": r.method, "domain": r.domain, "setting": r.setting, "selected_step": r.selected_step, "seeds": r.seeds}))
                .collect();
            let meta = serde_json::json!({
                "bootstrap": {"method": "percentile", "ci": o.boot.ci, "reps": o.boot.reps, "seed": o.boot.seed, "stratified_over": "runs within each (domain, setting, task)"},
                "curve_reps": o.curve_reps, "normalised_by": norm, "select": o.select, "records": records.len(), "groups": selected,
                "probability_of_improvement": poi,
                "reference": o.reference.as_ref().map(|r| &r.label),
            });
            write_file(tmp, "report.json", pretty(&meta).as_bytes())?;
            let mut files: Vec<String> =
                ["tables.md", "summary.csv", "summary.json", "report.json"]
                    .map(String::from)
                    .to_vec();
            if o.figures {
                files.extend(plots::write_figures(
                    tmp,
                    &results,
                    &summary,
                    norm.is_some(),
                    Bootstrap {
                        reps: o.curve_reps.max(1),
                        ..o.boot
                    },
                    reference.as_ref(),
                )?);
            }
            Ok(files)
        },
        io_err,
    )?;
    Ok(ReportOutput {
        reference_cited: reference.as_ref().map(|r| (cited, r.cells.len())),
        summary,
        poi,
        files,
        stats_s,
    })
}

fn pretty<T: Serialize>(v: &T) -> String {
    serde_json::to_string_pretty(v).expect("report values serialise")
}
