#!/usr/bin/env bash
# The whole GPU check in one run (issue 33), sized for 8 minutes on a 16-core machine with one H100:
#   1. the build: release, --features wgpu (and cuda where nvidia-smi sees a GPU), unless FBM_BIN is given;
#   2. the wgpu smoke test (wgpu's updates against ndarray's on the same batch and weights);
#   3. `fbm bench fb` for fb, fbm and hilp on the GPU backends, twice in one run: with the metrics read back
#      after every update (as fbm did before) and as the training loop does now (only at log steps);
#   4. the PyTorch references (benches/reference/*_step.py) on the same GPU (CPU where there is none), if
#      python3 has torch;
#   5. a smoke train + eval (configs/smoke.toml, TRAIN_STEPS updates) on ndarray and on each GPU backend.
# Every stage's output lands in OUT_DIR; OUT_DIR/gpu_check.json gathers the figures (stage times, exit codes,
# ms per update with the ratio, PyTorch's times, the trains' last losses and returns). A failed stage is
# recorded and the rest still run; the exit code is non-zero if any failed.
#
# Usage: scripts/gpu_check.sh OUT_DIR
# Environment (all optional):
#   FBM_BIN=path      a built fbm (with the wgpu feature, and cuda for BACKENDS=...,cuda): skips the build
#   FBM_SMOKE=path    the built wgpu_smoke test binary (`cargo test --features wgpu --test wgpu_smoke
#                     --no-run` prints it): skips compiling the test; without FBM_BIN or FBM_SMOKE, cargo builds
#   BACKENDS=wgpu     the GPU backends to time and train on (default: wgpu, plus cuda when built here for a GPU)
#   SIZES=small,paper the bench sizes; STEPS=10 timed updates (FB, HILP); FBM_STEPS=3 (FB-M)
#   TRAIN_STEPS=2000  the smoke train's updates; TORCH=python3 the interpreter with torch
# On a machine without a GPU (lavapipe): SIZES=small STEPS=2 FBM_STEPS=1 TRAIN_STEPS=200 scripts/gpu_check.sh /tmp/gc
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
root=$PWD
[ $# -eq 1 ] || { echo "usage: scripts/gpu_check.sh OUT_DIR" >&2; exit 2; }
out=$(mkdir -p "$1" && cd "$1" && pwd) || { echo "gpu_check: cannot create $1" >&2; exit 2; }
: > "$out/stages.jsonl"
SIZES=${SIZES:-small,paper}
STEPS=${STEPS:-10}
FBM_STEPS=${FBM_STEPS:-3}
TRAIN_STEPS=${TRAIN_STEPS:-2000}
TORCH=${TORCH:-python3}
have_gpu=0
if command -v nvidia-smi > /dev/null && nvidia-smi -L > /dev/null 2>&1; then have_gpu=1; fi
if [ -d "$root/.mujoco" ]; then
  export FBM_MUJOCO_DIR=${FBM_MUJOCO_DIR:-$root/.mujoco}
  export LD_LIBRARY_PATH="$root/.mujoco/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
fi
failed=0

# stage NAME CMD...: runs CMD with its stdout and stderr in OUT_DIR/NAME.log, records its exit code and time
stage() {
  local name=$1
  shift
  local t0 t1 rc
  t0=$(date +%s.%N)
  echo "gpu_check: $name" >&2
  "$@" > "$out/$name.log" 2>&1
  rc=$?
  t1=$(date +%s.%N)
  awk -v n="$name" -v rc="$rc" -v a="$t0" -v b="$t1" \
    'BEGIN { printf "{\"stage\": \"%s\", \"rc\": %d, \"seconds\": %.1f}\n", n, rc, b - a }' >> "$out/stages.jsonl"
  if [ "$rc" -ne 0 ]; then
    failed=1
    echo "gpu_check: $name failed (exit $rc); the end of $out/$name.log:" >&2
    tail -n 5 "$out/$name.log" >&2
  fi
  return 0
}

# the machine
{
  echo "date: $(date -u +%FT%TZ)"
  echo "commit: $(git rev-parse HEAD 2>/dev/null || echo unknown)"
  echo "cores: $(nproc)"
  uname -a
  if [ "$have_gpu" = 1 ]; then nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; fi
  command -v vulkaninfo > /dev/null && vulkaninfo --summary 2>/dev/null | grep -E "deviceName|driverName" || true
} > "$out/machine.txt" 2>&1

# 1. the build
features=wgpu
if [ -z "${BACKENDS:-}" ]; then
  BACKENDS=wgpu
  if [ "$have_gpu" = 1 ] && [ -z "${FBM_BIN:-}" ]; then features=wgpu,cuda; BACKENDS=wgpu,cuda; fi
fi
case ",$BACKENDS," in *,cuda,*) features=wgpu,cuda ;; esac
if [ -n "${FBM_BIN:-}" ]; then
  fbm=$(cd "$(dirname "$FBM_BIN")" && pwd)/$(basename "$FBM_BIN")
  [ -x "$fbm" ] || { echo "gpu_check: FBM_BIN=$FBM_BIN is not an executable" >&2; exit 2; }
else
  stage build cargo build --release --locked --features "$features"
  fbm=$root/target/release/fbm
fi

