"""Azure Kinect recordings in the NICE-SLAM "Apartment" layout (as written by Open3D's Azure
Kinect reader and reconstruction system): ``color/*.jpg``, ``depth/*.png`` (uint16 mm), optional
``scene/trajectory.log`` and optional ``intrinsic.json``.

Assumptions (layout documented from NICE-SLAM's ``Azure`` loader and Open3D's tools):
- colour and depth pair by sorted file order; timestamps are frame numbers / 30 Hz;
- ``trajectory.log`` is Open3D's pose log: blocks of 5 lines, ``id id n`` then a 4x4 T_wc in
  OpenCV axes (NICE-SLAM flips y/z afterwards for its own OpenGL convention; we do not). The
  first number of each header line is the frame index;
- ``intrinsic.json`` is Open3D's ``{"width", "height", "intrinsic_matrix": [9, column-major]}``;
  without it the NICE-SLAM apartment.yaml values are used (1280x720, fx 607.4694,
  fy 607.4535, cx 636.9967, cy 369.2690) — pass ``intrinsics=`` for other recordings.
"""
from __future__ import annotations

import json

import numpy as np

from .base import DatasetError, FileRGBDDataset, Intrinsics, numeric_key, parse_intrinsics, sorted_files

__all__ = ["AzureDataset", "APARTMENT_INTRINSICS", "read_trajectory_log"]

APARTMENT_INTRINSICS = Intrinsics(607.4694213867188, 607.4534912109375, 636.9967041015625,
                                  369.2689514160156, 1280, 720)


def read_trajectory_log(path, n: int) -> np.ndarray:
    """(n, 4, 4) T_wc from an Open3D .log file (NaN for frames it does not list)."""
    lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    if len(lines) % 5:
        raise DatasetError(f"{path}: {len(lines)} lines, expected blocks of 5 (header + 4x4)")
    poses = np.full((n, 4, 4), np.nan)
    for b in range(0, len(lines), 5):
        try:
            idx = int(float(lines[b][0]))
            T = np.array([[float(v) for v in row] for row in lines[b + 1:b + 5]])
        except ValueError as e:
            raise DatasetError(f"{path}:{b + 1}: bad pose block ({e})") from e
        if T.shape != (4, 4):
            raise DatasetError(f"{path}:{b + 1}: pose block is not 4x4")
        if 0 <= idx < n:
            poses[idx] = T
    return poses


class AzureDataset(FileRGBDDataset):
    """A NICE-SLAM Apartment / Azure Kinect folder."""
    depth_scale = 1000.0

    def __init__(self, root, *, intrinsics=None, depth_scale=1000.0, **options):
        super().__init__(root, **options)
        self.depth_scale = float(depth_scale)
        self.rgb_paths = sorted_files(self.root / "color", ["*.jpg", "*.png"], numeric_key)
        self.depth_paths = sorted_files(self.root / "depth", ["*.png"], numeric_key)
        if len(self.rgb_paths) != len(self.depth_paths):
            raise DatasetError(f"{self.root}: {len(self.rgb_paths)} colour but {len(self.depth_paths)} depth images")
        n = len(self.rgb_paths)
        log = self.root / "scene" / "trajectory.log"
        poses = read_trajectory_log(log, n) if log.is_file() else None
        K = self._intrinsics(intrinsics)
        self._setup(np.arange(n, dtype=np.float64) / 30.0, poses, K)

    def _intrinsics(self, intrinsics) -> Intrinsics:
        path = self.root / "intrinsic.json"
        if intrinsics is None and path.is_file():
            try:
                d = json.loads(path.read_text())
                K = np.asarray(d["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T  # column-major
                return Intrinsics.from_K(K, d["width"], d["height"])
            except (KeyError, ValueError, TypeError) as e:
                raise DatasetError(f"{path}: bad intrinsics ({e})") from e
        return parse_intrinsics(intrinsics, APARTMENT_INTRINSICS.width, APARTMENT_INTRINSICS.height) or APARTMENT_INTRINSICS
