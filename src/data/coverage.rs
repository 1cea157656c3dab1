//! How much of the state space a dataset covers, from its stored physics states: the number of occupied cells
//! of a coarse grid over a few key dimensions (height, orientation, the main joint angles) and each key
//! dimension's quantile ranges. The grid's bounds are fixed per domain (joint ranges from the models), so
//! figures of two datasets of one domain compare directly.

use std::collections::HashSet;
use std::f64::consts::PI;

use serde::Serialize;

use super::Dataset;
use crate::env::Domain;

/// Bins per key dimension.
pub const BINS: usize = 10;

/// How a key dimension is read from a physics row `qpos | qvel | act`.
#[derive(Clone, Copy, Debug)]
enum Read {
    /// `state[i]`.
    At(usize),
    /// `state[i]` wrapped to (-π, π] (an unlimited hinge).
    Angle(usize),
    /// The z component of the body's z axis, `1 - 2 (qx² + qy²)`, from the quaternion at `state[i..i+4]`.
    Upright(usize),
}

/// One grid dimension: its name, how to read it and its bounds (values outside fall into the edge bins).
#[derive(Clone, Copy, Debug)]
pub struct KeyDim {
    pub name: &'static str,
    read: Read,
    pub lo: f64,
    pub hi: f64,
}

const fn deg(d: f64) -> f64 {
    d * PI / 180.0
}

const WALKER: [KeyDim; 6] = [
    // qpos: rootz, rootx, rooty, right_hip, right_knee, right_ankle, left_hip, left_knee, left_ankle
    KeyDim {
        name: "rootz (m, torso height - 1.3)",
        read: Read::At(0),
        lo: -1.3,
        hi: 0.3,
    },
    KeyDim {
        name: "rooty (rad, torso pitch)",
        read: Read::Angle(2),
        lo: -PI,
        hi: PI,
    },
    KeyDim {
        name: "right_hip (rad)",
        read: Read::At(3),
        lo: deg(-20.0),
        hi: deg(100.0),
    },
    KeyDim {
        name: "right_knee (rad)",
        read: Read::At(4),
        lo: deg(-150.0),
        hi: 0.0,
    },
    KeyDim {
        name: "left_hip (rad)",
        read: Read::At(6),
        lo: deg(-20.0),
        hi: deg(100.0),
    },
    KeyDim {
        name: "left_knee (rad)",
        read: Read::At(7),
        lo: deg(-150.0),
        hi: 0.0,
    },
];

const CHEETAH: [KeyDim; 6] = [
    // qpos: rootx, rootz, rooty, bthigh, bshin, bfoot, fthigh, fshin, ffoot
    KeyDim {
        name: "rootz (m, torso height - 0.7)",
        read: Read::At(1),
        lo: -0.7,
        hi: 0.7,
    },
    KeyDim {
        name: "rooty (rad, torso pitch)",
        read: Read::Angle(2),
        lo: -PI,
        hi: PI,
    },
    KeyDim {
        name: "bthigh (rad)",
        read: Read::At(3),
        lo: deg(-30.0),
        hi: deg(60.0),
    },
    KeyDim {
        name: "bshin (rad)",
        read: Read::At(4),
        lo: deg(-50.0),
        hi: deg(50.0),
    },
    KeyDim {
        name: "fthigh (rad)",
        read: Read::At(6),
        lo: deg(-57.0),
        hi: deg(0.4),
    },
    KeyDim {
        name: "fshin (rad)",
        read: Read::At(7),
        lo: deg(-70.0),
        hi: deg(50.0),
    },
];

const QUADRUPED: [KeyDim; 4] = [
    // qpos: the free joint x, y, z, qw, qx, qy, qz, then the hinges; qvel starts at 23
    KeyDim {
        name: "torso height (m)",
        read: Read::At(2),
        lo: 0.0,
        hi: 1.5,
    },
    KeyDim {
        name: "upright (cos of the tilt)",
        read: Read::Upright(3),
        lo: -1.0,
        hi: 1.0,
    },
    KeyDim {
        name: "torso x velocity (m/s)",
        read: Read::At(23),
        lo: -3.0,
        hi: 3.0,
    },
    KeyDim {
        name: "torso y velocity (m/s)",
        read: Read::At(24),
        lo: -3.0,
        hi: 3.0,
    },
];

/// The grid's dimensions for a domain.
pub fn key_dims(domain: Domain) -> &'static [KeyDim] {
    match domain {
        Domain::Walker => &WALKER,
        Domain::Cheetah => &CHEETAH,
        Domain::Quadruped => &QUADRUPED,
    }
}

impl KeyDim {
    fn value(&self, state: &[f64]) -> f64 {
        match self.read {
            Read::At(i) => state[i],
            Read::Angle(i) => {
                let a = state[i].rem_euclid(2.0 * PI);
                if a > PI { a - 2.0 * PI } else { a }
            }
            Read::Upright(i) => 1.0 - 2.0 * (state[i + 1].powi(2) + state[i + 2].powi(2)),
        }
    }

