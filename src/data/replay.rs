//! Does a dataset follow the dynamics its footer names? Every stored transition is replayed in the
//! simulator: the physics state of row k − 1 is imposed (with the relabelling semantics, environments §7),
//! row k's action (ExORL's layout: the action that led to row k) is applied for one control step, and the
//! state reached is compared with row k's stored state. Data collected at the dynamics it claims reproduces to
//! the constraint solver's tolerance (its warm start is the one difference from the collection's run); data
//! from other masses or damping does not, by orders of magnitude, since one control step already moves the
//! velocities by the changed accelerations. `fbm dataset replay` prints it for the footer's dynamics and any
//! other asked for.

use rayon::prelude::*;
use serde::Serialize;

use super::{DataError, Dataset};
use crate::env::{Dynamics, Simulator};

/// A transition whose scaled state error (see [`transition_error`]) is at most this replays.
pub const TOLERANCE: f64 = 1e-6;

/// The replay of a dataset's transitions at one dynamics setting.
#[derive(Clone, Debug, Serialize)]
pub struct ReplayStats {
    pub dynamics: Dynamics,
    /// Transitions replayed (every step of the episodes read; resets are not transitions).
    pub transitions: usize,
    /// Of which the state reached is within [`TOLERANCE`] of the stored one.
    pub within: usize,
    /// The largest and the median scaled state error over the transitions, and its 99th percentile.
    pub max_error: f64,
    pub median_error: f64,
    pub p99_error: f64,
    /// The largest |observation − stored observation| (float32 observations of the state reached).
    pub max_obs_error: f64,
}

impl ReplayStats {
    /// The fraction of transitions that replay.
    pub fn fraction_within(&self) -> f64 {
        if self.transitions == 0 {
            return 0.0;
        }
        self.within as f64 / self.transitions as f64
    }
    /// Whether the dataset follows these dynamics: every transition but at most one in a thousand replays.
    pub fn reproduces(&self) -> bool {
        self.transitions > 0 && self.fraction_within() >= 0.999
    }
}

/// The scaled error of a reached state against the stored one: `max_i |x̂_i − x_i| / max(1, |x_i|)` over
/// `qpos | qvel | act` (absolute for small entries, relative for large velocities).
pub fn transition_error(reached: &[f64], stored: &[f64]) -> f64 {
    reached
        .iter()
        .zip(stored)
        .map(|(a, b)| (a - b).abs() / b.abs().max(1.0))
        .fold(0.0, f64::max)
}

/// Replays every transition of the first `episodes` episodes (all of them if it holds fewer) at `dynamics`,
/// one simulator per chunk of episodes, in parallel; `on_episode` is called after each episode (a progress bar).
pub fn replay(
    ds: &Dataset,
    dynamics: Dynamics,
    episodes: usize,
    on_episode: &(dyn Fn() + Sync),
) -> Result<ReplayStats, DataError> {
    let n = episodes.min(ds.episodes());
    let eps: Vec<usize> = (0..n).collect();
    let chunk = n.div_ceil(rayon::current_num_threads()).max(1);
    let parts: Vec<(Vec<f64>, f64)> = eps
        .par_chunks(chunk)
        .map(|es| -> Result<(Vec<f64>, f64), DataError> {
            let mut sim = Simulator::new(ds.meta.domain, dynamics)?;
            let mut errors = Vec::new();
            let mut obs_err = 0.0f64;
            let mut obs = vec![0.0f32; ds.meta.obs_dim];
            for &e in es {
                let rows = ds.episode(e);
                for k in rows.start + 1..rows.end {
                    sim.set_state(ds.physics_row(k - 1))?;
                    sim.step(ds.action_row(k))?;
                    errors.push(transition_error(&sim.state(), ds.physics_row(k)));
                    sim.observe(&mut obs);
                    for (a, b) in obs.iter().zip(ds.obs_row(k)) {
                        obs_err = obs_err.max((a - b).abs() as f64);
                    }
                }
                on_episode();
            }
            Ok((errors, obs_err))
        })
        .collect::<Result<_, _>>()?;
    let max_obs_error = parts.iter().map(|p| p.1).fold(0.0, f64::max);
    let mut errors: Vec<f64> = parts.into_iter().flat_map(|p| p.0).collect();
    let within = errors.iter().filter(|&&x| x <= TOLERANCE).count();
    errors.sort_by(f64::total_cmp);
    let at = |q: f64| -> f64 {
        if errors.is_empty() {
            return 0.0;
        }
        errors[((errors.len() - 1) as f64 * q).round() as usize]
    };
    Ok(ReplayStats {
        dynamics,
        transitions: errors.len(),
        within,
        max_error: errors.last().copied().unwrap_or(0.0),
        median_error: at(0.5),
        p99_error: at(0.99),
        max_obs_error,
    })
}
