#!/usr/bin/env bash
# `fbm report` over FB and FB-M runs whose run.json all say method "fbm" / "fb" and setting "flickering":
# each run gets the method label given beside it, written into one tidy scores file
# (method,domain,setting,task,seed,step,episode,return), so that FB-M with different memory models are
# told apart. Usage: scripts/memory_ablation_report.sh OUT LABEL=RUN_DIR [LABEL=RUN_DIR ...] [--poi A:B ...]
# (arguments from the first one starting with -- on go to `fbm report`). SETTING=flickering writes that
# setting for every run instead of each eval.csv's own (runs told apart by their run.setting label).
# The memory-model ablation at the CPU size (docs/results.md, "Memory models at 100,000 updates"):
#   scripts/memory_ablation_report.sh runs/report_memory_100k \
#     fb=runs/sweeps/fbm_flickering_rnd_100k/cells/method=fb__seed=0/run ... \
#     fbm_s4d=runs/sweeps/memory_model_rnd_100k/cells/method=fbm_s4d__seed=0/run ...
set -euo pipefail
out=${1:?usage: $0 OUT LABEL=RUN_DIR [LABEL=RUN_DIR ...]}
shift
fbm=${FBM:-target/release/fbm}
mkdir -p "$out"
tidy="$out/scores.csv"
tmp="$tidy.partial"
echo "method,domain,setting,task,seed,step,episode,return" > "$tmp"
while [ $# -gt 0 ] && [ "${1#--}" = "$1" ]; do
  arg=$1
  shift
  label=${arg%%=*}
  dir=${arg#*=}
  [ -f "$dir/eval.csv" ] && [ -f "$dir/run.json" ] || { echo "$dir: not a run directory (no eval.csv or run.json)" >&2; rm -f "$tmp"; exit 1; }
  domain=$(sed -n 's/.*"domain": *"\([^"]*\)".*/\1/p' "$dir/run.json")
  seed=$(sed -n 's/.*"seed": *\([0-9]*\).*/\1/p' "$dir/run.json")
  # eval.csv: step,task,episode,return,setting
  awk -F, -v m="$label" -v d="$domain" -v s="$seed" -v setting="${SETTING:-}" \
    'NR > 1 { print m "," d "," (setting == "" ? $5 : setting) "," $2 "," s "," $1 "," $3 "," $4 }' "$dir/eval.csv" >> "$tmp"
done
mv "$tmp" "$tidy"
"$fbm" report --scores "$tidy" --out "$out" --no-figures "$@"
