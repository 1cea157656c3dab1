#!/usr/bin/env python3
"""How much of the step-to-step swing of committed evaluations is evaluation noise (issue 47).

Reads every run folder under the given results folders (each with an eval.csv: step,task,episode,return[,setting])
and, per (cell, setting, task):
  - the within-evaluation spread: the standard deviation of the episode returns of one evaluation, and the
    standard error of its mean (std / sqrt(episodes)): what a repeat of the same evaluation on the same
    checkpoint would move by, from the episodes' own draws (resets, occlusion);
  - the swing: |mean(step t) - mean(step t-1)| between consecutive evaluations of the same run.
If the swing were evaluation noise alone, consecutive means would differ by about sqrt(2) standard errors (the
expected |difference| of two independent means is sqrt(2/pi) * sqrt(2) * SE ~ 1.13 SE). The ratio of the
median swing to the median 1.13 SE says how much more the model itself moves from one evaluation to the next.
(The label draw for z, the other part of evaluation noise, needs checkpoints: `fbm eval --seed` on a probe
cell's step_N checkpoints measures it.)

  eval_noise.py RESULTS_DIR... [--json OUT]      e.g. eval_noise.py results/table3_mini
Standard library only.
"""
import argparse
import csv
import json
import math
import os
import statistics as st


def runs(folders):
    for f in folders:
        for name in sorted(os.listdir(f)):
            p = os.path.join(f, name, "eval.csv")
            if os.path.isfile(p):
                yield name, p


def domain_of(name):
    for part in name.split("__"):
        if part.startswith("domain="):
            return part.split("=", 1)[1]
    return "?"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("results", nargs="+")
    ap.add_argument("--json")
    args = ap.parse_args()
    by_domain = {}
    for name, path in runs(args.results):
        groups = {}
        with open(path) as fh:
            for row in csv.DictReader(fh):
                key = (row.get("setting", ""), row["task"])
                groups.setdefault(key, {}).setdefault(int(row["step"]), []).append(float(row["return"]))
        d = by_domain.setdefault(domain_of(name), {"std": [], "se": [], "swing": [], "episodes": set(), "cells": 0,
                                                  "all_se": [], "all_swing": []})
        d["cells"] += 1
        # the all-task score per (setting, step): the mean of the task means, its SE from the tasks' SEs
        settings = sorted({k[0] for k in groups})
        for setting in settings:
            tasks = [v for k, v in groups.items() if k[0] == setting]
            common = sorted(set.intersection(*(set(t) for t in tasks)))
            score = {}
            for s in common:
                means = [st.mean(t[s]) for t in tasks]
                ses = [st.stdev(t[s]) / math.sqrt(len(t[s])) for t in tasks if len(t[s]) >= 2]
                score[s] = st.mean(means)
                if len(ses) == len(tasks):
                    d["all_se"].append(math.sqrt(sum(x * x for x in ses)) / len(tasks))
            for a, b in zip(common, common[1:]):
                d["all_swing"].append(abs(score[b] - score[a]))
        for steps in groups.values():
            ordered = sorted(steps)
            for s in ordered:
                r = steps[s]
                if len(r) >= 2:
                    sd = st.stdev(r)
                    d["std"].append(sd)
                    d["se"].append(sd / math.sqrt(len(r)))
                    d["episodes"].add(len(r))
            for a, b in zip(ordered, ordered[1:]):
                d["swing"].append(abs(st.mean(steps[b]) - st.mean(steps[a])))
    out = {}
    print(f"{'domain':<10} {'cells':>5} {'episodes':>8} {'median std':>10} {'median SE':>9} "
          f"{'median swing':>12} {'swing / 1.13 SE':>15} {'swings > 2.8 SE':>15}")
    for dom, d in sorted(by_domain.items()):
        se, swing = st.median(d["se"]), st.median(d["swing"])
        # a swing beyond 2.8 SE of the pair (2 sqrt(2) SE, about the 95% range of a noise-only difference)
        se_pairs = d["se"]
        big = sum(1 for s in d["swing"] if s > 2.8 * st.median(se_pairs)) / max(len(d["swing"]), 1)
        row = {
            "cells": d["cells"],
            "episodes": sorted(d["episodes"]),
            "median_std": st.median(d["std"]),
            "median_se": se,
            "median_swing": swing,
            "swing_over_noise": swing / (1.13 * se),
            "share_of_swings_beyond_noise": big,
            "all_task_median_se": st.median(d["all_se"]),
            "all_task_median_swing": st.median(d["all_swing"]),
        }
        row["all_task_swing_over_noise"] = row["all_task_median_swing"] / (1.13 * row["all_task_median_se"])
        out[dom] = row
        print(f"{dom:<10} {d['cells']:>5} {','.join(map(str, sorted(d['episodes']))):>8} {row['median_std']:>10.1f} "
              f"{se:>9.1f} {swing:>12.1f} {row['swing_over_noise']:>15.2f} {100 * big:>14.0f}%")
    print("the all-task score (mean of the task means) per evaluation:")
    print(f"{'domain':<10} {'median SE':>9} {'median swing':>12} {'swing / 1.13 SE':>15}")
    for dom, row in sorted(out.items()):
        print(f"{dom:<10} {row['all_task_median_se']:>9.1f} {row['all_task_median_swing']:>12.1f} "
              f"{row['all_task_swing_over_noise']:>15.2f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
