//! `fbm collect` and `fbm dataset`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Subcommand;

use fbm::env::{Domain, Dynamics};

use super::progress;

#[derive(clap::Args, Debug)]
pub(crate) struct CollectArgs {
    /// An RND collection's config file (`configs/collect/*.toml`); the flags below override its values.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Domain to collect in: walker, cheetah or quadruped.
    #[arg(long)]
    domain: Option<Domain>,
    /// Behaviour policy: random (uniform actions) or rnd (URLB's RND on DDPG, trained as it collects).
    #[arg(long)]
    agent: Option<fbm::collect::Collector>,
    /// Number of 1000-step episodes (or give --steps).
    #[arg(long, value_parser = super::positive)]
    episodes: Option<usize>,
    /// Env steps in all, a multiple of 1000 (or give --episodes).
    #[arg(long, value_parser = super::positive)]
    steps: Option<usize>,
    /// Output dataset file (Parquet); written atomically.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Changed dynamics: `mass=K,damping=K[,set_const=false]` or a bare K for both.
    #[arg(long)]
    dynamics: Option<Dynamics>,
    /// Seed of the reset, policy and (RND) update streams and of the networks' initialisation.
    #[arg(long)]
    seed: Option<u64>,
    /// RND: the engine, fused (the CPU engine) or a Burn backend (ndarray, flex, wgpu, cuda).
    #[arg(long)]
    backend: Option<fbm::backend::Compute>,
    /// RND: hidden width of every network (URLB 1024).
    #[arg(long)]
    hidden: Option<usize>,
    /// RND: transitions per update (URLB 1024).
    #[arg(long)]
    batch: Option<usize>,
    /// RND: env steps of uniform actions before the first update (URLB 4000).
    #[arg(long)]
    seed_steps: Option<usize>,
    /// RND: episodes between checkpoints (a killed collection resumes from the last one when rerun).
    #[arg(long, value_parser = super::positive)]
    checkpoint_episodes: Option<usize>,
}

#[derive(Subcommand, Debug)]
pub(crate) enum DatasetCommand {
    /// Convert an ExORL folder of `episode_*_*.npz` files (or its parent holding `buffer/`) to the native store.
    ImportExorl {
        /// The ExORL dataset folder, e.g. datasets/walker/rnd (holding buffer/) or the buffer folder itself.
        src: PathBuf,
        /// Domain the data belongs to; every array's dimensions are checked against it.
        #[arg(long)]
        domain: Domain,
        /// Output dataset file (Parquet); written atomically.
        #[arg(long)]
        out: PathBuf,
        /// Import only the first N episodes (sorted by index).
        #[arg(long, value_parser = super::positive)]
        max_episodes: Option<usize>,
    },
    /// Episodes, transitions, dimensions, provenance and size of a dataset.
    Info {
        /// Dataset file.
        path: PathBuf,
        /// Print JSON on stdout.
        #[arg(long)]
        json: bool,
        /// Also the state-space coverage (loads the whole file): occupied cells of a coarse grid over key
        /// state dimensions and their quantile ranges (`data::coverage`).
        #[arg(long)]
        coverage: bool,
        /// Also every task's reward over the dataset's states, relabelled from the stored physics (loads the
        /// whole file): the mean, the fraction of states above 0.5, the 99th percentile and the maximum.
        #[arg(long)]
        rewards: bool,
    },
    /// The first episodes of a dataset, or of an unfinished RND collection (its `<out>.collecting` folder),
    /// as a dataset of their own: `fbm dataset head datasets/walker_rnd_1000.parquet --episodes 200 --out
    /// datasets/walker_rnd_200.parquet` gives the file a 200-episode collection of the same config writes.
    Head {
        /// Dataset file, or an RND collection's working folder (`<out>.collecting`).
        src: PathBuf,
        /// Episodes to keep (there must be at least that many).
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
        episodes: u64,
        /// Output dataset file (Parquet); written atomically.
        #[arg(long)]
        out: PathBuf,
    },
    /// Check a dataset in full: every column chunk against its checksums, the schema, the episode index and
    /// every value's finiteness. Exit 1 when anything is wrong.
    Verify {
        /// Dataset file.
        path: PathBuf,
        /// For a file written before fbm stored checksums: add them, rewriting the file atomically.
        #[arg(long)]
        repair_checksums: bool,
    },
    /// Replay every stored transition in the simulator (the state of row k − 1 imposed, row k's action applied
    /// for one control step) and compare the state reached with row k's: at the dynamics the footer names,
    /// and at each `--against`. Exit 1 when the footer's dynamics do not reproduce the data (more than one
    /// transition in a thousand off by over 1e-6, scaled as `data::replay` says).
    Replay {
        /// Dataset file.
        path: PathBuf,
        /// Other dynamics to replay at as well (`mass=K,damping=K` or a bare K), e.g. 1.0 for the nominal ones.
        #[arg(long)]
        against: Vec<Dynamics>,
        /// Replay only the first N episodes.
        #[arg(long, value_parser = super::positive)]
        episodes: Option<usize>,
        /// Print JSON on stdout.
        #[arg(long)]
        json: bool,
    },
}

