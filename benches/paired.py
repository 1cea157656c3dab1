#!/usr/bin/env python3
"""Paired step timing on a shared, noisy host: two step servers, timed alternately, one step each in turn.

On this project's 2-core VM the same step's time drifts by up to 2x within minutes (neighbours, frequency),
so two programs timed in separate runs, even alternated run by run, give ratios anywhere from 0.7 to 1.3.
Here the two programs' steps alternate one at a time (order A B, B A, A B, ... so neither always goes
first), with a short pause between steps so that the other side's idle threads stop spinning; each pair of
steps sees nearly the same host, and the median of the per-pair ratios A/B is what to quote, with its
quartiles and each side's min and median.

Each side is a command speaking the serve protocol: after its set-up and warm-up it prints `ready`; then for
each `step` line it reads it runs one update and prints its milliseconds (`fbm bench fb --serve`,
`benches/reference/{fb,fbm,hilp}_step.py --serve SIZE`).

Usage:
  benches/paired.py --pairs 20 \\
      --a "target/release/fbm bench fb --serve --methods hilp --backends fused --sizes paper" \\
      --b ".venv-torch/bin/python benches/reference/hilp_step.py --serve paper"
Prints one JSON object on stdout (`--label` names it).
"""
import argparse
import json
import shlex
import statistics
import subprocess
import sys
import time


class Server:
    def __init__(self, cmd, name):
        self.name = name
        self.proc = subprocess.Popen(shlex.split(cmd), stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        line = self.proc.stdout.readline().strip()
        if line != "ready":
            self.proc.kill()
            sys.exit(f"paired.py: side {name} ({cmd}) did not start: it printed {line!r} instead of 'ready'")

    def step(self):
        self.proc.stdin.write("step\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline().strip()
        try:
            return float(line)
        except ValueError:
            sys.exit(f"paired.py: side {self.name} answered {line!r} instead of a time in ms")

    def close(self):
        try:
            self.proc.stdin.close()
        except BrokenPipeError:
            pass
        self.proc.wait(timeout=60)


def quartiles(xs):
    q = statistics.quantiles(xs, n=4, method="inclusive")
    return q[0], statistics.median(xs), q[2]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--a", required=True, help="side A's serve command")
    ap.add_argument("--b", required=True, help="side B's serve command")
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--pause", type=float, default=0.3, help="seconds between steps (idle threads stop spinning)")
    ap.add_argument("--label", default="")
    args = ap.parse_args()
    # one side is set up while the other waits: set-up costs are not timed
    a = Server(args.a, "A")
    b = Server(args.b, "B")
    ta, tb = [], []
    for i in range(args.pairs):
        order = (a, b) if i % 2 == 0 else (b, a)
        for side in order:
            time.sleep(args.pause)
            (ta if side is a else tb).append(side.step())
    a.close()
    b.close()
    ratios = [x / y for x, y in zip(ta, tb)]
    q1, med, q3 = quartiles(ratios)
    out = {
        "label": args.label,
        "pairs": args.pairs,
        "a": args.a,
        "b": args.b,
        "a_ms": {"min": min(ta), "median": statistics.median(ta), "max": max(ta)},
        "b_ms": {"min": min(tb), "median": statistics.median(tb), "max": max(tb)},
        "ratio_a_over_b": {"q1": q1, "median": med, "q3": q3, "pairs_a_faster": sum(r < 1 for r in ratios)},
    }
    print(json.dumps(out))
    print(
        f"{args.label or 'A/B'}: A median {out['a_ms']['median']:.1f} ms (min {min(ta):.1f}), "
        f"B median {out['b_ms']['median']:.1f} ms (min {min(tb):.1f}); A/B per pair: median {med:.3f} "
        f"[{q1:.3f}, {q3:.3f}], A faster in {out['ratio_a_over_b']['pairs_a_faster']} of {args.pairs}",
        file=sys.stderr,
    )


if __name__ == "__main__":
    main()
