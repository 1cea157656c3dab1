#!/usr/bin/env bash
# The test command of README.md (and of .ci/run): set up MuJoCo when missing, run every test in release mode
# (the fast suite, then the slow tests), then the wgpu smoke test on whatever Vulkan driver the machine has (Mesa's lavapipe on a CPU-only machine;
# .ci/run installs it), then the sweeps on a one-node Slurm cluster (scripts/test_slurm.sh, as root). Extra
# arguments go to the first `cargo test` and skip the wgpu and Slurm steps.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
scripts/setup.sh
cargo test --release --locked "$@"
if [ $# -eq 0 ]; then
  # the slow tests: #[ignore = "slow ..."], each named slow_* (docs/testing.md); the same binaries, no rebuild
  cargo test --release --locked -- --ignored slow_
  if compgen -G "/usr/share/vulkan/icd.d/*.json" > /dev/null; then
    # minimal autotuning: fewer candidate kernels for the software driver's LLVM to compile (the first three
    # runs of the transformer's update on lavapipe, beside two training jobs, passed and then died at exit:
    # once in an LLVM abort, twice by a segfault; sixteen later runs passed; each test also waits for its queue)
    CUBECL_AUTOTUNE_LEVEL=minimal cargo test --release --locked --features wgpu --test wgpu_smoke
  else
    echo "test.sh: no Vulkan driver found, skipping the wgpu smoke test (apt-get install mesa-vulkan-drivers libvulkan1)" >&2
  fi
  # the sweeps on a one-node Slurm cluster, whose daemons run as root
  if [ "$(id -u)" = 0 ]; then
    scripts/test_slurm.sh
  else
    echo "test.sh: not root, skipping the Slurm sweep test (scripts/test_slurm.sh starts slurmctld, slurmd and munged as root)" >&2
  fi
fi
