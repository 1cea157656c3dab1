//! Planar walker (dm_control `suite/walker.py`; flip from URLB/ExORL `custom_dmc_tasks/walker.py`).

use mujoco_rs::mujoco_c::mjtJoint;
use mujoco_rs::prelude::MjtObjBase;

use super::physics::Physics;
use super::tolerance::{Sigmoid, tolerance};
use super::{EnvError, ResetSampler};

/// Minimal torso height for the full standing reward, metres.
pub const STAND_HEIGHT: f64 = 1.2;
/// Horizontal centre-of-mass speed for the full walk reward, m/s.
pub const WALK_SPEED: f64 = 1.0;
/// Horizontal centre-of-mass speed for the full run reward, m/s.
pub const RUN_SPEED: f64 = 8.0;
/// Torso-subtree angular momentum about y for the full flip reward (kg m²/s).
pub const SPIN_SPEED: f64 = 5.0;

pub const TASKS: &[&str] = &["stand", "walk", "run", "flip"];
pub const OBS_DIM: usize = 24;
/// The velocity entries of the observation (`qvel`, 9), which `occluded` removes.
pub const VELOCITIES: &[std::ops::Range<usize>] = &[15..24];

/// Ids resolved once at load.
pub struct Walker {
    torso: usize,
    nbody: usize,
    /// Address of the `torso_subtreelinvel` sensor (world-frame centre-of-mass velocity of the walker).
    subtreelinvel: usize,
}

impl Walker {
    pub fn new(p: &Physics) -> Result<Self, EnvError> {
        let (subtreelinvel, _) = p.sensor("torso_subtreelinvel")?;
        let nbody = p.body_mass().len();
        if nbody != 8 || p.nq() != 9 || p.nu() != 6 {
            return Err(EnvError::Model(format!(
                "walker.xml: expected 8 bodies, 9 dofs, 6 actuators; got {nbody}, {}, {}",
                p.nq(),
                p.nu()
            )));
        }
        Ok(Self {
            torso: p.id(MjtObjBase::mjOBJ_BODY, "torso")?,
            nbody,
            subtreelinvel,
        })
    }

    /// Torso height above the floor, metres.
    fn torso_height(&self, p: &Physics) -> f64 {
        p.xpos(self.torso)[2]
    }
    /// Projection of the torso z-axis on the world z-axis (`xmat zz`).
    fn torso_upright(&self, p: &Physics) -> f64 {
        p.xmat(self.torso)[8]
    }
    /// World-frame x velocity of the walker's centre of mass.
    fn horizontal_velocity(&self, p: &Physics) -> f64 {
        p.sensordata()[self.subtreelinvel]
    }
    /// y angular momentum of the torso subtree.
    fn angmomentum(&self, p: &Physics) -> f64 {
        p.subtree_angmom(self.torso)[1]
    }

    /// `randomize_limited_and_rotational_joints`: limited joints uniform in range, the unlimited hinge `rooty`
    /// uniform in [-π, π], unlimited slides left at 0; joints in model order.
    pub fn initialize_episode(
        &self,
        p: &mut Physics,
        rng: &mut dyn ResetSampler,
    ) -> Result<(), EnvError> {
        let hinge = mjtJoint::mjJNT_HINGE as i32;
        let slide = mjtJoint::mjJNT_SLIDE as i32;
        let types = p.joint_types().to_vec();
        let limited = p.joint_limited().to_vec();
        for (j, (&t, &lim)) in types.iter().zip(&limited).enumerate() {
            let adr = p.joint_qpos_adr(j);
            if lim && (t == hinge || t == slide) {
                let (lo, hi) = p.joint_range(j);
                p.qpos_mut()[adr] = rng.uniform(lo, hi);
            } else if !lim && t == hinge {
                p.qpos_mut()[adr] = rng.uniform(-std::f64::consts::PI, std::f64::consts::PI);
            } else if t != slide {
                return Err(EnvError::Model(format!(
                    "walker: joint {j} has an unsupported type {t}"
                )));
            }
        }
        Ok(())
    }

    /// orientations (14) | height (1) | velocity (9).
    pub fn observe(&self, p: &Physics, out: &mut [f32]) {
        debug_assert_eq!(out.len(), OBS_DIM);
        for b in 1..self.nbody {
            let xmat = p.xmat(b);
            out[2 * (b - 1)] = xmat[0] as f32; // xx
            out[2 * (b - 1) + 1] = xmat[2] as f32; // xz
        }
        out[14] = self.torso_height(p) as f32;
        for (o, v) in out[15..].iter_mut().zip(p.qvel()) {
            *o = *v as f32;
        }
    }

    pub fn reward(&self, p: &Physics, task: usize) -> f64 {
        let standing = tolerance(
            self.torso_height(p),
            STAND_HEIGHT,
            f64::INFINITY,
            STAND_HEIGHT / 2.0,
            Sigmoid::Gaussian,
            0.1,
        );
        let upright = (1.0 + self.torso_upright(p)) / 2.0;
        let stand_reward = (3.0 * standing + upright) / 4.0;
        let move_reward = match TASKS[task] {
            "stand" => return stand_reward,
            "walk" | "run" => {
                let speed = if TASKS[task] == "walk" {
                    WALK_SPEED
                } else {
                    RUN_SPEED
                };
                tolerance(
                    self.horizontal_velocity(p),
                    speed,
                    f64::INFINITY,
                    speed / 2.0,
                    Sigmoid::Linear,
                    0.5,
                )
            }
            "flip" => tolerance(
                self.angmomentum(p),
                SPIN_SPEED,
                f64::INFINITY,
                SPIN_SPEED,
                Sigmoid::Linear,
                0.0,
            ),
            other => unreachable!("walker task {other}"),
        };
        stand_reward * (5.0 * move_reward + 1.0) / 6.0
    }
}
