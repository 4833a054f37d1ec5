"""Issue #6: what the final global BA (``global_ba.final_rounds``) gives, and what limits the mesh.

From a state saved after the last frame, before the final global BA (``python -m
benchmarks.quality --only synthetic_room --save-state DIR``), run global BA rounds and score
the trajectory and the mesh after each number of rounds. ``--gt-keyframe-poses`` first puts
every keyframe at its ground-truth pose (in the estimate's frame) and holds the poses fixed: a
diagnostic of the map alone, what the same training reaches when the poses are right. Ground
truth enters only that diagnostic, never the SLAM loop.

    python -m benchmarks.final_rounds runs/quality/synthetic_room.pt --rounds 0 5 20 50 \\
        --out benchmarks/results/final-rounds-cpu-room.json
    python -m benchmarks.final_rounds runs/quality/synthetic_room.pt --rounds 0 10 --gt-keyframe-poses ...

``--tour WxH`` scores a state of ``benchmarks.long_sequence`` (<setting>/final.pt, saved after the
last frame, before the run's own final rounds) on the four-room tour rendered at WxH instead.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("state", help="SLAM state saved by benchmarks.quality --save-state (synthetic_room)")
    p.add_argument("--tour", metavar="WxH",
                   help="the state is a long_sequence run of the four-room tour at WxH (scene seed 0, its default)")
    p.add_argument("--layout", default="four_rooms", help="with --tour: that run's layout")
    p.add_argument("--rounds", type=int, nargs="+", default=[0, 5, 10, 20], help="cumulative round counts to score")
    p.add_argument("--gt-keyframe-poses", action="store_true", help="diagnostic: keyframes at their GT poses, fixed")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides (e.g. global_ba.reprojection=0.1)")
    p.add_argument("--out", default="benchmarks/results/final-rounds.json")
    p.add_argument("--match-span", type=int, default=0, metavar="N",
                   help="first match SIFT between every two keyframes up to N apart (the run matches 2)")
    p.add_argument("--save", metavar="PATH", help="write the state after the last round (e.g. for benchmarks.tracker_noise)")
    return p


def gt_in_estimate_frame(slam, gt: np.ndarray) -> np.ndarray:
    """(N, 4, 4) the GT poses T_wc ``gt`` (N, 4, 4) moved into the estimate's frame, anchored at
    the first keyframe (global BA holds it fixed; a position-only alignment of a short, straight
    stretch would leave its roll free)."""
    first = slam.keyframes.frames[0].frame
    to_est = slam.keyframes.poses[0].double().cpu().numpy() @ np.linalg.inv(gt[first])
    return np.stack([to_est @ g for g in gt])


def put_keyframes_at_gt(slam, gt: np.ndarray) -> None:
    """Every keyframe's pose := its GT pose (from ``gt`` (N, 4, 4)) in the estimate's frame."""
    import torch
    gt_est = gt_in_estimate_frame(slam, gt)
    for k, kf in enumerate(slam.keyframes.frames):
        slam.keyframes.poses[k] = torch.from_numpy(gt_est[kf.frame]).to(slam.keyframes.poses)


def match_span(slam, span: int) -> dict:
    """Add the SIFT matches of every keyframe pair up to ``span`` apart that the run did not
    match; returns {gap: pairs with matches}."""
    slam._match_pairs([(a, b) for b in range(len(slam.keyframes)) for a in range(max(0, b - span), b)])
    found = [b - a for (a, b), m in slam.matches.items() if m is not None]
    return {g: found.count(g) for g in range(1, span + 1)}


def score(slam, dataset) -> dict:
    from benchmarks.slam_runs import evaluate_run
    from plgslam.slam import SLAMResult
    res = SLAMResult(np.array(slam.timestamps), slam.trajectory(), slam.mesh(), {}, list(slam.failures),
                     np.asarray(dataset.gt_poses())[:len(slam.refs)])
    m = evaluate_run(res, dataset, slam)
    observed = {f"observed_{k}": v for k, v in m.get("mesh_observed", {}).items() if k != "accuracy_cm"}
    return {"ate_rmse_cm": m["ate"]["rmse_cm"], **m.get("mesh", {}), **observed,
            **({"mesh_error": m["mesh_error"]} if "mesh_error" in m else {})}


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    import torch

    from benchmarks import long_sequence
    from benchmarks.harness import machine
    from benchmarks.quality import make_dataset
    from benchmarks.slam_runs import write_json
    from plgslam.slam import SLAM
    if sorted(args.rounds) != args.rounds or args.rounds[0] < 0:
        print("final_rounds: --rounds must be ascending counts >= 0", file=sys.stderr)
        return 2
    extra = ["global_ba.lr_pose=0"] if args.gt_keyframe_poses else []
    slam = SLAM.load(args.state, [f"device={args.device}", *extra, *args.set])
    frames = len(slam.refs)                                                                   # the frames it ran
    dataset = (long_sequence.make_dataset(argparse.Namespace(size=args.tour, resize=None, seed=0,
                                                                layout=args.layout, frames=frames))
               if args.tour else make_dataset("synthetic_room", argparse.Namespace(frames=frames)))
    if args.gt_keyframe_poses:
        put_keyframes_at_gt(slam, np.asarray(dataset.gt_poses()))
    if args.match_span and not slam.sift:
        print(f"final_rounds: {args.state} holds no SIFT features (global_ba.reprojection was 0)", file=sys.stderr)
        return 2
    matched = match_span(slam, args.match_span) if args.match_span else None
    rows, done, spent = [], 0, 0.0
    for n in args.rounds:
        t0 = time.perf_counter()
        for _ in range(n - done):
            slam.global_ba()
        spent += time.perf_counter() - t0
        done = n
        rows.append({"rounds": n, "seconds": spent, **score(slam, dataset)})
        print(f"[final_rounds] {rows[-1]}", file=sys.stderr, flush=True)
        write_json(args.out, {"state": args.state, "tour": args.tour, "gt_keyframe_poses": args.gt_keyframe_poses,
                              "overrides": args.set,
                              "match_span": args.match_span, "matched_pairs_by_gap": matched,
                              "iters_per_round": slam.cfg.global_ba.iters, "machine": machine(torch.device(args.device)),
                              "rows": rows})
    if args.save:
        slam.save(args.save)
    print("| rounds | ATE RMSE [cm] | acc. [cm] | comp. [cm] | comp. ratio [%] | comp. ratio, observed GT [%] | seconds |\n"
          "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    nan = float("nan")
    for r in rows:
        print(f"| {r['rounds']} | {r['ate_rmse_cm']:.2f} | {r.get('accuracy_cm', nan):.2f} | {r.get('completion_cm', nan):.2f} | "
              f"{r.get('completion_ratio_pct', nan):.1f} | {r.get('observed_completion_ratio_pct', nan):.1f} | {r['seconds']:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
