//! Half-cheetah (dm_control `suite/cheetah.py`; walk and the backward tasks from controllable_agent / URLB).

use super::physics::Physics;
use super::tolerance::{Sigmoid, tolerance};
use super::{EnvError, ResetSampler};

/// Centre-of-mass speed for the full run reward, m/s.
pub const RUN_SPEED: f64 = 10.0;
/// Centre-of-mass speed for the full walk reward, m/s (controllable_agent's `_WALK_SPEED`).
pub const WALK_SPEED: f64 = 2.0;
/// Physics steps with zero control that let the randomised pose settle before an episode.
pub const SETTLE_STEPS: usize = 200;

pub const TASKS: &[&str] = &["walk", "run", "walk_backward", "run_backward"];
pub const OBS_DIM: usize = 17;
/// The velocity entries of the observation (`qvel`, 9), which `occluded` removes.
pub const VELOCITIES: &[std::ops::Range<usize>] = &[8..17];

pub struct Cheetah {
    /// Address of the `torso_subtreelinvel` sensor.
    subtreelinvel: usize,
}

impl Cheetah {
    pub fn new(p: &Physics) -> Result<Self, EnvError> {
        if p.nq() != 9 || p.nq() != p.joint_types().len() || p.nu() != 6 {
            return Err(EnvError::Model(format!(
                "cheetah.xml: expected 9 one-dof joints and 6 actuators; got nq {}, nu {}",
                p.nq(),
                p.nu()
            )));
        }
        Ok(Self {
            subtreelinvel: p.sensor("torso_subtreelinvel")?.0,
        })
    }

    /// World-frame x velocity of the cheetah's centre of mass.
    fn speed(&self, p: &Physics) -> f64 {
        p.sensordata()[self.subtreelinvel]
    }

    /// Limited joints uniform in range (joint order), then 200 legacy physics steps with zero control, then t = 0.
    pub fn initialize_episode(
        &self,
        p: &mut Physics,
        rng: &mut dyn ResetSampler,
    ) -> Result<(), EnvError> {
        let limited = p.joint_limited().to_vec();
        for (j, &lim) in limited.iter().enumerate() {
            if lim {
                let (lo, hi) = p.joint_range(j);
                p.qpos_mut()[j] = rng.uniform(lo, hi);
            }
        }
        p.legacy_step(SETTLE_STEPS);
        p.set_time(0.0);
        Ok(())
    }

    /// position = qpos[1..] (8, rootx dropped) | velocity = qvel (9).
    pub fn observe(&self, p: &Physics, out: &mut [f32]) {
        debug_assert_eq!(out.len(), OBS_DIM);
        for (o, v) in out[..8].iter_mut().zip(&p.qpos()[1..]) {
            *o = *v as f32;
        }
        for (o, v) in out[8..].iter_mut().zip(p.qvel()) {
            *o = *v as f32;
        }
    }

    pub fn reward(&self, p: &Physics, task: usize) -> f64 {
        let (sign, speed) = match TASKS[task] {
            "walk" => (1.0, WALK_SPEED),
            "run" => (1.0, RUN_SPEED),
            "walk_backward" => (-1.0, WALK_SPEED),
            "run_backward" => (-1.0, RUN_SPEED),
            other => unreachable!("cheetah task {other}"),
        };
        tolerance(
            sign * self.speed(p),
            speed,
            f64::INFINITY,
            speed,
            Sigmoid::Linear,
            0.0,
        )
    }
}
