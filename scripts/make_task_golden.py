#!/usr/bin/env python3
"""Golden rewards for all twelve tasks, each from the code that defines it, over states that reach every branch.

tests/golden.rs checks fbm's rewards along random-policy trajectories (scripts/make_golden.py), but those
trajectories are slow (cheetah_run stays below 0.03) and the six custom tasks there are this project's own
transcription. This script computes every task's reward with its defining code instead:

  dm_control 1.0.50 suite     walker stand / walk / run, cheetah run, quadruped walk / run
  ExORL custom_dmc_tasks      walker flip, cheetah run_backward, quadruped stand / jump
  controllable_agent          cheetah walk / walk_backward   (url_benchmark/custom_dmc_tasks/cheetah.py)

Each task's environment is built by its own module from its own XML (the custom cheetah.xml's include lines
name a path on its author's machine; they are pointed at dm_control's identical common/*.xml in memory). The
states are drawn far from the data's range (speeds to ±16 m/s, spins to ±14 rad/s, bodies lifted, tipped and
upside down) and the script refuses to write a fixture unless every branch of every reward is reached (the
regions are written next to the states, computed with the reference's own physics accessors).

None of the reference code is copied or committed: pass the checkouts.

Usage:
  pip install dm-control==1.0.50 mujoco==3.17.0
  git clone https://github.com/denisyarats/exorl; git clone https://github.com/facebookresearch/controllable_agent
  scripts/make_task_golden.py --exorl exorl --controllable-agent controllable_agent [--out tests/fixtures]
"""
import argparse
import importlib.util
import json
import os
import re

import mujoco
import numpy as np
from dm_control import suite
from dm_control.suite import common

assert mujoco.__version__ == "3.17.0", mujoco.__version__
if not hasattr(np, "in1d"):  # ExORL's quadruped.py calls np.in1d, which NumPy 2 removed; isin is its successor
    np.in1d = np.isin

STATES = 160  # per domain


def load_module(path, name):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def with_local_includes(module):
    """The reference XML names `/private/home/.../dm_control/common/X.xml`: load `./common/X.xml` instead."""
    original = module.get_model_and_assets

    def patched():
        xml, assets = original()
        text = xml.decode() if isinstance(xml, bytes) else xml
        text = re.sub(r'file="[^"]*/common/([a-z_]+\.xml)"', r'file="./common/\1"', text)
        return text, assets

    module.get_model_and_assets = patched
    return module


def references(exorl, ca):
    """(domain, task) -> (reference name, a function making the reference's environment)."""
    ex = lambda f: os.path.join(exorl, "custom_dmc_tasks", f)
    ex_walker = load_module(ex("walker.py"), "exorl_walker")
    ex_cheetah = with_local_includes(load_module(ex("cheetah.py"), "exorl_cheetah"))
    ex_quadruped = load_module(ex("quadruped.py"), "exorl_quadruped")
    ca_cheetah = with_local_includes(load_module(
        os.path.join(ca, "url_benchmark", "custom_dmc_tasks", "cheetah.py"), "ca_cheetah"))
    dmc = lambda d, t: ("dm_control 1.0.50 suite", lambda: suite.load(d, t, task_kwargs={"random": 0}))
    custom = lambda who, m, t: (who, lambda: m.SUITE[t](random=0))
    return {
        ("walker", "stand"): dmc("walker", "stand"),
        ("walker", "walk"): dmc("walker", "walk"),
        ("walker", "run"): dmc("walker", "run"),
        ("walker", "flip"): custom("ExORL custom_dmc_tasks/walker.py", ex_walker, "flip"),
        ("cheetah", "walk"): custom("controllable_agent custom_dmc_tasks/cheetah.py", ca_cheetah, "walk"),
        ("cheetah", "run"): dmc("cheetah", "run"),
        ("cheetah", "walk_backward"): custom("controllable_agent custom_dmc_tasks/cheetah.py", ca_cheetah,
                                             "walk_backward"),
        ("cheetah", "run_backward"): custom("ExORL custom_dmc_tasks/cheetah.py", ex_cheetah, "run_backward"),
        ("quadruped", "stand"): custom("ExORL custom_dmc_tasks/quadruped.py", ex_quadruped, "stand"),
        ("quadruped", "walk"): dmc("quadruped", "walk"),
        ("quadruped", "run"): dmc("quadruped", "run"),
        ("quadruped", "jump"): custom("ExORL custom_dmc_tasks/quadruped.py", ex_quadruped, "jump"),
    }


TASKS = {"walker": ["stand", "walk", "run", "flip"],
         "cheetah": ["walk", "run", "walk_backward", "run_backward"],
         "quadruped": ["stand", "walk", "run", "jump"]}


def random_quaternion(rng):
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def yaw_quaternion(rng):
    a = rng.uniform(-np.pi, np.pi)
    return np.array([np.cos(a / 2), 0.0, 0.0, np.sin(a / 2)])


