"""How often a submap grows along a dataset's ground-truth path, for each ``mapping.grow_slack``.

Replays the growth rule of the SLAM (observed bounds of 20000 back-projected pixels per frame,
``mapping.bounds_margin``, the submap's reach, the slack) with ground-truth poses instead of
tracked ones, so no SLAM runs; every growth re-creates the planes and the tracker's CUDA graph.

    python -m benchmarks.growth_count --data ../shared/data/tum_fr3_teddy --slack 0 0.5 1
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch


def count(dataset, slack: float) -> dict:
    """Growths, the final texel count and the seconds spent growing, from the first frame's box."""
    from plgslam.keyframes import backproject
    from plgslam.slam import SLAM
    slam = SLAM(None, dataset.intrinsics, overrides=["device=cpu", "backend=torch", f"mapping.grow_slack={slack}"])
    gt = np.asarray(dataset.gt_poses())
    to_first = np.linalg.inv(gt[0])
    slam.submaps.allocate(torch.zeros(3))
    s, cfg = slam.submaps.submaps[0], slam.cfg
    reach = s.half + cfg.submaps.max_margin
    growths, seconds = 0, 0.0
    for i in range(1, len(dataset)):
        T = torch.tensor(to_first @ gt[i], dtype=torch.float32)
        pts = backproject(torch.from_numpy(dataset[i].depth.astype(np.float32)), slam.K, T, 20000, slam.gen)
        if len(pts) == 0:
            continue
        m = cfg.mapping.bounds_margin
        lo, hi = (pts.min(0).values - m).double(), (pts.max(0).values + m).double()
        t0 = time.perf_counter()
        growths += s.field.grow(*slam._with_slack(s.field, lo, hi, reach, s.centre))
        seconds += time.perf_counter() - t0
    return {"slack_m": slack, "growths": growths, "texels": s.field.features.shape[0], "grow_s": seconds}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.growth_count", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a dataset folder with ground truth")
    p.add_argument("--slack", type=float, nargs="+", default=[0.0, 0.5, 1.0])
    args = p.parse_args(argv)
    from plgslam.datasets import open_dataset
    dataset = open_dataset(args.data)
    print(f"{len(dataset)} frames of {args.data}\n| slack [m] | growths | texels | growing [s] |\n| --- | ---: | ---: | ---: |")
    for slack in args.slack:
        r = count(dataset, slack)
        print(f"| {r['slack_m']} | {r['growths']} | {r['texels']} | {r['grow_s']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
