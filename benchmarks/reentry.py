"""Issue #8: when a loop closes, does the re-activated submap know where the camera is?

Continues a progressive run on the synthetic tour from a checkpoint taken before a re-activation,
frame by frame. At each re-activation it re-tracks that frame against the re-activated submap as it
is then (before mapping has seen the frame), from the tracked pose, with up to ``--iters`` tracking
iterations, by a tracker of its own, so the run goes on as it would have. The
ground truth serves the report only: the drift from frame 0 of the tracked and the relocalised pose.
If the relocalised pose is much closer, a loop closure at re-activation has a measurement to use.
``--set`` changes the continued run (e.g. ``submaps.relocalise_iters=200``: close the loops), and the
report gives the drift from frame 0 of every frame of the trajectory at the end, to compare two
continuations of one checkpoint. ``--probe K`` also re-tracks each of the K frames from a
re-activation on against a copy of the submap as it was re-activated, once from the tracked pose
and once from the true one, with the share of the frame's surface points that submap had seen: where
along the re-entry the older map holds the camera, and where its optimum lies.

    python -m benchmarks.reentry runs/full/checkpoint.pt --to 900 --frames 1500 --size 80x60 \\
        --layout eight_rooms --out benchmarks/results/reentry.json
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import numpy as np


def relocalise_frame(slam, field, rgb_u8: np.ndarray, depth: np.ndarray, T, iters: int, seed: int):
    """(4, 4) torch pose of the frame re-tracked against ``field`` from ``T`` (up to ``iters``
    iterations; :meth:`SLAM.relocalise`), or None where tracking fails."""
    rgb, d = slam._check_frame(rgb_u8, depth)
    res = slam.relocalise(field, rgb.float() / 255.0, d, T, iters, seed)
    return None if res.failed else res.pose.detach()


def drift_cm(P, truth: np.ndarray) -> float | None:
    """Distance [cm] of the camera of pose ``P`` (4, 4 torch; None passes through) from ``truth``'s."""
    return None if P is None else float(np.linalg.norm(P.cpu().double().numpy()[:3, 3] - truth[:3, 3]) * 100)


def probe_frame(slam, field, f, T, truth: np.ndarray, iters: int, i: int) -> dict:
    """Frame ``f`` (tracked pose ``T``) re-tracked against ``field`` from ``T`` and from the true
    pose ``truth`` (4, 4): the drift from frame 0 [cm] of each result and the share of the frame's
    surface points (at ``T``) in cells ``field`` saw."""
    import torch
    seen = slam.seen_share(field, slam._check_frame(f.rgb, f.depth)[1], T, seed=i)
    out = {"frame": i, "seen_fraction": round(seen, 3), "drift_tracked_cm": drift_cm(T, truth)}
    for name, start in (("from_tracked", T), ("from_truth", torch.as_tensor(truth, dtype=T.dtype))):
        out[f"drift_relocalised_{name}_cm"] = drift_cm(relocalise_frame(slam, field, f.rgb, f.depth, start, iters, i), truth)
    return out


def watch_reactivations(slam, dataset, gt: np.ndarray, iters: int, found: list, probe: int = 0,
                        probed: list | None = None) -> None:
    """Hook ``slam`` so that each re-activation appends its figures to ``found``, and (``probe`` > 0)
    each of the ``probe`` frames from it on its :func:`probe_frame` figures to ``probed``."""
    from plgslam.slam import frozen_copy
    update, held = slam._update_submaps, {}

    def hooked(depth, T, i):
        event = update(depth, T, i)
        if event == "reactivated" and probe > 0:
            held.update(field=frozen_copy(slam.field), until=i + probe, submap=slam.submaps.active)
        if held and i < held["until"]:
            probed.append({"submap": held["submap"], **probe_frame(slam, held["field"], dataset[i], T, gt[i], iters, i)})
            print(f"probe {probed[-1]}", flush=True)
        if event == "reactivated":
            f = dataset[i]
            A = relocalise_frame(slam, slam.field, f.rgb, f.depth, T, iters, seed=i)
            found.append({"frame": i, "submap": slam.submaps.active, "drift_tracked_cm": drift_cm(T, gt[i]),
                          "drift_relocalised_cm": drift_cm(A, gt[i]),
                          "correction_cm": None if A is None else float((A[:3, 3] - T[:3, 3]).norm() * 100)})
            print(f"frame {i}: submap {slam.submaps.active} re-activated; drift from frame 0 {found[-1]['drift_tracked_cm']:.2f} cm"
                  f" tracked, {found[-1]['drift_relocalised_cm']} relocalised", flush=True)
        return event

    slam._update_submaps = hooked


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", help="SLAM checkpoint of a progressive run on the synthetic tour")
    p.add_argument("--to", type=int, required=True, help="continue up to this frame (exclusive)")
    p.add_argument("--frames", type=int, default=1500, help="the run's sequence length")
    p.add_argument("--size", default="80x60", help="the run's image size WxH")
    p.add_argument("--layout", default="eight_rooms", help="the run's SyntheticScene layout")
    p.add_argument("--iters", type=int, default=200, help="most tracking iterations of a relocalisation")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="overrides for the continued run")
    p.add_argument("--probe", type=int, default=0, metavar="K",
                   help="re-track the K frames from each re-activation against the submap as re-activated")
    p.add_argument("--save", help="write the state at the end here")
    p.add_argument("--out", help="JSON with the figures")
    args = p.parse_args(argv)
    from plgslam.datasets import SyntheticScene
    from plgslam.eval.ate import ate
    from plgslam.slam import SLAM
    w, h = (int(v) for v in args.size.lower().split("x"))
    dataset = SyntheticScene(seed=0, layout=args.layout, width=w, height=h, n_frames=args.frames)
    gt = np.asarray(dataset.gt_poses())
    gt = np.linalg.inv(gt[0]) @ gt                     # in the frame of the first camera, as the SLAM's world
    slam = SLAM.load(args.checkpoint, ["device=cpu", *args.set])
    start, found, probed = len(slam.refs), [], []
    watch_reactivations(slam, dataset, gt, args.iters, found, args.probe, probed)
    for i in range(start, min(args.to, len(dataset))):
        f = dataset[i]
        slam.track(f.rgb, f.depth, f.timestamp)
    est = slam.trajectory()
    est = np.linalg.inv(est[0]) @ est                  # keyframe 0 is fixed: the identity, up to round-off
    drift = np.linalg.norm(est[:, :3, 3] - gt[:len(est), :3, 3], axis=1) * 100
    out = {"checkpoint": str(args.checkpoint), "from": start, "to": args.to, "iters": args.iters, "set": args.set,
           "frames_done": len(est), "ate_rmse_cm": ate(est, gt[:len(est)])["rmse_cm"],
           "reactivations": found, "probe": probed, "events": [e for e in slam.events if e[0] >= start],
           "drift_from_frame0_cm": [round(float(v), 3) for v in drift]}
    print(f"frames 0-{len(est) - 1}: ATE RMSE {out['ate_rmse_cm']:.3f} cm; events since frame {start}: {out['events']}")
    if args.save:
        slam.save(args.save)
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
