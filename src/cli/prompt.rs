//! `fbm prompt`: ask a trained model for a behaviour zero-shot, by task, by rewards a user computed over
//! dataset states, or by a stored z; roll it out and score the rollouts on every task of the domain.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

use fbm::env::Task;
use fbm::report::stats::{iqm, mean};

#[derive(clap::Args, Debug)]
#[command(group(clap::ArgGroup::new("prompt").required(true).args(["task", "rewards", "z", "goal", "goal_row"])))]
pub(crate) struct PromptArgs {
    /// Infer z for one of the domain's tasks, as `fbm eval` does.
    #[arg(long)]
    task: Option<String>,
    /// Infer z from a CSV or Parquet file of labelled states and the reward a user's own function gives
    /// each: columns `row,reward` (rows of the run's dataset), or `phys_0,…,phys_{n-1},reward` (physics
    /// states, `qpos | qvel | act`, read through their true observations).
    #[arg(long)]
    rewards: Option<PathBuf>,
    /// Use a stored z (a JSON file with `"z": [...]`, as `--save-z` writes).
    #[arg(long)]
    z: Option<PathBuf>,
    /// Reach a goal: a JSON file with the goal's physics state, `{"physics": [qpos | qvel | act]}` (a
    /// dataset's `physics` row layout). z is the model's goal inference (FB: B(g); HILP: φ(g) − φ̄; both
    /// normalised to √d) of the state's true observation.
    #[arg(long)]
    goal: Option<PathBuf>,
    /// Reach the state at a dataset row: `ROW` of the run's dataset, or `DATASET:ROW` of another dataset of the
    /// domain (memory models read B's window ending there).
    #[arg(long)]
    goal_row: Option<String>,
    /// Roll out a random z (a standard normal draw seeded by `--seed`, normalised to √d) instead of the
    /// prompt's, scored the same way: the baseline that says whether the prompt matters (with `--goal` or
    /// `--goal-row`, the distances to that goal).
    #[arg(long)]
    random_z: bool,
    /// Write the z used to this JSON file.
    #[arg(long)]
    save_z: Option<PathBuf>,
    /// With --task: write the labelled rows and their rewards as a `row,reward` CSV (a --rewards file).
    // (`requires = "task"` alone lets another member of the `prompt` group stand in for --task)
    #[arg(long, requires = "task", conflicts_with_all = ["rewards", "z", "goal", "goal_row"])]
    labels_out: Option<PathBuf>,
    /// Rollouts of the prompted policy.
    #[arg(long, value_parser = super::positive, default_value_t = 5)]
    episodes: usize,
    /// Draw the rollouts (one after another) into this animated GIF with MuJoCo's renderer (offscreen EGL);
    /// the picture options are `fbm render`'s.
    #[arg(long)]
    render: Option<PathBuf>,
    #[command(flatten)]
    pictures: super::render::PictureArgs,
    /// Write the visited states of the rollouts in the dataset layout (Parquet: true observations, actions,
    /// physics states), for scoring them with one's own reward function.
    #[arg(long)]
    states_out: Option<PathBuf>,
    /// With --task: write the critic's value of every step of the rollouts beside the discounted return
    /// earned from there, as a CSV `episode,t,q,reward,return`: q = min_k F_k(o_t, a_t, z)ᵀ w_R with w_R the
    /// task's vector before its √d normalisation (the model's Q of the task's reward, in its units), reward
    /// = r_{t+1}, return = Σ_k γ^k r_{t+1+k} to the episode's end (γ: the run's `agent.discount`). FB and
    /// the oracle (methods fb, mdp) only: their F reads the current step.
    #[arg(long, requires = "task")]
    values_out: Option<PathBuf>,
    #[command(flatten)]
    model: super::train::ModelArgs,
}

/// What a `--rewards` file labels: dataset rows, or physics states.
enum Labelled {
    Rows(Vec<usize>),
    /// `[n · state_dim]`
    States(Vec<f64>),
}

