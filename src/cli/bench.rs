//! `fbm bench`: the benchmarks of `fbm::bench`, printed as tables or JSON.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Subcommand;

use fbm::env::Domain;

#[derive(Subcommand, Debug)]
pub(crate) enum BenchCommand {
    /// The FB, FB-M and HILP update steps (ms/step) at the paper's sizes and at a small CPU size (widths 256,
    /// batch 256; FB-M with L = L_B = 8), per backend; compare with benches/reference/{fb,fbm,hilp}_step.py
    /// (PyTorch) via scripts/bench_fb.sh.
    Fb(FbArgs),
    /// Report statistics on 6 methods × 12 tasks × 5 seeds (synthetic scores): the full summary with CIs.
    Report(ReportArgs),
    /// Dataset save/load time and memory (a walker-sized dataset), and window / transition sampling rates.
    Data(DataArgs),
    /// RND collection (`fbm collect --agent rnd`): env steps per second at URLB's sizes (hidden 1024, batch
    /// 1024) and a small size (256, 256), split into physics, acting and updates, and the implied hours for
    /// 1M and 10M steps.
    Rnd(RndArgs),
    /// Control steps per second of raw physics and of the full env step, per domain.
    Env(EnvArgs),
}

/// The options of `fbm bench fb`.
#[derive(clap::Args, Debug)]
pub(crate) struct FbArgs {
    /// Methods to time (registry names): fb, mdp, fb_stack, fbm, hilp (default: fb).
    #[arg(long, value_delimiter = ',')]
    methods: Vec<fbm::agents::Method>,
    /// Backends to time (those compiled in; default: all compiled).
    #[arg(long, value_delimiter = ',')]
    backends: Vec<fbm::backend::Compute>,
    /// Timed updates per size.
    #[arg(long, value_parser = super::positive, default_value_t = 10)]
    steps: usize,
    /// Sizes to time: paper, small (default: both).
    #[arg(long, value_delimiter = ',')]
    sizes: Vec<String>,
    /// FB-M's memory models to time: gru, s4d, transformer (default: gru).
    #[arg(long, value_delimiter = ',')]
    memory: Vec<fbm::agents::core::nets::MemoryModel>,
    /// Print JSON on stdout.
    #[arg(long)]
    json: bool,
    /// Serve single timed steps on stdin/stdout for `benches/paired.py` (one method, backend and size).
    #[arg(long)]
    serve: bool,
    /// Burn backends: read the metrics back after every update (a host round trip each), as the training
    /// loop does only at its log steps; without it the timed updates never wait for the host.
    #[arg(long)]
    metrics_every_step: bool,
}

/// The options of `fbm bench report`.
#[derive(clap::Args, Debug)]
pub(crate) struct ReportArgs {
    /// Bootstrap replicates.
    #[arg(long, default_value_t = 50_000)]
    reps: usize,
    /// Also write the synthetic scores as a tidy CSV here (input for `fbm report --scores`).
    #[arg(long)]
    write_scores: Option<PathBuf>,
    /// Print JSON on stdout.
    #[arg(long)]
    json: bool,
}

/// The options of `fbm bench data`.
#[derive(clap::Args, Debug)]
pub(crate) struct DataArgs {
    /// Episodes of 1000 transitions (1000 = 1M transitions).
    #[arg(long, value_parser = super::positive, default_value_t = 1000)]
    episodes: usize,
    /// Folder for the temporary dataset file.
    #[arg(long, default_value = "datasets")]
    dir: PathBuf,
    /// Print JSON on stdout.
    #[arg(long)]
    json: bool,
}

/// The options of `fbm bench rnd`.
#[derive(clap::Args, Debug)]
pub(crate) struct RndArgs {
    /// Backends to time (default: fused and ndarray).
    #[arg(long, value_delimiter = ',')]
    backends: Vec<fbm::backend::Compute>,
    /// Sizes to time: urlb, small (default: both).
    #[arg(long, value_delimiter = ',')]
    sizes: Vec<String>,
    /// Timed updates per size.
    #[arg(long, default_value_t = 5)]
    updates: usize,
    /// Domain whose dimensions and physics are timed.
    #[arg(long, default_value = "walker")]
    domain: Domain,
    /// Print JSON on stdout.
    #[arg(long)]
    json: bool,
}

