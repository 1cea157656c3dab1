//! `fbm collect` and `fbm dataset`.

use std::path::PathBuf;

use anyhow::Result;
use clap::Subcommand;

use fbm::env::{Domain, Dynamics};

use super::progress;

#[derive(clap::Args, Debug)]
pub(crate) struct CollectArgs {
    /// Domain to collect in: walker, cheetah or quadruped.
    #[arg(long)]
    domain: Domain,
    /// Behaviour policy: random (uniform actions) or rnd (arrives with the agents).
    #[arg(long, default_value = "random")]
    agent: fbm::data::collect::Collector,
    /// Number of 1000-step episodes.
    #[arg(long)]
    episodes: usize,
    /// Output dataset file (Parquet); written atomically.
    #[arg(long)]
    out: PathBuf,
    /// Changed dynamics: `mass=K,damping=K[,set_const=false]` or a bare K for both.
    #[arg(long, default_value = "1.0")]
    dynamics: Dynamics,
    /// Seed of the reset and policy streams.
    #[arg(long, default_value_t = 0)]
    seed: u64,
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
        #[arg(long)]
        max_episodes: Option<usize>,
    },
    /// Episodes, transitions, dimensions, provenance and size of a dataset.
    Info {
        /// Dataset file.
        path: PathBuf,
        /// Print JSON on stdout.
        #[arg(long)]
        json: bool,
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
}

pub(crate) fn collect(a: CollectArgs) -> Result<()> {
    anyhow::ensure!(a.episodes > 0, "--episodes must be at least 1");
    let bar = progress(
        a.episodes as u64,
        &format!("collecting {} ({})", a.domain, a.agent.name()),
    );
    let ds =
        fbm::data::collect::collect(a.domain, a.agent, a.episodes, a.seed, a.dynamics, &|| {
            bar.inc(1)
        })?;
    bar.finish_and_clear();
    fbm::data::store::save(&ds, &a.out)?;
    eprintln!(
        "wrote {} episodes, {} transitions to {}",
        ds.episodes(),
        ds.transitions(),
        a.out.display()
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
        } => {
            let mut files = fbm::data::exorl::episode_files(&src)?;
            files.truncate(max_episodes.unwrap_or(usize::MAX));
            let bar = progress(files.len() as u64, &format!("importing {domain} episodes"));
            let ds = fbm::data::exorl::import_files(&src, &files, domain, &|| bar.inc(1))?;
            bar.finish_and_clear();
            fbm::data::store::save(&ds, &out)?;
            eprintln!(
                "imported {} episodes, {} transitions into {}",
                ds.episodes(),
                ds.transitions(),
                out.display()
            );
        }
        DatasetCommand::Info { path, json } => {
            let i = fbm::data::store::info(&path)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&i)?);
            } else {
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
                println!(
                    "  dynamics      mass ×{} damping ×{}{}",
                    m.dynamics.mass,
                    m.dynamics.damping,
                    if m.dynamics.set_const {
                        ""
                    } else {
                        " (no mj_setConst)"
                    }
                );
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
            }
        }
        DatasetCommand::Verify {
            path,
            repair_checksums,
        } => {
            let t = std::time::Instant::now();
            let (ds, stats) = fbm::data::store::load_with_stats(&path)?;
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
                fbm::data::store::rewrite_with_checksums(&ds, &path)?;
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
        }
    }
    Ok(())
}
