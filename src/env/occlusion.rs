//! Partial observability: wrappers that corrupt what the agent sees, composable with any task.
//!
//! `noisy` adds i.i.d. Gaussian noise (σ is the standard deviation) to every observation entry; `flickering`
//! replaces the whole observation by zeros with probability p; `sensors` (the reference code's other
//! observation model, algorithms §6) zeroes each entry independently with probability p; `occluded` (the
//! reference's fourth, environments §6) removes the velocities: walker keeps its orientations and height, cheetah its
//! positions, quadruped its egocentric state, torso upright and force/torque ([`Domain::velocities`]). Each
//! draws from its own seeded stream, so the physics and the reset stream are untouched by the occlusion.
//!
//! `occluded` zeroes the removed entries rather than shortening the vector, so that datasets, views and
//! networks keep one layout per domain. For these networks that is the same model as removing them: a
//! constant-zero input adds nothing to the first linear's output and its weights get no gradient, and
//! every first layer is followed by a LayerNorm, so the fan-in's effect on the initial scale cancels.

use std::fmt;
use std::str::FromStr;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::{Domain, EnvError, Environment, Simulator, StepInfo};

/// Default noise standard deviation of the paper's noisy setting.
pub const DEFAULT_NOISE_STD: f64 = 0.2;
/// Default drop probability of the paper's flickering setting.
pub const DEFAULT_FLICKER_PROB: f64 = 0.2;
/// Default per-entry drop probability of the reference's sensors setting.
pub const DEFAULT_SENSOR_PROB: f64 = 0.2;

/// How observations are corrupted.
/// Written as a string in configs and JSON: `none`, `noisy:0.2`, `flickering:0.2`, `sensors:0.2`, `occluded`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(try_from = "String", into = "String")]
pub enum Occlusion {
    /// The true observation.
    #[default]
    None,
    /// `o + std · ε`, ε ~ N(0, I).
    Noisy { std: f64 },
    /// `0` with probability `p`, else `o`.
    Flickering { p: f64 },
    /// Each entry `0` with probability `p` (independently), else its value.
    Sensors { p: f64 },
    /// The domain's velocity entries `0`, the others exact (`occluded`; no randomness).
    Velocities,
}

impl Occlusion {
    /// Corrupts one observation of `domain` in place.
    pub fn apply(&self, obs: &mut [f32], domain: Domain, rng: &mut StdRng) {
        match *self {
            Occlusion::None => {}
            Occlusion::Velocities => {
                for r in domain.velocities() {
                    obs[r.clone()].fill(0.0);
                }
            }
            Occlusion::Noisy { std } => {
                for x in obs.iter_mut() {
                    let e: f64 = rng.sample(StandardNormal);
                    *x += (std * e) as f32;
                }
            }
            Occlusion::Flickering { p } => {
                if rng.random::<f64>() < p {
                    obs.fill(0.0);
                }
            }
            Occlusion::Sensors { p } => {
                for x in obs.iter_mut() {
                    if rng.random::<f64>() < p {
                        *x = 0.0;
                    }
                }
            }
        }
    }
    pub fn name(&self) -> &'static str {
        match self {
            Occlusion::None => "none",
            Occlusion::Noisy { .. } => "noisy",
            Occlusion::Flickering { .. } => "flickering",
            Occlusion::Sensors { .. } => "sensors",
            Occlusion::Velocities => "occluded",
        }
    }
}

impl fmt::Display for Occlusion {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Occlusion::None => f.write_str("none"),
            Occlusion::Noisy { std } => write!(f, "noisy:{std}"),
            Occlusion::Flickering { p } => write!(f, "flickering:{p}"),
            Occlusion::Sensors { p } => write!(f, "sensors:{p}"),
            Occlusion::Velocities => f.write_str("occluded"),
        }
    }
}

impl TryFrom<String> for Occlusion {
    type Error = String;
    fn try_from(s: String) -> Result<Self, String> {
        s.parse()
    }
}

impl From<Occlusion> for String {
    fn from(o: Occlusion) -> String {
        o.to_string()
    }
}

impl FromStr for Occlusion {
    type Err = String;
    /// `none`, `noisy`, `noisy:0.1`, `flickering`, `flickering:0.5`, `sensors`, `sensors:0.1`.
    fn from_str(s: &str) -> Result<Self, String> {
        let (kind, arg) = match s.split_once(':') {
            Some((k, a)) => (k, Some(a)),
            None => (s, None),
        };
        let num = |default: f64| -> Result<f64, String> {
            arg.map_or(Ok(default), |a| {
                a.parse::<f64>()
                    .map_err(|_| format!("bad number '{a}' in occlusion '{s}'"))
            })
        };
        let o = match kind {
            "none" if arg.is_none() => Occlusion::None,
            "noisy" => Occlusion::Noisy {
                std: num(DEFAULT_NOISE_STD)?,
            },
            "flickering" => Occlusion::Flickering {
                p: num(DEFAULT_FLICKER_PROB)?,
            },
            "sensors" => Occlusion::Sensors {
                p: num(DEFAULT_SENSOR_PROB)?,
            },
            "occluded" if arg.is_none() => Occlusion::Velocities,
            "occluded" => {
                return Err(format!(
                    "occluded takes no parameter: write 'occluded', not '{s}'"
                ));
            }
            _ => {
                return Err(format!(
                    "unknown occlusion '{s}': expected none, noisy[:std], flickering[:p], sensors[:p] or occluded"
                ));
            }
        };
        match o {
            Occlusion::Noisy { std } if !(std >= 0.0 && std.is_finite()) => {
                Err(format!("noise std must be ≥ 0, got {std}"))
            }
            Occlusion::Flickering { p } if !(0.0..=1.0).contains(&p) => {
                Err(format!("flicker probability must be in [0, 1], got {p}"))
            }
            Occlusion::Sensors { p } if !(0.0..=1.0).contains(&p) => Err(format!(
                "sensor drop probability must be in [0, 1], got {p}"
            )),
            _ => Ok(o),
        }
    }
}

/// Any environment seen through an occlusion.
pub struct Occluded<E> {
    inner: E,
    occlusion: Occlusion,
    rng: StdRng,
}

impl<E: Environment> Occluded<E> {
    pub fn new(inner: E, occlusion: Occlusion, seed: u64) -> Self {
        Occluded {
            inner,
            occlusion,
            rng: StdRng::seed_from_u64(seed),
        }
    }
    pub fn inner(&self) -> &E {
        &self.inner
    }
    pub fn occlusion(&self) -> Occlusion {
        self.occlusion
    }
}

impl<E: Environment> Environment for Occluded<E> {
    fn obs_dim(&self) -> usize {
        self.inner.obs_dim()
    }
    fn act_dim(&self) -> usize {
        self.inner.act_dim()
    }
    fn reset(&mut self, obs: &mut [f32]) -> Result<(), EnvError> {
        self.inner.reset(obs)?;
        let domain = self.inner.simulator().domain();
        self.occlusion.apply(obs, domain, &mut self.rng);
        Ok(())
    }
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepInfo, EnvError> {
        let info = self.inner.step(action, obs)?;
        let domain = self.inner.simulator().domain();
        self.occlusion.apply(obs, domain, &mut self.rng);
        Ok(info)
    }
    fn simulator(&self) -> &Simulator {
        self.inner.simulator()
    }
}
