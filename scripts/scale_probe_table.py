#!/usr/bin/env python3
"""The scale probe's table (issue 47; docs/results.md, "What it takes to approach the paper"), from two
`fbm report` folders of the same cells: one read at each group's selected step (`--select best`, the paper's
protocol) and one at its last evaluated step (`--select last`).

Per domain, one row per factor (the report's setting; `table3_mini` is Table 3-mini's oracle cells, the
probe's base size): seeds, the all-task IQM [95% CI] and step at the selected step and at the last step, the
paper's oracle (results/paper/table3.csv's `overall`), the ratio of the selected-step IQM to it, and the
cost: each cell's wall time from its timing.csv (every step from process start, evaluations included), or,
for cells without one (Table 3-mini's), the update time from its train.csv (`scripts/cell_times.py`'s
estimate, marked ~), median over the cells of the row, in CPU-hours (one worker thread per cell).

Every number but the cost and the paper's comes from `fbm report`'s summary.csv and report.json: this script
computes no score. Usage: scripts/scale_probe_table.py BEST_REPORT LAST_REPORT RESULTS_FOLDER...
"""
import csv
import json
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from cell_times import cell_seconds  # noqa: E402

ORDER = ["table3_mini", "budget", "data", "batch", "widths", "combined"]


def read_report(folder):
    with open(os.path.join(folder, "summary.csv")) as f:
        rows = {(r["method"], r["group"]): r for r in csv.DictReader(f)}
    with open(os.path.join(folder, "report.json")) as f:
        meta = json.load(f)
    groups = {(g["method"], f'{g["domain"]}/{g["setting"]}'): g for g in meta["groups"]}
    return rows, groups, meta.get("select", "best")


def paper_oracle():
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "results", "paper", "table3.csv")
    out = {}
    with open(path) as f:
        for r in csv.DictReader(f):
            if r["method"] == "mdp" and r["task"] == "overall":
                out[r["domain"]] = float(r["mean"])
    return out


def costs(folders):
    """(domain, setting) -> list of (seconds, measured-from-timing.csv) over the cells of that group."""
    out = {}
    for folder in folders:
        for name in sorted(os.listdir(folder)):
            run = os.path.join(folder, name)
            if not os.path.isfile(os.path.join(run, "run.json")):
                continue
            with open(os.path.join(run, "run.json")) as f:
                meta = json.load(f)
            if meta["method"] != "mdp":
                continue
            setting = meta["setting"]
            if setting == "none":
                setting = "table3_mini"
            timing = os.path.join(run, "timing.csv")
            if os.path.isfile(timing):
                with open(timing) as f:
                    last = list(csv.DictReader(f))[-1]
                seconds, measured = float(last["seconds"]), True
            else:
                seconds, measured = cell_seconds(os.path.join(run, "train.csv"))[0], False
            out.setdefault((meta["domain"], setting), []).append((seconds, measured))
    return out


def interval(row):
    iqm, lo, hi = (float(row[k]) for k in ("iqm", "ci_low", "ci_high"))
    if int(row["n_runs"]) == 1:
        return f"{iqm:.1f} (one seed)"
    return f"{iqm:.1f} [{lo:.1f}, {hi:.1f}]"


def main(best_dir, last_dir, folders):
    best, best_groups, rule_b = read_report(best_dir)
    last, last_groups, rule_l = read_report(last_dir)
    if (rule_b, rule_l) != ("best", "last"):
        sys.exit(f"{best_dir} must be read with --select best and {last_dir} with --select last "
                 f"(their report.json say {rule_b} and {rule_l})")
    if set(best_groups) != set(last_groups):
        sys.exit(f"{best_dir} and {last_dir} are reports of different cells")
    paper = paper_oracle()
    cost = costs(folders)
    keys = [k for k in best if k[0] == "mdp" and k[1] != "all"]
    domains = sorted({k[1].split("/")[0] for k in keys})
    print("| domain | factor | seeds | IQM [95% CI] at the selected step (step) | IQM [95% CI] at the last step (step) "
          "| paper's oracle | selected / paper | cost per cell (CPU-h, median) |")
    print("|---|---|---|---|---|---|---|---|")
    for d in domains:
        settings = [k[1].split("/", 1)[1] for k in keys if k[1].startswith(d + "/")]
        settings.sort(key=lambda s: (ORDER.index(s) if s in ORDER else len(ORDER), s))
        for s in settings:
            g = ("mdp", f"{d}/{s}")
            b, l = best[g], last[g]
            sb, sl = best_groups[g]["selected_step"], last_groups[g]["selected_step"]
            c = cost.get((d, s), [])
            if c:
                med = statistics.median(x for x, _ in c) / 3600
                c_txt = f"{'' if all(m for _, m in c) else '~'}{med:.2f}"
            else:
                c_txt = "–"
            p = paper.get(d)
            p_txt, ratio = (f"{p:.0f}", f"{float(b['iqm']) / p:.2f}") if p else ("–", "–")
            print(f"| {d} | {s} | {b['n_runs']} | {interval(b)} ({sb:,}) | {interval(l)} ({sl:,}) "
                  f"| {p_txt} | {ratio} | {c_txt} |")


if __name__ == "__main__":
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
