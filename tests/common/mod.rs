//! Helpers shared by the integration tests: temporary folders, the `fbm` binary, small FB configs.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::{Command, Output};

use fbm::agents::fb::FbConfig;
use fbm::agents::fb::nets::Archi;

/// A fresh, empty folder under the system temp dir, unique to this test process.
pub fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fbm-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The `fbm` binary of this build, run in the repository root.
pub fn fbm_command(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_fbm"));
    c.args(args).current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

pub fn fbm(args: &[&str]) -> Output {
    fbm_command(args).output().unwrap()
}

/// Asserts that a command succeeded, showing its output otherwise.
pub fn ok(o: &Output) {
    assert!(
        o.status.success(),
        "stdout: {}\nstderr: {}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// FB with every width `w`, latent dimension `d` and batch `n` (the paper's other hyper-parameters).
pub fn small_fb(n: usize, d: usize, w: usize) -> FbConfig {
    FbConfig {
        archi: Archi {
            z_dim: d,
            preprocessor_dim: w,
            forward_hidden: w,
            backward_hidden: w,
            actor_hidden: w,
        },
        batch_size: n,
        ..FbConfig::default()
    }
}
