"""Torch ops per mapping iteration (local BA with the BA terms), by op and by mapper line.

Each op is a kernel launch plus dispatch on a GPU, so their count bounds the host-bound mapping
step. Counted with a TorchDispatchMode on the CPU, on a short synthetic run at the paper's
schedule: (ops of 3 iterations - ops of 1) / 2. The CPU's Adam is the single-tensor one
(~120 ops per iteration); a GPU's fused Adam is a few.

    python -m benchmarks.mapping_ops
"""
from __future__ import annotations

import argparse
import collections
import sys
import traceback

import torch
from torch.utils._python_dispatch import TorchDispatchMode


class _Count(TorchDispatchMode):
    """Counts aten ops by name and by the ``Mapper.run`` line they come from."""

    def __init__(self):
        super().__init__()
        self.ops, self.lines = collections.Counter(), collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops[str(func.overloadpacket)] += 1
        run = [f for f in traceback.extract_stack() if f.filename.endswith("mapper.py") and f.name == "run"]
        self.lines[f"{run[-1].line.strip()[:70]}" if run else "(outside the loop)"] += 1
        return func(*args, **(kwargs or {}))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.mapping_ops", description=__doc__.split("\n\n")[0])
    p.add_argument("--backend", default="warp")
    p.add_argument("--top", type=int, default=15)
    args = p.parse_args(argv)
    from plgslam import SLAM
    from plgslam.datasets import SyntheticScene

    from .bench_slam import SCHEDULES
    scene = SyntheticScene(width=80, height=60, n_frames=10)
    slam = SLAM(None, scene.intrinsics, overrides=SCHEDULES["paper"] + [
        "device=cpu", f"backend={args.backend}", "mapping.first_iters=5", "mapping.iters=5", "tracking.iters=3"])
    for i in range(9):
        slam.track(scene[i].rgb, scene[i].depth)
    rgb, depth = slam.frame_tensors(scene[9].rgb, scene[9].depth)
    T = torch.as_tensor(slam.trajectory()[-1], dtype=torch.float32)
    counts = {}
    for iters in (1, 3):
        c = _Count()
        with c:
            slam.mapper.run(slam.field, rgb.float() / 255, depth, T, iters, list(range(len(slam.keyframes))),
                            slam.max_depth, optimize_poses=True, matches=slam.keyframes.matches)
        counts[iters] = c
    per = lambda a, b: {k: (a[k] - b.get(k, 0)) / 2 for k in a if a[k] - b.get(k, 0)}  # noqa: E731
    ops, lines = per(counts[3].ops, counts[1].ops), per(counts[3].lines, counts[1].lines)
    print(f"torch ops per mapping iteration: {sum(ops.values()):.0f}")
    print("by mapper line:")
    for k, v in sorted(lines.items(), key=lambda kv: -kv[1]):
        print(f"  {v:6.0f}  {k}")
    print("by op:", ", ".join(f"{k.removeprefix('aten.')} {v:.0f}" for k, v in
                              sorted(ops.items(), key=lambda kv: -kv[1])[:args.top]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
