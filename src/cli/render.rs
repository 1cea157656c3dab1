//! `fbm render`: rollouts as pictures drawn by MuJoCo's renderer (offscreen EGL), written as an animated GIF
//! and/or PNG frames: a trained checkpoint prompted by a task (several checkpoints side by side), a uniform
//! random policy, or a stored dataset episode replayed from its physics states.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail, ensure};

use fbm::env::{Domain, Dynamics, Env, Occluded, Occlusion, Simulator, Task};
use fbm::render::{Camera, Frame, Overlay, RecordSpec, Recorder, Renderer, output};
use fbm::rollout::{RandomPolicy, Watcher, episode_seeds};

/// How pictures are taken and written; shared by `fbm render` and `fbm prompt --render`.
#[derive(clap::Args, Debug, Clone)]
pub(crate) struct PictureArgs {
    /// Frames per episode: the reset state, then one every `--every` control steps.
    #[arg(long, value_parser = super::positive, default_value_t = 250)]
    frames: usize,
    /// Control steps between frames.
    #[arg(long, value_parser = super::positive, default_value_t = 1)]
    every: usize,
    /// Frames per second of the GIF (GIF stores delays in 1/100 s).
    #[arg(long, value_parser = super::positive_f64, default_value_t = 30.0)]
    fps: f64,
    /// Picture size, WIDTHxHEIGHT.
    #[arg(long, default_value = "480x360", value_parser = parse_size)]
    size: (usize, usize),
    /// Camera: an index of the model's cameras, a name (walker/cheetah `side`, `back`; quadruped `global`,
    /// `x`, `y`, `egocentric`), or -1 for MuJoCo's free camera (default: walker/cheetah `side`, quadruped `y`).
    #[arg(long, allow_hyphen_values = true)]
    camera: Option<Camera>,
    /// Also write every frame as a PNG into this folder (frame_00000.png, ...).
    #[arg(long)]
    pub(crate) frames_dir: Option<PathBuf>,
    /// No text over the frames.
    #[arg(long)]
    no_overlay: bool,
}

/// Whether the overlay can be read at `size`; below `render::OVERLAY_MIN` it is left off, saying so.
fn overlay_fits(size: (usize, usize)) -> bool {
    let (w, h) = fbm::render::OVERLAY_MIN;
    let fits = size.0 >= w && size.1 >= h;
    if !fits {
        eprintln!(
            "{}x{}: too small for the overlay's text (it needs {w}x{h}), so the frames have none",
            size.0, size.1
        );
    }
    fits
}

fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s
        .split_once('x')
        .ok_or_else(|| format!("expected WIDTHxHEIGHT, e.g. 480x360, got {s:?}"))?;
    let p = |v: &str| {
        v.trim()
            .parse::<usize>()
            .ok()
            .filter(|&n| (1..=4096).contains(&n))
            .ok_or_else(|| format!("{s:?}: each side is a whole number of pixels, 1 to 4096"))
    };
    Ok((p(w)?, p(h)?))
}

impl PictureArgs {
    pub(crate) fn spec(&self, domain: Domain, title: String) -> Result<RecordSpec> {
        ensure!(self.frames >= 1, "--frames must be at least 1");
        ensure!(self.every >= 1, "--every must be at least 1");
        ensure!(
            self.fps > 0.0 && self.fps.is_finite(),
            "--fps must be a positive number"
        );
        Ok(RecordSpec {
            width: self.size.0,
            height: self.size.1,
            camera: self
                .camera
                .clone()
                .unwrap_or_else(|| Camera::default_for(domain)),
            frames: self.frames,
            every: self.every,
            overlay: !self.no_overlay && overlay_fits(self.size),
            title,
        })
    }
}