pub(crate) fn collect(a: CollectArgs) -> Result<()> {
    use fbm::collect::Collector;
    let agent = a.agent.unwrap_or(if a.config.is_some() {
        Collector::Rnd
    } else {
        Collector::Random
    });
    if agent == Collector::Rnd {
        return collect_rnd(a);
    }
    anyhow::ensure!(
        a.config.is_none()
            && a.backend.is_none()
            && a.hidden.is_none()
            && a.batch.is_none()
            && a.seed_steps.is_none()
            && a.checkpoint_episodes.is_none(),
        "--config, --backend, --hidden, --batch, --seed-steps and --checkpoint-episodes belong to --agent rnd"
    );
    let domain = a.domain.context("--domain is required")?;
    let out = a.out.context("--out is required")?;
    let episodes = episodes_of(a.episodes, a.steps)?;
    let (seed, dynamics) = (a.seed.unwrap_or(0), a.dynamics.unwrap_or_default());
    let bar = progress(episodes as u64, &format!("collecting {domain} (random)"));
    let lines = super::LogLines::new();
    lines.start();
    let ds = fbm::collect::random::collect(domain, agent, episodes, seed, dynamics, &|| {
        bar.inc(1);
        if lines.due() {
            eprintln!(
                "collecting {domain} (random): {}/{episodes} episodes",
                bar.position()
            );
        }
    })?;
    bar.finish_and_clear();
    fbm::data::store::save(&ds, &out)?;
    eprintln!(
        "wrote {} episodes, {} transitions to {}",
        ds.episodes(),
        ds.transitions(),
        out.display()
    );
    Ok(())
}

fn episodes_of(episodes: Option<usize>, steps: Option<usize>) -> Result<usize> {
    let n = match (episodes, steps) {
        (Some(e), None) => e,
        (None, Some(s)) => {
            anyhow::ensure!(
                s % 1000 == 0,
                "--steps must be a multiple of 1000 (whole episodes); got {s}"
            );
            s / 1000
        }
        (Some(_), Some(_)) => anyhow::bail!("give --episodes or --steps, not both"),
        (None, None) => anyhow::bail!("give --episodes N or --steps N"),
    };
    anyhow::ensure!(n > 0, "collect at least one episode");
    Ok(n)
}

