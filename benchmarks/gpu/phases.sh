#!/usr/bin/env bash
# There (after remote.sh install): one named phase of GPU work, results under $OUT.
#   tests     the whole test suite on the GPU machine (CUDA parameters included)
#   slam      bench_slam at the paper's schedule, 640x480 demo and teddy, with a profile
#   kernels   the kernel microbenchmarks, full (torch-compile rows) and direct
#   graphs    the tracker's CUDA-graph tests
#   bench N.. bench_slam (paper schedule) runs by name, NAME@SEED for another seed: demo640-graph,
#             demo640-torch (torch backend), demo640-eager (no CUDA graph), teddy-graph,
#             teddy-eager, teddy-torch, teddy-queue2 (graph, mapping_queue=2); teddy is staged
#             in /root/stage/slam by `remote.sh stage p3 slam`
#   long [S [T [ROW..]]]  the 1500-frame tour (FRAMES=N: its first N frames; LAYOUT=eight_rooms: the 2 x 4 rooms), the rows
#             (default all four) side by side, stops cleanly
#             after S s (default 480), killed after T s (default 570); resumable: repeat while warm (the evaluation after the last
#             frame takes minutes); SET="K=V ..": overrides for every row (e.g. backend=torch after remote.sh light);
#             SCENE=N: the scene's seed
#   pack      everything under $OUT into one $OUT/all.tgz (a reply brings back only a handful of files)
set -uo pipefail
source "$(dirname "$0")/env.sh"
OUT=${OUT:-/tmp/out}${TAG:+/$TAG}; mkdir -p "$OUT"   # TAG=name: a run of its own beside others (e.g. one per seed)
R=/root/runs/long_sequence${FRAMES:+-$FRAMES}${LAYOUT:+-$LAYOUT}${TAG:+-$TAG}   # the long rows: outside the repo, kept while warm
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
case "${1:-}" in
  tests)   python -m pytest -q -p no:cacheprovider tests/ "${@:2}" > "$OUT/tests.log" 2>&1; tail -30 "$OUT/tests.log" ;;
  slam)    python -m benchmarks.bench_slam --data demo --resize 640x480 --frames "${2:-60}" --schedule paper \
             --profile 3 --out "$OUT/slam-paper-demo640.json" > "$OUT/slam.log" 2>&1; head -8 "$OUT/slam.log" ;;
  kernels) python -m benchmarks --device cuda --out "$OUT/cuda.json" "${@:2}" > "$OUT/kernels.log" 2>&1
           tail -40 "$OUT/kernels.log" ;;
  graphs)  python -m pytest -q -p no:cacheprovider -rs tests/test_tracker.py > "$OUT/graphs-tests.log" 2>&1
           tail -4 "$OUT/graphs-tests.log" ;;
  bench)   for spec in "${@:2}"; do   # bench_slam at the paper's schedule; FRAMES frames (default 30)
             name=${spec%@*}; seed=0; [[ "$spec" == *@* ]] && seed=${spec#*@}   # NAME@SEED: another seed
             case "$name" in
               demo640-graph) args=(--data demo --resize 640x480 --profile 3 --set tracking.cuda_graph=true) ;;
               demo640-torch) args=(--data demo --resize 640x480 --backend torch --set tracking.cuda_graph=true) ;;
               demo640-eager) args=(--data demo --resize 640x480 --set tracking.cuda_graph=false) ;;
               teddy-graph)   args=(--data /root/stage/slam/tum_fr3_teddy --set tracking.cuda_graph=true) ;;
               teddy-eager)   args=(--data /root/stage/slam/tum_fr3_teddy --set tracking.cuda_graph=false) ;;
               teddy-torch)   args=(--data /root/stage/slam/tum_fr3_teddy --backend torch --set tracking.cuda_graph=false) ;;
               teddy-queue2)  args=(--data /root/stage/slam/tum_fr3_teddy --set tracking.cuda_graph=true mapping_queue=2) ;;
               *) echo "unknown bench $name" >&2; continue ;;
             esac
             python -m benchmarks.bench_slam --schedule paper --frames "${FRAMES:-30}" --out "$OUT/slam-$name-s$seed.json" \
               "${args[@]}" "seed=$seed" > "$OUT/slam-$name-s$seed.log" 2>&1; tail -3 "$OUT/slam-$name-s$seed.log"
           done ;;
  long)    timeout "${3:-570}" python -m benchmarks.long_sequence --device cuda --frames "${FRAMES:-1500}" --size 160x120 --parallel \
             --layout "${LAYOUT:-four_rooms}" --seed "${SCENE:-0}" \
             --resume --stop-after "${2:-480}" ${4:+--only "${@:4}"} ${SET:+--set $SET} --runs $R --out $R/results.json >> "$OUT/long.log" 2>&1
           cp $R/results.json "$OUT/"; mkdir -p "$OUT/rows"
           for d in $R/*/; do for f in row state; do cp "$d$f.json" "$OUT/rows/$(basename "$d")-$f.json" 2>/dev/null; done; done
           tail -8 "$OUT/long.log" ;;
  pack)    cd "$OUT" && tar czf /tmp/all.tgz . && find . -mindepth 1 -delete && mv /tmp/all.tgz . && ls -la ;;
  *) echo "usage: phases.sh tests|slam|kernels|graphs|bench NAME..|long [args]|pack" >&2; exit 2 ;;
esac