/// The options of `fbm bench env`.
#[derive(clap::Args, Debug)]
pub(crate) struct EnvArgs {
    /// Control steps timed per round and domain.
    #[arg(long, value_parser = super::positive, default_value_t = 20_000)]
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
}

pub(crate) fn bench_command(c: BenchCommand) -> Result<()> {
    match c {
        BenchCommand::Fb(a) => bench_fb(a),
        BenchCommand::Report(a) => bench_report(a),
        BenchCommand::Data(a) => bench_data(a),
        BenchCommand::Rnd(a) => bench_rnd(a),
        BenchCommand::Env(a) => bench_env(a),
    }
}

fn bench_fb(args: FbArgs) -> Result<()> {
    let FbArgs {
        methods,
        backends,
        steps,
        sizes: only,
        memory,
        json,
        serve,
        metrics_every_step,
    } = args;
    use fbm::agents::core::nets::{Inputs, MemoryModel};
    anyhow::ensure!(
        !serve
            || (methods.len() == 1 && backends.len() == 1 && only.len() == 1 && memory.len() <= 1),
        "--serve times one step: give exactly one of --methods, --backends and --sizes (and at most one --memory)"
    );
    let memory = if memory.is_empty() {
        vec![MemoryModel::Gru]
    } else {
        memory
    };
    use fbm::agents::Method;
    let methods = if methods.is_empty() {
        vec![Method::Fb]
    } else {
        methods
    };
    for &m in &methods {
        anyhow::ensure!(
            fbm::bench::step_kind(m, 1, 1, MemoryModel::Gru).is_some(),
            "{m} has no step benchmark: --methods takes fb, mdp, fb_stack, fbm or hilp"
        );
    }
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
            sizes.iter().any(|(n, ..)| n == s),
            "unknown size '{s}' for --sizes: expected paper or small"
        );
    }
    // (method, memory model) pairs: the models apply to the memory methods only
    let mut runs: Vec<(Method, MemoryModel)> = Vec::new();
    for &m in &methods {
        match m.entry().reads {
            fbm::agents::Reads::Memory => runs.extend(memory.iter().map(|&k| (m, k))),
            _ => runs.push((m, MemoryModel::Gru)),
        }
    }
    for b in backends {
        for &(method, model) in &runs {
            for &(name, archi, batch, l, gru_dim) in sizes
                .iter()
                .filter(|(n, ..)| only.is_empty() || only.iter().any(|s| s == n))
            {
                let fused = b.engine == fbm::agents::Engine::Fused;
                let kind = fbm::bench::step_kind(method, l, gru_dim, model)
                    .expect("checked with the arguments");
                let t = match kind {
                    fbm::bench::StepKind::Hilp => fbm::backend::dispatch(
                        b.backend,
                        fbm::bench::HilpStepBench {
                            archi,
                            batch,
                            steps,
                            fused,
                            serve,
                            metrics_every_step,
                        },
                    )?,
                    fbm::bench::StepKind::Fb(inputs) => fbm::backend::dispatch(
                        b.backend,
                        fbm::bench::FbStepBench {
                            archi,
                            batch,
                            steps,
                            inputs,
                            fused,
                            serve,
                            metrics_every_step,
                        },
                    )?,
                };
                if serve {
                    return Ok(());
                }
                if !json {
                    let split = match (t.gru_forward_ms, t.gru_backward_ms) {
                        (Some(f), Some(g)) => format!(
                            "   GRU forward {f:.1} ms, GRU BPTT {g:.1} ms, the rest {:.1} ms",
                            t.ms_per_step - f - g
                        ),
                        _ => String::new(),
                    };
                    let memory = method.entry().reads == fbm::agents::Reads::Memory;
                    let label = match memory {
                        true => format!("{method}/{}", model.name()),
                        false => method.to_string(),
                    };
                    println!(
                        "{:<8} {:<15} {:<6} batch {:>4}: {:>8.1} ms/step{split}",
                        b, label, name, batch, t.ms_per_step
                    );
                }
                let (window, memory) = match kind {
                    fbm::bench::StepKind::Fb(Inputs::Stack(s)) => (Some(s.l), None),
                    fbm::bench::StepKind::Fb(Inputs::Memory(m)) => (Some(m.l), Some(model.name())),
                    _ => (None, None),
                };
                rows.push(serde_json::json!({
                    "method": method.name(), "memory": memory, "backend": b.name(), "size": name, "batch": batch,
                    "l": window, "ms_per_step": t.ms_per_step,
                    "gru_forward_ms": t.gru_forward_ms, "gru_backward_ms": t.gru_backward_ms,
                    "metrics_every_step": metrics_every_step && !fused,
                    "backend_settings": b.backend.settings(),
                }));
            }
        }
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    }
    Ok(())
}

