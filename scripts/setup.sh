#!/usr/bin/env bash
# Fetches the real MuJoCo 3.17.0 shared library (from the `mujoco` wheel on PyPI) and the DeepMind Control
# Suite model files (from the `dm-control` wheel) into the git-ignored folder .mujoco/.
# Idempotent: does nothing when .mujoco/READY exists and matches the pinned versions.
#
#   .mujoco/lib/libmujoco.so.3.17.0   the library the binary loads (found through an rpath)
#   .mujoco/lib/libmujoco.so          link-time symlink
#   .mujoco/models/{walker,cheetah,quadruped}.xml, .mujoco/models/common/*.xml
set -euo pipefail

MUJOCO_VERSION=3.17.0
DM_CONTROL_VERSION=1.0.50
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
dest="$root/.mujoco"
stamp="mujoco==$MUJOCO_VERSION dm-control==$DM_CONTROL_VERSION"

if [ -f "$dest/READY" ] && [ "$(cat "$dest/READY")" = "$stamp" ]; then
  exit 0
fi

python=${PYTHON:-python3}
command -v "$python" >/dev/null || { echo "setup: python3 with pip is needed to fetch the MuJoCo wheel" >&2; exit 1; }

tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
echo "setup: downloading mujoco==$MUJOCO_VERSION and dm-control==$DM_CONTROL_VERSION wheels (no dependencies)" >&2
"$python" -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.11 --platform manylinux_2_28_x86_64 \
  -d "$tmp/wheels" "mujoco==$MUJOCO_VERSION" "dm-control==$DM_CONTROL_VERSION"

staging="$dest.partial"
rm -rf "$staging"
mkdir -p "$staging/lib" "$staging/models/common"
"$python" - "$tmp/wheels" "$staging" "$MUJOCO_VERSION" <<'PY'
import glob, os, sys, zipfile
wheels, out, version = sys.argv[1:4]
(mj,) = glob.glob(os.path.join(wheels, "mujoco-*.whl"))
(dmc,) = glob.glob(os.path.join(wheels, "dm_control-*.whl"))
lib = f"libmujoco.so.{version}"
with zipfile.ZipFile(mj) as z:
    with open(os.path.join(out, "lib", lib), "wb") as f:
        f.write(z.read(f"mujoco/{lib}"))
with zipfile.ZipFile(dmc) as z:
    for name in ("walker.xml", "cheetah.xml", "quadruped.xml",
                 "common/materials.xml", "common/skybox.xml", "common/visual.xml"):
        with open(os.path.join(out, "models", name), "wb") as f:
            f.write(z.read(f"dm_control/suite/{name}"))
PY
ln -sf "libmujoco.so.$MUJOCO_VERSION" "$staging/lib/libmujoco.so"
echo "$stamp" > "$staging/READY"
rm -rf "$dest"
mv "$staging" "$dest"
echo "setup: MuJoCo $MUJOCO_VERSION and the DMC models are in $dest" >&2
