#!/usr/bin/env bash
# Table 4-mini's report from the cells committed under results/table4_mini (docs/results.md): `fbm report`
# over them and Table 3-mini's oracle cells (the interpolation oracle: FB on ×1.0 data, relabelled to
# setting dynamics_1x; the extrapolation oracle is Table 4-mini's own mdp_2x cells, method mdp, setting
# dynamics_2x), beside the paper's Table 4 (results/paper/table4.csv), with P(FB-M > X) per dynamics
# setting for each baseline; then the same report normalised by each setting's oracle (the units of the
# paper's Figure for changed dynamics), the paper's scores divided by its own oracle's. The two aggregate
# figures go to docs/figures/table4_mini_{aggregate,normalised}.png, and which of the paper's Table 4
# statements hold to OUT/statements.md (scripts/table4_statements.py); the same report and statements read at
# each group's last step (`--select last`) to OUT_last. Usage: scripts/table4_mini_report.sh
# [OUT] (default reports/table4_mini; extra `fbm report` options after it).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
fbm=${FBM:-target/release/fbm}
out=${1:-reports/table4_mini}
shift || true
results=results/table4_mini
[ -d "$results" ] || { echo "$results: no committed cells yet (fbm sweep export DIR --to $results)" >&2; exit 1; }
oracles=(results/table3_mini/*method=mdp)
[ -d "${oracles[0]}" ] || { echo "results/table3_mini: no oracle (method=mdp) cells, the interpolation oracle" >&2; exit 1; }
args=("$results" "${oracles[@]}" --rename setting@mdp:none=dynamics_1x --reference results/paper/table4.csv
      --poi fbm:fb --poi fbm:hilp --poi fbm:fb_stack --poi fbm:mdp)
"$fbm" report "${args[@]}" --out "$out" "$@"
"$fbm" report "${args[@]}" --out "${out}_normalised" --normalise-by mdp "$@"
# the same read at each group's last step (no maximum over noisy evaluations): do the verdicts depend on it?
"$fbm" report "${args[@]}" --out "${out}_last" --select last --no-figures "$@"
mkdir -p docs/figures
cp "$out/aggregate.png" docs/figures/table4_mini_aggregate.png
cp "${out}_normalised/aggregate.png" docs/figures/table4_mini_normalised.png
python3 scripts/table4_statements.py "$out" > "$out/statements.md"
python3 scripts/table4_statements.py "${out}_last" > "${out}_last/statements.md"
echo "table4_mini_report: $out, ${out}_normalised, ${out}_last, $out/statements.md, ${out}_last/statements.md"
