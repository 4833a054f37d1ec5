"""ATE and wall time of the sequential and the threaded mode (``SLAMConfig.mode``) on the synthetic demo.

    python -m benchmarks.threads_vs_sequential --frames 60 --device cpu --out benchmarks/results/threads-cpu.json
    python -m benchmarks.threads_vs_sequential --frames 200 --device cuda --seeds 0 1 2 --out benchmarks/results/threads-cuda.json

Each (mode, seed) runs in this process, one after the other, after a 2-frame warm-up (kernel
compilation). The JSON is written after every run, so a cut-off benchmark keeps its rows; an
existing ``--out`` with the same setup gets the new rows added (split a long run with ``--modes``).
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np


def run_once(mode: str, seed: int, args, frames: int | None = None, extra=()) -> dict:
    """One SLAM run; ATE of the final trajectory, wall time of the frame loop (until mapped)."""
    from plgslam import eval as ev
    from plgslam.datasets import SyntheticScene
    from plgslam.slam import SLAM

    scene = SyntheticScene(width=args.width, height=args.height, n_frames=frames or args.frames)
    slam = SLAM(None, scene.intrinsics, overrides=[f"mode={mode}", f"device={args.device}", f"seed={seed}",
                                                   *args.set, *extra])
    t0 = time.perf_counter()
    for i in range(len(scene)):
        f = scene[i]
        slam.track(f.rgb, f.depth, f.timestamp)
    slam.close()
    wall = time.perf_counter() - t0
    poses = slam.trajectory()
    a = ev.ate(poses, scene.gt_poses())
    return {"mode": slam.mode, "seed": seed, "wall_s": wall, "frames_per_s": len(scene) / wall,
            "ate": {k: a[k] for k in ("rmse_cm", "mean_cm", "median_cm", "max_cm")},
            "tracking_failures": len(slam.failures), "keyframes": len(slam.keyframes),
            "submaps": len(slam.submaps), "thread_seconds": dict(slam.timings)}


def table(rows: list[dict]) -> str:
    out = ["| mode | seed | ATE RMSE [cm] | ATE max [cm] | failures | frames/s | wall [s] |",
           "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        out.append(f"| {r['mode']} | {r['seed']} | {r['ate']['rmse_cm']:.2f} | {r['ate']['max_cm']:.2f} | "
                   f"{r['tracking_failures']} | {r['frames_per_s']:.3f} | {r['wall_s']:.1f} |")
    for mode in sorted({r["mode"] for r in rows}):
        ate = [r["ate"]["rmse_cm"] for r in rows if r["mode"] == mode]
        fps = [r["frames_per_s"] for r in rows if r["mode"] == mode]
        out.append(f"| {mode} | mean of {len(ate)} | {np.mean(ate):.2f} | | | {np.mean(fps):.3f} | |")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--height", type=int, default=120)
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--modes", nargs="+", default=["sequential", "threaded"], choices=["sequential", "threaded"])
    p.add_argument("--set", nargs="*", default=[], help="config overrides for every run (key=value)")
    p.add_argument("--out", default="-", help="JSON path ('-': print only)")
    args = p.parse_args(argv)
    import torch
    setup = {"frames": args.frames, "width": args.width, "height": args.height, "device": args.device,
             "set": args.set, "torch_threads": torch.get_num_threads(),
             "gpu": torch.cuda.get_device_name() if args.device == "cuda" else None}
    out = None if args.out == "-" else pathlib.Path(args.out)
    rows = []
    if out is not None and out.is_file():
        old = json.loads(out.read_text())
        if old.get("setup") == setup:
            rows = old["runs"]
    run_once("sequential", 0, args, frames=2, extra=["mapping.first_iters=2"])     # warm-up: compile kernels
    for seed in args.seeds:
        for mode in args.modes:
            rows = [r for r in rows if (r["mode"], r["seed"]) != (mode, seed)] + [run_once(mode, seed, args)]
            print(f"{mode} seed {seed}: ATE {rows[-1]['ate']['rmse_cm']:.2f} cm, {rows[-1]['wall_s']:.1f} s",
                  file=sys.stderr, flush=True)
            if out is not None:
                out.parent.mkdir(parents=True, exist_ok=True)
                out.write_text(json.dumps({"setup": setup, "runs": rows}, indent=2))
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
