#!/usr/bin/env bash
# The main job of README.md on its default settings: set up MuJoCo when missing, build, and roll out a random
# policy on walker with a progress bar and a per-task return table. Extra arguments go to `fbm rollout`.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
scripts/setup.sh
cargo run --locked --release -- rollout --domain walker --episodes 20 "$@"