/// One value of a `--rewards` table: CSV text, or a Parquet column's value as stored (a float column's
/// value is not printed and parsed again, so a stored f32 reward is read bit for bit).
enum Cell {
    Text(String),
    Float(f32),
    Double(f64),
    Int(i64),
    Missing,
}

impl Cell {
    fn f32(&self) -> Option<f32> {
        match self {
            Cell::Text(s) => s.parse().ok(),
            Cell::Float(x) => Some(*x),
            Cell::Double(x) => Some(*x as f32),
            Cell::Int(i) => Some(*i as f32),
            Cell::Missing => None,
        }
    }
    fn f64(&self) -> Option<f64> {
        match self {
            Cell::Text(s) => s.parse().ok(),
            Cell::Float(x) => Some(*x as f64),
            Cell::Double(x) => Some(*x),
            Cell::Int(i) => Some(*i as f64),
            Cell::Missing => None,
        }
    }
    fn index(&self) -> Option<usize> {
        match self {
            Cell::Text(s) => s.parse().ok(),
            Cell::Int(i) => usize::try_from(*i).ok(),
            _ => None,
        }
    }
}

/// A `--rewards` file read as columns and rows, CSV or Parquet; `place[i]` names row i in messages
/// (`FILE:LINE` for CSV, `FILE: row I` for Parquet).
struct Table {
    header: Vec<String>,
    rows: Vec<Vec<Cell>>,
    place: Vec<String>,
}

fn read_table(path: &Path) -> Result<Table> {
    let cannot = || format!("{}: cannot read the rewards file", path.display());
    // a Parquet file starts with its magic bytes; only a CSV is read here as text
    let mut magic = [0u8; 4];
    let mut file = std::fs::File::open(path).with_context(cannot)?;
    if std::io::Read::read(&mut file, &mut magic).with_context(cannot)? == 4 && &magic == b"PAR1" {
        return read_parquet_table(path);
    }
    drop(file);
    let bytes = std::fs::read(path).with_context(cannot)?;
    let text = String::from_utf8(bytes).map_err(|_| {
        anyhow::anyhow!(
            "{}: neither a CSV text file nor a Parquet file",
            path.display()
        )
    })?;
    let mut lines = text.lines().enumerate();
    let header = lines
        .next()
        .map(|(_, h)| h.split(',').map(|c| c.trim().to_string()).collect())
        .unwrap_or_default();
    let (mut rows, mut place) = (Vec::new(), Vec::new());
    for (i, line) in lines.filter(|(_, l)| !l.trim().is_empty()) {
        rows.push(
            line.split(',')
                .map(|c| Cell::Text(c.trim().to_string()))
                .collect(),
        );
        place.push(format!("{}:{}", path.display(), i + 1));
    }
    Ok(Table {
        header,
        rows,
        place,
    })
}

/// A Parquet `--rewards` file: its top-level columns by name (integer, float and double columns; a null
/// is a missing value), as pandas or pyarrow write them.
fn read_parquet_table(path: &Path) -> Result<Table> {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    use parquet::record::Field;
    let corrupt = |e: parquet::errors::ParquetError| {
        anyhow::anyhow!(
            "{}: not a readable Parquet file ({e}); write it again, or give a CSV",
            path.display()
        )
    };
    let file = std::fs::File::open(path)
        .with_context(|| format!("{}: cannot read the rewards file", path.display()))?;
    let reader = SerializedFileReader::new(file).map_err(corrupt)?;
    let header: Vec<String> = reader
        .metadata()
        .file_metadata()
        .schema_descr()
        .root_schema()
        .get_fields()
        .iter()
        .map(|f| f.name().to_string())
        .collect();
    let (mut rows, mut place) = (Vec::new(), Vec::new());
    for (i, row) in reader.get_row_iter(None).map_err(corrupt)?.enumerate() {
        let row = row.map_err(corrupt)?;
        let cells = row
            .get_column_iter()
            .map(|(_, field)| match field {
                Field::Float(x) => Cell::Float(*x),
                Field::Double(x) => Cell::Double(*x),
                Field::Byte(x) => Cell::Int(*x as i64),
                Field::Short(x) => Cell::Int(*x as i64),
                Field::Int(x) => Cell::Int(*x as i64),
                Field::Long(x) => Cell::Int(*x),
                Field::UByte(x) => Cell::Int(*x as i64),
                Field::UShort(x) => Cell::Int(*x as i64),
                Field::UInt(x) => Cell::Int(*x as i64),
                Field::ULong(x) => i64::try_from(*x).map_or(Cell::Missing, Cell::Int),
                Field::Str(s) => Cell::Text(s.clone()),
                _ => Cell::Missing,
            })
            .collect();
        rows.push(cells);
        place.push(format!("{}: row {i}", path.display()));
    }
    Ok(Table {
        header,
        rows,
        place,
    })
}