#[derive(clap::Args, Debug)]
#[command(group(clap::ArgGroup::new("source").required(true).args(["checkpoint", "random", "replay"])))]
#[command(group(clap::ArgGroup::new("output").required(true).multiple(true).args(["out", "frames_dir"])))]
pub(crate) struct RenderArgs {
    /// A checkpoint or run directory, prompted by `--task` as `fbm eval` prompts it. Give it twice (or more)
    /// to lay the runs side by side in one GIF, each on the same episodes (seed, occlusion, dynamics).
    #[arg(long)]
    checkpoint: Vec<PathBuf>,
    /// Uniform random actions in [-1, 1] instead of a trained policy (needs `--task` or `--domain`).
    #[arg(long)]
    random: bool,
    /// Replay a stored episode (`--episode K`) of this dataset from its physics states.
    #[arg(long)]
    replay: Option<PathBuf>,
    /// The dataset episode to replay (0-based, as `fbm dataset info` and `--states-out` count them).
    #[arg(long, requires = "replay")]
    episode: Option<usize>,
    /// With --checkpoint: the run's dataset where it lies elsewhere on this machine (as `fbm eval
    /// --dataset`; default: where the run recorded it, `datasets.json`).
    #[arg(long, requires = "checkpoint")]
    dataset: Option<PathBuf>,
    /// The task: the checkpoint's z is inferred for it, and its reward is the overlay's return (default: the
    /// domain's first task).
    #[arg(long)]
    task: Option<String>,
    /// The domain of a `--random` rollout without `--task`.
    #[arg(long)]
    domain: Option<Domain>,
    /// The animated GIF to write (and/or PNG frames with --frames-dir).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Episodes, one after another in the GIF.
    #[arg(long, value_parser = super::positive, default_value_t = 1)]
    episodes: usize,
    /// Occlusion of the observations the policy acts on (default: the run's; none for --random).
    #[arg(long)]
    occlusion: Option<Occlusion>,
    /// Body-mass and damping multiplier of the rollouts.
    #[arg(long, default_value = "1.0")]
    dynamics: Dynamics,
    /// Seed of the task labels, resets and occlusion (the same seed gives `fbm prompt`'s episodes).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Labelled samples for task inference (default: the run's).
    #[arg(long, value_parser = super::positive)]
    labels: Option<usize>,
    /// Backend of the policy's forward passes: fused or ndarray (both on Burn's ndarray), flex, wgpu or cuda,
    /// where compiled in (default: the run's).
    #[arg(long)]
    backend: Option<fbm::backend::Compute>,
    #[command(flatten)]
    pictures: PictureArgs,
}

/// What one recorded clip is, for the summary.
struct Clip {
    label: String,
    frames: Vec<Frame>,
    returns: Vec<f64>,
}

pub(crate) fn render(a: RenderArgs) -> Result<()> {
    ensure!(a.episodes >= 1, "--episodes must be at least 1");
    let start = std::time::Instant::now();
    let (clips, gl, render_seconds, rendered) = if !a.checkpoint.is_empty() {
        checkpoint_clips(&a)?
    } else if a.random {
        random_clip(&a)?
    } else {
        dataset_clip(&a)?
    };
    let frames = side_by_side(&clips)?;
    write_frames(&a.pictures, a.out.as_deref(), &frames)?;
    let (w, h) = (frames[0].width, frames[0].height);
    eprintln!(
        "rendered {rendered} frames of {}x{} on {gl}: {:.1} frames/s drawing and reading back, {:.1} s in all",
        a.pictures.size.0,
        a.pictures.size.1,
        rendered as f64 / render_seconds.max(1e-9),
        start.elapsed().as_secs_f64()
    );
    for c in &clips {
        if !c.returns.is_empty() {
            let r: Vec<String> = c.returns.iter().map(|r| format!("{r:.1}")).collect();
            println!("{}: episode returns {}", c.label, r.join(", "));
        }
    }
    if let Some(out) = &a.out {
        let bytes = std::fs::metadata(out).map(|m| m.len()).unwrap_or(0);
        println!(
            "{}: {} frames of {w}x{h} at {} frames/s, {:.2} MB",
            out.display(),
            frames.len(),
            a.pictures.fps,
            bytes as f64 / 1e6
        );
    }
    if let Some(d) = &a.pictures.frames_dir {
        println!("{}: {} PNG frames", d.display(), frames.len());
    }
    Ok(())
}

