"""Trajectory (TUM format), metrics (JSON) and mesh (PLY) files."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from plgslam.datasets.base import pose_from_tq, rot_to_quat

__all__ = ["save_trajectory_tum", "load_trajectory_tum", "save_metrics_json", "save_mesh_ply", "to_jsonable"]


def save_trajectory_tum(path, timestamps, poses) -> None:
    """Write T_wc (N, 4, 4) as TUM lines ``t tx ty tz qx qy qz qw`` (non-finite poses skipped)."""
    poses = np.asarray(poses, dtype=np.float64)
    ts = np.asarray(timestamps, dtype=np.float64)
    if len(ts) != len(poses):
        raise ValueError(f"{len(ts)} timestamps for {len(poses)} poses")
    ok = np.isfinite(poses).all(axis=(1, 2))
    q = rot_to_quat(poses[ok, :3, :3]) if ok.any() else np.zeros((0, 4))
    lines = ["# timestamp tx ty tz qx qy qz qw (camera-to-world, OpenCV axes)"]
    for t, p, qq in zip(ts[ok], poses[ok, :3, 3], q):
        lines.append(" ".join([f"{t:.6f}"] + [f"{v:.7f}" for v in (*p, *qq)]))
    _mkdir(path).write_text("\n".join(lines) + "\n")


def load_trajectory_tum(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory file -> (timestamps (N,), T_wc (N, 4, 4))."""
    rows = [ln.split() for ln in Path(path).read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    if any(len(r) < 8 for r in rows):
        raise ValueError(f"{path}: every line needs 8 numbers (t tx ty tz qx qy qz qw)")
    a = np.array([[float(v) for v in r[:8]] for r in rows]).reshape(-1, 8)
    return a[:, 0], pose_from_tq(a[:, 1:4], a[:, 4:8])


def to_jsonable(x):
    """Recursively convert numpy scalars/arrays (and NaN/inf -> None) to plain JSON values."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    if isinstance(x, np.ndarray):
        return to_jsonable(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, Path):
        return str(x)
    return x


def save_metrics_json(path, metrics: dict) -> None:
    """Write a dict of metrics (numpy-safe, NaN -> null) as indented JSON."""
    _mkdir(path).write_text(json.dumps(to_jsonable(metrics), indent=2) + "\n")


def save_mesh_ply(path, mesh) -> None:
    """Write a trimesh.Trimesh as binary PLY (vertex colours kept)."""
    _mkdir(path).write_bytes(mesh.export(file_type="ply"))


def _mkdir(path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    return p
