#!/usr/bin/env python3
"""A run's learning curve evaluated again with more labels (issue 47, evaluation noise; docs/results.md).

For every checkpoint RUN/checkpoints/step_N, `fbm eval --checkpoint ... --labels L --json` with the seed of
training's own evaluation at that step (fbm eval's default): the same resets and occlusion draws as the run's
eval.csv, z inferred from L labelled states (drawn with the same seed) instead of the run's. If the run's step-to-step swings came from
the label draw, the curve with L = 50,000 swings less; swings of the model itself stay. The first checkpoint
is also evaluated with the run's own label count, and must give the run's eval.csv returns exactly (a
checkpoint that evaluates differently from its run is a defect, not noise).

Prints, per step, the all-task score (the mean over tasks of each task's IQM over its episodes, the
report's curve) of the run's evaluation and of the one with L labels, then the median |change| between consecutive evaluations of both, per
task and all-task. With --json OUT, writes the per-step, per-task IQMs.

  label_curve.py RUN [--labels 50000] [--fbm target/release/fbm] [--json OUT]
Standard library only.
"""
import argparse
import csv
import glob
import json
import os
import statistics
import subprocess
from collections import defaultdict


def iqm(v):
    """rliable's IQM: the mean of what is left after a quarter of the values (rounded down) is cut from each end.
    Only for the run's own eval.csv, which holds returns alone; checked against `fbm eval`'s on the first
    checkpoint."""
    v = sorted(v)
    k = int(0.25 * len(v))
    return statistics.fmean(v[k:len(v) - k])


def fbm_eval(fbm, ckpt, extra):
    """(setting, task) -> (the episode returns, their IQM) of `fbm eval` on one checkpoint."""
    out = subprocess.run([fbm, "eval", "--checkpoint", ckpt, "--json"] + extra, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"fbm eval {ckpt}: {out.stderr.strip()}")
    got = json.loads(out.stdout)
    return {(t["setting"], t["task"]): (t["returns"], t["iqm"]) for t in got["tasks"]}


def run_returns(run):
    """step -> (setting, task) -> the episode returns of the run's eval.csv, in episode order."""
    per = defaultdict(dict)
    with open(os.path.join(run, "eval.csv")) as fh:
        for r in csv.DictReader(fh):
            per[int(r["step"])].setdefault((r.get("setting", ""), r["task"]), []).append(
                (int(r["episode"]), float(r["return"])))
    return {s: {k: [x for _, x in sorted(v)] for k, v in m.items()} for s, m in per.items()}


def swings(curve):
    """Median |change| between consecutive steps of a {step: value} curve."""
    steps = sorted(curve)
    d = [abs(curve[b] - curve[a]) for a, b in zip(steps, steps[1:])]
    return statistics.median(d) if d else float("nan")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run")
    ap.add_argument("--labels", type=int, default=50000)
    ap.add_argument("--fbm", default="target/release/fbm")
    ap.add_argument("--json")
    a = ap.parse_args()
    returns = run_returns(a.run)
    ckpts = sorted(glob.glob(os.path.join(a.run, "checkpoints", "step_*")), key=lambda p: int(p.rsplit("_", 1)[1]))
    if not ckpts:
        raise SystemExit(f"{a.run}: no checkpoints/step_N folders")
    first = int(ckpts[0].rsplit("_", 1)[1])
    again = fbm_eval(a.fbm, ckpts[0], [])
    if {k: v for k, (v, _) in again.items()} != returns[first]:
        raise SystemExit(f"{ckpts[0]}: evaluates to {again}, not the run's eval.csv {returns[first]} at step {first}")
    for k, (v, fbm_iqm) in again.items():
        if abs(iqm(v) - fbm_iqm) > 1e-9 * max(1.0, abs(fbm_iqm)):
            raise SystemExit(f"{k}: this script's IQM {iqm(v)} is not fbm eval's {fbm_iqm}")
    base, more = {}, {}
    for c in ckpts:
        step = int(c.rsplit("_", 1)[1])
        base[step] = {k: iqm(v) for k, v in returns[step].items()}
        more[step] = {k: q for k, (_, q) in fbm_eval(a.fbm, c, ["--labels", str(a.labels)]).items()}
    steps = sorted(more)
    keys = sorted(more[steps[0]])
    print(f"{a.run}: step {first} re-evaluated with the run's labels gives its eval.csv's returns exactly")
    print(f"{'step':>8} {'all-task (run)':>15} {f'all-task ({a.labels} labels)':>24}")
    run_all, more_all = {}, {}
    for s in steps:
        run_all[s] = sum(base[s][k] for k in keys) / len(keys)
        more_all[s] = sum(more[s][k] for k in keys) / len(keys)
        print(f"{s:>8} {run_all[s]:>15.1f} {more_all[s]:>24.1f}")
    print("median |change| between consecutive evaluations (run's labels, then more):")
    rows = []
    for k in keys:
        r = swings({s: base[s][k] for s in steps})
        m = swings({s: more[s][k] for s in steps})
        rows.append({"setting": k[0], "task": k[1], "swing_run": r, "swing_more": m})
        print(f"  {k[1]:<22} {r:>8.1f} {m:>8.1f}")
    print(f"  {'all-task':<22} {swings(run_all):>8.1f} {swings(more_all):>8.1f}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"run": a.run, "labels": a.labels, "steps": steps,
                       "run_iqm": {str(s): {k[1]: base[s][k] for k in keys} for s in steps},
                       "more_iqm": {str(s): {k[1]: more[s][k] for k in keys} for s in steps},
                       "swings": rows, "all_task_swing_run": swings(run_all),
                       "all_task_swing_more": swings(more_all)}, fh, indent=1)


if __name__ == "__main__":
    main()