/// The `--rewards` file (CSV or Parquet): a `reward` column beside either a `row` column (rows of the run's
/// dataset) or the physics state's columns `phys_0` … `phys_{n-1}` (`qpos | qvel | act`, named as in fbm's
/// Parquet datasets).
fn read_rewards(path: &Path, domain: fbm::env::Domain) -> Result<(Labelled, Vec<f32>)> {
    let table = read_table(path)?;
    let header = &table.header;
    let col = |name: &str| header.iter().position(|h| h == name);
    let sd = domain.state_dim();
    let phys: Option<Vec<usize>> = (0..sd).map(|k| col(&format!("phys_{k}"))).collect();
    let (Some(wi), by_row) = (col("reward"), col("row")) else {
        bail!(
            "{}: the columns must be `row` and `reward` (dataset row, its reward), or \
             `phys_0` to `phys_{}` and `reward` (a {domain} physics state, its reward)",
            path.display(),
            sd - 1
        );
    };
    if by_row.is_none() && phys.is_none() {
        let found = header.iter().filter(|h| h.starts_with("phys_")).count();
        bail!(
            "{}: found {found} `phys_` columns, but a {domain} physics state has {sd} (`phys_0` to `phys_{}`), \
             and no `row` column; the columns must be `row` and `reward`, or the state's columns and \
             `reward`",
            path.display(),
            sd - 1
        );
    }
    let what = if by_row.is_some() {
        "`row,reward`"
    } else {
        "state and reward"
    };
    let (mut rows, mut physics, mut rewards) = (Vec::new(), Vec::new(), Vec::new());
    for (f, place) in table.rows.iter().zip(&table.place) {
        let bad = || format!("{place}: expected {what} numbers");
        let reward = f.get(wi).and_then(Cell::f32).with_context(bad)?;
        if !reward.is_finite() {
            bail!("{place}: the reward is {reward}");
        }
        match (by_row, &phys) {
            (Some(ri), _) => rows.push(f.get(ri).and_then(Cell::index).with_context(bad)?),
            (None, Some(cols)) => {
                for &c in cols {
                    let x = f.get(c).and_then(Cell::f64).with_context(bad)?;
                    if !x.is_finite() {
                        bail!("{place}: a state value is {x}");
                    }
                    physics.push(x);
                }
            }
            (None, None) => unreachable!("checked above"),
        }
        rewards.push(reward);
    }
    if rewards.is_empty() {
        bail!("{}: no labelled rows", path.display());
    }
    let labelled = if by_row.is_some() {
        Labelled::Rows(rows)
    } else {
        Labelled::States(physics)
    };
    Ok((labelled, rewards))
}

/// A stored z (its length is checked against the model's when it is loaded).
fn read_z(path: &Path) -> Result<Vec<f32>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read the z file", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    let z: Vec<f32> = v["z"]
        .as_array()
        .and_then(|a| a.iter().map(|x| x.as_f64().map(|x| x as f32)).collect())
        .with_context(|| format!("{}: expected {{\"z\": [numbers]}}", path.display()))?;
    if z.iter().any(|x| !x.is_finite()) {
        bail!("{}: z holds a value that is not finite", path.display());
    }
    Ok(z)
}