/// Writes the GIF and/or the PNG frames.
pub(crate) fn write_frames(p: &PictureArgs, out: Option<&Path>, frames: &[Frame]) -> Result<()> {
    if let Some(dir) = &p.frames_dir {
        for (i, f) in frames.iter().enumerate() {
            output::write_png(&dir.join(format!("frame_{i:05}.png")), f)?;
        }
    }
    if let Some(out) = out {
        output::write_gif(out, frames, p.fps)?;
    }
    Ok(())
}

/// The clips' frames laid side by side, frame by frame (a shorter clip holds its last frame).
fn side_by_side(clips: &[Clip]) -> Result<Vec<Frame>> {
    let n = clips.iter().map(|c| c.frames.len()).max().unwrap_or(0);
    ensure!(n > 0, "no frames were rendered");
    if clips.len() == 1 {
        return Ok(clips[0].frames.clone());
    }
    Ok((0..n)
        .map(|i| {
            let row: Vec<&Frame> = clips
                .iter()
                .map(|c| &c.frames[i.min(c.frames.len() - 1)])
                .collect();
            Frame::side_by_side(&row)
        })
        .collect())
}

type Clips = (Vec<Clip>, String, f64, usize);

fn checkpoint_clips(a: &RenderArgs) -> Result<Clips> {
    let mut clips = Vec::new();
    let (mut gl, mut seconds, mut rendered) = (String::new(), 0.0, 0);
    let mut domain = None;
    for path in &a.checkpoint {
        let fbm::train::Loaded {
            ckpt,
            state,
            cfg,
            kind,
            dataset,
            views,
        } = fbm::train::load_for_eval(path, a.backend, a.dataset.as_deref())?;
        let d = cfg.env.domain;
        if let Some(first) = domain
            && first != d
        {
            bail!(
                "{}: a {d} run, but the first checkpoint is a {first} run; side-by-side runs share a domain",
                ckpt.display()
            );
        }
        domain = Some(d);
        let task = task_of(a.task.as_deref(), d)?;
        // side by side, two runs of one method and step are told apart by their run directories
        let label = format!(
            "{} step {} ({})",
            cfg.run.method,
            state.step,
            run_name(&ckpt)
        );
        let mut recorder = Recorder::new(a.pictures.spec(d, label.clone())?, task.name());
        recorder.open_for(d, a.dynamics)?;
        let out = fbm::train::run_prompt_task(
            kind,
            fbm::train::PromptTask {
                checkpoint: ckpt.clone(),
                dataset: &dataset,
                views: &views,
                task,
                source: fbm::train::PromptSource::Task,
                episodes: a.episodes,
                labels: a.labels.unwrap_or(cfg.eval.labels),
                occlusion: a.occlusion.unwrap_or(cfg.views().0),
                dynamics: a.dynamics,
                seed: a.seed,
                random_z: None,
                watchers: vec![&mut recorder],
                values: false,
            },
        )?;
        recorder.finish()?;
        let k = d
            .tasks()
            .position(|t| t == task)
            .expect("the task is the domain's");
        gl = recorder.gl_renderer().unwrap_or("?").to_string();
        seconds += recorder.render_seconds;
        rendered += recorder.rendered;
        clips.push(Clip {
            label: format!("{} ({label}, {task})", ckpt.display()),
            frames: recorder.into_clip(),
            returns: out.returns.iter().map(|r| r[k]).collect(),
        });
    }
    Ok((clips, gl, seconds, rendered))
}

fn task_of(task: Option<&str>, domain: Domain) -> Result<Task> {
    let t: Task = match task {
        Some(t) => t.parse()?,
        None => domain.tasks().next().expect("a domain has tasks"),
    };
    ensure!(
        t.domain == domain,
        "task {t} is not a {domain} task (the checkpoint's domain)"
    );
    Ok(t)
}

