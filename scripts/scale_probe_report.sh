#!/usr/bin/env bash
# The scale probe's report (issue 47; docs/results.md, "What it takes to approach the paper"): `fbm report`
# over the committed probe cells (results/scale_probe, and results/scale_probe_combined once it has cells)
# and Table 3-mini's oracle cells (the probe's base size, relabelled to setting table3_mini), beside the
# paper's Table 3, read twice: at each group's selected step (the paper's protocol) and at its last step
# (`--select last`). Writes OUT (selected) and OUT_last, the probe's table to OUT/probe_table.md
# (scripts/scale_probe_table.py), and the per-domain learning-curve figures to
# docs/figures/scale_probe_<domain>.png. Usage: scripts/scale_probe_report.sh [OUT] (default
# reports/scale_probe; extra `fbm report` options after it).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
fbm=${FBM:-target/release/fbm}
out=${1:-reports/scale_probe}
shift || true
folders=(results/scale_probe)
[ -d results/scale_probe_combined ] && folders+=(results/scale_probe_combined)
[ -d results/scale_probe ] || { echo "results/scale_probe: no committed cells yet (fbm sweep export DIR --to results/scale_probe)" >&2; exit 1; }
oracles=(results/table3_mini/*method=mdp)
[ -d "${oracles[0]}" ] || { echo "results/table3_mini: no oracle (method=mdp) cells, the probe's base size" >&2; exit 1; }
args=("${folders[@]}" "${oracles[@]}" --rename setting@mdp:none=table3_mini --reference results/paper/table3.csv)
"$fbm" report "${args[@]}" --out "$out" "$@"
"$fbm" report "${args[@]}" --out "${out}_last" --select last --no-figures "$@"
python3 scripts/scale_probe_table.py "$out" "${out}_last" "${folders[@]}" results/table3_mini > "$out/probe_table.md"
mkdir -p docs/figures
for d in walker quadruped cheetah; do
  [ -f "$out/curves_$d.png" ] && cp "$out/curves_$d.png" "docs/figures/scale_probe_$d.png"
done
echo "scale_probe_report: $out, ${out}_last, $out/probe_table.md"
