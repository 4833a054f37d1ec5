#!/usr/bin/env bash
# Here: download the wheels the GPU machine lacks and split them into carry-sized pieces.
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
grep -qx '/.gpu/' .git/info/exclude 2>/dev/null || echo /.gpu/ >> .git/info/exclude
PY=${PYTHON:-python3}
mkdir -p .gpu/dl .gpu/p1 .gpu/p2 .gpu/p3 .gpu/p4 .gpu/light
[ -n "$(ls .gpu/dl/warp_lang-*.whl 2>/dev/null)" ] || $PY -m pip download -q --no-deps --only-binary=:all: \
  --python-version 3.12 --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
  --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d .gpu/dl warp-lang==1.19.0 taichi==1.7.4 dill trimesh
rm -f .gpu/p*/* .gpu/light/*
split -b 50M -d -a 1 .gpu/dl/warp_lang-*.whl .gpu/p1/warp.part.
mv .gpu/p1/warp.part.1 .gpu/p2/; mv .gpu/p1/warp.part.2 .gpu/p3/
basename .gpu/dl/warp_lang-*.whl > .gpu/p4/warp.name
cp .gpu/dl/taichi-*.whl .gpu/dl/dill-*.whl .gpu/dl/trimesh-*.whl .gpu/p4/
cp .gpu/dl/dill-*.whl .gpu/dl/trimesh-*.whl .gpu/light/     # one call, torch backend only (remote.sh light)
du -sh .gpu/p*
