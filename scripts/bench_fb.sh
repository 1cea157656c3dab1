#!/usr/bin/env bash
# The FB update step: fbm's CPU backends and the PyTorch reference, on the same cores in the same run.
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