/// A goal's physics state, `{"physics": [...]}`, of the domain's length.
fn read_goal(path: &Path, domain: fbm::env::Domain) -> Result<Vec<f64>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read the goal file", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    let physics: Vec<f64> = v["physics"]
        .as_array()
        .and_then(|a| a.iter().map(|x| x.as_f64()).collect())
        .with_context(|| {
            format!(
                "{}: expected {{\"physics\": [numbers]}} (qpos | qvel | act)",
                path.display()
            )
        })?;
    if physics.len() != domain.state_dim() {
        bail!(
            "{}: a {domain} physics state has {} values (qpos | qvel | act), the file has {}",
            path.display(),
            domain.state_dim(),
            physics.len()
        );
    }
    if physics.iter().any(|x| !x.is_finite()) {
        bail!(
            "{}: the physics state holds a value that is not finite",
            path.display()
        );
    }
    Ok(physics)
}

/// `ROW` or `DATASET:ROW`.
fn parse_goal_row(s: &str) -> Result<(Option<PathBuf>, usize)> {
    let (path, row) = match s.rsplit_once(':') {
        Some((p, r)) => (Some(PathBuf::from(p)), r),
        None => (None, s),
    };
    let row = row.trim().parse::<usize>().with_context(|| {
        format!("--goal-row {s:?}: expected ROW or DATASET:ROW, with ROW a dataset row number")
    })?;
    Ok((path, row))
}

fn write_atomic(path: &Path, text: &str) -> Result<()> {
    fbm::atomic::write_file(
        path,
        |t| std::fs::write(t, text).with_context(|| format!("cannot write {}", t.display())),
        |p, e| anyhow::anyhow!("{}: {e}", p.display()),
    )
}

