//! Quadruped (dm_control `suite/quadruped.py`; stand and jump from URLB/ExORL `custom_dmc_tasks/quadruped.py`).

use std::path::Path;

use mujoco_rs::mujoco_c::{mjtJoint, mjtSensor};
use mujoco_rs::prelude::{MjModel, MjSpec, MjtObjBase, SpecElement, SpecObject};

use super::physics::Physics;
use super::tolerance::{Sigmoid, tolerance};
use super::{EnvError, ResetSampler};

/// Forward torso-frame speed for the full walk reward, m/s.
pub const WALK_SPEED: f64 = 0.5;
/// Forward torso-frame speed for the full run reward, m/s.
pub const RUN_SPEED: f64 = 5.0;
/// Centre-of-mass height for the full jump reward, metres.
pub const JUMP_HEIGHT: f64 = 1.0;
/// Floor half-size used by `make_model(floor_size=_DEFAULT_TIME_LIMIT * _WALK_SPEED)`; rendering only.
pub const FLOOR_SIZE: f64 = 10.0;
/// Height step of the contact-free start search, metres.
const HEIGHT_STEP: f64 = 0.01;
const MAX_HEIGHT_ATTEMPTS: usize = 10_000;

pub const TASKS: &[&str] = &["stand", "walk", "run", "jump"];
pub const OBS_DIM: usize = 78;
/// The entries `occluded` removes: the torso velocity (3) and the IMU (6); the egocentric state (44, hinge
/// velocities included, as the reference keeps it), the torso's upright (1) and force/torque (24) stay.
pub const VELOCITIES: &[std::ops::Range<usize>] = &[44..47, 48..54];

const WALLS: [&str; 4] = ["wall_px", "wall_py", "wall_nx", "wall_ny"];

/// Loads `quadruped.xml` and trims it as `make_model(floor_size=10)` does (environments §6.1): walls, ball, target
/// site, terrain geom and all rangefinder sensors removed (the hfield asset and rangefinder sites stay).
pub fn load_model(path: &Path) -> Result<MjModel, EnvError> {
    let err = |e: &dyn std::fmt::Display| EnvError::Model(format!("{}: {e}", path.display()));
    let mut spec = MjSpec::from_xml(path).map_err(|e| err(&e))?;
    *spec
        .geom_mut("floor")
        .ok_or_else(|| err(&"no geom named floor"))?
        .size_mut() = [FLOOR_SIZE, FLOOR_SIZE, 0.5];
    let rangefinders: Vec<String> = spec
        .sensor_iter()
        .filter(|s| s.type_() == mjtSensor::mjSENS_RANGEFINDER)
        .map(|s| s.name().to_string())
        .collect();
    // SAFETY (every delete below): each element is looked up afresh by name and deleted once; no handle into
    // the spec outlives its statement.
    for wall in WALLS.iter().copied().chain(["terrain"]) {
        unsafe {
            spec.geom_mut(wall)
                .ok_or_else(|| err(&format!("no geom named {wall}")))?
                .delete()
        }
        .map_err(|e| err(&e))?;
    }
    unsafe {
        spec.body_mut("ball")
            .ok_or_else(|| err(&"no body named ball"))?
            .delete()
    }
    .map_err(|e| err(&e))?;
    unsafe {
        spec.site_mut("target")
            .ok_or_else(|| err(&"no site named target"))?
            .delete()
    }
    .map_err(|e| err(&e))?;
    for name in &rangefinders {
        unsafe {
            spec.sensor_mut(name)
                .ok_or_else(|| err(&format!("no sensor named {name}")))?
                .delete()
        }
        .map_err(|e| err(&e))?;
    }
    spec.compile().map_err(|e| err(&e))
}

pub struct Quadruped {
    torso: usize,
    /// (qpos adr, dof adr) of every hinge, in model order.
    hinges: Vec<(usize, usize)>,
    velocimeter: usize,
    center_of_mass: usize,
    /// sensordata ranges of the accelerometer and gyro sensors, in definition order.
    imu: Vec<(usize, usize)>,
    /// sensordata ranges of the force and torque sensors, in definition order.
    force_torque: Vec<(usize, usize)>,
}

