//! A thin owner of one MuJoCo model and its data, with the exact call sequences dm_control uses.
//!
//! This is the only file of the crate that touches MuJoCo's raw FFI for simulation: every slice accessor
//! here is bounds-checked against the model's sizes once, so the domain code above it is safe Rust.

use std::ptr::NonNull;

use mujoco_rs::mujoco_c as ffi;
use mujoco_rs::prelude::{MjModel, MjtObjBase};

use super::EnvError;

/// `mjDSBL_ACTUATION`: the flag dm_control sets around the forward passes of a reset.
const DISABLE_ACTUATION: i32 = ffi::mjtDisableBit::mjDSBL_ACTUATION as i32;

/// One simulator instance: a model (owned, so that dynamics can be scaled per instance) and its data.
pub struct Physics {
    model: MjModel,
    data: NonNull<ffi::mjData>,
    nq: usize,
    nv: usize,
    na: usize,
    nu: usize,
    nbody: usize,
    nsensordata: usize,
}

// SAFETY: `Physics` owns its mjModel and mjData exclusively; MuJoCo keeps no thread-local state for them.
unsafe impl Send for Physics {}

impl Physics {
    /// Takes ownership of a compiled model and allocates its data.
    pub fn new(model: MjModel) -> Result<Self, EnvError> {
        // SAFETY: the model pointer is valid for the lifetime of `model`, which `Physics` keeps.
        let raw = unsafe { ffi::mj_makeData(model.ffi()) };
        let data =
            NonNull::new(raw).ok_or_else(|| EnvError::Model("mj_makeData returned null".into()))?;
        let m = model.ffi();
        Ok(Self {
            nq: m.nq as usize,
            nv: m.nv as usize,
            na: m.na as usize,
            nu: m.nu as usize,
            nbody: m.nbody as usize,
            nsensordata: m.nsensordata as usize,
            model,
            data,
        })
    }

    #[inline]
    fn m(&self) -> &ffi::mjModel {
        self.model.ffi()
    }
    #[inline]
    fn d(&self) -> &ffi::mjData {
        // SAFETY: `data` is valid and uniquely owned by `self`.
        unsafe { self.data.as_ref() }
    }
    #[inline]
    fn d_mut(&mut self) -> &mut ffi::mjData {
        // SAFETY: as above; `&mut self` guarantees exclusivity.
        unsafe { self.data.as_mut() }
    }

    pub fn nq(&self) -> usize {
        self.nq
    }
    pub fn nv(&self) -> usize {
        self.nv
    }
    pub fn na(&self) -> usize {
        self.na
    }
    pub fn nu(&self) -> usize {
        self.nu
    }
    /// Length of the physics state vector `qpos | qvel | act`.
    pub fn state_dim(&self) -> usize {
        self.nq + self.nv + self.na
    }
    /// The physics timestep in seconds.
    pub fn timestep(&self) -> f64 {
        self.m().opt.timestep
    }

    // ----- model queries (ids and constants) -----

