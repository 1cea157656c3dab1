#!/usr/bin/env bash
# The sweeps on a real Slurm cluster: starts a one-node cluster on this machine (scripts/slurm_cluster.sh:
# Debian's slurm-wlm and munge, as root), submits sweeps/smoke.toml (FB and HILP × 2 seeds) as a job array,
# cancels one cell's task with scancel once it is past a checkpoint, resubmits that task, and checks that it
# resumed instead of restarting, that every cell finished with each evaluation recorded once, and that
# `fbm report` over the sweep directory writes its tables. Cells are longer than the local test's (2000 steps,
# an evaluation every 400) so that the cancel lands mid-run. About 2 minutes on 2 cores.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
fbm="$PWD/target/release/fbm"
[ -x "$fbm" ] || cargo build --release --locked
scripts/slurm_cluster.sh start
trap 'scripts/slurm_cluster.sh stop' EXIT
eval "$(scripts/slurm_cluster.sh env)"
work="$(mktemp -d /tmp/fbm-slurm-sweep.XXXXXX)"
out="$work/smoke"
fail() {
  echo "test_slurm.sh: FAILED: $*" >&2
  squeue >&2 || true
  "$fbm" sweep status "$out" >&2 || true
  tail -n 20 "$out"/slurm/*.out >&2 || true
  exit 1
}
wait_for_jobs() {
  local t0=$SECONDS
  while [ -n "$(squeue -h -o %i 2> /dev/null)" ]; do
    [ $((SECONDS - t0)) -lt 600 ] || fail "jobs still queued after 600 s"
    sleep 2
  done
}
set_args=(--set run.steps=2000 --set eval.every=400)
job="$("$fbm" sweep slurm sweeps/smoke.toml --out "$out" --cpus 1 --mem 2G --submit "${set_args[@]}")"
echo "test_slurm.sh: submitted array $job ($out)" >&2

# cell 2 (HILP, seed 0): cancel its task once its latest checkpoint is past step 0 and short of the end
victim="method=hilp__seed=0"
state="$out/cells/$victim/run/checkpoints/latest/state.json"
t0=$SECONDS
step=0
while :; do
  [ $((SECONDS - t0)) -lt 400 ] || fail "cell $victim never reached a checkpoint"
  if [ -f "$state" ]; then
    step="$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["step"])' "$state" 2> /dev/null || echo 0)"
    [ "$step" -gt 0 ] && break
  fi
  sleep 0.2
done
[ "$step" -lt 2000 ] || fail "cell $victim finished before it could be cancelled"
scancel "${job}_2"
t0=$SECONDS
while squeue -h -o %i | grep -q "^${job}_2$"; do
  [ $((SECONDS - t0)) -lt 60 ] || fail "task ${job}_2 did not end after scancel"
  sleep 0.5
done
sleep 1
"$fbm" sweep status "$out" --json | python3 -c '
import json, sys
s = {c["cell"]: c for c in json.load(sys.stdin)}
c = s[sys.argv[1]]
assert c["state"] == "interrupted" and 0 < c["step"] < 2000, c
' "$victim" || fail "the cancelled cell is not interrupted"
echo "test_slurm.sh: cancelled task ${job}_2 at checkpoint step $step; resubmitting it" >&2
sbatch --parsable --array=2 "$out/slurm/array.sbatch" > /dev/null
wait_for_jobs

"$fbm" sweep status "$out"
"$fbm" sweep status "$out" --json | python3 -c '
import json, sys
cells = json.load(sys.stdin)
assert len(cells) == 4, cells
for c in cells:
    assert c["state"] == "done" and c["step"] == 2000, c
' || fail "not every cell is done"
grep -q "resuming from step" "$out/cells/$victim/train.log" || fail "the resubmitted cell started again instead of resuming"
[ "$(grep -c "starting" "$out/cells/$victim/train.log")" = 1 ] || fail "the resubmitted cell restarted"
python3 - "$out" <<'PY' || fail "a cell's evaluations are not each recorded once"
import collections, csv, glob, sys
for path in glob.glob(sys.argv[1] + "/cells/*/run/eval.csv"):
    rows = list(csv.DictReader(open(path)))
    keys = [(r["step"], r["task"], r["episode"], r["setting"]) for r in rows]
    assert len(keys) == len(set(keys)), path
    per_step = collections.Counter(r["step"] for r in rows)
    assert sorted(map(int, per_step)) == [0, 400, 800, 1200, 1600, 2000], (path, per_step)
    assert len(set(per_step.values())) == 1, (path, per_step)
PY
"$fbm" report "$out" --out "$out/report" --no-figures --reps 1000
grep -q "hilp" "$out/report/tables.md" && grep -q "fb" "$out/report/tables.md" || fail "the report lacks a method"
echo "test_slurm.sh: ok (array $job, cell $victim cancelled at step $step and resumed)" >&2
rm -rf "$work"
