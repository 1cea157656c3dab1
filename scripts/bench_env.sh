#!/usr/bin/env bash
# Environment steps per second: raw MuJoCo, fbm's env step and dm_control's Python env, in one run.
# Makes a venv with dm-control 1.0.50 + mujoco 3.17.0 in .venv-bench the first time.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
scripts/setup.sh
cargo build --locked --release
if [ ! -x .venv-bench/bin/python ]; then
  python3 -m venv .venv-bench
  .venv-bench/bin/pip install --quiet dm-control==1.0.50 mujoco==3.17.0
fi
OMP_NUM_THREADS=1 .venv-bench/bin/python benches/env_steps.py "$@" 2> >(grep -v -e GLFW -e warnings.warn -e settotalmass >&2)