    /// The id of a named object, or a clear error naming it.
    pub fn id(&self, kind: MjtObjBase, name: &str) -> Result<usize, EnvError> {
        self.model
            .name_to_id(kind, name)
            .ok_or_else(|| EnvError::Model(format!("the model has no {kind:?} named '{name}'")))
    }
    /// The name of object `id` of `kind` ("" when it has none).
    pub fn name_of(&self, kind: MjtObjBase, id: usize) -> &str {
        self.model.id_to_name(kind, id).unwrap_or("")
    }
    /// Cameras of the model.
    pub fn ncam(&self) -> usize {
        self.m().ncam.max(0) as usize
    }
    /// The raw model, for MuJoCo's visualisation calls (`crate::render`), which only read it.
    pub(crate) fn model_ptr(&self) -> *const ffi::mjModel {
        self.m()
    }
    /// The raw data, for `mjv_updateScene` (`crate::render`), which reads it and writes nothing.
    pub(crate) fn data_ptr(&self) -> *mut ffi::mjData {
        self.data.as_ptr()
    }
    /// `jnt_type` of every joint (mjtJoint as i32).
    pub fn joint_types(&self) -> &[i32] {
        let n = self.m().njnt as usize;
        // SAFETY: jnt_type has njnt entries.
        unsafe { std::slice::from_raw_parts(self.m().jnt_type, n) }
    }
    /// Whether each joint is limited.
    pub fn joint_limited(&self) -> &[bool] {
        let n = self.m().njnt as usize;
        // SAFETY: jnt_limited has njnt entries.
        unsafe { std::slice::from_raw_parts(self.m().jnt_limited, n) }
    }
    /// `(lo, hi)` range of joint `j`.
    pub fn joint_range(&self, j: usize) -> (f64, f64) {
        let n = self.m().njnt as usize;
        assert!(j < n);
        // SAFETY: jnt_range has 2*njnt entries.
        let r = unsafe { std::slice::from_raw_parts(self.m().jnt_range, 2 * n) };
        (r[2 * j], r[2 * j + 1])
    }
    pub fn joint_qpos_adr(&self, j: usize) -> usize {
        let n = self.m().njnt as usize;
        assert!(j < n);
        // SAFETY: jnt_qposadr has njnt entries.
        unsafe { *self.m().jnt_qposadr.add(j) as usize }
    }
    pub fn joint_dof_adr(&self, j: usize) -> usize {
        let n = self.m().njnt as usize;
        assert!(j < n);
        // SAFETY: jnt_dofadr has njnt entries.
        unsafe { *self.m().jnt_dofadr.add(j) as usize }
    }
    /// `actuator_ctrlrange`, `nu × 2`.
    pub fn ctrl_range(&self) -> &[f64] {
        // SAFETY: actuator_ctrlrange has 2*nu entries.
        unsafe { std::slice::from_raw_parts(self.m().actuator_ctrlrange, 2 * self.nu) }
    }
    /// `(type, adr, dim)` of every sensor, in definition order.
    pub fn sensors(&self) -> Vec<(i32, usize, usize)> {
        let n = self.m().nsensor as usize;
        // SAFETY: the three arrays have nsensor entries.
        unsafe {
            let t = std::slice::from_raw_parts(self.m().sensor_type, n);
            let a = std::slice::from_raw_parts(self.m().sensor_adr, n);
            let d = std::slice::from_raw_parts(self.m().sensor_dim, n);
            (0..n)
                .map(|i| (t[i], a[i] as usize, d[i] as usize))
                .collect()
        }
    }
    /// `(adr, dim)` of a named sensor.
    pub fn sensor(&self, name: &str) -> Result<(usize, usize), EnvError> {
        let id = self.id(MjtObjBase::mjOBJ_SENSOR, name)?;
        let (_, adr, dim) = self.sensors()[id];
        Ok((adr, dim))
    }
    /// `body_mass`, one per body (world included).
    pub fn body_mass(&self) -> &[f64] {
        // SAFETY: body_mass has nbody entries.
        unsafe { std::slice::from_raw_parts(self.m().body_mass, self.nbody) }
    }
    /// `body_subtreemass`, one per body.
    pub fn body_subtreemass(&self) -> &[f64] {
        // SAFETY: body_subtreemass has nbody entries.
        unsafe { std::slice::from_raw_parts(self.m().body_subtreemass, self.nbody) }
    }
    /// `dof_damping`, one per degree of freedom.
    pub fn dof_damping(&self) -> &[f64] {
        // SAFETY: dof_damping has nv entries.
        unsafe { std::slice::from_raw_parts(self.m().dof_damping, self.nv) }
    }

    /// Multiplies every body mass by `mass` and every dof damping by `damping` (environments §10). With `set_const`,
    /// `mj_setConst` then recomputes the derived constants (subtree masses, invweight0, ...); without it the
    /// published behaviour (stale constants) is reproduced.
    pub fn scale_dynamics(&mut self, mass: f64, damping: f64, set_const: bool) {
        let (nbody, nv) = (self.nbody, self.nv);
        // SAFETY: we hold the only reference to the model; sizes as in the accessors above.
        unsafe {
            let m = self.model.ffi_mut();
            for x in std::slice::from_raw_parts_mut(m.body_mass, nbody) {
                *x *= mass;
            }
            for x in std::slice::from_raw_parts_mut(m.dof_damping, nv) {
                *x *= damping;
            }
            if set_const {
                ffi::mj_setConst(m, self.data.as_ptr());
            }
        }
    }

