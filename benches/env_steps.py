#!/usr/bin/env python3
"""Environment steps per second, single thread, in one run: raw MuJoCo physics and fbm's env step (from
`fbm bench env --json`) side by side with dm_control's Python env (dm-control 1.0.50, mujoco 3.17.0).

Usage: benches/env_steps.py [--steps 20000] [--fbm target/release/fbm]
Needs `pip install dm-control==1.0.50 mujoco==3.17.0` (scripts/bench_env.sh makes a venv with them).
"""
import argparse
import json
import os
import subprocess
import time

import numpy as np
from dm_control import suite

TASKS = {"walker": "walk", "cheetah": "run", "quadruped": "walk"}


def dm_control_rate(domain, steps, rounds):
    env = suite.load(domain, TASKS[domain], task_kwargs={"random": 0})
    spec = env.action_spec()
    rng = np.random.RandomState(7)
    actions = rng.uniform(spec.minimum, spec.maximum, (1000, spec.shape[0]))
    best = float("inf")
    for _ in range(rounds):
        ts = env.reset()
        t = time.perf_counter()
        for s in range(steps):
            ts = env.step(actions[s % 1000])
            if ts.last():
                env.reset()
        best = min(best, time.perf_counter() - t)
    return steps / best


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--fbm", default=os.path.join(os.path.dirname(__file__), "..", "target", "release", "fbm"))
    args = ap.parse_args()
    fbm = json.loads(subprocess.check_output(
        [args.fbm, "bench", "env", "--json", "--steps", str(args.steps), "--rounds", str(args.rounds)]))
    print(f"{'domain':<10} {'mj_step×n':>10} {'legacy':>10} {'fbm env':>10} {'dm_control':>11}"
          f" {'fbm/legacy':>11} {'fbm/dm_control':>15}")
    for row in fbm:
        d = row["domain"]
        py = dm_control_rate(d, args.steps, args.rounds)
        print(f"{d:<10} {row['raw_physics_steps_per_s']:>10.0f} {row['raw_legacy_steps_per_s']:>10.0f}"
              f" {row['env_steps_per_s']:>10.0f} {py:>11.0f} {row['env_steps_per_s'] / row['raw_legacy_steps_per_s']:>11.3f}"
              f" {row['env_steps_per_s'] / py:>15.2f}")


if __name__ == "__main__":
    main()