pub(crate) fn prompt(a: PromptArgs) -> Result<()> {
    use fbm::train::{self, PromptSource, PromptTask};
    let fbm::train::Loaded {
        ckpt,
        state,
        cfg,
        kind,
        dataset,
        views,
    } = fbm::train::load_for_eval(
        &a.model.checkpoint,
        a.model.backend,
        a.model.dataset.as_deref(),
    )?;
    let f = cfg.views().0;
    let domain = cfg.env.domain;
    // prompt's default seed (fbm eval's is training's evaluation seed)
    let seed = a.model.seed.unwrap_or(1);
    let task: Task = match &a.task {
        Some(t) => t.parse()?,
        None => domain.tasks().next().expect("a domain has tasks"),
    };
    if task.domain != domain {
        bail!("task {task} is not a {domain} task (the checkpoint's domain)");
    }
    let mut goal_data = None;
    let source = match (&a.task, &a.rewards, &a.z) {
        (Some(_), _, _) => PromptSource::Task,
        (_, Some(p), _) => match read_rewards(p, domain)? {
            (Labelled::Rows(rows), rewards) => PromptSource::Rows {
                path: p.clone(),
                rows,
                rewards,
            },
            (Labelled::States(physics), rewards) => PromptSource::States {
                path: p.clone(),
                physics,
                rewards,
            },
        },
        (_, _, Some(p)) => PromptSource::Z {
            path: p.clone(),
            z: read_z(p)?,
        },
        _ => match (&a.goal, &a.goal_row) {
            (Some(p), _) => PromptSource::GoalState {
                what: p.display().to_string(),
                physics: read_goal(p, domain)?,
            },
            (_, Some(spec)) => {
                let (path, row) = parse_goal_row(spec)?;
                if let Some(p) = path {
                    let ds = fbm::data::store::load(&p)?;
                    if ds.meta.domain != domain {
                        bail!(
                            "{}: a {} dataset, but the checkpoint is a {domain} run",
                            p.display(),
                            ds.meta.domain
                        );
                    }
                    let (vf, vb) = cfg.views();
                    let v = fbm::data::views::Views::new(&ds, vf, vb, cfg.run.seed);
                    goal_data = Some((p, ds, v));
                }
                let (what, ds, v) = match &goal_data {
                    Some((p, ds, v)) => (format!("{}:{row}", p.display()), ds, v),
                    None => (format!("the run's dataset, row {row}"), &dataset, &views),
                };
                PromptSource::GoalRow {
                    what,
                    dataset: ds,
                    views: v,
                    row,
                }
            }
            _ => unreachable!("clap requires one of --task, --rewards, --z, --goal, --goal-row"),
        },
    };
    let title = format!("{} step {}", cfg.run.method, state.step);
    let mut recorder = match (&a.render, &a.pictures.frames_dir) {
        (None, None) => None,
        _ => {
            // the caption names what was asked; the return shown is the scoring task's
            let asked = match (&a.task, &a.rewards, &a.z, &a.goal, &a.goal_row) {
                (Some(_), ..) => task.name(),
                (_, Some(p), ..) => format!("rewards {} (return: {task})", file_name(p)),
                (_, _, Some(p), ..) => format!("z {} (return: {task})", file_name(p)),
                (_, _, _, Some(p), _) => format!("goal {} (return: {task})", file_name(p)),
                (.., Some(r)) => format!("goal row {r} (return: {task})"),
                _ => task.name(),
            };
            let asked = if a.random_z {
                format!("random z (return: {task})")
            } else {
                asked
            };
            let mut r = fbm::render::Recorder::new(a.pictures.spec(domain, title)?, asked);
            r.open_for(domain, a.model.dynamics)?;
            Some(r)
        }
    };
    let mut log = a.states_out.as_ref().map(|_| fbm::collect::StateLog::new());
    let mut watchers: Vec<&mut dyn fbm::rollout::Watcher<_>> = Vec::new();
    if let Some(r) = recorder.as_mut() {
        watchers.push(r);
    }
    if let Some(l) = log.as_mut() {
        watchers.push(l);
    }
    let out = train::run_prompt_task(
        kind,
        PromptTask {
            checkpoint: ckpt.clone(),
            dataset: &dataset,
            views: &views,
            task,
            source,
            episodes: a.episodes,
            labels: a.model.labels.unwrap_or(cfg.eval.labels),
            occlusion: a.model.occlusion.unwrap_or(f),
            dynamics: a.model.dynamics,
            seed,
            random_z: a.random_z.then_some(seed),
            watchers,
            values: a.values_out.is_some(),
        },
    )?;
    if let Some(mut r) = recorder {
        r.finish()?;
        let done = format!(
            "rendered {} frames on {}",
            r.rendered,
            r.gl_renderer().unwrap_or("?")
        );
        super::render::write_frames(&a.pictures, a.render.as_deref(), &r.into_clip())?;
        eprintln!("{done}");
    }
    if let (Some(p), Some(log)) = (&a.states_out, log) {
        let ds = log.into_dataset(domain, seed, a.model.dynamics);
        fbm::data::store::save(&ds, p)?;
    }
    write_prompt_files(&a, &ckpt, state.step, &out)?;
    print_prompt(&a, domain, &ckpt, state.step, &out)
}

/// `--values-out`'s summary, means over the episodes: (q, return) at t = 0, and over the first half of the
/// episode (t < 500, where the cut at the episode's end leaves at most γ^500 / (1 − γ) of the return out:
/// 0.002 at γ = 0.98).
fn values_summary(rows: &[fbm::train::eval::ValueRow]) -> ((f64, f64), (f64, f64)) {
    let half = fbm::env::EPISODE_STEPS / 2;
    let at = |keep: &dyn Fn(usize) -> bool| {
        let sel: Vec<_> = rows.iter().filter(|r| keep(r.t)).collect();
        let n = sel.len().max(1) as f64;
        (
            sel.iter().map(|r| r.q).sum::<f64>() / n,
            sel.iter().map(|r| r.ret).sum::<f64>() / n,
        )
    };
    (at(&|t| t == 0), at(&|t| t < half))
}