fn bench_report(args: ReportArgs) -> Result<()> {
    let ReportArgs {
        reps,
        write_scores,
        json,
    } = args;
    if let Some(path) = write_scores {
        let mut s = String::from("method,domain,setting,task,seed,step,episode,return\n");
        for r in fbm::bench::synthetic_scores(6, 5, 5, 1) {
            s += &format!(
                "{},{},{},{},{},{},{},{}\n",
                r.method, r.domain, r.setting, r.task, r.seed, r.step, r.episode, r.ret
            );
        }
        std::fs::write(&path, s).with_context(|| format!("cannot write {}", path.display()))?;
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
    Ok(())
}

fn bench_data(args: DataArgs) -> Result<()> {
    let DataArgs {
        episodes,
        dir,
        json,
    } = args;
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
            "  save {:.2} s, load {:.2} s (of which checksum verification {:.3} s, {:.1}%), peak RSS growth while loading {}",
            r.save_s,
            r.load_s,
            r.verify_s,
            100.0 * r.verify_s / r.load_s,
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
    Ok(())
}

fn bench_rnd(args: RndArgs) -> Result<()> {
    let RndArgs {
        backends,
        sizes,
        updates,
        domain,
        json,
    } = args;
    use fbm::backend::{BackendKind, Compute};
    let backends = if backends.is_empty() {
        vec![Compute::FUSED, Compute::burn(BackendKind::Ndarray)]
    } else {
        backends
    };
    for s in &sizes {
        anyhow::ensure!(
            fbm::bench::RND_SIZES.iter().any(|(n, ..)| n == s),
            "unknown size '{s}' for --sizes: expected urlb or small"
        );
    }
    let mut rows = Vec::new();
    for b in backends {
        for &(name, hidden, batch) in fbm::bench::RND_SIZES
            .iter()
            .filter(|(n, ..)| sizes.is_empty() || sizes.iter().any(|s| s == n))
        {
            let t = fbm::backend::dispatch(
                b.backend,
                fbm::bench::RndStepBench {
                    domain,
                    hidden,
                    batch,
                    updates: updates.max(1),
                    engine: b.engine,
                },
            )??;
            if !json {
                println!(
                    "{b:<8} rnd {name:<5} (hidden {hidden}, batch {batch}): {:>7.1} env steps/s | env {:.3} ms, act {:.3} ms, update {:.1} ms every {} steps | physics {:.1}%, updates {:.1}% | 1M steps {:.1} h, 10M {:.0} h",
                    t.steps_per_s,
                    t.env_ms,
                    t.act_ms,
                    t.update_ms,
                    t.update_every,
                    100.0 * t.physics_share,
                    100.0 * t.update_share,
                    t.hours_1m,
                    t.hours_10m
                );
            }
            rows.push(serde_json::json!({"backend": b.name(), "size": name, "hidden": hidden, "batch": batch, "time": t}));
        }
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    }
    Ok(())
}

fn bench_env(args: EnvArgs) -> Result<()> {
    let EnvArgs {
        steps,
        rounds,
        domains,
        json,
    } = args;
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
    Ok(())
}
