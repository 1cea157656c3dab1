//! `tables.md`: the paper's Tables 3 and 4 in markdown, optionally beside a published table.

use std::cell::RefCell;
use std::collections::BTreeSet;

use super::reference::{OVERALL, Reference};
use super::{GroupResult, Improvement, StepRule, SummaryRow, methods, stats};

/// The layout of the paper's Tables 3 and 4: environment × setting × task rows, one column per method in
/// the paper's order (mean ± std over seeds at the selected step), the best mean of each row in bold, then
/// the IQM rows. With a `reference`, each cell the reference also has ends with its published mean in
/// parentheses (a task's mean beside a task cell, the group's `overall` score beside its IQM row), with its
/// standard deviation where the reference gives one; the bold still marks this report's best. Returns the
/// markdown and how many of the reference's cells it cites.
pub fn tables_md(
    results: &[GroupResult],
    summary: &[SummaryRow],
    normalised: Option<&str>,
    reference: Option<&Reference>,
) -> (String, usize) {
    let ms = methods(results);
    let mut out = String::new();
    let (at, rule) = match results.first().map(|r| r.rule) {
        Some(StepRule::Last) => (
            "last evaluated step",
            " (`--select last`: no maximum over evaluations)",
        ),
        _ => (
            "selected step",
            " (the evaluation with the highest all-task score)",
        ),
    };
    out += &match normalised {
        Some(o) => format!(
            "Scores normalised by {o}'s per-task mean at its {at}; mean ± std over seeds at each group's {at}{rule}.\n\n"
        ),
        None => format!("Returns (mean ± std over seeds) at each group's {at}{rule}.\n\n"),
    };
    if let Some(r) = reference {
        out += &format!(
            "In parentheses: the published mean (± std over its seeds, where given) of the same cell (`{}`{}).\n\n",
            r.label,
            if normalised.is_some() {
                "; a task's published mean over the published oracle's on that task, an IQM row's published all-task score over the oracle's"
            } else {
                ""
            }
        );
    }
    out += &format!("| environment | setting | task | {} |\n", ms.join(" | "));
    out += &format!("|---|---|---|{}\n", "---|".repeat(ms.len()));
    let groups: BTreeSet<(String, String)> = results
        .iter()
        .map(|r| (r.domain.clone(), r.setting.clone()))
        .collect();
    let fmt = |x: f64| {
        if normalised.is_some() {
            format!("{x:.2}")
        } else {
            format!("{x:.1}")
        }
    };
    // the reference cells printed, so that the count fbm report prints is the table's own
    let cited = RefCell::new(BTreeSet::new());
    let published = |m: &str, d: &str, s: &str, t: &str| match reference
        .and_then(|r| r.get(m, d, s, t))
    {
        Some(p) => {
            cited
                .borrow_mut()
                .insert((m.to_string(), d.to_string(), s.to_string(), t.to_string()));
            match p.std {
                // a published return as published; a ratio to two places, as the report's own
                Some(sd) if normalised.is_some() => format!(" ({:.2} ± {sd:.2})", p.mean),
                None if normalised.is_some() => format!(" ({:.2})", p.mean),
                Some(sd) => format!(" ({} ± {sd})", p.mean),
                None => format!(" ({})", p.mean),
            }
        }
        None => String::new(),
    };
    for (d, s) in &groups {
        let tasks: BTreeSet<String> = results
            .iter()
            .filter(|r| &r.domain == d && &r.setting == s)
            .flat_map(|r| r.task_scores.keys().cloned())
            .collect();
        for t in &tasks {
            let cells: Vec<Option<(f64, f64)>> = ms
                .iter()
                .map(|m| {
                    results
                        .iter()
                        .find(|r| &r.method == m && &r.domain == d && &r.setting == s)
                        .and_then(|r| r.task_scores.get(t))
                        .map(|v| (stats::mean(v), stats::std(v)))
                })
                .collect();
            let best = cells
                .iter()
                .flatten()
                .map(|c| c.0)
                .fold(f64::NEG_INFINITY, f64::max);
            let cells: Vec<String> = cells
                .iter()
                .zip(&ms)
                .map(|(c, m)| match c {
                    Some((x, sd)) if *x == best => {
                        format!("**{} ± {}**{}", fmt(*x), fmt(*sd), published(m, d, s, t))
                    }
                    Some((x, sd)) => format!("{} ± {}{}", fmt(*x), fmt(*sd), published(m, d, s, t)),
                    None => "–".into(),
                })
                .collect();
            out += &format!("| {d} | {s} | {t} | {} |\n", cells.join(" | "));
        }
    }
    let mut groups_in_summary: Vec<String> = summary
        .iter()
        .map(|r| r.group.clone())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    groups_in_summary.retain(|g| g != "all");
    groups_in_summary.push("all".into());
    for g in groups_in_summary {
        let (d, s) = g.split_once('/').unwrap_or(("all", "all"));
        let cells: Vec<Option<&SummaryRow>> = ms
            .iter()
            .map(|m| summary.iter().find(|r| &r.method == m && r.group == g))
            .collect();
        let best = cells
            .iter()
            .flatten()
            .map(|r| r.iqm)
            .fold(f64::NEG_INFINITY, f64::max);
        let cells: Vec<String> = cells
            .iter()
            .map(|c| match c {
                Some(r) => {
                    let x = format!("{} [{}, {}]", fmt(r.iqm), fmt(r.ci_low), fmt(r.ci_high));
                    let x = if r.iqm == best { format!("**{x}**") } else { x };
                    x + &published(&r.method, d, s, OVERALL)
                }
                None => "–".into(),
            })
            .collect();
        out += &format!("| {d} | {s} | **IQM (95% CI)** | {} |\n", cells.join(" | "));
    }
    out += &curves_md(results, &ms, fmt);
    let n = cited.borrow().len();
    (out, n)
}