fn collect_rnd(a: CollectArgs) -> Result<()> {
    use fbm::collect::rnd::{RndCollectSpec, collect_rnd};
    let mut spec = match &a.config {
        Some(path) => RndCollectSpec::load(path)?,
        None => RndCollectSpec::new(
            a.domain
                .context("--domain is required (or give --config)")?,
            a.out
                .clone()
                .context("--out is required (or give --config)")?,
        ),
    };
    if let Some(d) = a.domain {
        spec.domain = d;
    }
    if let Some(o) = a.out {
        spec.out = o;
    }
    if a.episodes.is_some() || a.steps.is_some() {
        spec.steps = episodes_of(a.episodes, a.steps)? * 1000;
    }
    anyhow::ensure!(
        spec.steps > 0,
        "give --steps N (a multiple of 1000) or set steps in the config"
    );
    if let Some(s) = a.seed {
        spec.seed = s;
    }
    if let Some(d) = a.dynamics {
        spec.dynamics = d;
    }
    if let Some(b) = a.backend {
        spec.backend = b;
    }
    if let Some(h) = a.hidden {
        spec.rnd.hidden = h;
    }
    if let Some(b) = a.batch {
        spec.rnd.batch = b;
    }
    if let Some(s) = a.seed_steps {
        spec.rnd.seed_steps = s;
    }
    if let Some(c) = a.checkpoint_episodes {
        spec.checkpoint_episodes = c;
    }
    let bar = progress(
        spec.steps as u64,
        &format!("collecting {} (rnd, {})", spec.domain, spec.backend),
    );
    let mut shown_resume = false;
    // without a terminal (nohup, a log file) one line per checkpoint instead of the bar
    let lines = !std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mut last_line = usize::MAX;
    let summary = collect_rnd(&spec, &mut |p| {
        if p.resumed_from > 0 && !shown_resume {
            bar.println(format!(
                "resuming {} from episode {}",
                spec.work_dir().display(),
                p.resumed_from
            ));
            shown_resume = true;
        }
        let status = format!(
            "rnd {}: ep {} | {:.0} steps/s {:.1} upd/s | r_int {:.3} critic {:.3} | cells {}",
            spec.domain,
            p.episodes,
            p.env_steps_per_s,
            p.updates_per_s,
            p.last.intrinsic_reward,
            p.last.critic_loss,
            p.occupied_cells
        );
        if lines && p.episodes % spec.checkpoint_episodes == 0 && p.episodes != last_line {
            let eta =
                (spec.steps - p.env_steps.min(spec.steps)) as f64 / p.env_steps_per_s.max(1e-9);
            eprintln!(
                "{status} | {}/{} env steps | eta {}",
                p.env_steps,
                spec.steps,
                super::human_duration(eta)
            );
            last_line = p.episodes;
        }
        bar.set_position(p.env_steps as u64);
        bar.set_message(status);
    })?;
    bar.finish_and_clear();
    eprintln!(
        "wrote {} episodes, {} transitions to {} ({} updates, {} occupied coverage cells, {:.0} s{})",
        summary.episodes,
        summary.transitions,
        spec.out.display(),
        summary.updates,
        summary.occupied_cells,
        summary.seconds,
        if summary.resumed_from > 0 {
            format!(", resumed from episode {}", summary.resumed_from)
        } else {
            String::new()
        }
    );
    Ok(())
}

pub(crate) fn dataset_command(c: DatasetCommand) -> Result<()> {
    match c {
        DatasetCommand::ImportExorl {
            src,
            domain,
            out,
            max_episodes,
        } => import_exorl(&src, domain, &out, max_episodes),
        DatasetCommand::Info {
            path,
            json,
            coverage,
            rewards,
        } => dataset_info(&path, json, coverage, rewards),
        DatasetCommand::Head { src, episodes, out } => head(&src, episodes as usize, &out),
        DatasetCommand::Verify {
            path,
            repair_checksums,
        } => verify(&path, repair_checksums),
        DatasetCommand::Replay {
            path,
            against,
            episodes,
            json,
        } => replay(&path, &against, episodes, json),
    }
}

/// `fbm dataset import-exorl`: ExORL's `episode_*.npz` files into the native store.
fn import_exorl(src: &Path, domain: Domain, out: &Path, max_episodes: Option<usize>) -> Result<()> {
    let mut files = fbm::data::exorl::episode_files(src)?;
    files.truncate(max_episodes.unwrap_or(usize::MAX));
    let bar = progress(files.len() as u64, &format!("importing {domain} episodes"));
    let ds = fbm::data::exorl::import_files(src, &files, domain, &|| bar.inc(1))?;
    bar.finish_and_clear();
    fbm::data::store::save(&ds, out)?;
    eprintln!(
        "imported {} episodes, {} transitions into {}",
        ds.episodes(),
        ds.transitions(),
        out.display()
    );
    Ok(())
}