    // ----- data access -----

    pub fn qpos(&self) -> &[f64] {
        // SAFETY: qpos has nq entries.
        unsafe { std::slice::from_raw_parts(self.d().qpos, self.nq) }
    }
    pub fn qpos_mut(&mut self) -> &mut [f64] {
        let n = self.nq;
        // SAFETY: as above.
        unsafe { std::slice::from_raw_parts_mut(self.d_mut().qpos, n) }
    }
    pub fn qvel(&self) -> &[f64] {
        // SAFETY: qvel has nv entries.
        unsafe { std::slice::from_raw_parts(self.d().qvel, self.nv) }
    }
    pub fn qvel_mut(&mut self) -> &mut [f64] {
        let n = self.nv;
        // SAFETY: as above.
        unsafe { std::slice::from_raw_parts_mut(self.d_mut().qvel, n) }
    }
    pub fn act(&self) -> &[f64] {
        // SAFETY: act has na entries (a dangling-but-unused pointer when na = 0 is never dereferenced).
        if self.na == 0 {
            return &[];
        }
        unsafe { std::slice::from_raw_parts(self.d().act, self.na) }
    }
    pub fn act_mut(&mut self) -> &mut [f64] {
        let n = self.na;
        if n == 0 {
            return &mut [];
        }
        // SAFETY: act has na entries.
        unsafe { std::slice::from_raw_parts_mut(self.d_mut().act, n) }
    }
    pub fn ctrl_mut(&mut self) -> &mut [f64] {
        let n = self.nu;
        // SAFETY: ctrl has nu entries.
        unsafe { std::slice::from_raw_parts_mut(self.d_mut().ctrl, n) }
    }
    pub fn sensordata(&self) -> &[f64] {
        // SAFETY: sensordata has nsensordata entries.
        unsafe { std::slice::from_raw_parts(self.d().sensordata, self.nsensordata) }
    }
    /// World position of body `b`.
    pub fn xpos(&self, b: usize) -> [f64; 3] {
        assert!(b < self.nbody);
        // SAFETY: xpos has 3*nbody entries.
        let p = unsafe { std::slice::from_raw_parts(self.d().xpos.add(3 * b), 3) };
        [p[0], p[1], p[2]]
    }
    /// Row-major orientation matrix of body `b`.
    pub fn xmat(&self, b: usize) -> &[f64] {
        assert!(b < self.nbody);
        // SAFETY: xmat has 9*nbody entries.
        unsafe { std::slice::from_raw_parts(self.d().xmat.add(9 * b), 9) }
    }
    /// Angular momentum of the subtree rooted at body `b`, about its centre of mass, in the world frame.
    pub fn subtree_angmom(&self, b: usize) -> [f64; 3] {
        assert!(b < self.nbody);
        // SAFETY: subtree_angmom has 3*nbody entries.
        let p = unsafe { std::slice::from_raw_parts(self.d().subtree_angmom.add(3 * b), 3) };
        [p[0], p[1], p[2]]
    }
    /// Number of active contacts.
    pub fn ncon(&self) -> usize {
        self.d().ncon as usize
    }
    pub fn time(&self) -> f64 {
        self.d().time
    }
    pub fn set_time(&mut self, t: f64) {
        self.d_mut().time = t;
    }
    /// Total number of MuJoCo warnings raised on this data so far (dm_control raises PhysicsError on any).
    pub fn warning_count(&self) -> u64 {
        self.d()
            .warning
            .iter()
            .map(|w| w.number.max(0) as u64)
            .sum()
    }

    /// The physics state `qpos | qvel | act`, as dm_control's `physics.get_state()`.
    pub fn state(&self) -> Vec<f64> {
        let mut s = Vec::with_capacity(self.state_dim());
        self.write_state(&mut s);
        s
    }
    /// Appends the physics state to `out`.
    pub fn write_state(&self, out: &mut Vec<f64>) {
        out.extend_from_slice(self.qpos());
        out.extend_from_slice(self.qvel());
        out.extend_from_slice(self.act());
    }

    // ----- simulation calls -----

