"""Issue #6: how well the first frames' motion is recovered (where teddy's ATE comes from).

Runs the SLAM (sequential mode) on the first ``--frames`` frames of a sequence with ground
truth and prints, frame to frame, the estimated against the true camera motion (translation in
cm, rotation in degrees) and the ATE over those frames.

    python -m benchmarks.early_motion --frames 16 --set tracking.iters=40
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from benchmarks.quality import teddy_folder
from benchmarks.slam_runs import write_json


def steps(poses: np.ndarray) -> tuple[list[float], list[float]]:
    """Per consecutive pair of T_wc (N, 4, 4): translation (cm) and rotation angle (degrees)."""
    from plgslam.geometry import rotation_angle
    P = torch.as_tensor(poses, dtype=torch.float64)
    trans = (P[1:, :3, 3] - P[:-1, :3, 3]).norm(dim=-1) * 100
    rot = torch.rad2deg(rotation_angle(P[:-1, :3, :3].transpose(-1, -2) @ P[1:, :3, :3]))
    return trans.tolist(), rot.tolist()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", help="sequence folder (default: the teddy clip, as benchmarks.quality finds it)")
    p.add_argument("--frames", type=int, default=16)
    p.add_argument("--size", default="320x240", help="images resized to WxH")
    p.add_argument("--device", default="cpu")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", help="JSON with the per-frame figures")
    args = p.parse_args(argv)
    from plgslam import SLAM
    from plgslam import eval as ev
    from plgslam.datasets import open_dataset
    w, h = (int(v) for v in args.size.lower().split("x"))
    data = open_dataset(args.data or teddy_folder(None), resize=(w, h))
    n = min(args.frames, len(data))
    slam = SLAM(overrides=[f"device={args.device}", "mode=sequential", *args.set], intrinsics=data.intrinsics)
    for i in range(n):
        f = data[i]
        slam.track(f.rgb, f.depth, f.timestamp)
    est, gt = slam.trajectory(), data.gt_poses()[:n]
    (te, re_), (tg, rg) = steps(est), steps(gt)
    a = ev.ate(est, gt)
    print(f"overrides: {' '.join(args.set) or '(defaults)'}; tracking blocks: {slam.tracker.blocks}")
    print("translation est/gt [cm]:", " ".join(f"{x:.1f}/{y:.1f}" for x, y in zip(te, tg)))
    print("rotation est/gt [deg]:   ", " ".join(f"{x:.1f}/{y:.1f}" for x, y in zip(re_, rg)))
    print(f"ATE RMSE over {n} frames: {a['rmse_cm']:.2f} cm; per frame:", " ".join(f"{e:.1f}" for e in a["errors_cm"]))
    if args.out:
        write_json(args.out, {"frames": n, "size": args.size, "overrides": args.set, "blocks": slam.tracker.blocks,
                              "trans_cm": {"est": te, "gt": tg}, "rot_deg": {"est": re_, "gt": rg},
                              "ate_rmse_cm": a["rmse_cm"], "errors_cm": [float(e) for e in a["errors_cm"]]})
    slam.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