/// `fbm dataset head`: the first `episodes` episodes of a dataset or of an unfinished collection.
fn head(src: &Path, episodes: usize, out: &Path) -> Result<()> {
    let ds = if src.is_dir() {
        fbm::collect::rnd::collected_so_far(src)?
    } else {
        fbm::data::store::load(src)?
    };
    anyhow::ensure!(
        ds.episodes() >= episodes,
        "{}: holds {} episodes, fewer than the {episodes} asked for",
        src.display(),
        ds.episodes()
    );
    anyhow::ensure!(
        std::fs::canonicalize(src).ok() != std::fs::canonicalize(out).ok(),
        "{}: --out names the source itself; give another file",
        out.display()
    );
    let ds = ds.head(episodes);
    fbm::data::store::save(&ds, out)?;
    eprintln!(
        "wrote the first {} episodes ({} transitions) of {} to {}",
        ds.episodes(),
        ds.transitions(),
        src.display(),
        out.display()
    );
    Ok(())
}

/// `fbm dataset info`: the file's metadata, with `--coverage` and `--rewards` over its states.
fn dataset_info(path: &Path, json: bool, coverage: bool, rewards: bool) -> Result<()> {
    let i = fbm::data::store::info(path)?;
    let ds = if coverage || rewards {
        Some(fbm::data::store::load(path)?)
    } else {
        None
    };
    let cov = ds
        .as_ref()
        .filter(|_| coverage)
        .map(fbm::data::coverage::coverage);
    let task_rewards = match ds.as_ref().filter(|_| rewards) {
        Some(ds) => Some(
            fbm::data::coverage::task_rewards(ds)
                .with_context(|| format!("relabelling {}", path.display()))?,
        ),
        None => None,
    };
    if json {
        let mut v = serde_json::to_value(&i)?;
        if let Some(c) = &cov {
            v["coverage"] = serde_json::to_value(c)?;
        }
        if let Some(r) = &task_rewards {
            v["rewards"] = serde_json::to_value(r)?;
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        print_info(&i, cov.as_ref(), task_rewards.as_deref());
    }
    Ok(())
}

/// The text form of `fbm dataset info`.
fn print_info(
    i: &fbm::data::store::DatasetInfo,
    cov: Option<&fbm::data::coverage::CoverageReport>,
    task_rewards: Option<&[fbm::data::coverage::TaskRewards]>,
) {
    let m = &i.meta;
    println!("{}", i.path);
    println!("  domain        {}", m.domain);
    println!("  episodes      {}", i.episodes);
    println!("  transitions   {}", i.transitions);
    println!(
        "  dims          obs {} / act {} / physics {}",
        m.obs_dim, m.act_dim, m.physics_dim
    );
    println!(
        "  collector     {} (seed {})",
        m.collector,
        m.seed.map_or("unknown".into(), |s| s.to_string())
    );
    println!("  dynamics      {}", m.dynamics);
    println!("  mujoco        {}", m.mujoco_version);
    println!(
        "  checksums     {}",
        if i.checksums {
            "every column chunk (verified at each load)"
        } else {
            "none (written before fbm stored them; add with `fbm dataset verify --repair-checksums`)"
        }
    );
    println!(
        "  size          {:.1} MB on disk, {:.1} MB in memory",
        i.file_bytes as f64 / 1e6,
        i.array_bytes as f64 / 1e6
    );
    if let Some(c) = cov {
        print_coverage(c);
    }
    if let Some(r) = task_rewards {
        println!(
            "  rewards over {} states (relabelled from physics)",
            i.transitions + i.episodes
        );
        println!(
            "    {:<24} {:>8} {:>10} {:>8} {:>8}",
            "task", "mean", "share>0.5", "p99", "max"
        );
        for t in r {
            println!(
                "    {:<24} {:>8.4} {:>10.4} {:>8.4} {:>8.4}",
                t.task, t.mean, t.above_half, t.p99, t.max
            );
        }
    }
}

/// `fbm dataset verify`: every column chunk against its checksum (`--repair-checksums` adds missing ones).
fn verify(path: &Path, repair_checksums: bool) -> Result<()> {
    let t = std::time::Instant::now();
    let (ds, stats) = fbm::data::store::load_with_stats(path)?;
    let what = format!(
        "{} episodes, {} transitions, {} columns",
        ds.episodes(),
        ds.transitions(),
        1 + ds.meta.obs_dim + ds.meta.act_dim + ds.meta.physics_dim
    );
    if stats.checksums {
        println!(
            "{}: ok ({what}; every column chunk matches its checksum; {:.2} s)",
            path.display(),
            t.elapsed().as_secs_f64()
        );
    } else if repair_checksums {
        fbm::data::store::rewrite_with_checksums(&ds, path)?;
        println!(
            "{}: checksums added ({what}); they vouch for the data as it is now, not for any damage done before",
            path.display()
        );
    } else {
        println!(
            "{}: well-formed ({what}), but it has no checksums (written before fbm stored them), so damage cannot be detected: add them with `fbm dataset verify {} --repair-checksums`",
            path.display(),
            path.display()
        );
    }
    Ok(())
}

/// `fbm dataset replay`: the stored transitions replayed at the footer's dynamics and at each `--against`.
fn replay(path: &Path, against: &[Dynamics], episodes: Option<usize>, json: bool) -> Result<()> {
    use fbm::data::replay::{TOLERANCE, replay};
    let ds = fbm::data::store::load(path)?;
    let footer = ds.meta.dynamics;
    let mut settings = vec![footer];
    settings.extend(against.iter().copied().filter(|d| *d != footer));
    let t = std::time::Instant::now();
    let n = episodes.unwrap_or(usize::MAX).min(ds.episodes());
    let bar = progress(
        (n * settings.len()) as u64,
        &format!(
            "replaying {n} episodes at {} dynamics settings",
            settings.len()
        ),
    );
    let stats: Vec<_> = settings
        .iter()
        .map(|&d| replay(&ds, d, n, &|| bar.inc(1)))
        .collect::<Result<_, _>>()?;
    bar.finish_and_clear();
    let ok = stats[0].reproduces();
    if json {
        println!(
            "{}",
            serde_json::json!({
                "path": path.display().to_string(),
                "domain": ds.meta.domain.name(),
                "tolerance": TOLERANCE,
                "footer_reproduces": ok,
                "replays": stats,
            })
        );
    } else {
        println!(
            "{}: {} transitions of {} episodes replayed ({}; {:.1} s)",
            path.display(),
            stats[0].transitions,
            n,
            ds.meta.domain.name(),
            t.elapsed().as_secs_f64()
        );
        println!(
            "  {:<48} {:>10} {:>10} {:>10} {:>10} {:>19}",
            "dynamics",
            "max error",
            "p99",
            "median",
            "max |Δobs|",
            format!("over {TOLERANCE:e}")
        );
        for (i, s) in stats.iter().enumerate() {
            let name = format!("{}{}", s.dynamics, if i == 0 { " (footer)" } else { "" });
            println!(
                "  {:<48} {:>10.2e} {:>10.2e} {:>10.2e} {:>10.2e} {:>19}",
                name,
                s.max_error,
                s.p99_error,
                s.median_error,
                s.max_obs_error,
                format!("{} of {}", s.transitions - s.within, s.transitions)
            );
        }
    }
    if !ok {
        let off = format!(
            "{} of {} transitions are off by more than {TOLERANCE:e} at the dynamics its footer names ({footer})",
            stats[0].transitions - stats[0].within,
            stats[0].transitions
        );
        let here = fbm::env::mujoco_version();
        if ds.meta.mujoco_version == here {
            anyhow::bail!(
                "{}: {off}, so it was collected at other dynamics or altered since; collect it again (`fbm collect --dynamics K`)",
                path.display()
            );
        }
        anyhow::bail!(
            "{}: {off}; it was made by MuJoCo {} and is replayed by MuJoCo {here}, so the simulators differ as well as perhaps the dynamics (`--against K` shows whether other dynamics fit better)",
            path.display(),
            ds.meta.mujoco_version
        );
    }
    Ok(())
}

fn print_coverage(c: &fbm::data::coverage::CoverageReport) {
    println!(
        "  coverage      {} of {} cells occupied ({} bins over {} key dimensions, {} states)",
        c.occupied,
        c.cells,
        c.bins,
        c.dims.len(),
        c.states
    );
    println!(
        "    {:<32} {:>8} {:>8} {:>6} {:>9} {:>9}",
        "dimension", "q01", "q99", "bins", "q99-q01", "q95-q05"
    );
    for d in &c.dims {
        println!(
            "    {:<32} {:>8.3} {:>8.3} {:>3}/{:<2} {:>9.3} {:>9.3}",
            d.name,
            d.q01,
            d.q99,
            d.bins_occupied,
            c.bins,
            d.range_98(),
            d.range_90()
        );
    }
}
