"""Issue #6: the frame-to-frame motion error of single-room runs, split into bias and jitter.

For each saved state (``benchmarks.quality --only synthetic_room --save-state DIR``), the error of
every estimated frame-to-frame motion against the ground truth's, in camera axes: its mean
over the frames is a bias (it adds up along the path), its spread a jitter. Ground truth enters
only this analysis.

    python -m benchmarks.motion_bias runs/a/synthetic_room.pt runs/b/synthetic_room.pt
"""
from __future__ import annotations

import argparse
import sys

import numpy as np


def motion_errors(est: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((N-1, 6) errors inv(GT motion) @ estimated motion, (N-1, 6) the GT motions), each as a rotation
    vector (deg) and a translation (cm) in camera axes; est and gt (N, 4, 4) T_wc."""
    from benchmarks.tracker_noise import error_vectors
    inv = np.linalg.inv
    moves = [(inv(est[i - 1]) @ est[i], inv(gt[i - 1]) @ gt[i]) for i in range(1, len(est))]
    return (np.array([error_vectors(e, g) for e, g in moves]),
            np.array([error_vectors(g, np.eye(4)) for _, g in moves]))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("states", nargs="+")
    args = p.parse_args(argv)
    from benchmarks.quality import make_dataset
    from plgslam.slam import SLAM
    print("| state | motion (rx ry rz deg, tx ty tz cm) | bias | jitter (sd) |\n| --- | --- | --- | --- |")
    for path in args.states:
        slam = SLAM.load(path, ["device=cpu"])
        gt = np.asarray(make_dataset("synthetic_room", argparse.Namespace(frames=len(slam.refs))).gt_poses())
        err, motion = motion_errors(slam.trajectory(), gt)
        fmt = lambda v: " ".join(f"{x:+.3f}" for x in v)   # noqa: E731
        print(f"| {path} | {fmt(motion.mean(0))} | {fmt(err.mean(0))} | {fmt(err.std(0))} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
