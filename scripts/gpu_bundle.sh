#!/usr/bin/env bash
# Packs what scripts/gpu_check.sh needs on a GPU machine that has no Rust toolchain and no network into one
# git-ignored folder (default .gpu/; fbm alone compresses to 14.7 MB): fbm and the wgpu_smoke test built here with
# --features wgpu,cuda, stripped and xz-compressed, the MuJoCo library and model files (.mujoco/), and the
# smoke config's dataset. On the GPU machine, from the repository root:
#
#   .gpu/run.sh OUT_DIR      # unpacks into /tmp/fbm-gpu, then runs scripts/gpu_check.sh OUT_DIR with them
#
# The build takes long on 2 cores (80 minutes beside other work): CARGO_TARGET_DIR (default target-gpu/)
# keeps it apart from the default build.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
dest=${1:-.gpu}
target=${CARGO_TARGET_DIR:-target-gpu}
scripts/setup.sh
CARGO_TARGET_DIR=$target cargo build --release --locked --features wgpu,cuda
smoke=$(CARGO_TARGET_DIR=$target cargo test --release --locked --features wgpu,cuda --test wgpu_smoke --no-run \
  --message-format=json 2>/dev/null | python3 -c '
import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m["target"]["name"] == "wgpu_smoke" and m.get("executable"):
        print(m["executable"])')
[ -x "$smoke" ] || { echo "gpu_bundle: the wgpu_smoke test binary was not built" >&2; exit 1; }
[ -f datasets/smoke_walker_random.parquet ] ||
  target/release/fbm collect --domain walker --episodes 4 --seed 0 --out datasets/smoke_walker_random.parquet
rm -rf "$dest"
mkdir -p "$dest/datasets"
for pair in "fbm:$target/release/fbm" "wgpu_smoke:$smoke"; do
  name=${pair%%:*}
  strip -o "$dest/$name" "${pair#*:}"
  xz -T0 -6 "$dest/$name"
done
cp -r .mujoco "$dest/mujoco"
cp datasets/smoke_walker_random.parquet "$dest/datasets/"
cat > "$dest/run.sh" <<'EOF'
#!/usr/bin/env bash
# Unpacks the bundle scripts/gpu_bundle.sh made and runs scripts/gpu_check.sh OUT_DIR with it.
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
cd "$here/.."
[ $# -eq 1 ] || { echo "usage: $0 OUT_DIR" >&2; exit 2; }
bin=/tmp/fbm-gpu
mkdir -p "$bin" datasets
for name in fbm wgpu_smoke; do
  python3 -c 'import lzma, shutil, sys; shutil.copyfileobj(lzma.open(sys.argv[1]), open(sys.argv[2], "wb"))' \
    "$here/$name.xz" "$bin/$name"
  chmod +x "$bin/$name"
done
[ -d .mujoco ] || cp -r "$here/mujoco" .mujoco
[ -f datasets/smoke_walker_random.parquet ] || cp "$here/datasets/smoke_walker_random.parquet" datasets/
FBM_BIN=$bin/fbm FBM_SMOKE=$bin/wgpu_smoke BACKENDS=${BACKENDS:-wgpu,cuda} exec scripts/gpu_check.sh "$1"
EOF
chmod +x "$dest/run.sh"
du -sh "$dest"
echo "gpu_bundle: on the GPU machine run $dest/run.sh OUT_DIR (carry $dest)"
