//! Collecting reward-free datasets in the simulator (`fbm collect`): [`random`], uniform random actions,
//! and [`rnd`], URLB's RND on DDPG with checkpoints and resume. Both write the native dataset store
//! (`data::store`); [`Collector`] names which one a config or the CLI asks for.

use serde::{Deserialize, Serialize};

pub mod random;
pub mod rnd;

pub use random::StateLog;

/// The behaviour policy that collects the data.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Collector {
    /// Uniform random actions in [-1, 1].
    Random,
    /// RND on DDPG (URLB defaults, environments §9): arrives with the agents, which it needs.
    Rnd,
}

impl std::str::FromStr for Collector {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "random" => Ok(Collector::Random),
            "rnd" => Ok(Collector::Rnd),
            _ => Err(format!("unknown collector '{s}': expected random or rnd")),
        }
    }
}

impl Collector {
    pub fn name(self) -> &'static str {
        match self {
            Collector::Random => "random",
            Collector::Rnd => "rnd",
        }
    }
}