    fn bin(&self, v: f64) -> usize {
        let u = (v - self.lo) / (self.hi - self.lo);
        ((u * BINS as f64).floor().max(0.0) as usize).min(BINS - 1)
    }
}

/// Occupied cells, accumulated state by state (the collectors' live figure; [`coverage`] adds the quantiles).
#[derive(Clone, Debug)]
pub struct Coverage {
    dims: &'static [KeyDim],
    cells: HashSet<u64>,
}

impl Coverage {
    pub fn new(domain: Domain) -> Self {
        Coverage {
            dims: key_dims(domain),
            cells: HashSet::new(),
        }
    }

    /// One physics state `qpos | qvel | act`.
    pub fn add(&mut self, state: &[f64]) {
        let cell = self.dims.iter().fold(0u64, |cell, d| {
            cell * BINS as u64 + d.bin(d.value(state)) as u64
        });
        self.cells.insert(cell);
    }

    /// Every state of a dataset.
    pub fn add_dataset(&mut self, ds: &Dataset) {
        for r in 0..ds.rows() {
            self.add(ds.physics_row(r));
        }
    }

    pub fn occupied(&self) -> usize {
        self.cells.len()
    }
}

/// The `p` quantile of sorted `v` by nearest rank (NaN when empty).
fn nearest_rank(v: &[f32], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v[((p * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)] as f64
}

/// One key dimension's quantiles and occupied bins over `states` (sorted in place).
fn dim_coverage(d: &KeyDim, mut v: Vec<f32>) -> DimCoverage {
    v.sort_by(|a, b| a.total_cmp(b));
    let q = |p: f64| nearest_rank(&v, p);
    let mut bins: Vec<usize> = v.iter().map(|x| d.bin(*x as f64)).collect();
    bins.dedup();
    DimCoverage {
        name: d.name,
        lo: d.lo,
        hi: d.hi,
        bins_occupied: bins.len(),
        q01: q(0.01),
        q05: q(0.05),
        q50: q(0.5),
        q95: q(0.95),
        q99: q(0.99),
    }
}

/// One key dimension's figures.
#[derive(Clone, Debug, Serialize)]
pub struct DimCoverage {
    pub name: &'static str,
    /// The grid's bounds.
    pub lo: f64,
    pub hi: f64,
    /// Of the dimension's `BINS` bins, how many hold a state.
    pub bins_occupied: usize,
    pub q01: f64,
    pub q05: f64,
    pub q50: f64,
    pub q95: f64,
    pub q99: f64,
}

impl DimCoverage {
    /// The 1–99% quantile range.
    pub fn range_98(&self) -> f64 {
        self.q99 - self.q01
    }
    /// The 5–95% quantile range.
    pub fn range_90(&self) -> f64 {
        self.q95 - self.q05
    }
}

/// A dataset's coverage.
#[derive(Clone, Debug, Serialize)]
pub struct CoverageReport {
    pub states: usize,
    pub bins: usize,
    /// `bins ^ dims`.
    pub cells: usize,
    pub occupied: usize,
    pub dims: Vec<DimCoverage>,
}

/// The coverage of every stored state of `ds`.
pub fn coverage(ds: &Dataset) -> CoverageReport {
    let mut c = Coverage::new(ds.meta.domain);
    c.add_dataset(ds);
    let dims = c
        .dims
        .iter()
        .map(|d| {
            let values = (0..ds.rows())
                .map(|r| d.value(ds.physics_row(r)) as f32)
                .collect();
            dim_coverage(d, values)
        })
        .collect();
    CoverageReport {
        states: ds.rows(),
        bins: BINS,
        cells: BINS.pow(c.dims.len() as u32),
        occupied: c.occupied(),
        dims,
    }
}

/// One task's reward over a dataset's states: how much of the task's signal the data holds.
#[derive(Clone, Debug, Serialize)]
pub struct TaskRewards {
    pub task: String,
    /// Mean over every row (every stored state).
    pub mean: f64,
    /// Fraction of rows whose reward is above 0.5.
    pub above_half: f64,
    pub p99: f64,
    pub max: f64,
}

/// Every task of the dataset's domain, relabelled at every row from its physics state under the dataset's
/// own dynamics (`fbm dataset info --rewards`).
pub fn task_rewards(ds: &Dataset) -> Result<Vec<TaskRewards>, super::DataError> {
    let rows: Vec<usize> = (0..ds.rows()).collect();
    let per_row = super::sampler::relabel_rows_every_task(ds, ds.meta.dynamics, &rows)?;
    let n = per_row.len().max(1) as f64;
    Ok(ds
        .meta
        .domain
        .tasks()
        .map(|task| {
            let mut r: Vec<f32> = per_row.iter().map(|all| all[task.index]).collect();
            let mean = r.iter().map(|&x| x as f64).sum::<f64>() / n;
            let above_half = r.iter().filter(|&&x| x > 0.5).count() as f64 / n;
            r.sort_by(f32::total_cmp);
            TaskRewards {
                task: task.to_string(),
                mean,
                above_half,
                p99: nearest_rank(&r, 0.99),
                max: nearest_rank(&r, 1.0),
            }
        })
        .collect())
}
