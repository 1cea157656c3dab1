#!/usr/bin/env python3
"""Does a goal prompt reach its goal better than a random z? (docs/prompting.md)

For GOALS dataset rows drawn with a fixed seed, runs `fbm prompt --checkpoint RUN --goal-row ROW` and the same
prompt with `--random-z` (the same episodes: same --seed, a random z normalised to √d instead of the goal's),
and compares the distances of the rollouts' true observations to the goal's: final, closest and mean over
the episode. Prints a table and writes the numbers as JSON. Only the Python standard library is needed.

Usage: scripts/goal_check.py RUN --rows N [--goals 10] [--episodes 3] [--seed 1] [--fbm target/release/fbm]
                             [--out goal_check.json]        (N: the run dataset's rows, `fbm dataset info`)
"""
import argparse
import json
import random
import subprocess


def distances(fbm, run, row, episodes, seed, random_z):
    cmd = [fbm, "prompt", "--checkpoint", run, "--goal-row", str(row), "--episodes", str(episodes),
           "--seed", str(seed), "--json"] + (["--random-z"] if random_z else [])
    out = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
    d = out["goal_distance"]
    return {k: sum(e[k] for e in d) / len(d) for k in ("final", "closest", "mean")}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run")
    ap.add_argument("--rows", type=int, required=True)
    ap.add_argument("--goals", type=int, default=10)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--fbm", default="target/release/fbm")
    ap.add_argument("--out", default="goal_check.json")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    rows = [rng.randrange(args.rows) for _ in range(args.goals)]
    results = []
    print(f"{'row':>8} | {'goal z: final':>13} {'closest':>8} {'mean':>7} | {'random z: final':>15} {'closest':>8} {'mean':>7}")
    for row in rows:
        g = distances(args.fbm, args.run, row, args.episodes, args.seed, False)
        r = distances(args.fbm, args.run, row, args.episodes, args.seed, True)
        results.append({"row": row, "goal_z": g, "random_z": r})
        print(f"{row:>8} | {g['final']:>13.3f} {g['closest']:>8.3f} {g['mean']:>7.3f} | "
              f"{r['final']:>15.3f} {r['closest']:>8.3f} {r['mean']:>7.3f}", flush=True)
    summary = {}
    for k in ("final", "closest", "mean"):
        wins = sum(x["goal_z"][k] < x["random_z"][k] for x in results)
        summary[k] = {"goal_z_closer": wins, "of": len(results),
                      "goal_z_mean": sum(x["goal_z"][k] for x in results) / len(results),
                      "random_z_mean": sum(x["random_z"][k] for x in results) / len(results)}
        print(f"{k}: the goal z is closer on {wins} of {len(results)} goals "
              f"(mean {summary[k]['goal_z_mean']:.3f} vs {summary[k]['random_z_mean']:.3f})")
    with open(args.out, "w") as f:
        json.dump({"run": args.run, "episodes": args.episodes, "seed": args.seed, "goals": results,
                   "summary": summary}, f, indent=1)


if __name__ == "__main__":
    main()
