#!/usr/bin/env python3
"""How much a zero-shot score moves with the labels z is inferred from (issue 47, evaluation noise).

For one checkpoint and each task: z is inferred twice, from two independent draws of `--labels` labelled
states (`fbm prompt --task T --seed S --save-z`, label seeds S1 and S2), and each z is rolled out on the same
episodes (`fbm prompt --z Z --seed E`: the same resets and occlusion draws for both). The difference of the
two mean returns is the part of evaluation noise that comes from the label draw alone; the cosine of the two
z says how far apart they point. For comparison, the first z is also rolled out on other episodes (episode
seed + 1): the difference there is the episodes' part. Two draws of 10,000 of a 200,000-row dataset share about 5% of their rows.

  label_noise.py CHECKPOINT [--label-seeds 11 12] [--episode-seed 1] [--episodes 10] [--labels 10000]
                 [--fbm target/release/fbm] [--json OUT]
Standard library only.
"""
import argparse
import json
import math
import os
import subprocess
import tempfile


def run(fbm, args):
    out = subprocess.run([fbm] + args, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"fbm {' '.join(args)}: {out.stderr.strip()}")
    return json.loads(out.stdout)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint")
    ap.add_argument("--label-seeds", type=int, nargs=2, default=[11, 12])
    ap.add_argument("--episode-seed", type=int, default=1)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--labels", type=int, default=10000)
    ap.add_argument("--fbm", default="target/release/fbm")
    ap.add_argument("--json")
    a = ap.parse_args()
    common = ["--checkpoint", a.checkpoint, "--labels", str(a.labels), "--json"]
    # the domain's tasks, from a one-episode prompt of a random z
    first = run(a.fbm, ["prompt"] + common + ["--episodes", "1", "--seed", str(a.label_seeds[0]),
                                              "--goal-row", "0", "--random-z"])
    tasks = [t["task"] for t in first["tasks"]]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for task in tasks:
            zs, means = [], []
            for s in a.label_seeds:
                zf = os.path.join(tmp, f"{task}_{s}.json")
                run(a.fbm, ["prompt"] + common + ["--task", task, "--seed", str(s), "--episodes", "1",
                                                  "--save-z", zf])
                with open(zf) as fh:
                    zs.append(json.load(fh)["z"])
                got = run(a.fbm, ["prompt"] + common + ["--z", zf, "--seed", str(a.episode_seed),
                                                        "--episodes", str(a.episodes)])
                ret = next(t for t in got["tasks"] if t["task"] == task)
                means.append(ret["mean"])
            # the same z (the first) on other episodes (episode seed + 1): the episodes' part, for comparison
            zf = os.path.join(tmp, f"{task}_{a.label_seeds[0]}.json")
            got = run(a.fbm, ["prompt"] + common + ["--z", zf, "--seed", str(a.episode_seed + 1),
                                                    "--episodes", str(a.episodes)])
            other_episodes = next(t for t in got["tasks"] if t["task"] == task)["mean"]
            dot = sum(x * y for x, y in zip(*zs))
            cos = dot / math.sqrt(sum(x * x for x in zs[0]) * sum(y * y for y in zs[1]))
            ep_diff = abs(means[0] - other_episodes)
            rows.append({"task": task, "means": means, "difference": abs(means[0] - means[1]), "cosine": cos,
                         "other_episodes_mean": other_episodes, "episodes_difference": ep_diff})
            print(f"{task:<22} z1, z2 on the same episodes {means[0]:7.1f} {means[1]:7.1f} (|Δ| "
                  f"{abs(means[0] - means[1]):6.1f}, cos {cos:.3f}); z1 on other episodes {other_episodes:7.1f} "
                  f"(|Δ| {ep_diff:6.1f})")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"checkpoint": a.checkpoint, "episodes": a.episodes, "labels": a.labels, "tasks": rows},
                      fh, indent=2)


if __name__ == "__main__":
    main()
