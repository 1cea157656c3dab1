//! Recording a rollout as pictures: a [`Recorder`] watches the rollout runner (`rollout::run`'s `first` and
//! `observe` callbacks) and renders every episode's first frames, with an overlay of the task, the step, the
//! return so far, and a mark where the flickering occlusion dropped the observation the agent acted on.

use crate::env::{Domain, Dynamics, Environment, Occluded, Occlusion, Simulator};
use crate::rollout::{Step, Watcher};

use super::{Camera, Frame, Overlay, RenderError, Renderer};

/// What to record of each episode.
#[derive(Clone, Debug)]
pub struct RecordSpec {
    pub width: usize,
    pub height: usize,
    pub camera: Camera,
    /// Frames kept per episode: the reset state, then one every `every` control steps.
    pub frames: usize,
    pub every: usize,
    /// Draw the task, step and return over each frame.
    pub overlay: bool,
    /// A label for the overlay's first line (e.g. the method and checkpoint step).
    pub title: String,
}

/// The recorded frames of a batch of episodes (in the rollout's episode order).
pub struct Recorder {
    spec: RecordSpec,
    renderer: Option<Renderer>,
    /// Per episode: its frames so far.
    pub episodes: Vec<Vec<Frame>>,
    returns: Vec<f64>,
    task: String,
    /// Frames rendered and the seconds spent rendering them (MuJoCo's drawing and the read-back).
    pub rendered: usize,
    pub render_seconds: f64,
    error: Option<RenderError>,
}

impl Recorder {
    pub fn new(spec: RecordSpec, task: String) -> Recorder {
        Recorder {
            spec,
            renderer: None,
            episodes: Vec::new(),
            returns: Vec::new(),
            task,
            rendered: 0,
            render_seconds: 0.0,
            error: None,
        }
    }

    /// The GL implementation that drew the frames (once one was drawn).
    pub fn gl_renderer(&self) -> Option<&str> {
        self.renderer.as_ref().map(|r| r.gl_renderer())
    }

    /// Makes the renderer for `sim`'s domain; done by the first frame, or earlier to fail before a rollout.
    pub fn open(&mut self, sim: &Simulator) -> Result<(), RenderError> {
        if self.renderer.is_none() {
            let s = &self.spec;
            self.renderer = Some(Renderer::new(sim, s.width, s.height, &s.camera)?);
        }
        Ok(())
    }

    /// Makes the renderer for `domain` before a rollout, so that a machine without EGL fails at once.
    pub fn open_for(&mut self, domain: Domain, dynamics: Dynamics) -> Result<(), RenderError> {
        let sim = Simulator::new(domain, dynamics)?;
        self.open(&sim)
    }

    /// Ends the recording: the first error a frame met, if any.
    pub fn finish(&mut self) -> Result<(), RenderError> {
        match self.error.take() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    fn frame<E: Environment>(&mut self, i: usize, env: &Occluded<E>, obs: &[f32], t: usize) {
        if self.error.is_some() || self.episodes[i].len() >= self.spec.frames {
            return;
        }
        if let Err(e) = self.open(env.simulator()) {
            self.error = Some(e);
            return;
        }
        let overlay = self.spec.overlay.then(|| {
            let dropped = matches!(env.occlusion(), Occlusion::Flickering { .. })
                && obs.iter().all(|&x| x == 0.0);
            // episodes count from 0, as in eval.csv, `--states-out` and `fbm render --episode`
            Overlay::fitted(
                self.spec.width,
                self.spec.height,
                &self.spec.title,
                format!("{}  episode {i}", self.task),
                format!("step {t}  return {:.1}", self.returns[i]),
                dropped.then(|| "observation dropped".to_string()),
            )
        });
        let start = std::time::Instant::now();
        let r = self.renderer.as_mut().expect("opened above");
        let f = r.render(env.simulator(), overlay.as_ref());
        self.render_seconds += start.elapsed().as_secs_f64();
        self.rendered += 1;
        self.episodes[i].push(f);
    }

    /// The episodes' frames one after another, as one clip.
    pub fn into_clip(self) -> Vec<Frame> {
        self.episodes.into_iter().flatten().collect()
    }
}

impl<E: Environment> Watcher<Occluded<E>> for Recorder {
    /// The reset frame of every episode.
    fn first(&mut self, envs: &[Occluded<E>], obs: &[f32]) {
        self.episodes = vec![Vec::new(); envs.len()];
        self.returns = vec![0.0; envs.len()];
        let od = obs.len() / envs.len().max(1);
        for (i, env) in envs.iter().enumerate() {
            self.frame(i, env, &obs[i * od..(i + 1) * od], 0);
        }
    }

    /// A frame every `every` steps, until each episode has its frames.
    fn step(&mut self, s: &Step<Occluded<E>>) {
        let od = s.obs.len() / s.envs.len().max(1);
        for (i, env) in s.envs.iter().enumerate() {
            self.returns[i] += s.info[i].reward;
            if s.t % self.spec.every.max(1) == 0 {
                self.frame(i, env, &s.obs[i * od..(i + 1) * od], s.t);
            }
        }
    }
}
