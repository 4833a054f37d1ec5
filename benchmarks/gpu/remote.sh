#!/usr/bin/env bash
# There: `stage pN [extra]` copies a carried piece (and the carried folder .gpu/extra) to
# /root/stage; `install` reassembles and installs; `light` (carry .gpu/light) installs trimesh and
# dill alone, in one call: enough for the torch backend (`--set backend=torch`), no Warp or Taichi.
set -euo pipefail
case "$1" in
  stage) mkdir -p /root/stage && cp ".gpu/$2"/* /root/stage/
         if [ -n "${3:-}" ]; then cp -r ".gpu/$3" /root/stage/; fi    # e.g. slam: teddy and trimesh
         ls -la /root/stage ;;
  install)
    cp .gpu/p4/* /root/stage/
    cd /root/stage
    cat warp.part.0 warp.part.1 warp.part.2 > "$(cat warp.name)"
    python3 -m pip install -q --no-index --no-deps --no-compile --target /root/site ./*.whl
    ;;
  light)
    python3 -m pip install -q --no-index --no-deps --no-compile --target /root/site .gpu/light/*.whl
    ;;
  *) echo "usage: remote.sh stage pN | install | light" >&2; exit 2 ;;
esac
