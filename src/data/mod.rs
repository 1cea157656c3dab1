//! Offline datasets: the native Parquet store, the ExORL import, occluded views and the samplers (collecting
//! new data is `crate::collect`) FB, HILP and FB-M train on. Knows episodes and windows, nothing of networks.
//!
//! Layout (the ExORL convention, environments §8.2): an episode of T transitions is T + 1 rows; row 0 holds the reset
//! observation and physics state with a dummy zero action, row k the action applied at step k and the
//! observation and state it produced.

pub mod coverage;
pub mod exorl;
pub mod npy;
pub mod replay;
pub mod sampler;
pub mod store;
pub mod views;

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::env::{Domain, Dynamics};

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: {msg}")]
    Invalid { path: PathBuf, msg: String },
    /// (`error` rather than `source`: the message already holds the I/O error, so it is not also a source
    /// that `{:#}` would print a second time)
    #[error("{path}: {error}")]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error(transparent)]
    Env(#[from] crate::env::EnvError),
}

impl DataError {
    pub fn invalid(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        DataError::Invalid {
            path: path.into(),
            msg: msg.into(),
        }
    }
    pub fn io(path: impl Into<PathBuf>, error: std::io::Error) -> Self {
        DataError::Io {
            path: path.into(),
            error,
        }
    }
}

/// Where a dataset came from, stored in the file's metadata.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    pub domain: Domain,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub physics_dim: usize,
    /// `random`, `rnd`, or `exorl:<folder>` for an import.
    pub collector: String,
    /// Collection seed, when known.
    pub seed: Option<u64>,
    /// Body-mass and damping multipliers the data was collected under.
    pub dynamics: Dynamics,
    /// MuJoCo version of the simulator that produced the data (`unknown` for imports).
    pub mujoco_version: String,
}

impl DatasetMeta {
    /// The metadata of a `domain` dataset, with the domain's dimensions.
    pub fn new(
        domain: Domain,
        collector: impl Into<String>,
        seed: Option<u64>,
        dynamics: Dynamics,
        mujoco_version: impl Into<String>,
    ) -> Self {
        DatasetMeta {
            domain,
            obs_dim: domain.obs_dim(),
            act_dim: domain.act_dim(),
            physics_dim: domain.state_dim(),
            collector: collector.into(),
            seed,
            dynamics,
            mujoco_version: mujoco_version.into(),
        }
    }
}

/// A dataset in memory: contiguous row-major arrays, one row per stored timestep.
#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    pub meta: DatasetMeta,
    /// `[rows, obs_dim]`, float32.
    pub obs: Vec<f32>,
    /// `[rows, act_dim]`, normalised to [-1, 1]; row 0 of every episode is the dummy zero action.
    pub actions: Vec<f32>,
    /// `[rows, physics_dim]`: `qpos | qvel | act`.
    pub physics: Vec<f64>,
    /// First row of every episode, plus the total row count as a sentinel (`len = episodes + 1`).
    pub episode_starts: Vec<usize>,
}

impl Dataset {
    pub fn new(meta: DatasetMeta) -> Self {
        Dataset {
            meta,
            obs: Vec::new(),
            actions: Vec::new(),
            physics: Vec::new(),
            episode_starts: vec![0],
        }
    }
    pub fn episodes(&self) -> usize {
        self.episode_starts.len() - 1
    }
    pub fn rows(&self) -> usize {
        *self.episode_starts.last().unwrap()
    }
    /// Transitions (rows minus one per episode).
    pub fn transitions(&self) -> usize {
        self.rows() - self.episodes()
    }
    /// Rows of episode `e`: `start..end`.
    pub fn episode(&self, e: usize) -> std::ops::Range<usize> {
        self.episode_starts[e]..self.episode_starts[e + 1]
    }
    /// Number of transitions of episode `e`.
    pub fn episode_len(&self, e: usize) -> usize {
        self.episode(e).len() - 1
    }
    pub fn obs_row(&self, r: usize) -> &[f32] {
        &self.obs[r * self.meta.obs_dim..][..self.meta.obs_dim]
    }
    pub fn action_row(&self, r: usize) -> &[f32] {
        &self.actions[r * self.meta.act_dim..][..self.meta.act_dim]
    }
    pub fn physics_row(&self, r: usize) -> &[f64] {
        &self.physics[r * self.meta.physics_dim..][..self.meta.physics_dim]
    }
    /// Bytes of the three arrays.
    pub fn array_bytes(&self) -> usize {
        self.obs.len() * 4 + self.actions.len() * 4 + self.physics.len() * 8
    }