fn random_clip(a: &RenderArgs) -> Result<Clips> {
    let task: Task = match (&a.task, a.domain) {
        (Some(t), d) => {
            let t: Task = t.parse()?;
            if let Some(d) = d {
                ensure!(t.domain == d, "task {t} is not a {d} task");
            }
            t
        }
        (None, Some(d)) => d.tasks().next().expect("a domain has tasks"),
        (None, None) => bail!("--random needs --task (e.g. walker_walk) or --domain"),
    };
    let domain = task.domain;
    let occlusion = a.occlusion.unwrap_or_default();
    let mut recorder = Recorder::new(
        a.pictures.spec(domain, "random actions".into())?,
        task.name(),
    );
    recorder.open_for(domain, a.dynamics)?;
    let mut envs = Vec::new();
    let mut policy_seeds = Vec::new();
    for e in 0..a.episodes {
        let (reset_seed, occ_seed, policy_seed) = episode_seeds(a.seed, e);
        envs.push(Occluded::new(
            Env::new(task, reset_seed, a.dynamics)?,
            occlusion,
            occ_seed,
        ));
        policy_seeds.push(policy_seed);
    }
    let mut policy = RandomPolicy::new(policy_seeds, domain.act_dim());
    let recorder_cell = std::cell::RefCell::new(&mut recorder);
    let returns = fbm::rollout::run(
        &mut envs,
        &mut policy,
        |envs, obs| recorder_cell.borrow_mut().first(envs, obs),
        |s| recorder_cell.borrow_mut().step(&s),
    )?;
    recorder.finish()?;
    let gl = recorder.gl_renderer().unwrap_or("?").to_string();
    let (seconds, rendered) = (recorder.render_seconds, recorder.rendered);
    Ok((
        vec![Clip {
            label: format!("random actions ({task})"),
            frames: recorder.into_clip(),
            returns,
        }],
        gl,
        seconds,
        rendered,
    ))
}

/// A checkpoint's run directory name (`RUN/checkpoints/latest` → `RUN`), or its own name.
fn run_name(ckpt: &Path) -> String {
    let dir = fbm::train::tasks::run_dir_of(ckpt).unwrap_or_else(|| ckpt.to_path_buf());
    dir.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn dataset_clip(a: &RenderArgs) -> Result<Clips> {
    let path = a.replay.as_ref().expect("clap requires a source");
    let Some(k) = a.episode else {
        bail!("--replay needs --episode K (the episode to replay, 0-based)");
    };
    let ds = fbm::data::store::load(path)?;
    ensure!(
        k < ds.episodes(),
        "{}: episode {k} does not exist (the dataset has episodes 0 to {})",
        path.display(),
        ds.episodes().saturating_sub(1)
    );
    let domain = ds.meta.domain;
    let task = task_of(a.task.as_deref(), domain)?;
    let k_task = domain
        .tasks()
        .position(|t| t == task)
        .expect("the domain's");
    let spec = a
        .pictures
        .spec(domain, format!("{} episode {k}", path.display()))?;
    // the stored episode's own dynamics, so that contacts and the rewards match what was collected
    let mut sim = Simulator::new(domain, ds.meta.dynamics)?;
    let mut renderer = Renderer::new(&sim, spec.width, spec.height, &spec.camera)?;
    let rows = ds.episode(k);
    let (mut frames, mut ret, mut seconds) = (Vec::new(), 0.0, 0.0);
    for (t, r) in rows.enumerate() {
        sim.set_state(ds.physics_row(r))
            .with_context(|| format!("{}: row {r}", path.display()))?;
        if t > 0 {
            ret += sim.reward(k_task);
        }
        if t % spec.every != 0 || frames.len() >= spec.frames {
            continue;
        }
        let overlay = spec.overlay.then(|| {
            Overlay::fitted(
                spec.width,
                spec.height,
                &spec.title,
                format!("{task} (relabelled)"),
                format!("step {t}  return {ret:.1}"),
                None,
            )
        });
        let s = std::time::Instant::now();
        frames.push(renderer.render(&sim, overlay.as_ref()));
        seconds += s.elapsed().as_secs_f64();
    }
    let n = frames.len();
    Ok((
        vec![Clip {
            label: format!("{} episode {k} ({task}, relabelled)", path.display()),
            frames,
            returns: vec![ret],
        }],
        renderer.gl_renderer().to_string(),
        seconds,
        n,
    ))
}
