"""Issue #8: what a loop-closure correction would give a finished progressive run (a what-if).

A re-activation of an older submap closes a loop: the camera is back where that submap was built.
For each one, the keyframes of the re-entry stretch (up to the next submap event) are re-tracked
against the re-activated submap alone, from their estimated poses, with up to ``--iters`` tracking
iterations: their relocalised poses (no ground truth enters). The trajectory is then corrected:

- each relocalised keyframe takes its relocalised pose;
- the keyframes of the loop (from when the camera left that submap to the re-activation) take a
  share of the first re-entry keyframe's correction that grows linearly along the loop, from none
  to all of it (what a chain pose graph with equal edge weights gives);
- every frame keeps its pose relative to its keyframe.

The maps are not moved, so this is the trajectory a loop closure would report, not a rerun.

    python -m benchmarks.loop_correction /tmp/s28/runs-full/full/final.pt --frames 1500 \\
        --size 80x60 --layout eight_rooms --out benchmarks/results/loop-correction.json
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
from dataclasses import replace

import numpy as np


def rotvec_matrix(w: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of the rotation vector ``w`` (3,) (Rodrigues)."""
    a = float(np.linalg.norm(w))
    if a < 1e-12:
        return np.eye(3)
    k = w / a
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def matrix_rotvec(R: np.ndarray) -> np.ndarray:
    """(3,) rotation vector of the rotation ``R`` (3, 3); angles below pi."""
    a = float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))
    if a < 1e-12:
        return np.zeros(3)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return v * a / (2 * np.sin(a))


def partial_correction(T_from: np.ndarray, T_to: np.ndarray, share: float) -> np.ndarray:
    """(4, 4) world-frame correction that moves the pose ``T_from`` a ``share`` in [0, 1] of the way
    to ``T_to``: rotation about T_from's camera centre by that share of the angle, translation by
    that share of the offset. share 1 maps T_from onto T_to exactly."""
    dR = T_to[:3, :3] @ T_from[:3, :3].T
    R = rotvec_matrix(share * matrix_rotvec(dR))
    p, q = T_from[:3, 3], T_to[:3, 3]
    C = np.eye(4)
    C[:3, :3], C[:3, 3] = R, p + share * (q - p) - R @ p
    return C


def loops(events: list, n: int) -> list[dict]:
    """Each re-activation as a loop: the re-activated submap, the frame the camera left it last
    (loop start), the re-activation frame and the end of its stretch (next event or ``n``)."""
    from benchmarks.submap_drift import stretches
    runs, out = stretches(events, n), []
    for j, (a, b, s) in enumerate(runs):
        before = [r for r in runs[:j] if r[2] == s]
        if before and a > before[-1][1] - 1:
            out.append({"submap": s, "left": before[-1][1], "reactivated": a, "end": b})
    return out


def relocalise(slam, kf: int, submap: int, T_init: np.ndarray, iters: int):
    """The pose of keyframe ``kf`` re-tracked against ``submap`` alone from ``T_init`` (4, 4), with
    up to ``iters`` iterations; (4, 4) numpy, or None where tracking fails."""
    import torch
    from plgslam.keyframes import _decode_depth
    k = slam.keyframes.frames[kf]
    field = slam.submaps.submaps[submap].field.to(slam.device)
    cfg = slam.tracker.cfg
    slam.tracker.cfg = replace(cfg, max_iters=iters)
    try:
        rgb = k.rgb.to(slam.device).float() / 255.0
        depth = _decode_depth(k.depth_mm.to(slam.device))
        T0 = torch.as_tensor(T_init, dtype=slam.keyframes.poses.dtype, device=slam.device)
        res = slam.tracker.track(field, rgb, depth, T0, slam.max_depth)
    finally:
        slam.tracker.cfg = cfg
    return None if res.failed else res.pose.detach().cpu().double().numpy()


def corrected_keyframes(slam, iters: int) -> tuple[np.ndarray, list[dict]]:
    """((K, 4, 4) keyframe poses after every loop's correction, per loop what was done). A loop's
    share of the correction starts where the last one's relocalised keyframes end (nested loops)."""
    poses = slam.keyframes.poses.detach().cpu().double().numpy().copy()
    frames = np.array([k.frame for k in slam.keyframes.frames])
    report, anchored = [], 0
    for lp in loops(slam.events, len(slam.refs)):
        start = max(lp["left"], anchored)
        reentry = np.nonzero((frames >= lp["reactivated"]) & (frames < lp["end"]))[0]
        inside = np.nonzero((frames >= start) & (frames < lp["reactivated"]))[0]
        moved = []
        for kf in reentry:
            A = relocalise(slam, int(kf), lp["submap"], poses[kf], iters)
            if A is None:
                continue
            if not moved:                                           # the loop's keyframes share the first
                span = max(frames[kf] - start, 1)
                for k in inside:
                    poses[k] = partial_correction(poses[kf], A, (frames[k] - start) / span) @ poses[k]
            moved.append(float(np.linalg.norm(A[:3, 3] - poses[kf][:3, 3]) * 100))
            poses[kf], anchored = A, int(frames[kf])
        report.append({**lp, "loop_from": start, "relocalised": len(moved), "keyframes_in_loop": int(len(inside)),
                       "moved_cm": [round(m, 2) for m in moved]})
    return poses, report


def trajectory(slam, kf_poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) every frame's pose from ``kf_poses`` and its pose relative to its keyframe."""
    return np.stack([kf_poses[k] @ rel.detach().cpu().double().numpy() for k, rel in slam.refs])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", help="SLAM state of a finished progressive run on the synthetic tour")
    p.add_argument("--frames", type=int, default=1500)
    p.add_argument("--size", default="80x60", help="the run's image size WxH")
    p.add_argument("--layout", default="eight_rooms", help="the run's SyntheticScene layout")
    p.add_argument("--iters", type=int, default=200, help="most tracking iterations of a relocalisation")
    p.add_argument("--out", help="JSON with the figures")
    args = p.parse_args(argv)
    from benchmarks.submap_drift import analyse
    from plgslam.datasets import SyntheticScene
    from plgslam.eval.ate import ate
    from plgslam.slam import SLAM
    w, h = (int(v) for v in args.size.lower().split("x"))
    gt = np.asarray(SyntheticScene(seed=0, layout=args.layout, width=w, height=h, n_frames=args.frames).gt_poses())
    slam = SLAM.load(args.checkpoint, ["device=cpu"])
    before = slam.trajectory()
    kf_poses, report = corrected_keyframes(slam, args.iters)
    after = trajectory(slam, kf_poses)
    gt = gt[:len(before)]
    out = {"checkpoint": str(args.checkpoint), "iters": args.iters, "loops": report}
    for name, est in (("as_run", before), ("loop_corrected", after)):
        a = ate(est, gt)
        out[name] = {"ate_rmse_cm": a["rmse_cm"], "ate_mean_cm": a["mean_cm"],
                     "stretches": analyse(est, gt, slam.events)["stretches"]}
        print(f"{name}: ATE RMSE {a['rmse_cm']:.3f} cm, mean {a['mean_cm']:.3f} cm")
    for lp in report:
        print(f"loop to submap {lp['submap']} (frames {lp['left']}-{lp['reactivated']}, re-entry to {lp['end']}): "
              f"{lp['relocalised']} keyframes relocalised, moved " + ", ".join(f"{m:.1f}" for m in lp["moved_cm"][:8])
              + " cm ...")
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