impl Quadruped {
    pub fn new(p: &Physics) -> Result<Self, EnvError> {
        let hinge = mjtJoint::mjJNT_HINGE as i32;
        let hinges: Vec<_> = (0..p.joint_types().len())
            .filter(|&j| p.joint_types()[j] == hinge)
            .map(|j| (p.joint_qpos_adr(j), p.joint_dof_adr(j)))
            .collect();
        let by_type = |types: &[mjtSensor]| -> Vec<(usize, usize)> {
            p.sensors()
                .into_iter()
                .filter(|(t, _, _)| types.iter().any(|&x| x as i32 == *t))
                .map(|(_, a, d)| (a, d))
                .collect()
        };
        let q = Self {
            torso: p.id(MjtObjBase::mjOBJ_BODY, "torso")?,
            velocimeter: p.sensor("velocimeter")?.0,
            center_of_mass: p.sensor("center_of_mass")?.0,
            imu: by_type(&[mjtSensor::mjSENS_ACCELEROMETER, mjtSensor::mjSENS_GYRO]),
            force_torque: by_type(&[mjtSensor::mjSENS_FORCE, mjtSensor::mjSENS_TORQUE]),
            hinges,
        };
        let dim = |v: &[(usize, usize)]| v.iter().map(|x| x.1).sum::<usize>();
        let obs = 2 * q.hinges.len() + p.na() + 3 + 1 + dim(&q.imu) + dim(&q.force_torque);
        if obs != OBS_DIM || p.nq() != 23 || p.nv() != 22 || p.na() != 12 {
            return Err(EnvError::Model(format!(
                "quadruped: trimmed model has nq {}, nv {}, na {} and a {obs}-dim observation; expected 23, 22, 12, {OBS_DIM}",
                p.nq(),
                p.nv(),
                p.na()
            )));
        }
        Ok(q)
    }

    /// `xmat zz` of the torso.
    fn torso_upright(&self, p: &Physics) -> f64 {
        p.xmat(self.torso)[8]
    }
    /// Velocimeter reading (torso frame).
    fn torso_velocity(&self, p: &Physics) -> [f64; 3] {
        let s = &p.sensordata()[self.velocimeter..self.velocimeter + 3];
        [s[0], s[1], s[2]]
    }
    /// World z of the whole quadruped's centre of mass.
    fn com_height(&self, p: &Physics) -> f64 {
        p.sensordata()[self.center_of_mass + 2]
    }
    /// 1 when the torso is upright, 0 upside down.
    fn upright_reward(&self, p: &Physics) -> f64 {
        let deviation = 0.0f64.to_radians().cos();
        tolerance(
            self.torso_upright(p),
            deviation,
            f64::INFINITY,
            1.0 + deviation,
            Sigmoid::Linear,
            0.0,
        )
    }

    /// A uniformly random orientation, then the lowest contact-free height on a 1 cm grid (environments §6.2).
    pub fn initialize_episode(
        &self,
        p: &mut Physics,
        rng: &mut dyn ResetSampler,
    ) -> Result<(), EnvError> {
        let mut q = [rng.normal(), rng.normal(), rng.normal(), rng.normal()];
        let norm = q.iter().map(|x| x * x).sum::<f64>().sqrt();
        for x in &mut q {
            *x /= norm;
        }
        let mut z = 0.0f64;
        for _ in 0..MAX_HEIGHT_ATTEMPTS {
            p.reset_data();
            p.forward_without_actuation();
            let qpos = p.qpos_mut();
            qpos[..3].copy_from_slice(&[0.0, 0.0, z]);
            qpos[3..7].copy_from_slice(&q);
            p.forward_without_actuation();
            if p.ncon() == 0 {
                return Ok(());
            }
            z += HEIGHT_STEP;
        }
        Err(EnvError::Model(format!(
            "quadruped: no contact-free start height after {MAX_HEIGHT_ATTEMPTS} attempts"
        )))
    }

    /// egocentric state (hinge qpos 16 | hinge qvel 16 | act 12) | torso velocity 3 | upright 1 | imu 6 |
    /// asinh(force, torque) 24.
    pub fn observe(&self, p: &Physics, out: &mut [f32]) {
        debug_assert_eq!(out.len(), OBS_DIM);
        let (qpos, qvel, sd) = (p.qpos(), p.qvel(), p.sensordata());
        let mut i = 0;
        let mut push = |x: f64| {
            out[i] = x as f32;
            i += 1;
        };
        self.hinges.iter().for_each(|&(a, _)| push(qpos[a]));
        self.hinges.iter().for_each(|&(_, d)| push(qvel[d]));
        p.act().iter().for_each(|&a| push(a));
        self.torso_velocity(p).into_iter().for_each(&mut push);
        push(self.torso_upright(p));
        for &(a, d) in &self.imu {
            sd[a..a + d].iter().for_each(|&x| push(x));
        }
        for &(a, d) in &self.force_torque {
            sd[a..a + d].iter().for_each(|&x| push(x.asinh()));
        }
    }

    pub fn reward(&self, p: &Physics, task: usize) -> f64 {
        let upright = self.upright_reward(p);
        let linear_half =
            |x: f64, target: f64| tolerance(x, target, f64::INFINITY, target, Sigmoid::Linear, 0.5);
        match TASKS[task] {
            "stand" => upright,
            "walk" => upright * linear_half(self.torso_velocity(p)[0], WALK_SPEED),
            "run" => upright * linear_half(self.torso_velocity(p)[0], RUN_SPEED),
            "jump" => upright * linear_half(self.com_height(p), JUMP_HEIGHT),
            other => unreachable!("quadruped task {other}"),
        }
    }
}
