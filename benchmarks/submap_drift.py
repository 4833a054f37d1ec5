"""Issue #8: where the progressive system's trajectory error comes from, on a finished run.

Splits a run's trajectory into stretches at its submap events (allocation, re-activation) and
reports, per stretch, the ATE RMSE under the whole run's alignment and under the stretch's own
alignment, and the largest frame-to-frame motion errors with the nearest event. If every
stretch is good alone but poor under the whole run's alignment, the submaps disagree with each
other (drift between submaps), not the tracker within one.

    python -m benchmarks.submap_drift runs/fusion_rule/full-450-80x60.pt \\
        runs/fusion_rule/single-450-80x60.pt --frames 450 --size 80x60 \\
        --out benchmarks/results/submap-drift-cpu-450.json
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np


def stretches(events: list, n: int) -> list[tuple[int, int, int]]:
    """(start, end, submap) of the runs of frames between submap events, ``end`` exclusive."""
    starts = [(f, s) for f, e, s in events if e in ("allocated", "reactivated")]
    starts = sorted(dict(starts).items()) or [(0, 0)]
    ends = [f for f, _ in starts[1:]] + [n]
    return [(f, e, s) for (f, s), e in zip(starts, ends) if e > f]


def frame_motion_errors_cm(est: np.ndarray, gt: np.ndarray, step: int = 1) -> np.ndarray:
    """(N-step,) translation error of each motion T_i^-1 T_i+step over ``step`` frames (cm)."""
    rel = lambda T: np.linalg.inv(T[:-step]) @ T[step:]
    return np.linalg.norm(rel(est)[:, :3, 3] - rel(gt)[:, :3, 3], axis=1) * 100.0


def analyse(est: np.ndarray, gt: np.ndarray, events: list, top: int = 8, step: int = 25) -> dict:
    """Per stretch: ATE RMSE under the whole run's and its own alignment, and the mean error of the
    motions over ``step`` frames that start in it (local drift); the worst frame-to-frame motions."""
    from plgslam.eval.ate import ate
    whole = ate(est, gt)
    err, local = whole["errors_cm"], frame_motion_errors_cm(est, gt, step) if len(est) > step else np.zeros(0)
    rows = []
    for a, b, s in stretches(events, len(est)):
        own = ate(est[a:b], gt[a:b])["rmse_cm"] if b - a > 2 else float("nan")
        rows.append({"frames": [a, b], "submap": s, "rmse_whole_alignment_cm": float(np.sqrt(np.mean(err[a:b] ** 2))),
                     "rmse_own_alignment_cm": own,
                     f"motion_error_over_{step}_cm": float(local[a:b].mean()) if len(local[a:b]) else None})
    motion = frame_motion_errors_cm(est, gt)
    event_frames = np.array([f for f, _, _ in events])
    worst = np.argsort(motion)[::-1][:top] + 1                 # the frame that ends the motion
    return {"ate_rmse_cm": whole["rmse_cm"], "stretches": rows, "motion_error_mean_cm": float(motion.mean()),
            "worst_motions": [{"frame": int(f), "error_cm": float(motion[f - 1]),
                               "frames_after_event": int(f - event_frames[event_frames <= f].max())} for f in worst]}


def run_names(paths: list[str]) -> list[str]:
    """A key per checkpoint: its file name without suffix, or folder/name where two share it
    (every long_sequence setting keeps its state as <setting>/final.pt)."""
    stems = [pathlib.Path(p).stem for p in paths]
    return [s if stems.count(s) == 1 else f"{pathlib.Path(p).parent.name}/{s}" for p, s in zip(paths, stems)]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoints", nargs="+", help="SLAM checkpoints of runs on the synthetic tour")
    p.add_argument("--frames", type=int, default=450)
    p.add_argument("--size", default="80x60", help="the runs' image size WxH")
    p.add_argument("--layout", default="four_rooms", help="the runs' SyntheticScene layout")
    p.add_argument("--same-stretches", action="store_true",
                   help="split every run at the first run's submap events (e.g. one map over the full system's stretches)")
    p.add_argument("--out", help="JSON with the figures")
    args = p.parse_args(argv)
    from plgslam.datasets import SyntheticScene
    from plgslam.slam import SLAM
    w, h = (int(v) for v in args.size.lower().split("x"))
    gt = np.asarray(SyntheticScene(seed=0, layout=args.layout, width=w, height=h, n_frames=args.frames).gt_poses())
    out, first_events = {}, None
    for path, name in zip(args.checkpoints, run_names(args.checkpoints)):
        slam = SLAM.load(path, ["device=cpu"])
        est = slam.trajectory()
        first_events = slam.events if first_events is None else first_events
        r = out[name] = analyse(est, gt[:len(est)], first_events if args.same_stretches else slam.events)
        print(f"{name}: ATE RMSE {r['ate_rmse_cm']:.2f} cm, frame-to-frame motion error "
              f"{r['motion_error_mean_cm']:.2f} cm on average")
        print("| frames | submap | RMSE, whole run's alignment [cm] | RMSE, own alignment [cm] |\n| --- | ---: | ---: | ---: |")
        for s in r["stretches"]:
            print(f"| {s['frames'][0]}-{s['frames'][1] - 1} | {s['submap']} | {s['rmse_whole_alignment_cm']:.2f} "
                  f"| {s['rmse_own_alignment_cm']:.2f} |")
        print("worst motions (frame: cm, frames after the last event): "
              + ", ".join(f"{m['frame']}: {m['error_cm']:.2f} ({m['frames_after_event']})" for m in r["worst_motions"]))
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
