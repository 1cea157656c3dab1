#!/usr/bin/env python3
"""Golden vectors from dm_control itself, for the parity tests in tests/golden.rs.

Runs dm-control 1.0.50 on mujoco 3.17.0 (pip) with ExORL's wrapper stack (float32 actions in [-1, 1] mapped
to ctrl by dm_control's `action_scale.Wrapper`, action repeat 1) and writes one JSON fixture per domain:

  resets    for several seeds: the random draws the task made, and the reset physics state and observation
  replays   from states reached by a random policy: 60 random actions, with observation, physics and the
            reward of every task of the domain after each step
  relabel   states along those trajectories with every task's reward and the observation, computed as ExORL's
            `relable_episode` does (reset_context + set_state)

The custom tasks (walker flip, cheetah walk / walk_backward / run_backward, quadruped stand / jump) are not
in dm_control; their rewards are written here from URLB / ExORL / controllable_agent's definitions with
dm_control's own `rewards.tolerance` and physics accessors.

Usage:  scripts/make_golden.py [--out tests/fixtures]   (needs `pip install dm-control==1.0.50 mujoco==3.17.0`)
"""
import argparse
import json
import os

import mujoco
import numpy as np
from dm_control import suite
from dm_control.suite import cheetah, quadruped, walker
from dm_control.suite.wrappers import action_scale
from dm_control.utils import rewards

assert mujoco.__version__ == "3.17.0", mujoco.__version__

SEEDS = [0, 1, 2, 3, 4]
REPLAYS = 3
REPLAY_STEPS = 60
WARMUP_STEPS = [0, 40, 150]  # random steps from reset before the replayed state is taken


class ActionDType:
    """ExORL's ActionDTypeWrapper: the agent's float32 actions are cast to the env's float64 spec."""

    def __init__(self, env):
        self._env = env
        spec = env.action_spec()
        self._spec = spec.replace(dtype=np.float32)

    def action_spec(self):
        return self._spec

    def step(self, action):
        return self._env.step(action.astype(self._env.action_spec().dtype))

    def reset(self):
        return self._env.reset()

    def __getattr__(self, name):
        return getattr(self._env, name)


class RecordingRandom:
    """Wraps the task's RandomState and records every value it hands out."""

    def __init__(self, rs):
        self.rs = rs
        self.uniform_draws, self.normal_draws = [], []

    def uniform(self, low=0.0, high=1.0, size=None):
        v = self.rs.uniform(low, high, size)
        self.uniform_draws.extend(np.atleast_1d(v).astype(float).tolist())
        return v

    def randn(self, *shape):
        v = self.rs.randn(*shape)
        self.normal_draws.extend(np.atleast_1d(v).astype(float).tolist())
        return v

    def __getattr__(self, name):
        raise AttributeError(f"unrecorded RandomState method {name}")


# ---- rewards of every task, from dm_control's physics -------------------------------------------------------

def walker_rewards(physics):
    def suite_reward(speed):
        return walker.PlanarWalker(move_speed=speed).get_reward(physics)
    standing = rewards.tolerance(physics.torso_height(), bounds=(walker._STAND_HEIGHT, float("inf")),
                                 margin=walker._STAND_HEIGHT / 2)
    upright = (1 + physics.torso_upright()) / 2
    stand_reward = (3 * standing + upright) / 4
    # URLB/ExORL custom_dmc_tasks/walker.py `Flip`, forward = +1
    flip_move = rewards.tolerance(physics.named.data.subtree_angmom["torso"][1], bounds=(5.0, float("inf")),
                                  margin=5.0, value_at_margin=0, sigmoid="linear")
    return {"stand": suite_reward(0.0), "walk": suite_reward(walker._WALK_SPEED),
            "run": suite_reward(walker._RUN_SPEED), "flip": stand_reward * (5 * flip_move + 1) / 6}


def cheetah_rewards(physics):
    def move(v, speed):
        return rewards.tolerance(v, bounds=(speed, float("inf")), margin=speed, value_at_margin=0,
                                 sigmoid="linear")
    v = physics.speed()
    return {"walk": move(v, 2.0), "run": cheetah.Cheetah().get_reward(physics),
            "walk_backward": move(-v, 2.0), "run_backward": move(-v, cheetah._RUN_SPEED)}