    pub fn reset_data(&mut self) {
        // SAFETY: valid model and data.
        unsafe { ffi::mj_resetData(self.m(), self.data.as_ptr()) }
    }
    /// `mj_forward` with actuation disabled, as dm_control's reset context does.
    pub fn forward_without_actuation(&mut self) {
        // SAFETY: we hold the only reference to the model; the flag is restored before returning.
        unsafe {
            let m = self.model.ffi_mut();
            let saved = m.opt.disableflags;
            m.opt.disableflags = saved | DISABLE_ACTUATION;
            ffi::mj_forward(m, self.data.as_ptr());
            m.opt.disableflags = saved;
        }
    }
    pub fn step1(&mut self) {
        // SAFETY: valid model and data.
        unsafe { ffi::mj_step1(self.m(), self.data.as_ptr()) }
    }
    pub fn step2(&mut self) {
        // SAFETY: valid model and data.
        unsafe { ffi::mj_step2(self.m(), self.data.as_ptr()) }
    }
    /// `n` plain `mj_step` calls.
    pub fn mj_step(&mut self, n: usize) {
        for _ in 0..n {
            // SAFETY: valid model and data.
            unsafe { ffi::mj_step(self.m(), self.data.as_ptr()) }
        }
    }
    /// dm_control's legacy `physics.step(n)`: `mj_step2`, `mj_step × (n-1)`, `mj_step1`, so that position- and
    /// velocity-stage quantities describe the new state (environments §1.3).
    pub fn legacy_step(&mut self, n: usize) {
        assert!(n >= 1);
        self.step2();
        self.mj_step(n - 1);
        self.step1();
    }

    /// Imposes a stored state with the relabelling semantics of environments §7 (dm_control's `reset_context` around
    /// `set_state`): reset, forward, write `qpos | qvel | act`, forward, all with actuation disabled.
    pub fn set_state_reset_context(&mut self, state: &[f64]) -> Result<(), EnvError> {
        if state.len() != self.state_dim() {
            return Err(EnvError::StateLength {
                expected: self.state_dim(),
                got: state.len(),
            });
        }
        if let Some(i) = state.iter().position(|x| !x.is_finite()) {
            return Err(EnvError::NonFinite(format!(
                "physics state entry {i} is {}",
                state[i]
            )));
        }
        let (nq, nv) = (self.nq, self.nv);
        self.reset_data();
        self.forward_without_actuation();
        self.qpos_mut().copy_from_slice(&state[..nq]);
        self.qvel_mut().copy_from_slice(&state[nq..nq + nv]);
        self.act_mut().copy_from_slice(&state[nq + nv..]);
        self.forward_without_actuation();
        Ok(())
    }
}

impl Drop for Physics {
    fn drop(&mut self) {
        // SAFETY: `data` was made by mj_makeData and is freed once; the model is dropped after this.
        unsafe { ffi::mj_deleteData(self.data.as_ptr()) }
    }
}

/// Routes MuJoCo's messages to stderr instead of stdout and `MUJOCO_LOG.TXT`, once per process, before the first
/// model is loaded. The known deprecation warning for cheetah.xml's `settotalmass` (environments §5.1) is dropped.
pub(crate) fn install_log_handler() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    fn handler(msg: &mujoco_rs::prelude::MjLogMessage) {
        let subject = msg.subject();
        if (msg.level() as i32) < (ffi::mjtLogLevel::mjLOG_WARNING as i32)
            || subject.contains("'settotalmass' is deprecated")
        {
            return;
        }
        eprintln!(
            "mujoco {:?}: {subject}{}",
            msg.level(),
            msg.body().map(|b| format!("\n{b}")).unwrap_or_default()
        );
    }
    // SAFETY: `Once` runs this before any model of this crate is loaded; the handler is thread-safe.
    ONCE.call_once(|| unsafe { mujoco_rs::prelude::set_log_handler(handler) });
}

/// The MuJoCo version string of the linked library (e.g. "3.17.0").
pub fn mujoco_version() -> String {
    // SAFETY: mj_versionString returns a static NUL-terminated string.
    unsafe {
        std::ffi::CStr::from_ptr(ffi::mj_versionString())
            .to_string_lossy()
            .into_owned()
    }
}
