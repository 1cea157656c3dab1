#!/usr/bin/env bash
# Table 3-mini's report from the cells committed under results/table3_mini (docs/results.md): `fbm report`
# over them beside the paper's numbers (results/paper/table3.csv), P(FB-M > X) for each baseline that has
# cells, and the aggregate figure copied to docs/figures/table3_mini_aggregate.png; then the same report
# normalised by the oracle (the units of the paper's Figure for partially observed states: each score over
# FB's on true states, the paper's own values divided the same way) into OUT_normalised, its aggregate
# figure copied to docs/figures/table3_mini_normalised.png. Usage: scripts/table3_mini_report.sh [OUT]
# (default reports/table3_mini; extra `fbm report` options after it).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
fbm=${FBM:-target/release/fbm}
out=${1:-reports/table3_mini}
shift || true
results=results/table3_mini
[ -d "$results" ] || { echo "$results: no committed cells yet (fbm sweep export DIR --to $results)" >&2; exit 1; }
poi=()
if compgen -G "$results/*method=fbm" > /dev/null; then
  for m in fb hilp fb_stack; do
    compgen -G "$results/*method=$m" > /dev/null && poi+=(--poi "fbm:$m")
  done
fi
"$fbm" report "$results" --out "$out" --reference results/paper/table3.csv "${poi[@]}" "$@"
mkdir -p docs/figures
cp "$out/aggregate.png" docs/figures/table3_mini_aggregate.png
"$fbm" report "$results" --out "${out}_normalised" --normalise-by mdp --reference results/paper/table3.csv "${poi[@]}" "$@"
cp "${out}_normalised/aggregate.png" docs/figures/table3_mini_normalised.png
