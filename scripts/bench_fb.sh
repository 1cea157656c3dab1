#!/usr/bin/env bash
# The FB and FB-M update steps: fbm's CPU backends and the PyTorch references, on the same cores in the same run.
# Builds fbm with the ndarray and flex backends; makes .venv-torch (pip's torch) the first time.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
scripts/setup.sh
cargo build --locked --release --features flex
if [ ! -x .venv-torch/bin/python ]; then
  python3 -m venv .venv-torch
  .venv-torch/bin/pip install --quiet torch numpy
fi
steps=${STEPS:-10}
target/release/fbm bench fb --steps "$steps"
.venv-torch/bin/python benches/reference/fb_step.py --steps "$steps" --threads "$(nproc)"
# FB-M: the fused engine and Burn's ndarray, then torch.nn.GRU (small: L = 8; paper: L = 32)
fbm_steps=${FBM_STEPS:-3}
target/release/fbm bench fb --methods fbm --backends fused --sizes small,paper --steps "$fbm_steps"
target/release/fbm bench fb --methods fbm --backends ndarray --sizes small --steps "$fbm_steps"
.venv-torch/bin/python benches/reference/fbm_step.py --steps "$fbm_steps" --threads "$(nproc)"
# HILP: the fused engine and Burn's ndarray, then the PyTorch step
target/release/fbm bench fb --methods hilp --backends fused,ndarray --steps "$steps"
.venv-torch/bin/python benches/reference/hilp_step.py --steps "$steps" --threads "$(nproc)"