    /// Appends one episode (`rows = T + 1`), checking shapes.
    pub fn push_episode(&mut self, obs: &[f32], actions: &[f32], physics: &[f64]) {
        let m = &self.meta;
        let rows = obs.len() / m.obs_dim;
        assert!(rows >= 2, "an episode needs at least one transition");
        assert_eq!(obs.len(), rows * m.obs_dim);
        assert_eq!(actions.len(), rows * m.act_dim);
        assert_eq!(physics.len(), rows * m.physics_dim);
        self.obs.extend_from_slice(obs);
        self.actions.extend_from_slice(actions);
        self.physics.extend_from_slice(physics);
        self.episode_starts.push(self.rows() + rows);
    }

    /// Appends every episode of `other` (same domain and dimensions).
    pub fn extend(&mut self, other: &Dataset) {
        assert_eq!(
            (self.meta.domain, self.meta.obs_dim),
            (other.meta.domain, other.meta.obs_dim)
        );
        for e in 0..other.episodes() {
            let r = other.episode(e);
            let m = &other.meta;
            self.push_episode(
                &other.obs[r.start * m.obs_dim..r.end * m.obs_dim],
                &other.actions[r.start * m.act_dim..r.end * m.act_dim],
                &other.physics[r.start * m.physics_dim..r.end * m.physics_dim],
            );
        }
    }

    /// The first `n` episodes (all of them when there are fewer), with the same metadata.
    pub fn head(&self, n: usize) -> Dataset {
        let n = n.min(self.episodes());
        let rows = self.episode_starts[n];
        let m = &self.meta;
        Dataset {
            meta: m.clone(),
            obs: self.obs[..rows * m.obs_dim].to_vec(),
            actions: self.actions[..rows * m.act_dim].to_vec(),
            physics: self.physics[..rows * m.physics_dim].to_vec(),
            episode_starts: self.episode_starts[..=n].to_vec(),
        }
    }

    /// Checks dimensions against the domain and every value for NaN / inf; `path` names the source in errors.
    pub fn validate(&self, path: &std::path::Path) -> Result<(), DataError> {
        let m = &self.meta;
        let d = m.domain;
        if (m.obs_dim, m.act_dim, m.physics_dim) != (d.obs_dim(), d.act_dim(), d.state_dim()) {
            return Err(DataError::invalid(
                path,
                format!(
                    "dimensions obs {} / act {} / physics {} do not match {d} ({} / {} / {})",
                    m.obs_dim,
                    m.act_dim,
                    m.physics_dim,
                    d.obs_dim(),
                    d.act_dim(),
                    d.state_dim()
                ),
            ));
        }
        if self.episodes() == 0 {
            return Err(DataError::invalid(path, "the dataset holds no episodes"));
        }
        let rows = self.rows();
        if self.obs.len() != rows * m.obs_dim
            || self.actions.len() != rows * m.act_dim
            || self.physics.len() != rows * m.physics_dim
        {
            return Err(DataError::invalid(
                path,
                "array lengths disagree with the episode index",
            ));
        }
        let bad = |what: &str, i: usize, dim: usize| {
            let r = i / dim;
            let e = self.episode_starts.partition_point(|&s| s <= r) - 1;
            DataError::invalid(
                path,
                format!(
                    "non-finite {what} value in episode {e}, row {} (column {})",
                    r - self.episode_starts[e],
                    i % dim
                ),
            )
        };
        if let Some(i) = self.obs.iter().position(|x| !x.is_finite()) {
            return Err(bad("observation", i, m.obs_dim));
        }
        if let Some(i) = self.actions.iter().position(|x| !x.is_finite()) {
            return Err(bad("action", i, m.act_dim));
        }
        if let Some(i) = self.physics.iter().position(|x| !x.is_finite()) {
            return Err(bad("physics", i, m.physics_dim));
        }
        Ok(())
    }
}

/// Writes a dataset file atomically (`crate::atomic::write_file`): `write` gets a temporary path.
pub fn write_atomically(
    path: &std::path::Path,
    write: impl FnOnce(&std::path::Path) -> Result<(), DataError>,
) -> Result<(), DataError> {
    crate::atomic::write_file(path, write, |p, e| DataError::io(p, e))
}
