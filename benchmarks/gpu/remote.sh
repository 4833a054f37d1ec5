#!/usr/bin/env bash
# There: `stage pN` copies a carried piece to /root/stage; `install` reassembles and installs.
set -euo pipefail
case "$1" in
  stage) mkdir -p /root/stage && cp ".gpu/$2"/* /root/stage/ && ls -la /root/stage ;;
  install)
    cp .gpu/p4/* /root/stage/
    cd /root/stage
    cat warp.part.0 warp.part.1 warp.part.2 > "$(cat warp.name)"
    python3 -m pip install -q --no-index --no-deps --no-compile --target /root/site ./*.whl
    ;;
  *) echo "usage: remote.sh stage pN | install" >&2; exit 2 ;;
esac
