#!/usr/bin/env bash
# Fetch the samurai monastery mesh (samurai_monastry.obj + .mtl, 10 MB, a modelled temple compound
# about 125 m x 120 m, y up, meters) from the pybullet 3.2.7 wheel on PyPI, whose pybullet_data
# folder ships it (Bullet Physics, zlib license), into experiments/meshes/samurai_monastery/
# (ignored by git). Then: raem run experiments/configs/monastery.toml
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
dest="$here/samurai_monastery"
if [[ -f "$dest/samurai_monastry.obj" ]]; then
  echo "already there: $dest/samurai_monastry.obj"
  exit 0
fi
repo="$(cd "$here/../.." && pwd)"
python="${PYTHON:-$repo/.venv/bin/python}"  # the project's environment (bash dev.sh setup), which has pip
[[ -x "$python" ]] || python=python3
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
"$python" -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.11 \
  --platform manylinux2014_x86_64 --dest "$tmp" pybullet==3.2.7
wheel="$(ls "$tmp"/pybullet-3.2.7-*.whl)"
"$python" - "$wheel" "$tmp/out" <<'PY'
import sys, zipfile
with zipfile.ZipFile(sys.argv[1]) as z:
    for name in ("pybullet_data/samurai_monastry.obj", "pybullet_data/samurai_monastry.mtl"):
        z.extract(name, sys.argv[2])
PY
mkdir -p "$dest"
mv "$tmp/out/pybullet_data/samurai_monastry.obj" "$tmp/out/pybullet_data/samurai_monastry.mtl" "$dest/"
echo "fetched: $dest/samurai_monastry.obj"
