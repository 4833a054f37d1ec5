"""Issue #6: the tracker alone, on a fixed map that agrees with the ground truth.

The state comes from ``benchmarks.final_rounds STATE --gt-keyframe-poses --save MAP``: the single
room's map trained with every keyframe at its ground-truth pose. Each scored frame is tracked
once from its ground-truth pose (in the map's frame) moved by a random rotation of
``--perturb-deg`` and a translation of ``--perturb-cm`` (the error a constant-velocity
prediction carries in), and the tracked pose is compared with the ground truth. Nothing is
mapped, so every setting sees the same map and the same starts: the spread between settings is
the tracker's. Ground truth enters only this diagnostic, never a SLAM run.

    python -m benchmarks.tracker_noise MAP --setting default --setting decay:tracking.lr_final=0.1 \\
        --out benchmarks/results/tracker-noise-cpu-room.json
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("state", help="state from benchmarks.final_rounds --gt-keyframe-poses --save")
    p.add_argument("--setting", action="append", default=[], metavar="NAME[:KEY=VALUE,...]",
                   help="a tracking setting to score (repeatable; default: the defaults)")
    p.add_argument("--every", type=int, default=3, help="score every N-th frame")
    p.add_argument("--perturb-deg", type=float, default=0.3)
    p.add_argument("--perturb-cm", type=float, default=0.5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--out", default="benchmarks/results/tracker-noise.json")
    return p


def perturbation(rng: np.random.Generator, deg: float, cm: float) -> np.ndarray:
    """(4, 4) a rotation of ``deg`` about a random axis and a translation of ``cm`` in a random direction."""
    from scipy.spatial.transform import Rotation
    axis, step = rng.normal(size=3), rng.normal(size=3)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(deg) * axis / np.linalg.norm(axis)).as_matrix()
    T[:3, 3] = cm / 100 * step / np.linalg.norm(step)
    return T


def error_vectors(T: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """(6,) the error of T against ref in ref's camera axes: rotation vector (deg), translation (cm)."""
    from scipy.spatial.transform import Rotation
    E = np.linalg.inv(ref) @ T
    return np.concatenate([np.degrees(Rotation.from_matrix(E[:3, :3]).as_rotvec()), E[:3, 3] * 100])


def pose_error(T: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    """(rotation deg, translation cm) of T against ref, both (4, 4) T_wc: the error vectors' lengths."""
    v = error_vectors(T, ref)
    return float(np.linalg.norm(v[:3])), float(np.linalg.norm(v[3:]))


def score(state: str, overrides: list[str], frames, gt_map: np.ndarray, starts: dict, device: str) -> dict:
    """Track each of ``frames`` ((index, rgb, depth)) once from ``starts[index]``; errors against ``gt_map``."""
    import torch

    from plgslam.slam import SLAM
    slam = SLAM.load(state, [f"device={device}", *overrides])
    rot, trans, moved, vecs = [], [], [], []
    t0 = time.perf_counter()
    for i, rgb, depth in frames:
        f = slam._new_frame(rgb, depth, None)
        T0 = torch.from_numpy(starts[i]).to(slam.keyframes.poses)
        res = slam.tracker.track(slam._tracking_field(T0), f.rgb, f.depth, T0, f.max_depth)
        T = res.pose.double().cpu().numpy()
        vecs.append(error_vectors(T, gt_map[i]))
        rot.append(np.linalg.norm(vecs[-1][:3])), trans.append(np.linalg.norm(vecs[-1][3:]))
        moved.append(pose_error(T, starts[i])[0])
    return {"overrides": overrides, "frames": len(rot), "rot_err_deg_mean": float(np.mean(rot)),
            "rot_err_deg_median": float(np.median(rot)), "trans_err_cm_mean": float(np.mean(trans)),
            "trans_err_cm_median": float(np.median(trans)), "start_moved_deg_mean": float(np.mean(moved)),
            "seconds_per_frame": (time.perf_counter() - t0) / max(len(rot), 1),
            "error_vector_mean": np.mean(vecs, 0).round(4).tolist()}   # a bias: rotation (deg), translation (cm)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    import torch

    from benchmarks.final_rounds import gt_in_estimate_frame
    from benchmarks.harness import machine
    from benchmarks.quality import make_dataset
    from benchmarks.slam_runs import write_json
    from plgslam.slam import SLAM
    settings = [(s.split(":", 1)[0], s.split(":", 1)[1].split(",") if ":" in s else []) for s in args.setting] \
        or [("default", [])]
    slam = SLAM.load(args.state, [f"device={args.device}"])
    dataset = make_dataset("synthetic_room", argparse.Namespace(frames=len(slam.refs)))
    gt_map = gt_in_estimate_frame(slam, np.asarray(dataset.gt_poses()))   # GT in the map's frame
    rng = np.random.default_rng(args.seed)
    idx = list(range(1, len(dataset), args.every))
    starts = {i: gt_map[i] @ perturbation(rng, args.perturb_deg, args.perturb_cm) for i in idx}
    frames = [(i, dataset[i].rgb, dataset[i].depth) for i in idx]
    rows = {}
    for name, overrides in settings:
        rows[name] = score(args.state, overrides, frames, gt_map, starts, args.device)
        print(f"[tracker_noise] {name}: {rows[name]}", file=sys.stderr, flush=True)
        write_json(args.out, {"state": args.state, "perturb_deg": args.perturb_deg, "perturb_cm": args.perturb_cm,
                              "seed": args.seed, "machine": machine(torch.device(args.device)), "rows": rows})
    print("| setting | rot. err. mean [deg] | median | trans. err. mean [cm] | median | s/frame |\n"
          "| --- | ---: | ---: | ---: | ---: | ---: |")
    for name, r in rows.items():
        print(f"| {name} | {r['rot_err_deg_mean']:.3f} | {r['rot_err_deg_median']:.3f} | {r['trans_err_cm_mean']:.2f} | "
              f"{r['trans_err_cm_median']:.2f} | {r['seconds_per_frame']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
