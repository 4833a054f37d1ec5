"""The trajectory a stopped ``long_sequence`` row has tracked so far, scored against the ground truth.

``python -m benchmarks.tracked RUNS_DIR --frames 1500 --size 160x120 --layout eight_rooms --out DIR``
loads each row's newest checkpoint under RUNS_DIR (``checkpoint.pt``: the frames tracked until it
stopped; ``final.pt``: after the last frame, before the final global BA rounds), writes its
trajectory (``ROW-traj.npy``, (N, 4, 4)) and events to DIR, and prints the ATE RMSE of its first
150, 300, ... frames. The JSON also holds the drift: every 25th frame's translation error relative
to frame 0, without an alignment, which shows where along the tour the error builds up. The
checkpoints hold the whole map (hundreds of MB at 1500 frames); the trajectories are what a GPU
call can bring back.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from plgslam import eval as ev
from plgslam.datasets import SyntheticScene
from plgslam.slam import SLAM

MARKS = (150, 300, 450, 600, 750, 1000, 1250, 1500)


def scores(P: np.ndarray, gt: np.ndarray) -> dict:
    """ATE RMSE of the first 150, 300, ... frames and the drift from frame 0 [cm] of poses P (N, 4, 4)."""
    gt = np.asarray(gt)[:len(P)]
    ate = {m: ev.ate(P[:m], gt[:m])["rmse_cm"] for m in (*[m for m in MARKS if m < len(P)], len(P))}
    rel_p, rel_g = np.linalg.inv(P[0]) @ P, np.linalg.inv(gt[0]) @ gt
    drift = 100 * np.linalg.norm(rel_p[:, :3, 3] - rel_g[:, :3, 3], axis=1)
    return {"frames": len(P), "ate_rmse_cm_first": ate,
            "drift_from_frame0_cm_every_25": {i: round(float(drift[i]), 2) for i in range(0, len(P), 25)}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", type=Path)
    p.add_argument("--frames", type=int, default=1500)
    p.add_argument("--size", default="160x120")
    p.add_argument("--layout", default="eight_rooms")
    p.add_argument("--seed", type=int, default=0, help="the scene's seed")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    w, h = (int(v) for v in a.size.split("x"))
    gt_all = SyntheticScene(seed=a.seed, layout=a.layout, width=w, height=h, n_frames=a.frames).gt_poses()
    a.out.mkdir(parents=True, exist_ok=True)
    for folder in sorted(d for d in a.runs.iterdir() if d.is_dir()):
        found = [f for f in (folder / "checkpoint.pt", folder / "final.pt") if f.exists()]
        if not found:
            continue
        ckpt, row = max(found, key=lambda f: f.stat().st_mtime), folder.name      # the newest state
        slam = SLAM.load(ckpt, ["device=cpu"])
        P = slam.trajectory()
        np.save(a.out / f"{row}-traj.npy", P)
        s = scores(P, gt_all)
        (a.out / f"{row}-tracked.json").write_text(json.dumps(
            {"checkpoint": ckpt.name, **s, "events": slam.events}, indent=1, default=str))
        print(row, len(P), " ".join(f"{m}:{v:.3f}" for m, v in s["ate_rmse_cm_first"].items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
