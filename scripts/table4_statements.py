#!/usr/bin/env python3
"""Which of the paper's Table 4 statements hold in a Table 4-mini report (issue 48; docs/results.md).

Reads REPORT/summary.csv (`fbm report`'s all-task IQM with its 95% CI per method and domain/setting, from
scripts/table4_mini_report.sh) and the paper's Table 4 (`overall` rows of results/paper/table4.csv), and
prints one markdown row per statement and domain/setting. Two groups are compared by their intervals, as
Table 3-mini's orderings are read: "above" or "below" when the 95% CIs are disjoint, "overlap" when not.
A group with fewer than --seeds runs (the grid's 3) is "pending": one seed's interval is a point.

The statements (the paper's Section 5.2):
  1. FB matches the oracle under interpolation (×1.0): holds where the intervals overlap.
  2. HILP is the lowest-scoring method everywhere: holds where HILP is below FB, FB-stack and FB-M;
     reversed where it is above any of them.
  3. FB-stack scores below FB in 5 of 6 settings: per setting, holds where the order is the paper's
     (its `overall` scores give the paper's order in each setting), reversed where it is the other order.
  4. FB-M performs similarly to or better than every method in every setting: holds where FB-M is above or
     overlaps FB, HILP and FB-stack; reversed where it is below any of them.
  5. FB-M slightly outperforms the oracle under extrapolation (×2.0) on cheetah and quadruped: holds where
     it is above, reversed where below.
Anything not disjoint in either direction is "not resolved". Statements 2 and 4 need every comparison of
their group, so one finished comparison against them settles them as reversed while another still waits
for seeds ("reversed, whatever the pending comparison gives (...)").

  table4_statements.py REPORT [--reference results/paper/table4.csv] [--seeds 3]
Standard library only.
"""
import argparse
import csv
import os

DOMAINS = ["walker", "quadruped", "cheetah"]
SETTINGS = ["dynamics_1x", "dynamics_2x"]
BASELINES = ["fb", "hilp", "fb_stack"]
NAMES = {"fb": "FB", "hilp": "HILP", "fb_stack": "FB-stack", "fbm": "FB-M", "mdp": "oracle"}


def read_summary(report):
    rows = {}
    with open(os.path.join(report, "summary.csv")) as fh:
        for r in csv.DictReader(fh):
            rows[(r["method"], r["group"])] = (float(r["iqm"]), float(r["ci_low"]), float(r["ci_high"]),
                                               int(r["n_runs"]))
    return rows


def read_paper(path):
    paper = {}
    with open(path) as fh:
        for r in csv.DictReader(fh):
            if r["task"] == "overall":
                paper[(r["method"], f'{r["domain"]}/{r["setting"]}')] = float(r["mean"])
    return paper


def compare(rows, a, b, group, seeds):
    """'above', 'below', 'overlap', or 'pending (...)' for method a against method b in group."""
    ra, rb = rows.get((a, group)), rows.get((b, group))
    missing = [NAMES[m] for m, r in ((a, ra), (b, rb)) if r is None]
    if missing:
        return f"pending (no {' or '.join(missing)} cells)"
    few = [f"{NAMES[m]} {r[3]} of {seeds} seeds" for m, r in ((a, ra), (b, rb)) if r[3] < seeds]
    if few:
        return f"pending ({', '.join(few)})"
    if ra[1] > rb[2]:
        return "above"
    if ra[2] < rb[1]:
        return "below"
    return "overlap"


def fmt(rows, m, group):
    r = rows.get((m, group))
    return "–" if r is None else f"{NAMES[m]} {r[0]:.1f} [{r[1]:.1f}, {r[2]:.1f}] (n={r[3]})"


def verdict(parts, holds, reversed_):
    """Combine the comparisons of one statement and group, which holds only if every comparison does: one
    finished comparison against it settles it as reversed even while another waits for seeds (said so);
    otherwise pending first, then holds, then not resolved."""
    pend = [p for p in parts if p.startswith("pending")]
    if any(reversed_(p) for p in parts if not p.startswith("pending")):
        if pend:
            return f"reversed, whatever the pending comparison gives ({pend[0][len('pending ('):-1]})"
        return "reversed"
    if pend:
        return pend[0]
    if all(holds(p) for p in parts):
        return "holds"
    return "not resolved"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("report")
    ap.add_argument("--reference", default="results/paper/table4.csv")
    ap.add_argument("--seeds", type=int, default=3)
    a = ap.parse_args()
    rows, paper = read_summary(a.report), read_paper(a.reference)

    def pap(m, g):
        v = paper.get((m, g))
        return "–" if v is None else f"{v:.0f}"

    out = ["| statement | group | this report | the paper | verdict |", "|---|---|---|---|---|"]

    def row(statement, group, methods, v):
        here = "; ".join(fmt(rows, m, group) for m in methods)
        there = ", ".join(f"{NAMES[m]} {pap(m, group)}" for m in methods)
        out.append(f"| {statement} | {group} | {here} | {there} | {v} |")

    for d in DOMAINS:
        g = f"{d}/dynamics_1x"
        c = compare(rows, "fb", "mdp", g, a.seeds)
        v = c if c.startswith("pending") else ("holds" if c == "overlap" else f"does not hold (FB {c})")
        row("1. FB matches the oracle (interpolation)", g, ["fb", "mdp"], v)
    for d in DOMAINS:
        for s in SETTINGS:
            g = f"{d}/{s}"
            others = ["fb", "fb_stack", "fbm"]
            parts = [compare(rows, "hilp", o, g, a.seeds) for o in others]
            row("2. HILP lowest", g, ["hilp"] + others,
                verdict(parts, lambda p: p == "below", lambda p: p == "above"))
    for d in DOMAINS:
        for s in SETTINGS:
            g = f"{d}/{s}"
            pa, pb = paper.get(("fb_stack", g)), paper.get(("fb", g))
            want = "below" if pa is None or pb is None or pa < pb else "above"
            opposite = "above" if want == "below" else "below"
            c = compare(rows, "fb_stack", "fb", g, a.seeds)
            v = verdict([c], lambda p: p == want, lambda p: p == opposite)
            row(f"3. FB-stack {want} FB (the paper's order here)", g, ["fb_stack", "fb"], v)
    for d in DOMAINS:
        for s in SETTINGS:
            g = f"{d}/{s}"
            parts = [compare(rows, "fbm", o, g, a.seeds) for o in BASELINES]
            row("4. FB-M similar to or better than every method", g, ["fbm"] + BASELINES,
                verdict(parts, lambda p: p in ("above", "overlap"), lambda p: p == "below"))
    for d in ["cheetah", "quadruped"]:
        g = f"{d}/dynamics_2x"
        c = compare(rows, "fbm", "mdp", g, a.seeds)
        row("5. FB-M above the oracle (extrapolation)", g, ["fbm", "mdp"],
            verdict([c], lambda p: p == "above", lambda p: p == "below"))
    print("\n".join(out))


if __name__ == "__main__":
    main()
