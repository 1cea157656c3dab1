#!/usr/bin/env bash
# The test command of README.md (and of .ci/run): set up MuJoCo when missing, then run every test.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
scripts/setup.sh
cargo test --release --locked "$@"