def quadruped_rewards(physics):
    upright = quadruped._upright_reward(physics)
    jump = rewards.tolerance(physics.named.data.sensordata["center_of_mass"][2], bounds=(1.0, float("inf")),
                             margin=1.0, value_at_margin=0.5, sigmoid="linear")
    return {"stand": upright,
            "walk": quadruped.Move(desired_speed=quadruped._WALK_SPEED).get_reward(physics),
            "run": quadruped.Move(desired_speed=quadruped._RUN_SPEED).get_reward(physics),
            "jump": upright * jump}


DOMAINS = {
    # (suite task used to build the physics, reward function)
    "walker": ("walk", walker_rewards),
    "cheetah": ("run", cheetah_rewards),
    "quadruped": ("walk", quadruped_rewards),
}


def make_env(domain, seed):
    task, _ = DOMAINS[domain]
    env = suite.load(domain, task, task_kwargs={"random": seed})
    recorder = RecordingRandom(env.task._random)
    env.task._random = recorder
    return action_scale.Wrapper(ActionDType(env), minimum=-1.0, maximum=+1.0), env, recorder


def floats(x):
    return np.asarray(x, dtype=np.float64).ravel().tolist()


def observation(ts):
    return floats(np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in ts.observation.values()])
                  .astype(np.float32))


def relabelled(raw, state):
    physics = raw.physics
    with physics.reset_context():
        physics.set_state(np.asarray(state))
    obs = np.concatenate([np.asarray(v).ravel() for v in raw.task.get_observation(physics).values()])
    return DOMAINS[raw_domain(raw)][1](physics), floats(obs.astype(np.float32))


def raw_domain(raw):
    return type(raw.task).__module__.rsplit(".", 1)[-1]


def golden(domain):
    _, reward_fn = DOMAINS[domain]
    out = {"domain": domain, "mujoco": mujoco.__version__, "dm_control": "1.0.50", "resets": [], "replays": [],
           "relabel": {"states": [], "rewards": [], "observations": []}}
    for seed in SEEDS:
        env, raw, rec = make_env(domain, seed)
        ts = env.reset()
        out["resets"].append({"seed": seed, "uniform": rec.uniform_draws, "normal": rec.normal_draws,
                              "physics": floats(raw.physics.get_state()), "observation": observation(ts)})
    rng = np.random.RandomState(1234)
    for r in range(REPLAYS):
        env, raw, _ = make_env(domain, 100 + r)
        env.reset()
        dim = env.action_spec().shape[0]
        for _ in range(WARMUP_STEPS[r]):
            env.step(rng.uniform(-1, 1, dim).astype(np.float32))
        start = floats(raw.physics.get_state())
        # the replay starts from the state imposed with relabelling semantics, as `fbm env replay` does
        with raw.physics.reset_context():
            raw.physics.set_state(np.asarray(start))
        actions, steps = [], []
        for _ in range(REPLAY_STEPS):
            a = rng.uniform(-1, 1, dim).astype(np.float32)
            ts = env.step(a)
            actions.append(floats(a))
            steps.append({"observation": observation(ts), "physics": floats(raw.physics.get_state()),
                          "rewards": reward_fn(raw.physics)})
        out["replays"].append({"physics": start, "actions": actions, "steps": steps})
        for s in [start] + [steps[i]["physics"] for i in range(0, REPLAY_STEPS, 6)]:
            rw, ob = relabelled(raw, s)
            out["relabel"]["states"].append(s)
            out["relabel"]["rewards"].append({k: float(v) for k, v in rw.items()})
            out["relabel"]["observations"].append(ob)
    for step in (s for rep in out["replays"] for s in rep["steps"]):
        step["rewards"] = {k: float(v) for k, v in step["rewards"].items()}
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures"))
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    for domain in DOMAINS:
        path = os.path.join(args.out, f"golden_{domain}.json")
        with open(path, "w") as f:
            json.dump(golden(domain), f)
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
