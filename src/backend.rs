//! The one place that names Burn backends. Code elsewhere is generic over `B: AutodiffBackend` and runs
//! through [`dispatch`], which picks the backend chosen on the command line among those compiled in (cargo
//! features `ndarray`, `flex`, `wgpu`, `cuda`).
//!
//! A backend is where tensors live; an engine ([`Engine`]) is what computes an agent's training step: Burn's
//! autodiff on that backend, or the hand-written CPU layers of `nn::fused`. Users set both with one knob,
//! [`Compute`] (`--backend fused|ndarray|flex|wgpu|cuda`): `fused` is the fused engine with ndarray serving
//! evaluation and checkpoints.

use std::fmt;
use std::str::FromStr;

use burn::tensor::backend::AutodiffBackend;
use serde::{Deserialize, Serialize};

pub use crate::agents::Engine;

/// A Burn backend.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum BackendKind {
    /// burn-ndarray on the CPU (what CI uses).
    #[default]
    Ndarray,
    /// burn-flex, the faster pure-Rust CPU backend.
    Flex,
    /// burn-wgpu on the default GPU adapter (Vulkan; Mesa's llvmpipe on a CPU-only machine).
    Wgpu,
    /// burn-cuda on the first NVIDIA GPU (CubeCL; the driver is loaded at run time).
    Cuda,
}

impl BackendKind {
    pub fn name(self) -> &'static str {
        match self {
            BackendKind::Ndarray => "ndarray",
            BackendKind::Flex => "flex",
            BackendKind::Wgpu => "wgpu",
            BackendKind::Cuda => "cuda",
        }
    }
    /// Whether this build has the backend (its cargo feature).
    pub fn compiled(self) -> bool {
        match self {
            BackendKind::Ndarray => cfg!(feature = "ndarray"),
            BackendKind::Flex => cfg!(feature = "flex"),
            BackendKind::Wgpu => cfg!(feature = "wgpu"),
            BackendKind::Cuda => cfg!(feature = "cuda"),
        }
    }
    /// What this build runs the backend with, for benchmark reports: the Burn type (a `Fusion<…>` wrapper
    /// means kernel fusion is on), and whether autotune is compiled in (fbm's `wgpu` and `cuda` features turn
    /// on Burn's `fusion` and `autotune`).
    pub fn settings(self) -> serde_json::Value {
        let gpu = matches!(self, BackendKind::Wgpu | BackendKind::Cuda);
        let burn_type = match self {
            #[cfg(feature = "ndarray")]
            BackendKind::Ndarray => std::any::type_name::<burn::backend::NdArray>(),
            #[cfg(feature = "flex")]
            BackendKind::Flex => std::any::type_name::<burn::backend::Flex>(),
            #[cfg(feature = "wgpu")]
            BackendKind::Wgpu => std::any::type_name::<burn::backend::Wgpu>(),
            #[cfg(feature = "cuda")]
            BackendKind::Cuda => std::any::type_name::<burn::backend::Cuda>(),
            #[allow(unreachable_patterns)]
            _ => "not compiled",
        };
        serde_json::json!({
            "burn_type": burn_type,
            "fusion": burn_type.contains("Fusion<"),
            "autotune": gpu && self.compiled(),
        })
    }
}

/// The user's `--backend` / `run.backend`: an engine and the Burn backend beside it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct Compute {
    pub engine: Engine,
    pub backend: BackendKind,
}

impl Default for Compute {
    fn default() -> Self {
        Compute::burn(BackendKind::Ndarray)
    }
}

impl Compute {
    pub const FUSED: Compute = Compute {
        engine: Engine::Fused,
        backend: BackendKind::Ndarray,
    };
    pub fn burn(backend: BackendKind) -> Self {
        Compute {
            engine: Engine::Burn,
            backend,
        }
    }
    /// Every choice, in the order benchmarks list them.
    pub const ALL: [Compute; 5] = [
        Compute::FUSED,
        Compute {
            engine: Engine::Burn,
            backend: BackendKind::Ndarray,
        },
        Compute {
            engine: Engine::Burn,
            backend: BackendKind::Flex,
        },
        Compute {
            engine: Engine::Burn,
            backend: BackendKind::Wgpu,
        },
        Compute {
            engine: Engine::Burn,
            backend: BackendKind::Cuda,
        },
    ];
    pub fn name(self) -> &'static str {
        match self.engine {
            Engine::Fused => "fused",
            Engine::Burn => self.backend.name(),
        }
    }
    pub fn compiled(self) -> bool {
        self.backend.compiled()
    }
}

impl fmt::Display for Compute {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Compute {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Compute::ALL
            .into_iter()
            .find(|c| c.name() == s)
            .ok_or_else(|| {
                format!("unknown backend '{s}': expected ndarray, flex, wgpu, cuda or fused")
            })
    }
}

impl TryFrom<String> for Compute {
    type Error = String;
    fn try_from(s: String) -> Result<Self, String> {
        s.parse()
    }
}

impl From<Compute> for String {
    fn from(c: Compute) -> String {
        c.name().to_string()
    }
}

/// Work to run on whichever backend is chosen.
pub trait BackendTask {
    type Output;
    fn run<B: AutodiffBackend>(self, device: B::Device) -> Self::Output;
}

#[derive(Debug, thiserror::Error)]
#[error(
    "this fbm was built without the {} backend: rebuild with `cargo build --release --features {}`", .0.name(), .0.name()
)]
pub struct MissingBackend(pub BackendKind);

/// Runs `task` on the backend `kind`.
pub fn dispatch<T: BackendTask>(kind: BackendKind, task: T) -> Result<T::Output, MissingBackend> {
    match kind {
        #[cfg(feature = "ndarray")]
        BackendKind::Ndarray => {
            Ok(task.run::<burn::backend::Autodiff<burn::backend::NdArray>>(Default::default()))
        }
        #[cfg(feature = "flex")]
        BackendKind::Flex => {
            Ok(task.run::<burn::backend::Autodiff<burn::backend::Flex>>(Default::default()))
        }
        #[cfg(feature = "wgpu")]
        BackendKind::Wgpu => {
            Ok(task.run::<burn::backend::Autodiff<burn::backend::Wgpu>>(Default::default()))
        }
        #[cfg(feature = "cuda")]
        BackendKind::Cuda => {
            Ok(task.run::<burn::backend::Autodiff<burn::backend::Cuda>>(Default::default()))
        }
        #[allow(unreachable_patterns)]
        other => Err(MissingBackend(other)),
    }
}
