//! The integration suite as one test binary: each file under `tests/` is a module here, so Burn's generic
//! code is compiled and linked once instead of once per file (`cargo test --release --test suite [FILTER]`;
//! a module's tests: `--test suite fbm::`). The resident-memory tests (`tests/rss.rs`, `tests/rss_fbm.rs`)
//! stay binaries of their own, so that no other test's allocations share their process, and so does
//! `tests/wgpu_smoke.rs` (built with `--features wgpu`). Tests that build or train Burn modules in this
//! process hold `common::serial()`: Burn's ndarray backend seeds one process-wide generator.

mod common;

mod agents;
mod cli;
mod conformance;
mod data;
mod docs;
mod eval;
mod fb;
mod fb_stack;
mod fbm;
mod first_hour;
mod fused;
mod golden;
mod hilp;
mod integrity;
mod memory_models;
mod render;
mod report;
mod rnd;
mod step_golden;
mod sweep;
mod train;
