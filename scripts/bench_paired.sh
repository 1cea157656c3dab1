#!/usr/bin/env bash
# The fused engine's FB, FB-M and HILP update steps against the PyTorch references, timed in pairs
# (benches/paired.py: one step of each in turn, so both see the same load on a shared host). Prints one
# JSON line per comparison on stdout and a summary line per comparison on stderr.
# PAIRS (default 20; FB-M at the paper's size: FBM_PAIRS, default 6) and ONLY (e.g. "hilp") select.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
scripts/setup.sh >&2
cargo build --locked --release >&2
if [ ! -x .venv-torch/bin/python ]; then
  python3 -m venv .venv-torch
  .venv-torch/bin/pip install --quiet torch numpy >&2
fi
pairs=${PAIRS:-20}
py=.venv-torch/bin/python
for method in fb hilp fbm; do
  case " ${ONLY:-fb hilp fbm} " in *" $method "*) ;; *) continue ;; esac
  for size in paper small; do
    n=$pairs
    if [ "$method" = fbm ] && [ "$size" = paper ]; then n=${FBM_PAIRS:-6}; fi
    python3 benches/paired.py --pairs "$n" --label "$method $size fused/pytorch" \
      --a "target/release/fbm bench fb --serve --methods $method --backends fused --sizes $size" \
      --b "$py benches/reference/${method}_step.py --serve $size --threads $(nproc)"
  done
done
