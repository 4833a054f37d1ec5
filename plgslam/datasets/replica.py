"""Replica in the NICE-SLAM layout: ``results/frame%06d.jpg``, ``results/depth%06d.png``
(uint16, 6553.5 = 1 m) and ``traj.txt`` (one row-major 4x4 T_wc per line, OpenCV axes).

Intrinsics default to the NICE-SLAM renders (1200x680, fx=fy=600, cx=599.5, cy=339.5); a
``cam_params.json`` (Replica renderer: ``{"camera": {"w", "h", "fx", "fy", "cx", "cy",
"scale"}}``) in the scene folder or its parent, or the ``intrinsics`` argument, overrides them.
Timestamps are frame numbers (the renders have no clock).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .base import DatasetError, FileRGBDDataset, Intrinsics, numeric_key, parse_intrinsics, sorted_files

__all__ = ["ReplicaDataset", "REPLICA_INTRINSICS"]

REPLICA_INTRINSICS = Intrinsics(600.0, 600.0, 599.5, 339.5, 1200, 680)


def load_traj_rows(path: Path, n: int) -> np.ndarray:
    """(n, 4, 4) poses from a file with one row-major 4x4 per line."""
    try:
        m = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except Exception as e:  # noqa: BLE001
        raise DatasetError(f"{path}: cannot parse trajectory ({e})") from e
    if m.shape[1] != 16:
        raise DatasetError(f"{path}: expected 16 numbers per line, got {m.shape[1]}")
    if len(m) < n:
        raise DatasetError(f"{path}: {len(m)} poses for {n} frames")
    return m[:n].reshape(n, 4, 4)


class ReplicaDataset(FileRGBDDataset):
    """A NICE-SLAM Replica scene folder (e.g. ``Replica/room0``)."""
    depth_scale = 6553.5

    def __init__(self, root, *, intrinsics=None, depth_scale=None, cam_file=None, **options):
        super().__init__(root, **options)
        res = self.root / "results"
        self.rgb_paths = sorted_files(res, ["frame*.jpg", "frame*.png"], numeric_key)
        self.depth_paths = sorted_files(res, ["depth*.png"], numeric_key)
        if len(self.rgb_paths) != len(self.depth_paths):
            raise DatasetError(f"{res}: {len(self.rgb_paths)} colour but {len(self.depth_paths)} depth images")
        K, scale = self._camera(cam_file)
        self.depth_scale = float(depth_scale or scale)
        K = parse_intrinsics(intrinsics, K.width, K.height) or K
        traj = self.root / "traj.txt"
        poses = load_traj_rows(traj, len(self.rgb_paths)) if traj.is_file() else None
        self._setup(np.arange(len(self.rgb_paths), dtype=np.float64), poses, K)

    def _camera(self, cam_file):
        cands = [Path(cam_file)] if cam_file else [self.root / "cam_params.json", self.root.parent / "cam_params.json"]
        for p in cands:
            if p.is_file():
                try:
                    c = json.loads(p.read_text())["camera"]
                    return Intrinsics(c["fx"], c["fy"], c["cx"], c["cy"], c["w"], c["h"]), float(c.get("scale", 6553.5))
                except (KeyError, ValueError, TypeError) as e:
                    raise DatasetError(f"{p}: bad camera file ({e})") from e
            if cam_file:
                raise DatasetError(f"{p}: camera file not found")
        return REPLICA_INTRINSICS, 6553.5
