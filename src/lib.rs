//! fbm: zero-shot reinforcement learning under partial observability.
//!
//! Module map (see `docs/architecture.md` for the data flow and the dependency rules):
//! - [`agents`]: the agent interface (`Agent`, `ZeroShot`, `Policy`), the method registry
//!   (`agents::REGISTRY`) and the agents (FB, the oracle, FB-stack, FB-M, HILP, HILP-M, and RND for
//!   collection), each on Burn and on the fused CPU engine. Knows tensors and batches.
//! - [`atomic`]: atomic file and folder writes.
//! - [`nn`]: shared network blocks in Burn, and `nn::fused`, the hand-written CPU layer library.
//! - [`backend`]: the one place naming Burn backends (`--backend ndarray|flex|wgpu`).
//! - [`collect`]: `fbm collect`: random collection and the RND run (URLB's loop, checkpoints, resume).
//! - [`env`]: the ExORL DeepMind-Control tasks on MuJoCo 3.17 (physics, observations, rewards, resets,
//!   occlusions, changed dynamics). Knows MuJoCo, nothing of tensors.
//! - [`data`]: datasets (Parquet store, ExORL import, occluded views, samplers). Knows episodes
//!   and windows, nothing of networks.
//! - [`inspect`]: the JSON replay / relabel harness behind `fbm env`.
//! - [`render`]: pictures of the simulations by MuJoCo's renderer in an offscreen EGL context, GIF and PNG
//!   files (`fbm render`). Knows MuJoCo's visualisation, nothing of agents.
//! - [`report`]: IQM, stratified bootstrap CIs, the paper's tables and figures from evaluation scores.
//!   Knows numbers, nothing of Burn.
//! - [`rollout`]: running policies in environments, episodes in parallel.
//! - [`train`]: `fbm train` / `fbm eval`: configs, the training loop, evaluation, checkpoints, run files.
//! - [`sweep`]: experiment grids as cells run by `fbm train` processes, here or as Slurm job arrays, and
//!   their results folders. Sits above `train` and `report`.
//! - [`bench`]: throughput benchmarks behind `fbm bench`.

pub mod agents;
pub mod atomic;
pub mod backend;
pub mod bench;
pub mod collect;
pub mod data;
pub mod env;
pub mod inspect;
pub mod nn;
pub mod render;
pub mod report;
pub mod rollout;
pub mod sweep;
pub mod train;
