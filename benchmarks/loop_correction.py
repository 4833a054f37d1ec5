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
        --size 80x60 --layout eight_rooms --basin 0 --out benchmarks/results/loop-correction.json

``--basin S`` also moves submap S's own keyframes (those of its first stretch) 3 and 7 cm off
and relocalises them: how far a relocalisation pulls a pose back with that map.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np


def loops(events: list, n: int) -> list[dict]:
    """Each re-activation as a loop: the re-activated submap, the frame the camera left it last
    (loop start), the re-activation frame and the end of its stretch (next event or ``n``)."""
    from benchmarks.submap_drift import stretches
    runs, out = stretches(events, n), []
    for j, (a, b, s) in enumerate(runs):
        before = [r for r in runs[:j] if r[2] == s]
        if before:
            out.append({"submap": s, "left": before[-1][1], "reactivated": a, "end": b})
    return out


def relocalise(slam, kf: int, submap: int, T_init: np.ndarray, iters: int):
    """The pose of keyframe ``kf`` re-tracked against ``submap`` alone from ``T_init`` (4, 4), with
    up to ``iters`` iterations (:meth:`SLAM.relocalise`); (4, 4) numpy, or None where tracking fails."""
    import torch

    from plgslam.keyframes import _decode_depth
    k = slam.keyframes.frames[kf]
    field = slam.submaps.submaps[submap].field.to(slam.device)
    rgb = k.rgb.to(slam.device).float() / 255.0
    T0 = torch.as_tensor(T_init, dtype=slam.keyframes.poses.dtype, device=slam.device)
    res = slam.relocalise(field, rgb, _decode_depth(k.depth_mm.to(slam.device)), T0, iters, seed=kf)
    return None if res.failed else res.pose.detach().cpu().double().numpy()


def corrected_keyframes(slam, iters: int) -> tuple[np.ndarray, list[dict]]:
    """((K, 4, 4) keyframe poses after every loop's correction, per loop what was done). A loop's
    share of the correction starts where the last one's relocalised keyframes end (nested loops)."""
    import torch

    from plgslam.geometry import partial_correction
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
                    C = partial_correction(torch.from_numpy(poses[kf]), torch.from_numpy(A), (frames[k] - start) / span)
                    poses[k] = C.numpy() @ poses[k]
            moved.append(float(np.linalg.norm(A[:3, 3] - poses[kf][:3, 3]) * 100))
            poses[kf], anchored = A, int(frames[kf])
        report.append({**lp, "loop_from": start, "relocalised": len(moved), "keyframes_in_loop": int(len(inside)),
                       "moved_cm": [round(m, 2) for m in moved]})
    return poses, report


def basin(slam, submap: int, iters: int, every: int = 3, offsets=(0.03, 0.07), seed: int = 0) -> list[dict]:
    """How far a relocalisation pulls back: every ``every``-th keyframe taken while ``submap`` was
    first active (its own views), moved by each of ``offsets`` (m, random directions) and re-tracked
    against it; the distance left to its estimate [cm]."""
    poses = slam.keyframes.poses.detach().cpu().double().numpy()
    end = first_left(slam, submap)
    own = [k for k, kf in enumerate(slam.keyframes.frames) if kf.submap == submap and kf.frame < end]
    rng, out = np.random.default_rng(seed), []
    for k in own[1::every]:
        for mag in offsets:
            d = rng.normal(size=3)
            T0 = poses[k].copy()
            T0[:3, 3] += d / np.linalg.norm(d) * mag
            A = relocalise(slam, k, submap, T0, iters)
            out.append({"frame": slam.keyframes.frames[k].frame, "offset_cm": 100 * mag,
                        "left_cm": None if A is None else float(np.linalg.norm(A[:3, 3] - poses[k][:3, 3]) * 100)})
    return out


def first_left(slam, submap: int) -> int:
    """The frame at which the camera first left ``submap``."""
    from benchmarks.submap_drift import stretches
    return next(b for a, b, s in stretches(slam.events, len(slam.refs)) if s == submap)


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
    p.add_argument("--basin", type=int, metavar="SUBMAP",
                   help="also: how far relocalising against SUBMAP pulls its own keyframes back from 3 and 7 cm off")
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
    if args.basin is not None:
        out["basin"] = basin(slam, args.basin, args.iters)
        for off in sorted({b["offset_cm"] for b in out["basin"]}):
            left = [b["left_cm"] for b in out["basin"] if b["offset_cm"] == off and b["left_cm"] is not None]
            print(f"basin of submap {args.basin}: {off:.0f} cm off -> {np.mean(left):.2f} cm left on average "
                  f"(max {np.max(left):.2f}, {len(left)} keyframes)")
    for lp in report:
        print(f"loop to submap {lp['submap']} (frames {lp['left']}-{lp['reactivated']}, re-entry to {lp['end']}): "
              f"{lp['relocalised']} keyframes relocalised, moved " + ", ".join(f"{m:.1f}" for m in lp["moved_cm"][:8])
              + " cm ...")
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
