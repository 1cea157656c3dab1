#!/usr/bin/env python3
"""A reward of your own, in a few lines of Python, for `fbm prompt --rewards` (docs/prompting.md).

"Stand tall and still" on walker, a behaviour none of the twelve tasks asks for: the torso's height
(observation 14) above 1.2 m earns up to 1, scaled down by the torso's forward speed (physics state entry 9,
qvel[0]):  r = clip((h − 0.8) / 0.4, 0, 1) · exp(−|v_x|).

  example_reward.py label DATASET.parquet OUT.csv [--rows 10000]   labelled dataset rows (`row,reward`; at
                                                                    most as many rows as the dataset has)
  example_reward.py score STATES.parquet                            the reward summed over each episode of
                                                                    `fbm prompt --states-out` (steps 1..T)
Needs pyarrow to read Parquet (`pip install pyarrow`); nothing else beyond the standard library.
"""
import argparse
import math
import random

try:
    import pyarrow.parquet as pq
except ImportError:
    raise SystemExit("example_reward.py needs pyarrow to read Parquet: pip install pyarrow")


def reward(height, vx):
    return min(max((height - 0.8) / 0.4, 0.0), 1.0) * math.exp(-abs(vx))


def main():
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    lab = sub.add_parser("label")
    lab.add_argument("dataset")
    lab.add_argument("out")
    lab.add_argument("--rows", type=int, default=10000)
    lab.add_argument("--seed", type=int, default=0)
    sc = sub.add_parser("score")
    sc.add_argument("states")
    args = ap.parse_args()
    if args.cmd == "label":
        t = pq.read_table(args.dataset, columns=["obs_14", "phys_9"])
        h, v = t.column("obs_14").to_pylist(), t.column("phys_9").to_pylist()
        if args.rows < 1:
            ap.error("--rows must be at least 1")
        n = min(args.rows, len(h))
        if n < args.rows:
            print(f"{args.dataset}: {len(h)} rows, so all of them are labelled (--rows {args.rows})")
        rows = random.Random(args.seed).sample(range(len(h)), n)
        with open(args.out, "w") as f:
            f.write("row,reward\n")
            for r in rows:
                f.write(f"{r},{reward(h[r], v[r])}\n")
        print(f"{args.out}: {len(rows)} labelled rows")
    else:
        t = pq.read_table(args.states, columns=["episode", "obs_14", "phys_9"])
        ep, h, v = (t.column(c).to_pylist() for c in ("episode", "obs_14", "phys_9"))
        returns, first = {}, {}
        for e, hh, vv in zip(ep, h, v):
            if e not in first:  # row 0 of an episode is the reset: no reward
                first[e] = True
                returns[e] = 0.0
                continue
            returns[e] += reward(hh, vv)
        for e, r in sorted(returns.items()):
            print(f"episode {e}: stand-tall-and-still return {r:.1f}")


if __name__ == "__main__":
    main()