/// A path's last component, for captions.
fn file_name(p: &Path) -> String {
    p.file_name().map_or_else(
        || p.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

/// `--save-z` (the prompted z, its checkpoint and step) and `--labels-out` (a task prompt's labelled rows and
/// rewards, in the `--rewards` format), each written atomically.
fn write_prompt_files(
    a: &PromptArgs,
    ckpt: &Path,
    step: u64,
    out: &fbm::train::PromptOutput,
) -> Result<()> {
    if let Some(p) = &a.save_z {
        let json = serde_json::json!({"z": out.z, "checkpoint": ckpt, "step": step});
        write_atomic(p, &serde_json::to_string_pretty(&json)?)?;
    }
    if let (Some(p), Some(v)) = (&a.values_out, &out.values) {
        let mut text = String::from("episode,t,q,reward,return\n");
        for r in &v.rows {
            text += &format!("{},{},{},{},{}\n", r.episode, r.t, r.q, r.reward, r.ret);
        }
        write_atomic(p, &text)?;
    }
    if let (Some(p), Some((rows, rewards))) = (&a.labels_out, &out.labels) {
        let mut text = String::from("row,reward\n");
        for (r, w) in rows.iter().zip(rewards) {
            text += &format!("{r},{w}\n");
        }
        write_atomic(p, &text)?;
    }
    Ok(())
}

/// The rollouts' returns on every task of the domain (and the goal distances of a goal prompt), as a table
/// or, with `--json`, as JSON on stdout.
fn print_prompt(
    a: &PromptArgs,
    domain: fbm::env::Domain,
    ckpt: &Path,
    step: u64,
    out: &fbm::train::PromptOutput,
) -> Result<()> {
    let names: Vec<String> = domain.tasks().map(|t| t.name()).collect();
    let values = out
        .values
        .as_ref()
        .map(|v| (v.discount, values_summary(&v.rows)));
    let per_task: Vec<Vec<f64>> = (0..names.len())
        .map(|k| out.returns.iter().map(|r| r[k]).collect())
        .collect();
    if a.model.json {
        let tasks: Vec<_> = names
            .iter()
            .zip(&per_task)
            .map(|(t, v)| serde_json::json!({"task": t, "mean": mean(v), "iqm": iqm(v), "returns": v}))
            .collect();
        let mut j = serde_json::json!({
            "checkpoint": ckpt, "step": step, "z": out.z, "tasks": tasks
        });
        if let Some(d) = &out.goal_distances {
            j["goal_distance"] = serde_json::json!(d
                .iter()
                .map(|(last, closest, avg)| serde_json::json!({"final": last, "closest": closest, "mean": avg}))
                .collect::<Vec<_>>());
        }
        if let (Some((discount, ((q0, g0), (qh, gh)))), Some(p)) = (values, &a.values_out) {
            j["values"] = serde_json::json!({
                "file": p, "discount": discount,
                "t0": {"q": q0, "return": g0}, "first_half": {"q": qh, "return": gh}
            });
        }
        println!("{}", serde_json::to_string_pretty(&j)?);
    } else {
        println!(
            "{} at step {}: {} rollouts of the prompted z, scored on every {domain} task",
            ckpt.display(),
            step,
            a.episodes
        );
        println!("{:<26} {:>10} {:>10}", "task", "mean", "IQM");
        for (t, v) in names.iter().zip(&per_task) {
            println!("{t:<26} {:>10.1} {:>10.1}", mean(v), iqm(v));
        }
        if let (Some((discount, ((q0, g0), (qh, gh)))), Some(p)) = (values, &a.values_out) {
            println!(
                "the critic against the discounted return earned (γ = {discount}, {}; every step in {}):",
                a.task.as_deref().unwrap_or("?"),
                p.display()
            );
            println!("{:<26} {:>10} {:>10}", "", "Q", "return");
            println!("{:<26} {q0:>10.1} {g0:>10.1}", "t = 0");
            println!("{:<26} {qh:>10.1} {gh:>10.1}", "t < 500 (mean)");
        }
        if let Some(d) = &out.goal_distances {
            println!(
                "distance to the goal (Euclidean, the observation without its velocities), per episode:"
            );
            println!(
                "{:<10} {:>10} {:>10} {:>10}",
                "episode", "final", "closest", "mean"
            );
            for (e, (last, closest, avg)) in d.iter().enumerate() {
                // episodes count from 0, as in eval.csv, `--states-out` and `fbm render --episode`
                println!("{e:<10} {last:>10.3} {closest:>10.3} {avg:>10.3}");
            }
        }
    }
    Ok(())
}
