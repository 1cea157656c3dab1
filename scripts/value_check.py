#!/usr/bin/env python3
"""The critic against the return it predicts, over a run's checkpoints (issue 47: does the oracle's value run
away from what its policy earns while the score falls?).

For each checkpoint `RUN/checkpoints/step_*` (or the checkpoints named) and each task of the run's domain,
`fbm prompt --task T --values-out` rolls the policy out for z_T and writes, per step t, the critic's value
Q(o_t, a_t) = min_k F_k(o_t, a_t, z)ᵀ w_T in the task reward's units (w_T: the task vector before its √d
normalisation) beside the discounted return earned from there, G_t = Σ_k γ^k r_{t+1+k}. Printed per
(step, task), means over the episodes: Q and G at t = 0, their means over t < 500 (where the cut at the
episode's end leaves at most γ^500 / (1 − γ) out), and the ratio of those means; then per step the all-task
undiscounted return (the score) beside the all-task mean ratio.

  value_check.py RUN [--checkpoints C ...] [--episodes 3] [--seed 1] [--labels N] [--dataset D]
                 [--fbm target/release/fbm] [--csv OUT]
FB and the oracle only (`fbm prompt --values-out` refuses other methods). Standard library only.
"""
import argparse
import csv
import json
import os
import re
import subprocess
import sys
import tempfile


def checkpoints_of(run):
    root = os.path.join(run, "checkpoints")
    if not os.path.isdir(root):
        raise SystemExit(f"{run}: no checkpoints folder (give a run directory or --checkpoints)")
    steps = []
    for name in os.listdir(root):
        m = re.fullmatch(r"step_(\d+)", name)
        if m:
            steps.append((int(m.group(1)), os.path.join(root, name)))
    if not steps:
        raise SystemExit(f"{root}: no step_* checkpoints")
    return sorted(steps)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run")
    ap.add_argument("--checkpoints", nargs="*")
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--labels", type=int)
    ap.add_argument("--dataset")
    ap.add_argument("--fbm", default="target/release/fbm")
    ap.add_argument("--csv")
    a = ap.parse_args()
    if a.checkpoints:
        points = list(enumerate(a.checkpoints))
    else:
        points = checkpoints_of(a.run)
    with open(os.path.join(a.run, "run.json")) as f:
        run = json.load(f)
    domain = run["domain"]
    table = []
    with tempfile.TemporaryDirectory() as tmp:
        for step, ck in points:
            for task in tasks_of(a.fbm, domain):
                values = os.path.join(tmp, "values.csv")
                args = [a.fbm, "prompt", "--checkpoint", ck, "--task", task, "--episodes",
                        str(a.episodes), "--seed", str(a.seed), "--values-out", values, "--json"]
                if a.labels:
                    args += ["--labels", str(a.labels)]
                if a.dataset:
                    args += ["--dataset", a.dataset]
                out = subprocess.run(args, capture_output=True, text=True)
                if out.returncode != 0:
                    raise SystemExit(f"fbm prompt on {ck} ({task}): {out.stderr.strip()}")
                j = json.loads(out.stdout)
                score = next(t["mean"] for t in j["tasks"] if t["task"] == task)
                # prompt's own summary of the file it wrote: means over the episodes
                v = j["values"]
                q0, g0 = v["t0"]["q"], v["t0"]["return"]
                qh, gh = v["first_half"]["q"], v["first_half"]["return"]
                table.append({"step": step, "task": task, "score": score, "q0": q0, "g0": g0,
                              "q_half": qh, "g_half": gh,
                              "ratio": qh / gh if gh > 0 else float("inf")})
                print(f"step {step} {task}: score {score:.1f}, Q(t=0) {q0:.2f} vs G {g0:.2f}, "
                      f"mean over t<500 Q {qh:.2f} vs G {gh:.2f}", file=sys.stderr)
    print("| step | task | score | Q at t = 0 | G at t = 0 | Q, t < 500 | G, t < 500 | Q / G |")
    print("|---|---|---|---|---|---|---|---|")
    for r in table:
        print(f"| {r['step']} | {r['task']} | {r['score']:.1f} | {r['q0']:.2f} | {r['g0']:.2f} | "
              f"{r['q_half']:.2f} | {r['g_half']:.2f} | {r['ratio']:.2f} |")
    print()
    print("| step | all-task score | all-task mean Q, t < 500 | all-task mean G, t < 500 | Q / G |")
    print("|---|---|---|---|---|")
    for step in sorted({r["step"] for r in table}):
        rs = [r for r in table if r["step"] == step]
        n = len(rs)
        s, q, g = (sum(r[k] for r in rs) / n for k in ("score", "q_half", "g_half"))
        print(f"| {step} | {s:.1f} | {q:.2f} | {g:.2f} | {q / g if g > 0 else float('inf'):.2f} |")
    if a.csv:
        with open(a.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(table[0]))
            w.writeheader()
            w.writerows(table)


def tasks_of(fbm, domain):
    out = subprocess.run([fbm, "env", "tasks"], capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"fbm env tasks: {out.stderr.strip()}")
    names = [l.split()[0] for l in out.stdout.splitlines() if l.startswith(domain + "_")]
    if not names:
        raise SystemExit(f"fbm env tasks: no {domain} task in its output")
    return names


if __name__ == "__main__":
    main()