# 2. the wgpu smoke test
if [ -n "${FBM_SMOKE:-}" ]; then
  stage wgpu_smoke "$FBM_SMOKE" --test-threads 1
else
  stage wgpu_smoke cargo test --release --locked --features wgpu --test wgpu_smoke -- --test-threads 1
fi

# 3. the update steps on the GPU backends: metrics read after every update (before) and at log steps (now)
bench() {
  local json=$1
  shift
  "$fbm" bench fb --backends "$BACKENDS" --methods fb,hilp --sizes "$SIZES" --steps "$STEPS" --json "$@" \
    > "$out/$json.fb_hilp.json" &&
    "$fbm" bench fb --backends "$BACKENDS" --methods fbm --sizes "$SIZES" --steps "$FBM_STEPS" --json "$@" \
      > "$out/$json.fbm.json"
}
stage bench_metrics_every_step bench bench_metrics_every_step --metrics-every-step
stage bench bench bench

# 4. PyTorch on the same device
torch_device=cpu
[ "$have_gpu" = 1 ] && torch_device=cuda
if "$TORCH" -c "import torch" > /dev/null 2>&1; then
  for m in fb fbm hilp; do
    steps=$STEPS
    [ "$m" = fbm ] && steps=$FBM_STEPS
    stage "torch_$m" sh -c "'$TORCH' benches/reference/${m}_step.py --device $torch_device --steps $steps --threads $(nproc) > '$out/torch_$m.json'"
  done
else
  echo "gpu_check: $TORCH has no torch; the PyTorch references are skipped" >&2
fi

# 5. the smoke train + eval, on ndarray and on each GPU backend (the same config, seed and data)
for b in ndarray ${BACKENDS//,/ }; do
  rm -rf "$out/train_$b"
  stage "train_$b" "$fbm" train --config configs/smoke.toml --set "run.steps=$TRAIN_STEPS" --backend "$b" \
    --out "$out/train_$b"
done

# everything in one JSON
python3 - "$out" "$BACKENDS" "$SIZES" "$STEPS" "$FBM_STEPS" "$TRAIN_STEPS" <<'PY'
import csv, json, os, sys
out, backends, sizes, steps, fbm_steps, train_steps = sys.argv[1:7]
def load(name):
    p = os.path.join(out, name)
    try:
        with open(p) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None
rows = lambda k: (load(f"{k}.fb_hilp.json") or []) + (load(f"{k}.fbm.json") or [])
before, after = rows("bench_metrics_every_step"), rows("bench")
key = lambda r: (r["method"], r["memory"], r["backend"], r["size"])
old = {key(r): r["ms_per_step"] for r in before}
steps_table = []
for r in after:
    b = old.get(key(r))
    steps_table.append({
        "method": r["method"], "backend": r["backend"], "size": r["size"], "batch": r["batch"], "l": r["l"],
        "ms_per_update": r["ms_per_step"], "ms_per_update_metrics_every_step": b,
        "speedup": (b / r["ms_per_step"]) if b and r["ms_per_step"] else None,
        "hours_per_1m_updates": r["ms_per_step"] * 1e6 / 3.6e6,
        "backend_settings": r.get("backend_settings"),
    })
trains = {}
for b in ["ndarray"] + backends.split(","):
    d = os.path.join(out, f"train_{b}")
    t = {}
    try:
        with open(os.path.join(d, "train.csv")) as f:
            last = list(csv.DictReader(f))[-1]
        t["last_logged"] = {k: float(v) for k, v in last.items()}
        with open(os.path.join(d, "eval.csv")) as f:
            ev = list(csv.DictReader(f))
        final = max(int(r["step"]) for r in ev)
        per_task = {}
        for r in ev:
            if int(r["step"]) == final:
                per_task.setdefault(r["task"], []).append(float(r["return"]))
        t["final_step"] = final
        t["mean_return"] = {k: sum(v) / len(v) for k, v in per_task.items()}
    except (OSError, ValueError, IndexError, KeyError) as e:
        t["error"] = str(e)
    trains[b] = t
with open(os.path.join(out, "stages.jsonl")) as f:
    stages = [json.loads(l) for l in f if l.strip()]
with open(os.path.join(out, "machine.txt")) as f:
    machine = f.read().splitlines()
summary = {
    "machine": machine, "backends": backends, "sizes": sizes, "steps": int(steps), "fbm_steps": int(fbm_steps),
    "train_steps": int(train_steps), "stages": stages,
    "total_seconds": round(sum(s["seconds"] for s in stages), 1),
    "update_steps": steps_table,
    "torch": {m: load(f"torch_{m}.json") for m in ("fb", "fbm", "hilp")},
    "smoke_train": trains,
}
with open(os.path.join(out, "gpu_check.json"), "w") as f:
    json.dump(summary, f, indent=1)
for r in steps_table:
    print(f"{r['backend']:<6} {r['method']:<5} {r['size']:<6} {r['ms_per_update']:9.1f} ms/update "
          f"(metrics every update: {r['ms_per_update_metrics_every_step'] or float('nan'):9.1f} ms), "
          f"{r['hours_per_1m_updates']:8.1f} h per 1M")
print(f"gpu_check: {len(stages)} stages in {summary['total_seconds']} s; "
      f"failed: {[s['stage'] for s in stages if s['rc'] != 0] or 'none'}; {out}/gpu_check.json")
PY
exit $failed
