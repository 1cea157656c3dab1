#!/usr/bin/env bash
# The main job of README.md: set up MuJoCo when missing, build, and train FB on the default config
# (configs/walker_noisy.toml: the paper's sizes and protocol; it collects its dataset on the first run).
# Usage: scripts/run.sh [CONFIG] [fbm train options...]   e.g. scripts/run.sh configs/smoke.toml
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
config=configs/walker_noisy.toml
if [ $# -gt 0 ] && [ "${1#--}" = "$1" ]; then config=$1; shift; fi
scripts/setup.sh
cargo run --locked --release -- train --config "$config" "$@"
