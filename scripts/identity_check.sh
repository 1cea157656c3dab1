#!/usr/bin/env bash
# Byte-identity check for refactors that must not change a number (issue 31's rule): run the smoke config
# (configs/smoke.toml) for every method and engine, and two small collections, with one binary, writing each
# run's eval.csv and each dataset into OUT. Run it with the binary from before a change and the one from after,
# then compare the two folders: `diff -r OUT_BEFORE OUT_AFTER` (or `sha256sum`).
#
#   scripts/identity_check.sh BIN OUT
set -euo pipefail
[ $# -eq 2 ] || { echo "usage: scripts/identity_check.sh BIN OUT" >&2; exit 2; }
bin=$(realpath "$1")
out=$2
cd "$(dirname "${BASH_SOURCE[0]}")/.."
mkdir -p "$out"
out=$(realpath "$out")
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

# the smoke data once, shared by every run (the collect step of smoke.toml writes it when missing)
data="$work/smoke_walker_random.parquet"
"$bin" collect --domain walker --agent random --episodes 4 --seed 0 --out "$data" > /dev/null
cp "$data" "$out/collect_random.parquet"
"$bin" collect --domain walker --agent rnd --steps 2000 --seed 0 --backend fused --hidden 32 --batch 32 \
  --seed-steps 500 --out "$out/collect_rnd_fused.parquet" > /dev/null

memory=(--set agent.memory.l=3 --set agent.memory.l_b=2 --set agent.memory.gru_dim=16)
s4d=(--set 'agent.memory.model="s4d"' --set agent.memory.l=3 --set agent.memory.l_b=2)
transformer=(--set 'agent.memory.model="transformer"' --set agent.memory.l=3 --set agent.memory.l_b=2)
# name | extra --set flags
runs=(
  "fb|"
  "fb_stack|--set run.method=\"fb_stack\" --set agent.stack.l=3 --set agent.stack.l_b=2"
  "mdp|--set run.method=\"mdp\" --set env.occlusion_f=\"none\" --set env.occlusion_b=\"none\""
  "fbm_gru_all|--set run.method=\"fbm\" ${memory[*]}"
  "fbm_gru_f_pi|--set run.method=\"fbm\" ${memory[*]} --set agent.memory.on=\"f_pi\""
  "fbm_s4d|--set run.method=\"fbm\" ${s4d[*]}"
  "fbm_transformer|--set run.method=\"fbm\" ${transformer[*]}"
  "fbm_transformer_per_update|--set run.method=\"fbm\" ${transformer[*]} --set agent.memory.transformer.power=\"per_update\" --set agent.memory.transformer.train_mode_dropout=false"
  "hilp|--set run.method=\"hilp\""
  "hilp_m|--set run.method=\"hilp_m\" ${memory[*]}"
)
for entry in "${runs[@]}"; do
  name=${entry%%|*}
  # shellcheck disable=SC2206
  extra=(${entry#*|})
  for backend in fused ndarray; do
    dir="$work/$name.$backend"
    if "$bin" train --config configs/smoke.toml --set "data.datasets=[{path=\"$data\"}]" \
      --set run.steps=100 --set eval.every=50 "${extra[@]}" --backend "$backend" --out "$dir" \
      > "$work/log" 2>&1; then
      cp "$dir/eval.csv" "$out/$name.$backend.eval.csv"
    else
      echo "$name on $backend: $(tail -1 "$work/log")" | tee "$out/$name.$backend.refused"
    fi
  done
done
(cd "$out" && sha256sum ./* > SHA256SUMS)
echo "identity_check: $(ls "$out" | grep -c eval.csv) eval.csv files and 2 datasets in $out"
