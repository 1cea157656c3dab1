#!/usr/bin/env python3
"""Training wall time per cell kind (method, domain) of a results folder, from each cell's train.csv.

A cell's kind is its folder name's method= and domain=; a folder without method= (the scale probe's, named
by factor=) is kinded by its run.json's method and setting (`mdp/batch`).

A cell's time is the sum over train.csv's rows of (steps since the previous row) / steps_per_s: the wall
time of its updates and of every evaluation but the last (fbm train's rate window runs from one log row to
the next, so an evaluation's time falls in the window after it). Process start, data loading and the final
evaluation are not counted. Cells that shared the cores with other work are slower: the fastest cell of a
kind is the best estimate of its cost. Usage: scripts/cell_times.py results/table3_mini
"""
import csv
import json
import os
import statistics
import sys
from collections import defaultdict


def cell_seconds(path):
    prev, total, rows = 0, 0.0, 0
    with open(path) as f:
        for r in csv.DictReader(f):
            step, rate = int(r["step"]), float(r["steps_per_s"])
            if step <= prev or rate <= 0:
                sys.exit(f"{path}: step {step} after {prev} or rate {rate}: not a train.csv of one run")
            total += (step - prev) / rate
            prev, rows = step, rows + 1
    return total, prev


def main(folder):
    kinds = defaultdict(list)
    for name in sorted(os.listdir(folder)):
        train = os.path.join(folder, name, "train.csv")
        if not os.path.isfile(train):
            continue
        fields = dict(p.split("=", 1) for p in name.split("__") if "=" in p)
        run_json = os.path.join(folder, name, "run.json")
        if "method" not in fields and os.path.isfile(run_json):
            with open(run_json) as f:
                run = json.load(f)
            fields["method"] = f'{run["method"]}/{run["setting"]}'
        if "method" not in fields or "domain" not in fields:
            sys.exit(f"{os.path.join(folder, name)}: a cell folder name needs method= and domain= (or a run.json)")
        seconds, steps = cell_seconds(train)
        kinds[(fields["method"], fields["domain"], steps)].append(seconds)
    if not kinds:
        sys.exit(f"{folder}: no cell folder with a train.csv")
    print("| method | domain | updates | cells | fastest (s) | median (s) | slowest (s) | median (CPU-h) |")
    print("|---|---|---|---|---|---|---|---|")
    for (m, d, steps), v in sorted(kinds.items()):
        med = statistics.median(v)
        print(f"| {m} | {d} | {steps:,} | {len(v)} | {min(v):,.0f} | {med:,.0f} | {max(v):,.0f} | {med / 3600:.2f} |")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