/// The learning curves as a table: per group, the all-task score (mean over tasks, then seeds) at every
/// evaluated step, the selected step's in bold. It shows what the selection rule (the step with the highest
/// all-task score) chose from: an early peak that later steps lose, or a curve still rising at the end.
fn curves_md(results: &[GroupResult], ms: &[String], fmt: impl Fn(f64) -> String) -> String {
    let steps: BTreeSet<u64> = results
        .iter()
        .flat_map(|r| r.curve.keys().copied())
        .collect();
    let mut out = String::from(
        "\nAll-task score (mean over tasks, then seeds) at each evaluated step; the selected step's in bold.\n\n",
    );
    out += "| environment | setting | method | seeds |";
    for st in &steps {
        out += &format!(" {st} |");
    }
    out += &format!("\n|---|---|---|---|{}\n", "---|".repeat(steps.len()));
    let mut rows: Vec<&GroupResult> = results.iter().collect();
    let rank = |m: &str| ms.iter().position(|x| x == m);
    rows.sort_by(|a, b| {
        (&a.domain, &a.setting, rank(&a.method)).cmp(&(&b.domain, &b.setting, rank(&b.method)))
    });
    for r in rows {
        out += &format!(
            "| {} | {} | {} | {} |",
            r.domain,
            r.setting,
            r.method,
            r.seeds.len()
        );
        for st in &steps {
            out += &match r.curve.get(st) {
                Some(x) if *st == r.selected_step => format!(" **{}** |", fmt(*x)),
                Some(x) => format!(" {} |", fmt(*x)),
                None => " – |".into(),
            };
        }
        out += "\n";
    }
    out
}

/// The probabilities of improvement (`--poi`), pooled and per setting; empty without any.
pub fn poi_md(poi: &[Improvement]) -> String {
    if poi.is_empty() {
        return String::new();
    }
    let mut out = String::from(
        "\nProbability of improvement P(A > B) at the selected steps, with its 95% stratified-bootstrap CI, over the task \
         columns (domain, setting, task) both methods have: all of them, then each setting's.\n\n\
         | A | B | setting | P(A > B) [95% CI] | columns |\n|---|---|---|---|---|\n",
    );
    for p in poi {
        out += &format!(
            "| {} | {} | {} | {:.3} [{:.3}, {:.3}] | {} |\n",
            p.a,
            p.b,
            p.setting.as_deref().unwrap_or("all"),
            p.probability,
            p.ci_low,
            p.ci_high,
            p.columns
        );
    }
    out
}
