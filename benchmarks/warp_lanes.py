"""Sweep of the Warp tri-plane kernel's threads per (point, level) on CUDA.

Times the forward, the backward to the points only (tracking: the map is frozen) and the
backward to points and features (mapping), at the tracking and mapping sizes, for each
``lanes`` value; the Taichi kernel's times are the reference row. Median of ``--reps`` calls
after a warm-up (CUDA events, benchmarks.harness.measure). Writes JSON and prints a table.

    python -m benchmarks.warp_lanes --out benchmarks/results/cuda-warp-lanes.json
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

import torch

from . import harness as H

CASES = (("tracking 2000x40", 2000, 40), ("mapping 4000x40", 4000, 40))


def _time(fn, settings: H.Settings) -> float:
    """Median milliseconds of ``fn()`` (:func:`benchmarks.harness.measure`)."""
    return H.measure(lambda _: fn(), [None], settings)["median_ms"]


def _calls(backend: str, pts, feats, meta, grad):
    """The three timed calls of one backend: forward, backward to points, backward to both."""
    if backend == "warp":
        from plgslam.kernels.warp import triplane as K
        return {"forward": lambda: K.forward(pts, feats, meta),
                "backward_points": lambda: K.backward(pts, feats, meta, grad, True, False),
                "backward_both": lambda: K.backward(pts, feats, meta, grad, True, True)}
    from plgslam import ops
    p, f = pts.clone().requires_grad_(), feats.clone().requires_grad_()
    layout = H.default_layout()

    def bwd(points_only):
        f.requires_grad_(not points_only)
        out = ops.triplane_sample(p, f, layout, backend=backend)
        return torch.autograd.grad(out, [p] if points_only else [p, f], grad)
    return {"forward": lambda: ops.triplane_sample(pts, feats, layout, backend=backend),
            "backward_points": lambda: bwd(True), "backward_both": lambda: bwd(False)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.warp_lanes", description=__doc__.split("\n\n")[0])
    p.add_argument("--lanes", default="1,2,4,8,16,32")
    p.add_argument("--reps", type=int, default=50)
    p.add_argument("--out")
    args = p.parse_args(argv)
    if not torch.cuda.is_available():
        p.error("needs a CUDA device")
    from plgslam.kernels.warp import triplane as K
    dev = torch.device("cuda")
    layout = H.default_layout()
    meta = layout.meta(dev)
    settings = H.Settings(device=dev, min_reps=args.reps, max_reps=args.reps, warmup=1)
    rows = []
    for case, rays, samples in CASES:
        g = torch.Generator().manual_seed(0)
        pts = H.ray_points(rays, samples, g).to(dev)
        feats = layout.init_features(std=0.1, generator=g).to(dev)
        grad = torch.randn(pts.shape[0], layout.out_channels, generator=g).to(dev)
        for lanes in [int(v) for v in args.lanes.split(",")]:
            K.CUDA_LANES.update(forward=lanes, backward=lanes)
            row = {"case": case, "impl": f"warp lanes={lanes}", "lanes": lanes}
            row.update({k: _time(fn, settings) for k, fn in _calls("warp", pts, feats, meta, grad).items()})
            rows.append(row)
        ref = {"case": case, "impl": "taichi (autograd op)", "lanes": None}
        ref.update({k: _time(fn, settings) for k, fn in _calls("taichi", pts, feats, meta, grad).items()})
        rows.append(ref)
    result = {"schema": "plgslam-warp-lanes/1", "machine": H.machine(dev), "rows": rows}
    if args.out:
        pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(args.out).write_text(json.dumps(result, indent=2))
    print("| case | impl | forward [ms] | backward, points [ms] | backward, both [ms] |\n| --- | --- | ---: | ---: | ---: |")
    for r in rows:
        print(f"| {r['case']} | {r['impl']} | {r['forward']:.3f} | {r['backward_points']:.3f} | {r['backward_both']:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
