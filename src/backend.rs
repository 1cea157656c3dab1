//! The one place that names Burn backends. Code elsewhere is generic over `B: AutodiffBackend` and runs
//! through [`dispatch`], which picks the backend chosen on the command line (`--backend`) among those compiled
//! in (cargo features `ndarray`, `flex`, `wgpu`). `fused` is the hand-written CPU training step
//! (`agents::fused`); it runs its tasks on ndarray, which serves evaluation and checkpoints, and tasks that
//! train ask [`BackendKind::fused`] whether to step with it.

use std::fmt;
use std::str::FromStr;

use burn::tensor::backend::AutodiffBackend;
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum BackendKind {
    /// burn-ndarray on the CPU (what CI uses).
    #[default]
    Ndarray,
    /// burn-flex, the faster pure-Rust CPU backend.
    Flex,
    /// burn-wgpu on the default GPU adapter (Vulkan; Mesa's llvmpipe on a CPU-only machine).
    Wgpu,
    /// The hand-written CPU training step (`agents::fused`), with ndarray for evaluation and checkpoints.
    Fused,
}

impl BackendKind {
    pub fn name(self) -> &'static str {
        match self {
            BackendKind::Ndarray => "ndarray",
            BackendKind::Flex => "flex",
            BackendKind::Wgpu => "wgpu",
            BackendKind::Fused => "fused",
        }
    }
    /// Whether training steps with the hand-written CPU step.
    pub fn fused(self) -> bool {
        self == BackendKind::Fused
    }
    /// Whether this build has the backend (its cargo feature).
    pub fn compiled(self) -> bool {
        match self {
            BackendKind::Ndarray => cfg!(feature = "ndarray"),
            BackendKind::Flex => cfg!(feature = "flex"),
            BackendKind::Wgpu => cfg!(feature = "wgpu"),
            BackendKind::Fused => cfg!(feature = "ndarray"),
        }
    }
}

impl fmt::Display for BackendKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for BackendKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "ndarray" => Ok(BackendKind::Ndarray),
            "flex" => Ok(BackendKind::Flex),
            "wgpu" => Ok(BackendKind::Wgpu),
            "fused" => Ok(BackendKind::Fused),
            _ => Err(format!(
                "unknown backend '{s}': expected ndarray, flex, wgpu or fused"
            )),
        }
    }
}

/// Work to run on whichever backend is chosen.
pub trait BackendTask {
    type Output;
    fn run<B: AutodiffBackend>(self, device: B::Device) -> Self::Output;
}

#[derive(Debug, thiserror::Error)]
#[error(
    "this fbm was built without the {0} backend: rebuild with `cargo build --release --features {0}`"
)]
pub struct MissingBackend(pub BackendKind);

/// Runs `task` on the backend `kind`.
pub fn dispatch<T: BackendTask>(kind: BackendKind, task: T) -> Result<T::Output, MissingBackend> {
    match kind {
        #[cfg(feature = "ndarray")]
        BackendKind::Ndarray | BackendKind::Fused => {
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
        #[allow(unreachable_patterns)]
        other => Err(MissingBackend(other)),
    }
}
