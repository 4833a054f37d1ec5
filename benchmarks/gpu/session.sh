#!/usr/bin/env bash
# There (after remote.sh install): one named phase of GPU work, results under $OUT.
#   tests     the whole test suite on the GPU machine (CUDA parameters included)
#   slam      bench_slam at the paper's schedule, 640x480 demo and teddy, with a profile
#   kernels   the kernel microbenchmarks, full (torch-compile rows) and direct
set -uo pipefail
source "$(dirname "$0")/env.sh"
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
case "${1:-}" in
  tests)   python -m pytest -q -p no:cacheprovider tests/ "${@:2}" > "$OUT/tests.log" 2>&1; tail -30 "$OUT/tests.log" ;;
  slam)    python -m benchmarks.bench_slam --data demo --resize 640x480 --frames "${2:-60}" --schedule paper \
             --profile 3 --out "$OUT/slam-paper-demo640.json" > "$OUT/slam.log" 2>&1; head -8 "$OUT/slam.log" ;;
  kernels) python -m benchmarks --device cuda --out "$OUT/cuda.json" "${@:2}" > "$OUT/kernels.log" 2>&1
           tail -40 "$OUT/kernels.log" ;;
  *) echo "usage: session.sh tests|slam|kernels [args]" >&2; exit 2 ;;
esac
