//! `fbm report`: the report folder (`report::write_report`) and its summary on stdout.

use std::path::PathBuf;

use anyhow::{Context, Result};

#[derive(clap::Args, Debug)]
pub(crate) struct ReportArgs {
    /// Run directories (each with eval.csv and run.json), or sweep directories (their cells' runs).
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
    /// Which evaluated step each (method, domain, setting) is read at: `best`, the highest all-task score
    /// (the paper's protocol; optimistic where curves are noisy), or `last`, the last step every run
    /// evaluated (no selection over evaluations). The oracle that --normalise-by divides by is read the same way.
    #[arg(long, default_value = "best")]
    select: fbm::report::StepRule,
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
    /// Probability of improvement of method A over method B, as `A:B` (repeatable): over every task column
    /// both have, and over each setting's where they share two or more settings. A pair naming a method
    /// with no record is said on stderr and left out.
    #[arg(long)]
    poi: Vec<String>,
    /// A published table to set beside this one in tables.md, as dashed lines on the curve figures and as
    /// diamonds on the aggregate figure: columns method,domain,setting,task,mean[,std] (task `overall` for a
    /// group's all-task score), e.g. results/paper/table3.csv, the paper's Table 3. With --normalise-by, each
    /// published score is divided by the published oracle's (the paper's figures' units).
    #[arg(long)]
    reference: Option<PathBuf>,
    /// Relabel records before the statistics, as `FIELD:FROM=TO` or `FIELD@METHOD:FROM=TO` with FIELD `method`
    /// or `setting` (repeatable, applied in order): Table 4-mini sets Table 3-mini's oracle cells beside its
    /// own as the interpolation oracle with `--rename setting@mdp:none=dynamics_1x`. A rename that matches no
    /// record is said on stderr.
    #[arg(long)]
    rename: Vec<fbm::report::Rename>,
    /// Skip the figures.
    #[arg(long)]
    no_figures: bool,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    json: bool,
}

/// Sweep directories (with a plan.json) replaced by the runs of their cells that have evaluations, and a
/// results folder (`fbm sweep export`'s: no run.json of its own, run folders inside) by its run folders.
fn expand_sweeps(inputs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in inputs {
        if !fbm::sweep::is_sweep_dir(p) {
            match results_runs(p)? {
                Some(runs) => {
                    eprintln!("results {}: {} runs", p.display(), runs.len());
                    out.extend(runs);
                }
                None => out.push(p.clone()),
            }
            continue;
        }
        let (runs, missing) = fbm::sweep::run_dirs(p)?;
        eprintln!(
            "sweep {}: {} cells with evaluations{}",
            p.display(),
            runs.len(),
            if missing.is_empty() {
                String::new()
            } else {
                format!(", {} without any yet (left out)", missing.len())
            }
        );
        anyhow::ensure!(
            !runs.is_empty(),
            "{}: no cell of this sweep has evaluated yet (`fbm sweep status` shows them)",
            p.display()
        );
        out.extend(runs);
    }
    Ok(out)
}

/// The run folders (holding run.json) directly inside `dir`, sorted, when `dir` is not a run folder itself
/// and holds at least one; `None` otherwise.
fn results_runs(dir: &std::path::Path) -> Result<Option<Vec<PathBuf>>> {
    if !dir.is_dir() || dir.join("run.json").exists() {
        return Ok(None);
    }
    let mut runs: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("{}: cannot list the folder", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("run.json").is_file())
        .collect();
    runs.sort();
    Ok((!runs.is_empty()).then_some(runs))
}

pub(crate) fn report(a: ReportArgs) -> Result<()> {
    use fbm::report::{self, stats::Bootstrap};
    let mut records = match (&a.scores, a.runs.is_empty()) {
        (Some(f), _) => report::read_scores_csv(f)?,
        (None, false) => report::read_run_dirs(&expand_sweeps(&a.runs)?)?,
        (None, true) => anyhow::bail!("give run directories or --scores FILE.csv"),
    };
    // a rename that matches nothing is said (a mistyped label, or a sweep whose cells of it have not run yet)
    for (n, changed) in a.rename.iter().zip(report::rename(&mut records, &a.rename)) {
        if changed == 0 {
            let field = match n.field {
                report::Field::Method => "method",
                report::Field::Setting => "setting",
            };
            let of = n.method.as_ref().map(|m| format!(" for method {m}"));
            eprintln!(
                "report: --rename matched nothing: no record has {field} '{}'{} (fbm report without --rename lists the methods and groups)",
                n.from,
                of.unwrap_or_default()
            );
        }
    }
    let poi = a
        .poi
        .iter()
        .map(|p| {
            p.split_once(':')
                .map(|(x, y)| (x.to_string(), y.to_string()))
                .with_context(|| format!("--poi '{p}': expected METHOD_A:METHOD_B"))
        })
        .collect::<Result<Vec<_>>>()?;
    // a pair naming a method with no record is said and left out, like an unmatched --rename (a sweep
    // whose cells of that method have not run yet, or a mistyped name)
    let has = |m: &str| records.iter().any(|r| r.method == m);
    let poi: Vec<_> = poi
        .into_iter()
        .filter(|(x, y)| {
            let missing: Vec<&str> = [x, y].into_iter().filter(|m| !has(m)).map(|m| m.as_str()).collect();
            if !missing.is_empty() {
                eprintln!(
                    "report: --poi {x}:{y} left out: no record has method '{}' (fbm report without --poi lists the methods)",
                    missing.join("' or '")
                );
            }
            missing.is_empty()
        })
        .collect();
    anyhow::ensure!(a.out.file_name().is_some(), "--out must name a folder");
    let options = report::ReportOptions {
        normalise_by: a.normalise_by.as_deref(),
        select: a.select,
        boot: Bootstrap {
            reps: a.reps.max(1),
            ci: 0.95,
            seed: a.seed,
        },
        curve_reps: a.curve_reps,
        poi_reps: a.poi_reps,
        poi,
        figures: !a.no_figures,
        reference: a
            .reference
            .as_deref()
            .map(report::read_reference_csv)
            .transpose()?,
    };
    let report::ReportOutput {
        summary,
        poi,
        files: written,
        stats_s,
        reference_cited,
    } = report::write_report(&records, &a.out, &options)?;
    if let (Some(path), Some((n, of))) = (&a.reference, reference_cited) {
        eprintln!(
            "reference {}: {n} of its {of} published cells stand beside this report's in tables.md",
            path.display()
        );
    }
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
            let within = p
                .setting
                .as_ref()
                .map_or(String::new(), |s| format!(" in {s}"));
            println!(
                "P({} > {}){within} = {:.3} [{:.3}, {:.3}] over {} task columns",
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