def perturbed(domain, physics, rng):
    """A state far from the data's range, from a reset state of `physics`."""
    m = physics.model
    qpos = physics.data.qpos.copy()
    qvel = rng.normal(0.0, 2.0, size=m.nv)
    if domain == "walker":  # rootz, rootx, rooty
        qpos[0] = rng.uniform(-1.2, 0.4)
        qpos[2] = rng.uniform(-np.pi, np.pi) if rng.uniform() < 0.5 else rng.uniform(-0.3, 0.3)
        qvel[1] = rng.uniform(-4.0, 16.0)
        qvel[2] = rng.uniform(-10.0, 14.0)
    elif domain == "cheetah":  # rootx, rootz, rooty
        qvel[0] = rng.uniform(-16.0, 16.0)
        qvel[2] = rng.uniform(-10.0, 10.0)
    else:  # the free joint: position, quaternion, then linear and angular velocity
        qpos[2] = rng.uniform(0.2, 2.4)
        qpos[3:7] = yaw_quaternion(rng) if rng.uniform() < 0.6 else random_quaternion(rng)
        qvel[:3] = rng.uniform(-9.0, 9.0, size=3)
    state = physics.get_state().copy()
    state[:m.nq] = qpos
    state[m.nq:m.nq + m.nv] = qvel
    return state


def impose(env, state):
    physics = env.physics
    with physics.reset_context():
        physics.set_state(np.asarray(state))
    return physics


def regions(domain, physics):
    """The quantities each reward branches on, read with the reference physics' own accessors."""
    d = physics.named.data
    if domain == "walker":
        return {"torso_height": float(physics.torso_height()), "horizontal_velocity": float(
            physics.horizontal_velocity()), "angmomentum": float(d.subtree_angmom["torso"][1]),
            "torso_upright": float(physics.torso_upright())}
    if domain == "cheetah":
        return {"speed": float(physics.speed())}
    return {"com_height": float(d.sensordata["center_of_mass"][2]),
            "torso_velocity_x": float(physics.torso_velocity()[0]),
            "torso_upright": float(physics.torso_upright())}


# every branch the fixture must reach: (quantity, low, high) half-open intervals
BRANCHES = {
    "walker": [("torso_height", 1.2, np.inf), ("torso_height", 0.6, 1.2), ("torso_height", -np.inf, 0.6),
               ("horizontal_velocity", 8.0, np.inf), ("horizontal_velocity", 4.0, 8.0),
               ("horizontal_velocity", 1.0, 4.0), ("horizontal_velocity", 0.0, 1.0),
               ("horizontal_velocity", -np.inf, 0.0),
               ("angmomentum", 5.0, np.inf), ("angmomentum", 0.0, 5.0), ("angmomentum", -np.inf, 0.0),
               ("torso_upright", -1.0, -0.5), ("torso_upright", 0.5, 1.0)],
    "cheetah": [("speed", 10.0, np.inf), ("speed", 2.0, 10.0), ("speed", 0.0, 2.0), ("speed", -2.0, 0.0),
                ("speed", -10.0, -2.0), ("speed", -np.inf, -10.0)],
    "quadruped": [("com_height", 1.0, np.inf), ("com_height", 0.0, 1.0),
                  ("torso_velocity_x", 5.0, np.inf), ("torso_velocity_x", 0.5, 5.0),
                  ("torso_velocity_x", 0.0, 0.5), ("torso_velocity_x", -np.inf, 0.0),
                  ("torso_upright", -1.0, -0.5), ("torso_upright", 0.9, 1.0 + 1e-9)],
}


def golden(domain, refs, rng):
    envs = {t: refs[(domain, t)][1]() for t in TASKS[domain]}
    for env in envs.values():
        env.reset()
    base = envs[TASKS[domain][0]]
    states = []
    for i in range(STATES):
        if i % 20 == 0:
            base.reset()
        states.append(perturbed(domain, base.physics, rng).tolist())
    out = {"domain": domain, "mujoco": mujoco.__version__, "dm_control": "1.0.50",
           "references": {t: refs[(domain, t)][0] for t in TASKS[domain]},
           "states": states, "rewards": [], "regions": []}
    for s in states:
        out["rewards"].append({t: float(env.task.get_reward(impose(env, s))) for t, env in envs.items()})
        out["regions"].append(regions(domain, impose(base, s)))
    for q, lo, hi in BRANCHES[domain]:
        n = sum(lo <= r[q] < hi for r in out["regions"])
        assert n >= 2, f"{domain}: only {n} states with {q} in [{lo}, {hi}); draw more"
    for t in TASKS[domain]:
        values = [r[t] for r in out["rewards"]]
        assert max(values) > 0.99 and min(values) < 0.05, f"{domain} {t}: rewards {min(values)}..{max(values)}"
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--exorl", required=True, help="a checkout of github.com/denisyarats/exorl")
    ap.add_argument("--controllable-agent", required=True,
                    help="a checkout of github.com/facebookresearch/controllable_agent")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures"))
    args = ap.parse_args()
    refs = references(args.exorl, args.controllable_agent)
    rng = np.random.RandomState(2024)
    path = os.path.join(args.out, "golden_tasks.json")
    fixture = {d: golden(d, refs, rng) for d in TASKS}
    with open(path, "w") as f:
        json.dump(fixture, f)
    for d, g in fixture.items():
        print(d, {t: f"{min(r[t] for r in g['rewards']):.3f}..{max(r[t] for r in g['rewards']):.3f}"
                  for t in TASKS[d]})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
