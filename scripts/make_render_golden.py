#!/usr/bin/env python3
"""Golden frames from dm_control's own renderer, for the pixel test in tests/render.rs.

For each domain, two physics states (the reset of seed 0 of the ExORL task's dm_control environment, and the
state after 40 uniform random actions from it) are rendered by `physics.render(height, width, camera_id)`
with MUJOCO_GL=egl, from the domain's usual camera and from the free camera (-1). Writes
tests/fixtures/render/<domain>_<state>_<camera>.png and states.json (the physics states, the cameras, the
size and the GL implementation that drew them: compare only frames drawn by the same one).

Usage:  MUJOCO_GL=egl scripts/make_render_golden.py [--out tests/fixtures/render]
        (needs `pip install dm-control==1.0.50 mujoco==3.17.0 pyopengl pillow`)
"""
import argparse
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from dm_control import suite  # noqa: E402
from OpenGL import GL  # noqa: E402
from PIL import Image  # noqa: E402

assert mujoco.__version__ == "3.17.0", mujoco.__version__

WIDTH, HEIGHT = 160, 120
DOMAINS = {"walker": ("walk", "side"), "cheetah": ("run", "side"), "quadruped": ("walk", "y")}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="tests/fixtures/render")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    fixture = {"width": WIDTH, "height": HEIGHT, "mujoco": mujoco.__version__, "frames": []}
    for domain, (task, camera) in DOMAINS.items():
        env = suite.load(domain, task, task_kwargs={"random": 0})
        env.reset()
        physics = env.physics
        rng = np.random.default_rng(0)
        states = {"reset": physics.get_state().copy()}
        spec = env.action_spec()
        for _ in range(40):
            env.step(rng.uniform(spec.minimum, spec.maximum))
        states["walked"] = physics.get_state().copy()
        for name, state in states.items():
            with physics.reset_context():
                physics.set_state(state)
            for cam in (camera, -1):
                pixels = physics.render(height=HEIGHT, width=WIDTH, camera_id=cam)
                file = f"{domain}_{name}_{'free' if cam == -1 else cam}.png"
                Image.fromarray(pixels).save(os.path.join(args.out, file), optimize=True)
                fixture["frames"].append(
                    {"domain": domain, "state": name, "camera": cam, "file": file,
                     "physics": [float(x) for x in state]})
        if "gl" not in fixture:
            fixture["gl"] = "{} {}".format(GL.glGetString(GL.GL_VENDOR).decode(),
                                           GL.glGetString(GL.GL_RENDERER).decode())
    with open(os.path.join(args.out, "states.json"), "w") as f:
        json.dump(fixture, f, indent=1)
    print(f"wrote {len(fixture['frames'])} frames drawn by {fixture['gl']} to {args.out}")


if __name__ == "__main__":
    main()
